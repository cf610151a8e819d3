//! [`TriangleBvh`]: a BVH over a triangle mesh, ready for ray queries.

mod packets;
pub(crate) mod wide;

use crate::build::{
    BoxCheck, BuildOptions, BuildScratch, Builder, build_bvh2_into_checked, build_morton_wide,
    collect_boxes,
};
use crate::bvh::{Bvh2, BvhStats, CollapseOptions, Layout, WideBvhStats};
use crate::cluster::{ClusterStats, ClusteredTriangles, Partition};
use crate::intersect::WatertightRay;
use crate::traverse::{
    Counters, LeafQuery, PathIndex, RayStats, traverse_bvh2, traverse_bvh2_stackless,
};
use crate::{Hit, Ray, TriangleMesh};
use envoy_math::{Aabb, AvailableIsa, Vec3};
use rayon::prelude::*;
use std::sync::OnceLock;
use wide::{QuantizedTriangles, WideTriangles};

/// Rays per rayon task in the batch queries: large enough to amortise scheduling, small
/// enough to balance two cores on uneven rays.
const RAYS_PER_TASK: usize = 256;

/// A triangle mesh's BVH, in the node layout chosen by [`BuildOptions::layout`], together with
/// the triangles copied into leaf order.
///
/// Leaves then read their triangles from consecutive memory, with no index indirection: for
/// the binary layout one triangle at a time (36 bytes each), for the wide layouts (the default
/// [`Layout::Bvh8`]) as SIMD packs of four (48 bytes each). Hits report the caller's original
/// triangle index. With a builder that splits triangles ([`crate::Builder::splits_primitives`]),
/// a triangle may be stored in several leaves; it is still reported by its own index.
///
/// For a scene that changes every frame, [`TriangleBvh::rebuild`] builds again reusing the
/// builder's working buffers, the binary tree, and the previous layout's memory: the triangle
/// copy of [`Layout::Bvh2`], or the nodes and packs of [`Layout::Bvh4`] and [`Layout::Bvh8`]
/// (the compressed [`Layout::Bvh8q`] is made afresh). Those working buffers stay allocated
/// between builds; [`TriangleBvh::release_build_memory`] frees them.
#[derive(Debug)]
pub struct TriangleBvh {
    bvh: Bvh2,
    /// Distinct triangles in the tree (fewer than `bvh.prim_indices` when some are split).
    triangles: usize,
    storage: Storage,
    options: BuildOptions,
    isa: AvailableIsa,
    scratch: BuildScratch,
    /// True when the Morton builder made the wide layout straight from its keys, with no
    /// binary tree (`bvh` is then empty, see [`TriangleBvh::bvh`]).
    straight: bool,
    /// For a `straight` tree, its binary form, made on first use.
    expanded: OnceLock<Bvh2>,
}

/// What traversal reads, per layout.
#[derive(Clone, Debug)]
enum Storage {
    /// The binary tree; `tris[k]` is triangle `bvh.prim_indices[k]`. With `stackless`, the
    /// tree's path-key index, and queries run the stackless kernel ([`Layout::Bvh2Stackless`]).
    Bvh2 {
        tris: Vec<[Vec3; 3]>,
        stackless: Option<PathIndex>,
    },
    Bvh4(WideTriangles<4, 4>),
    Bvh8(WideTriangles<8, 4>),
    Bvh8q(QuantizedTriangles<8, 4>),
    /// A BVH8 over clusters ([`BuildOptions::partition`]); `bvh` is the binary tree over them.
    Clustered(Box<ClusteredTriangles>),
}

impl Storage {
    /// This storage, leaving an empty binary one in its place (a rebuild may reuse the memory
    /// of what it takes).
    fn take(&mut self) -> Storage {
        std::mem::replace(
            self,
            Storage::Bvh2 {
                tris: Vec::new(),
                stackless: None,
            },
        )
    }
}

