//! The watertight ray–triangle test of Woop, Benthin & Wald, "Watertight Ray/Triangle
//! Intersection" (JCGT 2013) — the kernel every traversal and the brute-force oracle use.
//!
//! Per ray, the axes are permuted so that the direction's largest component is `z`, and a shear
//! maps the ray to the `+z` axis through the origin. Each triangle vertex `p` is then taken to
//! 2D by `(p − o)` followed by that shear. The three edge functions are 2D cross products of
//! transformed vertices — Plücker products `(p × q) · d` written in the ray's own frame:
//!
//! ```text
//!   U = Cx·By − Cy·Bx,   V = Ax·Cy − Ay·Cx,   W = Bx·Ay − By·Ax.
//! ```
//!
//! Why this is watertight where the 3D Plücker form ([`super::intersect_pluecker`]) is only
//! watertight along edges: every vertex is transformed by the *same* arithmetic in every
//! triangle that uses it, so two triangles sharing an edge compute the same two products with
//! the operands swapped (exact negatives), and all triangles around a vertex see the *same*
//! rounded 2D point. A ray aimed exactly at a vertex therefore meets a consistent fan of
//! triangles around one point near the origin and cannot slip through, whereas the 3D form
//! evaluates each spoke edge with independent rounding noise (all spokes are exactly zero for
//! such a ray, and the noise can give them all one sign). `fl(a·b) − fl(c·d)` has the sign of
//! `fl(a·b) − fl(c·d)` exactly; only a zero is ambiguous, and then the edge function is
//! recomputed in `f64` (the paper's fallback). Both faces are hit.
//!
//! **The hit distance** is not the paper's `t = (U·Az + V·Bz + W·Cz) / (U + V + W)`: that
//! interpolates the vertices' distances with edge functions computed from coordinates
//! relative to the ray's origin, which cancel badly for long, thin triangles. On sponza's
//! slivers (edges 11.7 and 0.013 long, rays at 40–70° to them) it was off by 2·10⁻⁵ to
//! 1.7·10⁻⁴, against an exact (`f64`) value that Embree's kernel matched to 10⁻⁸. So the hit
//! is decided by the edge functions, which is what makes the test watertight, and `t` is the
//! distance to the triangle's plane, `(v0 − o)·n / (d·n)` with `n = (v1 − v0) × (v2 − v0)`
//! ([`plane_t`]). Its error is a few ulps of `|v0 − o| / cos θ`: on the same rays it is
//! within 3·10⁻⁸ of the exact value.

use super::TriangleHit;
use crate::Ray;
use envoy_math::Vec3;

/// The distance along `dir` from `origin` to the plane of the triangle `v0 v1 v2`:
/// `(v0 − o)·n / (d·n)` with `n = (v1 − v0) × (v2 − v0)` (see the module documentation). NaN or
/// infinite for a degenerate triangle or a ray parallel to the plane. Generic over the lane
/// type, so that the scalar, pack and packet kernels compute it with the same operations in
/// the same order, and so get the same bits.
#[inline(always)]
pub(crate) fn plane_t<L: envoy_math::Lane>(
    v0: Vec3<L>,
    v1: Vec3<L>,
    v2: Vec3<L>,
    origin: Vec3<L>,
    dir: Vec3<L>,
) -> L {
    plane_distance(v0, plane_normal(v0, v1, v2), origin, dir)
}

/// The unnormalised normal `(v1 − v0) × (v2 − v0)` of [`plane_t`].
#[inline(always)]
pub(crate) fn plane_normal<L: envoy_math::Lane>(v0: Vec3<L>, v1: Vec3<L>, v2: Vec3<L>) -> Vec3<L> {
    (v1 - v0).cross(v2 - v0)
}

/// [`plane_t`] for the plane through `v0` with normal `n` ([`plane_normal`]): one triangle's
/// normal serves a whole packet of rays.
#[inline(always)]
pub(crate) fn plane_distance<L: envoy_math::Lane>(
    v0: Vec3<L>,
    n: Vec3<L>,
    origin: Vec3<L>,
    dir: Vec3<L>,
) -> L {
    (v0 - origin).dot(n) / dir.dot(n)
}

