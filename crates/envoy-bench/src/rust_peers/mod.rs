//! Peers from other Rust BVH crates (each behind its own cargo feature): `obvhs`, `bvh`
//! (svenstaro) and `parry3d`.
//!
//! Each crate's structure is wrapped in a type implementing [`RayPeer`]: single-ray closest-hit
//! and any-hit queries in Envoy's ray and hit types. The batch loops, the work counters and the
//! any-hit record are shared here, so a new peer only writes its per-ray queries (and, where it
//! can count them, its per-ray work).
//!
//! Hits are reported as Envoy reports them, so the agreement check applies unchanged: `t` in
//! units of the (unnormalised) ray direction, `prim` the triangle's index in the caller's mesh,
//! and `u`, `v` recomputed for the hit triangle with Envoy's Möller–Trumbore test (the crates
//! return no barycentrics, or ones in their own convention).

#![cfg_attr(
    not(any(feature = "obvhs", feature = "bvh-crate", feature = "parry")),
    allow(dead_code)
)]

use crate::report::Work;
use envoy::intersect::intersect_moller_trumbore;
use envoy::{Hit, Ray, TriangleMesh};
use rayon::prelude::*;

#[cfg(feature = "bvh-crate")]
pub mod bvh_crate;
#[cfg(feature = "obvhs")]
pub mod obvhs;
#[cfg(feature = "parry")]
pub mod parry;

/// Rays per rayon task in the batch loops (Envoy's own batch functions use the same size).
const RAYS_PER_TASK: usize = 256;

/// Runs `chunk` on matching chunks of `rays` and `hits`, [`RAYS_PER_TASK`] rays per rayon task
/// on `pool`: the batch loop of every peer whose API answers one ray (or one packet) per call.
pub fn for_each_chunk<F>(pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit], chunk: F)
where
    F: Fn(&[Ray], &mut [Hit]) + Sync,
{
    pool.install(|| {
        rays.par_chunks(RAYS_PER_TASK)
            .zip(hits.par_chunks_mut(RAYS_PER_TASK))
            .for_each(|(rays, hits)| chunk(rays, hits))
    });
}

/// The work of one query, as far as a crate lets it be seen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counted {
    /// BVH nodes whose box was tested or entered, where the crate's traversal exposes it.
    pub nodes: Option<u64>,
    /// Triangle tests.
    pub tris: u64,
}

/// A peer's built structure, queried one ray at a time.
///
/// Implementors write the per-ray queries; the batch and counter methods have default bodies,
/// which are monomorphised per implementor, so the per-ray calls inside them are static even
/// when the peer is used as `dyn RayPeer`.
pub trait RayPeer: Sync {
    /// The closest hit along `ray` in `[tmin, tmax]`, or [`Hit::MISS`].
    fn intersect(&self, ray: &Ray) -> Hit;

    /// Whether anything lies along `ray` in `[tmin, tmax]`.
    fn occluded(&self, ray: &Ray) -> bool;

    /// Bytes the structure holds (nodes, index arrays and the crate's own triangle copy).
    fn memory_bytes(&self) -> Option<usize>;

    /// The work of one closest-hit (`any = false`) or any-hit query, where the crate lets it be
    /// counted; `None` when it does not. Untimed: may run a slower, instrumented traversal that
    /// visits the same nodes.
    fn count(&self, ray: &Ray, any: bool) -> Option<Counted> {
        let _ = (ray, any);
        None
    }

    /// Closest hits of `rays` into `hits`, spread over `pool`.
    fn intersect_batch(&self, pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit]) {
        for_each_chunk(pool, rays, hits, |rays, hits| {
            for (r, h) in rays.iter().zip(hits) {
                *h = self.intersect(r);
            }
        });
    }

    /// Any-hit queries of `rays` into `hits` (a hit is recorded as [`occluded_hit`]).
    fn occluded_batch(&self, pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit]) {
        for_each_chunk(pool, rays, hits, |rays, hits| {
            for (r, h) in rays.iter().zip(hits) {
                *h = if self.occluded(r) {
                    occluded_hit()
                } else {
                    Hit::MISS
                };
            }
        });
    }

    /// Closest-hit and any-hit work over `rays`, or `None` when the crate exposes none.
    fn counters(&self, pool: &rayon::ThreadPool, rays: &[Ray]) -> Option<(Work, Work)> {
        let probe = Ray::new(envoy::Vec3::ZERO, envoy::Vec3::new(0.0, 0.0, 1.0));
        self.count(&probe, false)?;
        let sum = |any: bool| {
            // (rays, nodes, tris, every query reported its nodes)
            let (n, nodes, tris, all_nodes) = pool.install(|| {
                rays.par_iter()
                    .map(|r| {
                        let c = self.count(r, any).unwrap_or_default();
                        (1u64, c.nodes.unwrap_or(0), c.tris, c.nodes.is_some())
                    })
                    .reduce(
                        || (0, 0, 0, true),
                        |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2, a.3 && b.3),
                    )
            });
            Work {
                rays: n,
                nodes: all_nodes.then_some(nodes),
                tris,
            }
        };
        Some((sum(false), sum(true)))
    }
}

/// The any-hit record, as Embree's peer writes it: no hit details (`t = NaN`, `prim = 0`).
#[inline]
pub fn occluded_hit() -> Hit {
    Hit {
        t: f32::NAN,
        prim: 0,
        u: 0.0,
        v: 0.0,
    }
}

/// The hit record for triangle `prim` of `mesh` at `t` along `ray`, with Envoy's barycentrics
/// (from a Möller–Trumbore test of that one triangle; `0, 0` if it misses in Envoy's kernel).
#[inline]
pub fn hit_record(mesh: &TriangleMesh<'_>, ray: &Ray, prim: u32, t: f32) -> Hit {
    let tri = mesh.triangle(prim as usize);
    let (u, v) =
        intersect_moller_trumbore(ray.origin, ray.dir, f32::NEG_INFINITY, f32::INFINITY, &tri)
            .map_or((0.0, 0.0), |h| (h.u, h.v));
    Hit { t, prim, u, v }
}