impl Clone for TriangleBvh {
    /// Clones the tree and triangles; the clone starts with empty working buffers.
    fn clone(&self) -> Self {
        Self {
            bvh: self.bvh.clone(),
            triangles: self.triangles,
            storage: self.storage.clone(),
            options: self.options,
            isa: self.isa,
            scratch: BuildScratch::default(),
            straight: self.straight,
            expanded: self.expanded.clone(),
        }
    }
}

impl TriangleBvh {
    /// Builds a BVH over `mesh` with `options`, on the current rayon pool (call inside
    /// [`rayon::ThreadPool::install`] to choose the thread count). Triangles that cannot be hit
    /// (a NaN or infinite vertex, or zero area: see [`TriangleMesh::is_hittable`]) are left out.
    ///
    /// Queries use the best instruction set the CPU has, or the one named by the `ENVOY_ISA`
    /// environment variable ([`AvailableIsa::from_env`]); see [`TriangleBvh::set_isa`].
    pub fn build(mesh: &TriangleMesh<'_>, options: &BuildOptions) -> Self {
        let mut bvh = Self {
            bvh: Bvh2::empty(),
            triangles: 0,
            storage: Storage::Bvh2 {
                tris: Vec::new(),
                stackless: None,
            },
            options: *options,
            isa: AvailableIsa::from_env(),
            scratch: BuildScratch::default(),
            straight: false,
            expanded: OnceLock::new(),
        };
        bvh.rebuild(mesh);
        bvh
    }

    /// Builds again over `mesh` (the same mesh after its vertices moved, or another one) with
    /// the same options, reusing the previous build's buffers where the layout allows (see the
    /// type's documentation).
    pub fn rebuild(&mut self, mesh: &TriangleMesh<'_>) {
        self.straight = false;
        self.expanded = OnceLock::new();
        let mut boxes = std::mem::take(&mut self.scratch.boxes);
        // The boxes, and in the same pass the check (valid count, centre bounds) that every
        // builder starts from.
        let check = Some(collect_boxes(mesh, &mut boxes));
        if self.options.partition != Partition::None {
            // The tree is built over clusters instead (below), from these boxes.
            self.scratch.boxes = boxes;
            if let Some(c) = self.build_clustered(mesh) {
                self.storage = Storage::Clustered(Box::new(c));
                return;
            }
            boxes = std::mem::take(&mut self.scratch.boxes);
        }
        // With an optimiser the Morton builder makes its binary tree, collapsed as the others.
        if self.options.builder == Builder::Morton
            && self.options.optimize.is_none()
            && self.rebuild_morton_wide(mesh, &boxes, check)
        {
            self.scratch.boxes = boxes;
            return;
        }
        let collapse = CollapseOptions {
            unique_prims: !self.options.builder.splits_primitives(),
            ..CollapseOptions::for_pack_width(4)
        };
        // A builder that can solve the wide collapse's DP as it builds is asked to.
        let width = match self.options.layout {
            Layout::Bvh2 | Layout::Bvh2Stackless => None,
            Layout::Bvh4 => Some(4),
            Layout::Bvh8 | Layout::Bvh8q => Some(8),
        };
        self.scratch.request_collapse(width.map(|w| (w, collapse)));
        self.triangles = build_bvh2_into_checked(
            &boxes,
            check,
            Some(mesh),
            &self.options,
            &mut self.scratch,
            &mut self.bvh,
        );
        self.scratch.boxes = boxes;
        let solved = self.scratch.solved_collapse();
        // A wide tree of the same layout is rebuilt in its own memory.
        let previous = self.storage.take();
        let wide = match (self.options.layout, previous) {
            (Layout::Bvh2 | Layout::Bvh2Stackless, previous) => {
                self.storage = previous;
                None
            }
            (Layout::Bvh4, Storage::Bvh4(mut w)) => w
                .rebuild(&self.bvh, mesh, &collapse, solved)
                .is_ok()
                .then_some(Storage::Bvh4(w)),
            (Layout::Bvh4, _) => WideTriangles::new(&self.bvh, mesh, &collapse, solved)
                .ok()
                .map(Storage::Bvh4),
            (Layout::Bvh8, Storage::Bvh8(mut w)) => w
                .rebuild(&self.bvh, mesh, &collapse, solved)
                .is_ok()
                .then_some(Storage::Bvh8(w)),
            (Layout::Bvh8, _) => WideTriangles::new(&self.bvh, mesh, &collapse, solved)
                .ok()
                .map(Storage::Bvh8),
            (Layout::Bvh8q, _) => QuantizedTriangles::new(&self.bvh, mesh, &collapse, solved)
                .ok()
                .map(Storage::Bvh8q),
        };
        self.storage = match wide {
            Some(w) => w,
            // The binary layout, also the fallback for a tree too large for the wide layouts'
            // 32-bit child references (and, with the stack kernel, for a tree too deep for the
            // stackless kernel's 128-bit keys, which the builders never make).
            None => {
                let mut tris = match self.storage.take() {
                    Storage::Bvh2 { tris, .. } => tris,
                    _ => Vec::new(),
                };
                crate::memory::reserve_huge(&mut tris, self.bvh.prim_indices.len());
                self.bvh
                    .prim_indices
                    .par_iter()
                    .with_min_len(1 << 12)
                    .map(|&i| mesh.triangle(i as usize))
                    .collect_into_vec(&mut tris);
                let stackless = (self.options.layout == Layout::Bvh2Stackless)
                    .then(|| PathIndex::new(&self.bvh).ok())
                    .flatten();
                Storage::Bvh2 { tris, stackless }
            }
        };
    }