/// A ray prepared for [`WatertightRay::intersect`]: axis permutation and shear constants.
#[derive(Clone, Copy, Debug)]
pub struct WatertightRay {
    origin: [f32; 3],
    dir: [f32; 3],
    /// Permuted axes: `kz` is the direction's largest component.
    kx: usize,
    ky: usize,
    kz: usize,
    /// Shear: `sx = dx/dz`, `sy = dy/dz` (in permuted axes).
    sx: f32,
    sy: f32,
}

impl WatertightRay {
    /// Prepares `ray` (any valid ray; see [`Ray::is_valid`]).
    #[inline]
    pub fn new(ray: &Ray) -> Self {
        let d = ray.dir.abs();
        let kz = if d.x >= d.y && d.x >= d.z {
            0
        } else if d.y >= d.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        let dir = ray.dir.to_array();
        // Keep the winding of the permuted frame when the main axis points backwards.
        if dir[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        Self {
            origin: ray.origin.to_array(),
            dir,
            kx,
            ky,
            kz,
            sx: dir[kx] / dir[kz],
            sy: dir[ky] / dir[kz],
        }
    }

    /// The vertex `p` in the ray's sheared frame, `(x, y)` across the ray.
    #[inline(always)]
    fn transform(&self, p: Vec3) -> [f32; 2] {
        let p = p.to_array();
        let a = [
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        ];
        let (ax, ay, az) = (a[self.kx], a[self.ky], a[self.kz]);
        [ax - self.sx * az, ay - self.sy * az]
    }

    /// The hit of this ray with triangle `tri` at a `t` in `[tmin, tmax]`, if any.
    /// Zero-area triangles and rays in the triangle's plane miss.
    #[inline(always)]
    pub fn intersect(&self, tri: &[Vec3; 3], tmin: f32, tmax: f32) -> Option<TriangleHit> {
        let a = self.transform(tri[0]);
        let b = self.transform(tri[1]);
        let c = self.transform(tri[2]);
        let edge = |p: &[f32; 2], q: &[f32; 2]| {
            let e = q[0] * p[1] - q[1] * p[0];
            if e == 0.0 {
                // Exactly zero in f32 says nothing about the sign: recompute exactly-ish.
                (q[0] as f64 * p[1] as f64 - q[1] as f64 * p[0] as f64) as f32
            } else {
                e
            }
        };
        let u = edge(&b, &c); // opposite a (weight of v0)
        let v = edge(&c, &a); // opposite b (weight of v1)
        let w = edge(&a, &b); // opposite c (weight of v2)
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 || det.is_nan() {
            return None; // the ray lies in the triangle's plane, or the triangle is degenerate
        }
        let inv_det = 1.0 / det;
        let t = plane_t(
            tri[0],
            tri[1],
            tri[2],
            Vec3::from_array(self.origin),
            Vec3::from_array(self.dir),
        );
        // Written so that NaN fails; an infinite `t` (overflow) fails too.
        if !(t >= tmin && t <= tmax && t.is_finite()) {
            return None;
        }
        Some(TriangleHit {
            t,
            u: (v * inv_det).clamp(0.0, 1.0),
            v: (w * inv_det).clamp(0.0, 1.0),
        })
    }
}

/// One-shot form of [`WatertightRay::intersect`] (prepares the ray each call).
#[inline]
pub fn intersect_watertight(ray: &Ray, tri: &[Vec3; 3]) -> Option<TriangleHit> {
    WatertightRay::new(ray).intersect(tri, ray.tmin, ray.tmax)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::intersect::intersect_moller_trumbore;

    const TRI: [Vec3; 3] = [
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(0.0, 1.0, 0.0),
    ];

    #[test]
    fn agrees_with_moller_trumbore_on_plain_hits() {
        let o = Vec3::new(0.2, 0.3, -1.0);
        for d in [
            Vec3::new(0.0, 0.0, 2.0),
            Vec3::new(0.1, -0.05, 1.0),
            Vec3::new(-0.1, 0.1, 0.9),
        ] {
            let r = Ray::new(o, d);
            let h = intersect_watertight(&r, &TRI).unwrap();
            let m = intersect_moller_trumbore(o, d, 0.0, f32::INFINITY, &TRI).unwrap();
            assert!((h.t - m.t).abs() < 1e-6, "{h:?} {m:?}");
            assert!(
                (h.u - m.u).abs() < 1e-6 && (h.v - m.v).abs() < 1e-6,
                "{h:?} {m:?}"
            );
        }
    }

    #[test]
    fn both_faces_range_and_backward_main_axis() {
        let r = Ray::new(Vec3::new(0.2, 0.3, 1.0), Vec3::new(0.0, 0.0, -1.0));
        assert!((intersect_watertight(&r, &TRI).unwrap().t - 1.0).abs() < 1e-6);
        let short = Ray::segment(r.origin, r.dir, 0.0, 0.5);
        assert!(intersect_watertight(&short, &TRI).is_none());
        let away = Ray::new(r.origin, -r.dir);
        assert!(intersect_watertight(&away, &TRI).is_none());
        // Main axis x, pointing backwards.
        let tri_x = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
        ];
        let rx = Ray::new(Vec3::new(2.0, 0.25, 0.25), Vec3::new(-1.0, 0.0, 0.0));
        let h = intersect_watertight(&rx, &tri_x).unwrap();
        assert!((h.t - 2.0).abs() < 1e-6 && (h.u - 0.25).abs() < 1e-6 && (h.v - 0.25).abs() < 1e-6);
    }

