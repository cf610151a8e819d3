//! [`TriangleBvh`]: a BVH over a triangle mesh, ready for ray queries.

use crate::build::{BuildOptions, BuildScratch, build_bvh2_into};
use crate::bvh::{Bvh2, BvhStats};
use crate::intersect::WatertightRay;
use crate::traverse::{Counters, LeafQuery, RayStats, traverse_bvh2};
use crate::{Hit, Ray, TriangleMesh};
use envoy_math::{Aabb, Vec3};
use rayon::prelude::*;

/// Rays per rayon task in the batch queries: large enough to amortise scheduling, small
/// enough to balance two cores on uneven rays.
const RAYS_PER_TASK: usize = 256;

/// A triangle mesh's BVH together with the triangles copied into leaf order.
///
/// Leaves then read their triangles from consecutive memory, with no index indirection; the
/// copy costs 36 bytes per triangle. Hits report the caller's original triangle index.
///
/// For a scene that changes every frame, [`TriangleBvh::rebuild`] builds again into the same
/// memory (the tree, the triangle copy and the builder's working buffers are all reused).
#[derive(Debug)]
pub struct TriangleBvh {
    bvh: Bvh2,
    /// `tris[k]` is triangle `bvh.prim_indices[k]`.
    tris: Vec<[Vec3; 3]>,
    options: BuildOptions,
    scratch: BuildScratch,
}

impl Clone for TriangleBvh {
    /// Clones the tree and triangles; the clone starts with empty working buffers.
    fn clone(&self) -> Self {
        Self {
            bvh: self.bvh.clone(),
            tris: self.tris.clone(),
            options: self.options,
            scratch: BuildScratch::default(),
        }
    }
}

impl TriangleBvh {
    /// Builds a BVH over `mesh` with `options`, on the current rayon pool (call inside
    /// [`rayon::ThreadPool::install`] to choose the thread count). Triangles that cannot be hit
    /// (a NaN or infinite vertex, or zero area: see [`TriangleMesh::is_hittable`]) are left out.
    pub fn build(mesh: &TriangleMesh<'_>, options: &BuildOptions) -> Self {
        let mut bvh = Self {
            bvh: Bvh2::empty(),
            tris: Vec::new(),
            options: *options,
            scratch: BuildScratch::default(),
        };
        bvh.rebuild(mesh);
        bvh
    }

    /// Builds again over `mesh` (the same mesh after its vertices moved, or another one) with
    /// the same options, reusing all memory from the previous build.
    pub fn rebuild(&mut self, mesh: &TriangleMesh<'_>) {
        let mut boxes = std::mem::take(&mut self.scratch.boxes);
        (0..mesh.triangle_count())
            .into_par_iter()
            .with_min_len(1 << 12)
            .map(|i| {
                if mesh.is_hittable(i) {
                    mesh.triangle_bounds(i)
                } else {
                    Aabb::EMPTY
                }
            })
            .collect_into_vec(&mut boxes);
        build_bvh2_into(&boxes, &self.options, &mut self.scratch, &mut self.bvh);
        self.scratch.boxes = boxes;
        self.bvh
            .prim_indices
            .par_iter()
            .with_min_len(1 << 12)
            .map(|&i| mesh.triangle(i as usize))
            .collect_into_vec(&mut self.tris);
    }

    /// Frees the builder's working buffers (about 100 bytes per triangle) that are kept for
    /// [`TriangleBvh::rebuild`]; the tree stays usable.
    pub fn release_build_memory(&mut self) {
        self.scratch = BuildScratch::default();
    }

    /// The tree.
    pub fn bvh(&self) -> &Bvh2 {
        &self.bvh
    }

    /// The options it was built with.
    pub fn options(&self) -> &BuildOptions {
        &self.options
    }

    /// Triangles in the tree (those that cannot be hit are not).
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// Bounds of every triangle in the tree.
    pub fn bounds(&self) -> Aabb {
        self.bvh.bounds()
    }

    /// Tree statistics; `memory_bytes` includes the leaf-ordered triangle copy.
    pub fn stats(&self) -> BvhStats {
        let mut s = self.bvh.stats();
        s.memory_bytes += std::mem::size_of_val(self.tris.as_slice());
        s
    }