    /// The Morton builder's wide layouts, made straight from its keys with no binary tree
    /// ([`crate::build::morton_wide`]), into the previous tree's memory where the layout is
    /// the same. False, with nothing built, for the binary layouts and for a tree too large
    /// for the wide layouts' references.
    fn rebuild_morton_wide(
        &mut self,
        mesh: &TriangleMesh<'_>,
        boxes: &[Aabb],
        check: Option<BoxCheck>,
    ) -> bool {
        fn build<const W: usize>(
            this: &mut TriangleBvh,
            mesh: &TriangleMesh<'_>,
            boxes: &[Aabb],
            check: Option<BoxCheck>,
            mut w: WideTriangles<W, 4>,
        ) -> Option<WideTriangles<W, 4>> {
            let (tree, packs) = (&mut w.tree, &mut w.packs);
            let n = build_morton_wide::<W>(
                mesh,
                boxes,
                check,
                &this.options,
                &mut this.scratch,
                tree,
                packs,
            )
            .ok()?;
            this.triangles = n;
            Some(w)
        }
        let previous = self.storage.take();
        let storage = match (self.options.layout, previous) {
            (Layout::Bvh2 | Layout::Bvh2Stackless, previous) => {
                self.storage = previous;
                return false;
            }
            (Layout::Bvh4, previous) => {
                let w = match previous {
                    Storage::Bvh4(w) => w,
                    _ => WideTriangles::empty(),
                };
                build(self, mesh, boxes, check, w).map(Storage::Bvh4)
            }
            (Layout::Bvh8, previous) => {
                let w = match previous {
                    Storage::Bvh8(w) => w,
                    _ => WideTriangles::empty(),
                };
                build(self, mesh, boxes, check, w).map(Storage::Bvh8)
            }
            (Layout::Bvh8q, _) => {
                build(self, mesh, boxes, check, WideTriangles::empty()).map(|w| {
                    // The compressed nodes' boxes are not exact: the binary form is made
                    // now, from the exact ones.
                    let _ = self.expanded.set(w.tree.to_bvh2());
                    Storage::Bvh8q(QuantizedTriangles::from_wide(w))
                })
            }
        };
        let Some(storage) = storage else {
            return false;
        };
        self.storage = storage;
        self.bvh.nodes.clear();
        self.bvh.prim_indices.clear();
        self.straight = true;
        true
    }

