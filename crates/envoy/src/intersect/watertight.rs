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

use super::TriangleHit;
use crate::Ray;
use envoy_math::Vec3;

/// A ray prepared for [`WatertightRay::intersect`]: axis permutation and shear constants.
#[derive(Clone, Copy, Debug)]
pub struct WatertightRay {
    origin: [f32; 3],
    /// Permuted axes: `kz` is the direction's largest component.
    kx: usize,
    ky: usize,
    kz: usize,
    /// Shear: `sx = dx/dz`, `sy = dy/dz`, `sz = 1/dz` (in permuted axes).
    sx: f32,
    sy: f32,
    sz: f32,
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
            kx,
            ky,
            kz,
            sx: dir[kx] / dir[kz],
            sy: dir[ky] / dir[kz],
            sz: 1.0 / dir[kz],
        }
    }

    /// The vertex `p` in the ray's sheared frame: `(x, y)` across the ray, `z` along it.
    #[inline(always)]
    fn transform(&self, p: Vec3) -> [f32; 3] {
        let p = p.to_array();
        let a = [
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        ];
        let (ax, ay, az) = (a[self.kx], a[self.ky], a[self.kz]);
        [ax - self.sx * az, ay - self.sy * az, self.sz * az]
    }

    /// The hit of this ray with triangle `tri` at a `t` in `[tmin, tmax]`, if any.
    /// Zero-area triangles and rays in the triangle's plane miss.
    #[inline(always)]
    pub fn intersect(&self, tri: &[Vec3; 3], tmin: f32, tmax: f32) -> Option<TriangleHit> {
        let a = self.transform(tri[0]);
        let b = self.transform(tri[1]);
        let c = self.transform(tri[2]);
        let edge = |p: &[f32; 3], q: &[f32; 3]| {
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
        let t = (u * a[2] + v * b[2] + w * c[2]) * inv_det;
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
}
