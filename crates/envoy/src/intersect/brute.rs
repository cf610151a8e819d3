//! The brute-force intersector: every ray against every triangle. The test oracle.

use crate::intersect::WatertightRay;
use crate::{Hit, Ray, TriangleMesh};
use envoy_math::Vec3;

/// Tests a ray against every triangle of a mesh, with the same kernel as the BVH traversal.
///
/// Slow by design (O(triangles) per ray); it is what BVH results are checked against. Ties in
/// `t` go to the lowest primitive index.
pub struct BruteForce {
    tris: Vec<[Vec3; 3]>,
}

impl BruteForce {
    /// Copies the mesh's triangles into a flat array. Triangles that cannot be hit
    /// ([`TriangleMesh::is_hittable`]) are replaced by a point that nothing hits, as the BVH
    /// builders leave them out.
    pub fn new(mesh: &TriangleMesh<'_>) -> Self {
        Self {
            tris: (0..mesh.triangle_count())
                .map(|i| {
                    if mesh.is_hittable(i) {
                        mesh.triangle(i)
                    } else {
                        [Vec3::ZERO; 3]
                    }
                })
                .collect(),
        }
    }

    /// The closest hit along `ray`, or `None`.
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        if !ray.is_valid() {
            return None;
        }
        let wr = WatertightRay::new(ray);
        let mut best: Option<Hit> = None;
        let mut tmax = ray.tmax;
        for (i, tri) in self.tris.iter().enumerate() {
            if let Some(h) = wr.intersect(tri, ray.tmin, tmax)
                && best.is_none_or(|b| h.t < b.t)
            {
                tmax = h.t;
                best = Some(Hit {
                    t: h.t,
                    prim: i as u32,
                    u: h.u,
                    v: h.v,
                });
            }
        }
        best
    }

    /// True when anything lies along `ray` within `[tmin, tmax]`.
    pub fn occluded(&self, ray: &Ray) -> bool {
        if !ray.is_valid() {
            return false;
        }
        let wr = WatertightRay::new(ray);
        self.tris
            .iter()
            .any(|tri| wr.intersect(tri, ray.tmin, ray.tmax).is_some())
    }
}