    /// The binary tree behind the layout: the builder's, or for a `straight` one its wide
    /// tree's binary form, made now if not yet.
    fn binary(&self) -> &Bvh2 {
        if !self.straight {
            return &self.bvh;
        }
        self.expanded.get_or_init(|| match &self.storage {
            Storage::Bvh4(w) => w.tree.to_bvh2(),
            Storage::Bvh8(w) => w.tree.to_bvh2(),
            // Set when it was built; anything else has a binary tree.
            _ => Bvh2::empty(),
        })
    }

    /// Partitions `mesh` (its boxes are in `scratch.boxes`) and builds the tree over clusters;
    /// `None` when it is too large for the wide layout.
    fn build_clustered(&mut self, mesh: &TriangleMesh<'_>) -> Option<ClusteredTriangles> {
        let boxes = std::mem::take(&mut self.scratch.boxes);
        let c = ClusteredTriangles::build(
            mesh,
            &boxes,
            &self.options,
            &mut self.scratch,
            &mut self.bvh,
        );
        self.scratch.boxes = boxes;
        c
    }

    /// Bytes of every array this value keeps, where [`BvhStats::memory_bytes`] (from
    /// [`TriangleBvh::stats`]) counts only what queries read. This adds the binary tree that a
    /// wide layout was collapsed from (for one the Morton builder made straight, its binary form
    /// once [`TriangleBvh::bvh`] or [`TriangleBvh::stats`] made it), the wide leaves' primitive
    /// ids, and the working buffers
    /// kept for [`TriangleBvh::rebuild`] (see [`TriangleBvh::release_build_memory`]): the
    /// builder's, by capacity, and those a collapse on several threads emits its parts into, by
    /// what they hold. Arrays are counted by length, so room reserved but never written (only
    /// address space) is left out. A tree over clusters counts its traced form only.
    pub fn held_bytes(&self) -> usize {
        let tree = self.tree_bytes();
        let layout = self.layout_bytes();
        let extra = match &self.storage {
            // The binary layout's figure already holds the tree.
            Storage::Bvh2 { .. } => 0,
            Storage::Bvh4(w) => tree + w.kept_bytes(),
            Storage::Bvh8(w) => tree + w.kept_bytes(),
            Storage::Bvh8q(_) | Storage::Clustered(_) => tree,
        };
        layout + extra + self.scratch.held_bytes()
    }

    /// Frees the builder's working buffers that are kept for [`TriangleBvh::rebuild`]; the tree
    /// stays usable. On the 1M-triangle sphere they are 53 MiB for the binned builder, and
    /// 69 MiB for the LBVH built on two threads (see [`TriangleBvh::held_bytes`]).
    pub fn release_build_memory(&mut self) {
        self.scratch = BuildScratch::default();
        match &mut self.storage {
            Storage::Bvh4(w) => w.release_build_memory(),
            Storage::Bvh8(w) => w.release_build_memory(),
            _ => {}
        }
    }

    /// The binary tree the builder made (the wide layouts are collapsed from it). For a tree
    /// over clusters ([`BuildOptions::partition`]) its primitives are the clusters, numbered as
    /// the partition made them. The Morton builder makes its wide layouts with no binary tree
    /// ([`crate::Builder::Morton`]): for those this is the wide tree's binary form
    /// ([`crate::bvh::WideBvh::to_bvh2`]), made on the first call (or by
    /// [`TriangleBvh::stats`]).
    pub fn bvh(&self) -> &Bvh2 {
        self.binary()
    }

    /// The options it was built with.
    pub fn options(&self) -> &BuildOptions {
        &self.options
    }

    /// The layout queries read: [`BuildOptions::layout`], or [`Layout::Bvh2`] where the tree
    /// was too large for a wide layout (or too deep for the stackless kernel). Trees over
    /// clusters are always [`Layout::Bvh8`] (clusters hold 8-wide inner trees and are traced by
    /// the wide traversal).
    pub fn layout(&self) -> Layout {
        match self.storage {
            Storage::Bvh2 {
                stackless: None, ..
            } => Layout::Bvh2,
            Storage::Bvh2 {
                stackless: Some(_), ..
            } => Layout::Bvh2Stackless,
            Storage::Bvh4(_) => Layout::Bvh4,
            Storage::Bvh8(_) | Storage::Clustered(_) => Layout::Bvh8,
            Storage::Bvh8q(_) => Layout::Bvh8q,
        }
    }