    #[test]
    fn degenerate_and_in_plane_rays_miss() {
        let line = [TRI[0], TRI[1], Vec3::new(2.0, 0.0, 0.0)];
        let r = Ray::new(Vec3::new(0.5, 0.0, -1.0), Vec3::new(0.0, 0.0, 1.0));
        assert!(intersect_watertight(&r, &line).is_none());
        let inplane = Ray::new(Vec3::new(-1.0, 0.2, 0.0), Vec3::new(1.0, 0.0, 0.0));
        assert!(intersect_watertight(&inplane, &TRI).is_none());
    }

    #[test]
    fn a_fan_is_hit_through_its_centre_vertex() {
        // Twelve triangles around a slightly raised centre; rays from above (steeper than the
        // fan's slopes, so its projection never folds) aimed exactly at the centre vertex.
        let c = Vec3::new(0.3, -0.2, 0.1);
        let ring: Vec<Vec3> = (0..12)
            .map(|k| {
                let a = k as f32 / 12.0 * std::f32::consts::TAU;
                c + Vec3::new(a.cos() * 0.01, a.sin() * 0.01, -0.0005 * (k % 3) as f32)
            })
            .collect();
        let tris: Vec<[Vec3; 3]> = (0..12).map(|k| [c, ring[k], ring[(k + 1) % 12]]).collect();
        let mut rng = crate::rays::Pcg32::new(4);
        for _ in 0..20_000 {
            let o = c + rng.unit_vector() * 3.0;
            let o = Vec3::new(o.x, o.y, o.z.abs() + 2.0);
            let r = Ray::new(o, c - o);
            assert!(
                tris.iter().any(|t| intersect_watertight(&r, t).is_some()),
                "ray {r:?} slipped through the centre vertex"
            );
        }
    }

    #[test]
    fn slivers_get_the_distance_to_their_plane() {
        // Two of sponza's slivers (edges about 11.6 and 0.014 long) and rays that hit them at
        // 40–60° from close by; the exact `t` was computed in f64. The paper's interpolated `t`
        // was off by 7.1e-5 and 1.7e-4 here.
        let cases = [
            (
                [
                    [-11.66476, 3.2705097, 5.8383107],
                    [-11.67276, 3.27851, 5.8483105],
                    [0.007240057, 3.2785103, 5.8483105],
                ],
                (
                    [-7.479144, 3.266766, 5.8508964],
                    [0.6678556, 0.48415074, -0.5653025],
                ),
                0.014750744_f64,
            ),
            (
                [
                    [11.614691, 3.2059603, 5.758311],
                    [11.61124, 3.2025099, 5.745311],
                    [0.007240057, 3.2025104, 5.745311],
                ],
                (
                    [2.7597122, 2.7731395, 5.4070206],
                    [0.6380484, 0.6046031, 0.47681165],
                ),
                0.710351105_f64,
            ),
        ];
        for (tri, (o, d), exact) in cases {
            let tri = tri.map(Vec3::from_array);
            let ray = Ray::new(Vec3::from_array(o), Vec3::from_array(d));
            let hit = intersect_watertight(&ray, &tri).expect("the sliver is hit");
            let err = (hit.t as f64 - exact).abs();
            assert!(
                err <= 4.0 * f32::EPSILON as f64 * exact,
                "t {} vs {exact}",
                hit.t
            );
        }
    }
}
