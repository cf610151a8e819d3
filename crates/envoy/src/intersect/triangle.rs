//! Scalar ray–triangle tests.
//!
//! [`intersect_pluecker`] is the one traversal uses. It follows Embree's robust Plücker
//! intersector (Woop et al.; see also "Watertight Ray/Triangle Intersection", JCGT 2013, which
//! solves the same problem by a shear): each edge is tested by the sign of a Plücker product
//! computed from the two edge vertices *relative to the ray origin*,
//!
//! ```text
//!   E(p, q) = ((q − p) × (q + p)) · d,
//! ```
//!
//! Two triangles sharing an edge evaluate it from the same two vertices in opposite order, and
//! `(p − q) = −(q − p)`, `p + q = q + p` hold exactly in IEEE arithmetic, so their edge values are
//! exact negatives: a ray can never slip between them (watertight). Edge values that are zero or
//! within rounding of zero are accepted on both sides, so a ray through an edge or vertex hits at
//! least one of the triangles there. Both faces are hit (no backface culling).
//!
//! [`intersect_moller_trumbore`] (Möller & Trumbore 1997) is the classic, slightly cheaper test;
//! it is kept as a comparison and is *not* watertight.

use envoy_math::Vec3;

/// Distance and barycentrics of a ray–triangle hit (`point = (1−u−v)·v0 + u·v1 + v·v2`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TriangleHit {
    /// Distance along the ray.
    pub t: f32,
    /// Weight of the second vertex.
    pub u: f32,
    /// Weight of the third vertex.
    pub v: f32,
}

/// Watertight Plücker ray–triangle test; `Some` when the ray meets the triangle at a `t` in
/// `[tmin, tmax]`. Degenerate (zero-area) triangles and rays in the triangle's plane miss.
#[inline(always)]
pub fn intersect_pluecker(
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    tmax: f32,
    tri: &[Vec3; 3],
) -> Option<TriangleHit> {
    // Vertices relative to the ray origin: every product below is then small near the ray.
    let v0 = tri[0] - origin;
    let v1 = tri[1] - origin;
    let v2 = tri[2] - origin;
    let e0 = v2 - v0;
    let e1 = v0 - v1;
    let e2 = v1 - v2;

    // Edge functions: U belongs to edge v0→v2 (opposite v1), V to v1→v0 (opposite v2),
    // W to v2→v1 (opposite v0). Inside means all three share a sign.
    let u = e0.cross(v2 + v0).dot(dir);
    let v = e1.cross(v0 + v1).dot(dir);
    let w = e2.cross(v1 + v2).dot(dir);
    let uvw = u + v + w;
    let eps = f32::EPSILON * uvw.abs();
    let inside = u.min(v).min(w) >= -eps || u.max(v).max(w) <= eps;
    if !inside {
        return None;
    }

    // Geometric normal from two edges; `t` is the plane distance over the direction's part
    // along the normal. Its sign convention cancels in the quotient.
    let ng = e2.cross(e1);
    let den = ng.dot(dir);
    if den == 0.0 || uvw == 0.0 {
        return None; // ray in the triangle's plane, or a degenerate triangle
    }
    let t = v0.dot(ng) / den;
    // Written so that a NaN `t` fails; an infinite `t` (overflow at huge coordinates) fails too.
    if !(t >= tmin && t <= tmax && t.is_finite()) {
        return None;
    }
    let inv = 1.0 / uvw;
    Some(TriangleHit {
        t,
        u: (u * inv).clamp(0.0, 1.0),
        v: (v * inv).clamp(0.0, 1.0),
    })
}

/// Möller–Trumbore ray–triangle test (not watertight); `Some` for a hit in `[tmin, tmax]`.
#[inline(always)]
pub fn intersect_moller_trumbore(
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    tmax: f32,
    tri: &[Vec3; 3],
) -> Option<TriangleHit> {
    let e1 = tri[1] - tri[0];
    let e2 = tri[2] - tri[0];
    let p = dir.cross(e2);
    let det = e1.dot(p);
    if det == 0.0 || det.is_nan() {
        return None;
    }
    let inv_det = 1.0 / det;
    let s = origin - tri[0];
    let u = s.dot(p) * inv_det;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = dir.dot(q) * inv_det;
    if !(v >= 0.0 && u + v <= 1.0) {
        return None;
    }
    let t = e2.dot(q) * inv_det;
    if !(t >= tmin && t <= tmax) {
        return None;
    }
    Some(TriangleHit { t, u, v })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRI: [Vec3; 3] = [
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(0.0, 1.0, 0.0),
    ];

    #[test]
    fn kernels_agree_on_a_plain_hit() {
        let o = Vec3::new(0.2, 0.3, -1.0);
        let d = Vec3::new(0.0, 0.0, 2.0);
        let p = intersect_pluecker(o, d, 0.0, f32::INFINITY, &TRI).unwrap();
        let m = intersect_moller_trumbore(o, d, 0.0, f32::INFINITY, &TRI).unwrap();
        assert!((p.t - 0.5).abs() < 1e-6 && (m.t - 0.5).abs() < 1e-6);
        assert!((p.u - 0.2).abs() < 1e-6 && (m.u - 0.2).abs() < 1e-6);
        assert!((p.v - 0.3).abs() < 1e-6 && (m.v - 0.3).abs() < 1e-6);
    }

    #[test]
    fn both_faces_hit_and_range_respected() {
        let o = Vec3::new(0.2, 0.3, 1.0);
        let d = Vec3::new(0.0, 0.0, -1.0);
        assert!(intersect_pluecker(o, d, 0.0, f32::INFINITY, &TRI).is_some());
        assert!(intersect_pluecker(o, d, 0.0, 0.5, &TRI).is_none());
        assert!(intersect_pluecker(o, d, 1.5, 2.0, &TRI).is_none());
        assert!(intersect_pluecker(o, -d, 0.0, f32::INFINITY, &TRI).is_none());
    }

    #[test]
    fn degenerate_and_parallel_miss() {
        let line = [TRI[0], TRI[1], Vec3::new(2.0, 0.0, 0.0)];
        let o = Vec3::new(0.5, 0.0, -1.0);
        let d = Vec3::new(0.0, 0.0, 1.0);
        assert!(intersect_pluecker(o, d, 0.0, f32::INFINITY, &line).is_none());
        let inplane = Vec3::new(1.0, 0.0, 0.0);
        let o2 = Vec3::new(-1.0, 0.2, 0.0);
        assert!(intersect_pluecker(o2, inplane, 0.0, f32::INFINITY, &TRI).is_none());
    }

    #[test]
    fn shared_edge_is_watertight() {
        // Two triangles sharing the diagonal of the unit square, wound consistently.
        let a = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
        ];
        let b = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        for i in 0..=1000 {
            let s = i as f32 / 1000.0;
            let o = Vec3::new(s, s, 1.0);
            let d = Vec3::new(0.001 * (i % 7) as f32, -0.002, -1.0);
            let o = o - d * 0.0;
            let hit_a = intersect_pluecker(o, d, 0.0, f32::INFINITY, &a).is_some();
            let hit_b = intersect_pluecker(o, d, 0.0, f32::INFINITY, &b).is_some();
            let p = o + d; // where it crosses z = 0
            let inside_square = (0.0..=1.0).contains(&p.x) && (0.0..=1.0).contains(&p.y);
            if inside_square {
                assert!(hit_a || hit_b, "ray {i} slipped through the shared edge");
            }
        }
    }
}