    /// The wide tree's shape, for the wide layouts (for a tree over clusters: the tree over
    /// them, whose packs are clusters).
    pub fn wide_stats(&self) -> Option<WideBvhStats> {
        match &self.storage {
            Storage::Bvh2 { .. } => None,
            Storage::Bvh4(w) => Some(w.tree.stats()),
            Storage::Bvh8(w) => Some(w.tree.stats()),
            Storage::Bvh8q(w) => Some(w.stats.clone()),
            Storage::Clustered(c) => Some(c.traced.tree.stats()),
        }
    }

    /// Quality of the clusters, for a tree over clusters ([`BuildOptions::partition`]).
    pub fn cluster_stats(&self) -> Option<&ClusterStats> {
        match &self.storage {
            Storage::Clustered(c) => Some(&c.stats),
            _ => None,
        }
    }

    /// The instruction set queries run with.
    pub fn isa(&self) -> AvailableIsa {
        self.isa
    }

    /// Makes queries run with `isa` (e.g. [`AvailableIsa::scalar`] to test the portable path).
    /// Results are the same on every ISA.
    pub fn set_isa(&mut self, isa: AvailableIsa) {
        self.isa = isa;
    }

    /// Triangles in the tree (those that cannot be hit are not), each counted once however
    /// many leaves reference it.
    pub fn triangle_count(&self) -> usize {
        match &self.storage {
            Storage::Clustered(c) => c.triangles,
            _ => self.triangles,
        }
    }

    /// Bounds of every triangle in the tree.
    pub fn bounds(&self) -> Aabb {
        match &self.storage {
            Storage::Bvh4(w) if self.straight => w.tree.bounds,
            Storage::Bvh8(w) if self.straight => w.tree.bounds,
            _ => self.binary().bounds(),
        }
    }

    /// Statistics of the binary tree; `memory_bytes` is what queries read: for the binary
    /// layout its nodes, index array and triangle copy (and for the stackless kernel its path
    /// index); for a wide layout its nodes and packs.
    pub fn stats(&self) -> BvhStats {
        BvhStats {
            memory_bytes: self.layout_bytes(),
            ..self.binary().stats()
        }
    }

    /// Bytes of the binary tree's node and index arrays (for a `straight` tree, those of its
    /// binary form once made).
    fn tree_bytes(&self) -> usize {
        let bvh = if self.straight {
            match self.expanded.get() {
                Some(b) => b,
                None => return 0,
            }
        } else {
            &self.bvh
        };
        std::mem::size_of_val(bvh.nodes.as_slice())
            + std::mem::size_of_val(bvh.prim_indices.as_slice())
    }

    /// [`BvhStats::memory_bytes`] of [`TriangleBvh::stats`], without the walk over the tree
    /// that the rest of the statistics need.
    fn layout_bytes(&self) -> usize {
        match &self.storage {
            Storage::Bvh2 { tris, stackless } => {
                self.tree_bytes()
                    + std::mem::size_of_val(tris.as_slice())
                    + stackless.as_ref().map_or(0, PathIndex::memory_bytes)
            }
            Storage::Bvh4(w) => w.memory_bytes(),
            Storage::Bvh8(w) => w.memory_bytes(),
            Storage::Bvh8q(w) => w.memory_bytes(),
            Storage::Clustered(c) => c.memory_bytes(),
        }
    }

