//! Rays and hits: the two records every query reads and writes.

use envoy_math::Vec3;

/// A ray `origin + t·dir` for `t` in `[tmin, tmax]`.
///
/// The layout is the on-disk ray record of `envoy rays` / `envoy trace`: eight little-endian
/// `f32` (ox oy oz dx dy dz tmin tmax), 32 bytes, so a ray file casts to `&[Ray]` directly.
///
/// `dir` need not be normalised; `t` is measured in units of `dir`. A ray whose direction is
/// zero, NaN or infinite, whose origin is not finite, or whose `tmin > tmax` (or is NaN) hits
/// nothing — queries report a miss, they never fail.
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Ray {
    /// Where the ray starts.
    pub origin: Vec3,
    /// The direction; any non-zero finite length.
    pub dir: Vec3,
    /// The smallest accepted hit distance.
    pub tmin: f32,
    /// The largest accepted hit distance (`f32::INFINITY` for an unbounded ray).
    pub tmax: f32,
}

impl Ray {
    /// A ray over `[0, +inf)`.
    #[inline]
    pub fn new(origin: Vec3, dir: Vec3) -> Self {
        Self::segment(origin, dir, 0.0, f32::INFINITY)
    }

    /// A ray over `[tmin, tmax]`.
    #[inline]
    pub fn segment(origin: Vec3, dir: Vec3, tmin: f32, tmax: f32) -> Self {
        Self {
            origin,
            dir,
            tmin,
            tmax,
        }
    }

    /// The point at distance `t`.
    #[inline]
    pub fn at(&self, t: f32) -> Vec3 {
        self.origin + self.dir * t
    }

    /// True when the ray can hit anything at all: finite origin, finite non-zero direction and
    /// `tmin ≤ tmax` (neither NaN). Queries test this first and report a miss otherwise.
    #[inline]
    pub fn is_valid(&self) -> bool {
        // Every term evaluated and combined with `&`: no branch per term (every query starts
        // here, and the terms are almost always true). `|x| < ∞` is false for NaN and ±∞, and
        // `tmin ≤ tmax` is false when either is NaN.
        let finite = |x: f32| x.abs() < f32::INFINITY;
        let (o, d) = (self.origin, self.dir);
        let all_finite = finite(o.x) & finite(o.y) & finite(o.z);
        let all_finite = all_finite & finite(d.x) & finite(d.y) & finite(d.z);
        let zero_dir = (d.x == 0.0) & (d.y == 0.0) & (d.z == 0.0);
        all_finite & !zero_dir & (self.tmin <= self.tmax)
    }
}

/// The closest intersection found along a ray.
///
/// The hit point is `(1 − u − v)·v0 + u·v1 + v·v2` for the triangle `prim`'s vertices, and also
/// `ray.at(t)`. The layout is the on-disk hit record of `envoy trace --hits`: `f32 t`, `u32
/// prim`, `f32 u`, `f32 v` (16 bytes, little-endian); a miss is written as [`Hit::MISS`].
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Hit {
    /// Distance along the ray, in units of its direction.
    pub t: f32,
    /// Index of the primitive (the triangle's index in the caller's mesh).
    pub prim: u32,
    /// Barycentric weight of the triangle's second vertex.
    pub u: f32,
    /// Barycentric weight of the triangle's third vertex.
    pub v: f32,
}

impl Hit {
    /// The record of a miss: `t = +inf`, `prim = 0xFFFF_FFFF`, `u = v = 0`.
    pub const MISS: Hit = Hit {
        t: f32::INFINITY,
        prim: u32::MAX,
        u: 0.0,
        v: 0.0,
    };

    /// True for a real hit, false for [`Hit::MISS`].
    #[inline]
    pub fn is_hit(&self) -> bool {
        self.prim != u32::MAX
    }

    /// `Some(self)` for a hit, `None` for a miss record.
    #[inline]
    pub fn to_option(self) -> Option<Hit> {
        self.is_hit().then_some(self)
    }

    /// The miss record for `None`.
    #[inline]
    pub fn from_option(hit: Option<Hit>) -> Hit {
        hit.unwrap_or(Hit::MISS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_sizes_match_the_file_formats() {
        assert_eq!(core::mem::size_of::<Ray>(), 32);
        assert_eq!(core::mem::size_of::<Hit>(), 16);
    }

    #[test]
    fn invalid_rays_are_recognised() {
        let o = Vec3::ZERO;
        assert!(Ray::new(o, Vec3::new(0.0, 0.0, 1.0)).is_valid());
        assert!(!Ray::new(o, Vec3::ZERO).is_valid());
        assert!(!Ray::new(o, Vec3::new(f32::NAN, 0.0, 1.0)).is_valid());
        assert!(!Ray::new(Vec3::new(f32::INFINITY, 0.0, 0.0), Vec3::ONE).is_valid());
        assert!(!Ray::segment(o, Vec3::ONE, 2.0, 1.0).is_valid());
        assert!(!Ray::segment(o, Vec3::ONE, f32::NAN, 1.0).is_valid());
        assert!(!Ray::segment(o, Vec3::ONE, 0.0, f32::NAN).is_valid());
    }

    #[test]
    fn validity_matches_its_definition_on_every_special_value() {
        // The branch-free form against the definition term by term, over every combination
        // of special values in each field.
        let specials = [
            0.0,
            -0.0,
            1.0,
            -2.5,
            f32::MIN_POSITIVE,
            f32::MAX,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        let definition = |r: &Ray| {
            r.origin.is_finite()
                && r.dir.is_finite()
                && r.dir != Vec3::ZERO
                && r.tmin <= r.tmax
                && !r.tmax.is_nan()
        };
        let mut checked = 0;
        for &a in &specials {
            for &b in &specials {
                for &c in &specials {
                    let v = Vec3::new(a, b, c);
                    for (t0, t1) in [(0.0, f32::INFINITY), (a, b), (b, a), (c, 1.0)] {
                        for (origin, dir) in [(v, Vec3::ONE), (Vec3::ONE, v)] {
                            let r = Ray::segment(origin, dir, t0, t1);
                            assert_eq!(r.is_valid(), definition(&r), "{r:?}");
                            checked += 1;
                        }
                    }
                }
            }
        }
        assert_eq!(checked, 9 * 9 * 9 * 8);
    }
}