    /// The closest hit along `ray` within `[tmin, tmax]`, or `None`.
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        self.closest(ray, &mut ())
    }

    /// As [`TriangleBvh::intersect`], adding the work done to `stats`.
    pub fn intersect_counted(&self, ray: &Ray, stats: &mut RayStats) -> Option<Hit> {
        stats.rays += 1;
        self.closest(ray, stats)
    }

    /// Some hit along `ray` within `[tmin, tmax]` (the first found, not the closest), or `None`.
    #[inline]
    pub fn intersect_any(&self, ray: &Ray) -> Option<Hit> {
        self.any(ray, &mut ())
    }

    /// True when anything lies along `ray` within `[tmin, tmax]`: the shadow-ray query.
    #[inline]
    pub fn occluded(&self, ray: &Ray) -> bool {
        self.any(ray, &mut ()).is_some()
    }

    /// As [`TriangleBvh::intersect_any`], adding the work done to `stats`.
    pub fn intersect_any_counted(&self, ray: &Ray, stats: &mut RayStats) -> Option<Hit> {
        stats.rays += 1;
        self.any(ray, stats)
    }

    /// Closest hits for many rays, in parallel on the current rayon pool. `hits[i]` receives
    /// ray `i`'s hit or [`Hit::MISS`]. Panics if the slices differ in length.
    pub fn intersect_batch(&self, rays: &[Ray], hits: &mut [Hit]) {
        self.batch(rays, hits, |r, _| Hit::from_option(self.intersect(r)));
    }

    /// As [`TriangleBvh::intersect_batch`], returning the work done.
    pub fn intersect_batch_counted(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats {
        self.batch(rays, hits, |r, s| {
            Hit::from_option(self.intersect_counted(r, s))
        })
    }

    /// Any-hit queries for many rays in parallel; `hits[i]` is some hit of ray `i` or
    /// [`Hit::MISS`]. Panics if the slices differ in length.
    pub fn intersect_any_batch(&self, rays: &[Ray], hits: &mut [Hit]) {
        self.batch(rays, hits, |r, _| Hit::from_option(self.intersect_any(r)));
    }

    /// As [`TriangleBvh::intersect_any_batch`], returning the work done.
    pub fn intersect_any_batch_counted(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats {
        self.batch(rays, hits, |r, s| {
            Hit::from_option(self.intersect_any_counted(r, s))
        })
    }

    fn batch<F>(&self, rays: &[Ray], hits: &mut [Hit], f: F) -> RayStats
    where
        F: Fn(&Ray, &mut RayStats) -> Hit + Sync,
    {
        assert_eq!(rays.len(), hits.len(), "one hit slot per ray");
        rays.par_chunks(RAYS_PER_TASK)
            .zip(hits.par_chunks_mut(RAYS_PER_TASK))
            .map(|(rays, hits)| {
                let mut stats = RayStats::default();
                for (r, h) in rays.iter().zip(hits) {
                    *h = f(r, &mut stats);
                }
                stats
            })
            .reduce(RayStats::default, RayStats::merge)
    }

    #[inline(always)]
    fn closest<C: Counters>(&self, ray: &Ray, counters: &mut C) -> Option<Hit> {
        self.query::<false, C>(ray, counters)
    }

    #[inline(always)]
    fn any<C: Counters>(&self, ray: &Ray, counters: &mut C) -> Option<Hit> {
        self.query::<true, C>(ray, counters)
    }

    #[inline(always)]
    fn query<const ANY: bool, C: Counters>(&self, ray: &Ray, counters: &mut C) -> Option<Hit> {
        if !ray.is_valid() {
            return None;
        }
        let mut q = TriangleQuery::<ANY> {
            tris: &self.tris,
            ids: &self.bvh.prim_indices,
            ray: WatertightRay::new(ray),
            tmin: ray.tmin,
            tmax: ray.tmax,
            hit: None,
        };
        traverse_bvh2(&self.bvh.nodes, ray, &mut q, counters);
        q.hit
    }
}

/// The leaf test for triangles: closest hit (`ANY = false`) or first hit (`ANY = true`).
struct TriangleQuery<'a, const ANY: bool> {
    tris: &'a [[Vec3; 3]],
    ids: &'a [u32],
    ray: WatertightRay,
    tmin: f32,
    /// The far end of the ray, shrunk to the closest hit so far.
    tmax: f32,
    hit: Option<Hit>,
}

impl<const ANY: bool> LeafQuery for TriangleQuery<'_, ANY> {
    const ANY_HIT: bool = ANY;

    #[inline(always)]
    fn tmax(&self) -> f32 {
        self.tmax
    }

    #[inline(always)]
    fn leaf(&mut self, first: u32, count: u32) -> bool {
        let range = first as usize..(first + count) as usize;
        let mut found = false;
        for (tri, &id) in self.tris[range.clone()].iter().zip(&self.ids[range]) {
            if let Some(h) = self.ray.intersect(tri, self.tmin, self.tmax) {
                self.tmax = h.t;
                self.hit = Some(Hit {
                    t: h.t,
                    prim: id,
                    u: h.u,
                    v: h.v,
                });
                found = true;
                if ANY {
                    break;
                }
            }
        }
        found
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Builder;
    use crate::procedural::sphere;

    #[test]
    fn rebuild_reuses_memory_and_matches_a_fresh_build() {
        let meshes = [sphere(40, 80), sphere(8, 12), sphere(60, 90), sphere(2, 3)];
        for builder in Builder::ALL.iter().copied() {
            let opts = BuildOptions::with_builder(builder);
            let mut bvh = TriangleBvh::build(&meshes[0], &opts);
            for m in &meshes {
                bvh.rebuild(m);
                let fresh = TriangleBvh::build(m, &opts);
                assert_eq!(bvh.bvh.nodes, fresh.bvh.nodes, "{builder}");
                assert_eq!(bvh.bvh.prim_indices, fresh.bvh.prim_indices, "{builder}");
                assert_eq!(bvh.tris, fresh.tris, "{builder}");
            }
            bvh.rebuild(&TriangleMesh::empty());
            assert!(bvh.bvh().is_empty() && bvh.triangle_count() == 0);
            bvh.release_build_memory();
            let r = Ray::new(Vec3::new(0.0, 0.0, -5.0), Vec3::new(0.0, 0.0, 1.0));
            assert!(bvh.intersect(&r).is_none());
            let copy = bvh.clone();
            assert!(copy.bvh().is_empty());
        }
    }
}