    /// The closest hit along `ray` within `[tmin, tmax]`, or `None`.
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        self.query_one::<false, _>(ray, &mut ())
    }

    /// As [`TriangleBvh::intersect`], adding the work done to `stats`.
    pub fn intersect_counted(&self, ray: &Ray, stats: &mut RayStats) -> Option<Hit> {
        self.query_one::<false, _>(ray, stats)
    }

    /// Some hit along `ray` within `[tmin, tmax]` (the first found, not the closest), or `None`.
    #[inline]
    pub fn intersect_any(&self, ray: &Ray) -> Option<Hit> {
        self.query_one::<true, _>(ray, &mut ())
    }

    /// True when anything lies along `ray` within `[tmin, tmax]`: the shadow-ray query.
    #[inline]
    pub fn occluded(&self, ray: &Ray) -> bool {
        self.intersect_any(ray).is_some()
    }

    /// As [`TriangleBvh::intersect_any`], adding the work done to `stats`.
    pub fn intersect_any_counted(&self, ray: &Ray, stats: &mut RayStats) -> Option<Hit> {
        self.query_one::<true, _>(ray, stats)
    }

    /// Closest hits for many rays, in parallel on the current rayon pool. `hits[i]` receives
    /// ray `i`'s hit or [`Hit::MISS`]. Panics if the slices differ in length.
    pub fn intersect_batch(&self, rays: &[Ray], hits: &mut [Hit]) {
        self.batch::<false, ()>(rays, hits);
    }

    /// As [`TriangleBvh::intersect_batch`], returning the work done.
    pub fn intersect_batch_counted(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats {
        self.batch::<false, RayStats>(rays, hits)
    }

    /// Any-hit queries for many rays in parallel; `hits[i]` is some hit of ray `i` or
    /// [`Hit::MISS`]. Panics if the slices differ in length.
    pub fn intersect_any_batch(&self, rays: &[Ray], hits: &mut [Hit]) {
        self.batch::<true, ()>(rays, hits);
    }

    /// As [`TriangleBvh::intersect_any_batch`], returning the work done.
    pub fn intersect_any_batch_counted(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats {
        self.batch::<true, RayStats>(rays, hits)
    }

    /// Closest hits for many rays traced as packets of consecutive rays (16 with AVX-512, 8
    /// with AVX2), SIMD over the rays of a packet: faster than [`TriangleBvh::intersect_batch`]
    /// where consecutive rays are coherent (camera rays in pixel order, shadow rays towards one
    /// light), slower where they are not. Results equal `intersect_batch`'s ray by ray (the same
    /// `t`, triangle and barycentrics). Packets are traced in the [`Layout::Bvh8`] layout and
    /// over clusters (whose traced form is a BVH8); the other layouts trace the rays one by
    /// one. Runs in parallel on the current rayon pool;
    /// panics if the slices differ in length.
    pub fn intersect_packets(&self, rays: &[Ray], hits: &mut [Hit]) {
        self.packet_batch::<false, ()>(rays, hits);
    }

    /// As [`TriangleBvh::intersect_packets`], returning the work done (nodes entered and
    /// triangles tested are counted per ray, as for single rays).
    pub fn intersect_packets_counted(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats {
        self.packet_batch::<false, RayStats>(rays, hits)
    }

    /// Any-hit queries traced as packets, as [`TriangleBvh::intersect_packets`]; `hits[i]` is
    /// some hit of ray `i` or [`Hit::MISS`], and hits where `intersect_any_batch` hits.
    pub fn intersect_any_packets(&self, rays: &[Ray], hits: &mut [Hit]) {
        self.packet_batch::<true, ()>(rays, hits);
    }

    /// As [`TriangleBvh::intersect_any_packets`], returning the work done.
    pub fn intersect_any_packets_counted(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats {
        self.packet_batch::<true, RayStats>(rays, hits)
    }

    /// Packets in parallel, `RAYS_PER_TASK` rays (a whole number of packets) per task.
    fn packet_batch<const ANY: bool, C>(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats
    where
        C: Counters + Default + Send + IntoStats,
    {
        let w = match &self.storage {
            Storage::Bvh8(w) => w,
            Storage::Clustered(c) => &c.traced,
            _ => return self.batch::<ANY, C>(rays, hits),
        };
        assert_eq!(rays.len(), hits.len(), "one hit slot per ray");
        rays.par_chunks(RAYS_PER_TASK)
            .zip(hits.par_chunks_mut(RAYS_PER_TASK))
            .map(|(rays, hits)| {
                let mut counters = C::default();
                w.packet_chunk::<ANY, C>(self.isa, rays, hits, &mut counters);
                counters.into_stats()
            })
            .reduce(RayStats::default, RayStats::merge)
    }

    /// Rays in parallel, `RAYS_PER_TASK` per task, each task with its own counters `C`
    /// (`()` for none, or [`RayStats`]), summed at the end.
    fn batch<const ANY: bool, C>(&self, rays: &[Ray], hits: &mut [Hit]) -> RayStats
    where
        C: Counters + Default + Send + IntoStats,
    {
        assert_eq!(rays.len(), hits.len(), "one hit slot per ray");
        rays.par_chunks(RAYS_PER_TASK)
            .zip(hits.par_chunks_mut(RAYS_PER_TASK))
            .map(|(rays, hits)| {
                let mut counters = C::default();
                self.query_chunk::<ANY, C>(rays, hits, &mut counters);
                counters.into_stats()
            })
            .reduce(RayStats::default, RayStats::merge)
    }

    #[inline(always)]
    fn query_one<const ANY: bool, C: Counters>(&self, ray: &Ray, counters: &mut C) -> Option<Hit> {
        let mut hit = [Hit::MISS];
        self.query_chunk::<ANY, C>(std::slice::from_ref(ray), &mut hit, counters);
        hit[0].to_option()
    }

    /// Every query ends here: `rays` into `hits`, in the stored layout.
    #[inline(always)]
    fn query_chunk<const ANY: bool, C: Counters>(
        &self,
        rays: &[Ray],
        hits: &mut [Hit],
        counters: &mut C,
    ) {
        match &self.storage {
            Storage::Bvh2 { tris, stackless } => {
                for (ray, hit) in rays.iter().zip(hits) {
                    *hit = Hit::from_option(self.query_bvh2::<ANY, C>(
                        tris,
                        stackless.as_ref(),
                        ray,
                        counters,
                    ));
                }
            }
            Storage::Bvh4(w) => w.query_chunk::<ANY, C>(self.isa, rays, hits, counters),
            Storage::Bvh8(w) => w.query_chunk::<ANY, C>(self.isa, rays, hits, counters),
            Storage::Bvh8q(w) => w.query_chunk::<ANY, C>(self.isa, rays, hits, counters),
            Storage::Clustered(c) => c
                .traced
                .query_chunk::<ANY, C>(self.isa, rays, hits, counters),
        }
    }

    #[inline(always)]
    fn query_bvh2<const ANY: bool, C: Counters>(
        &self,
        tris: &[[Vec3; 3]],
        stackless: Option<&PathIndex>,
        ray: &Ray,
        counters: &mut C,
    ) -> Option<Hit> {
        counters.ray_traced();
        if !ray.is_valid() {
            return None;
        }
        let mut q = TriangleQuery::<ANY> {
            tris,
            ids: &self.bvh.prim_indices,
            ray: WatertightRay::new(ray),
            tmin: ray.tmin,
            tmax: ray.tmax,
            hit: None,
        };
        match stackless {
            None => traverse_bvh2(&self.bvh.nodes, ray, &mut q, counters),
            Some(index) => traverse_bvh2_stackless(&self.bvh.nodes, index, ray, &mut q, counters),
        }
        q.hit
    }
}

/// Counters a batch can sum.
trait IntoStats {
    fn into_stats(self) -> RayStats;
}

impl IntoStats for () {
    fn into_stats(self) -> RayStats {
        RayStats::default()
    }
}

impl IntoStats for RayStats {
    fn into_stats(self) -> RayStats {
        self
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
    fn wide_rebuilds_in_place_answer_like_fresh_builds() {
        // Each rebuild writes the wide tree and packs into the previous one's buffers, from a
        // larger mesh to smaller ones and back; every answer must match a fresh build's.
        let meshes = [sphere(40, 80), sphere(8, 12), sphere(60, 90), sphere(2, 3)];
        for layout in [Layout::Bvh4, Layout::Bvh8, Layout::Bvh8q] {
            let opts = BuildOptions {
                layout,
                ..BuildOptions::with_builder(Builder::Lbvh)
            };
            let mut bvh = TriangleBvh::build(&meshes[0], &opts);
            for m in meshes.iter().chain(&meshes[..1]) {
                bvh.rebuild(m);
                let fresh = TriangleBvh::build(m, &opts);
                assert_eq!(bvh.layout(), fresh.layout());
                assert_eq!(bvh.stats(), fresh.stats());
                let rays = crate::rays::generate_rays(
                    crate::rays::RayKind::Incoherent,
                    &fresh.bounds(),
                    500,
                    3,
                );
                for r in &rays {
                    assert_eq!(bvh.intersect(r), fresh.intersect(r), "{layout:?} {r:?}");
                    assert_eq!(bvh.occluded(r), fresh.occluded(r), "{layout:?} {r:?}");
                }
            }
        }
    }

    #[test]
    fn wide_rebuilds_match_fresh_builds_on_any_thread_count() {
        // The wide layouts' rebuilds reuse the collapse's part buffers (several threads) and
        // the LBVH's solved DP table; the result must be a fresh build's, bit for bit, and
        // the same on one thread as on three.
        let meshes = [
            sphere(60, 90),
            sphere(100, 150),
            sphere(8, 12),
            sphere(60, 90),
        ];
        let wide = |b: &TriangleBvh| match &b.storage {
            Storage::Bvh8(w) => (w.tree.nodes.clone(), vec![], w.tree.pack_prims.clone()),
            Storage::Bvh4(w) => (vec![], w.tree.nodes.clone(), w.tree.pack_prims.clone()),
            _ => panic!("not a wide layout"),
        };
        for builder in [Builder::Lbvh, Builder::Binned, Builder::Morton] {
            for layout in [Layout::Bvh8, Layout::Bvh4] {
                let opts = BuildOptions {
                    layout,
                    ..BuildOptions::with_builder(builder)
                };
                let pools = [1, 3].map(|t| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(t)
                        .build()
                        .unwrap()
                });
                let mut kept = pools
                    .each_ref()
                    .map(|p| p.install(|| TriangleBvh::build(&meshes[0], &opts)));
                for m in &meshes {
                    let mut fresh = Vec::new();
                    for (pool, bvh) in pools.iter().zip(&mut kept) {
                        pool.install(|| bvh.rebuild(m));
                        let f = pool.install(|| TriangleBvh::build(m, &opts));
                        let what = format!("{builder} {layout:?} {} tris", m.triangle_count());
                        assert!(wide(bvh) == wide(&f), "{what}: rebuild vs fresh");
                        fresh.push(wide(&f));
                    }
                    assert!(fresh[0] == fresh[1], "{builder} {layout:?}: 1 vs 3 threads");
                }
            }
        }
    }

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
                assert_eq!(bvh.layout(), fresh.layout(), "{builder}");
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

    #[test]
    fn held_bytes_count_the_tree_and_the_working_buffers() {
        let mesh = sphere(40, 80);
        let n = mesh.triangle_count();
        for layout in [Layout::Bvh2, Layout::Bvh8, Layout::Bvh8q] {
            for builder in Builder::ALL.iter().copied() {
                let opts = BuildOptions {
                    layout,
                    ..BuildOptions::with_builder(builder)
                };
                let mut bvh = TriangleBvh::build(&mesh, &opts);
                let read = bvh.stats().memory_bytes;
                let held = bvh.held_bytes();
                // At least what queries read, plus (for wide layouts) the binary tree; and
                // every builder keeps at least the triangle boxes (24 bytes each).
                let tree = bvh.bvh.nodes.len() * std::mem::size_of::<crate::bvh::Bvh2Node>();
                let tree_extra = if layout == Layout::Bvh2 { 0 } else { tree };
                assert!(held >= read + tree_extra + 24 * n, "{builder} {layout:?}");
                bvh.release_build_memory();
                let released = bvh.held_bytes();
                assert!(released >= read + tree_extra, "{builder} {layout:?}");
                assert!(held - released >= 24 * n, "{builder} {layout:?}");
            }
        }
    }
}
