//! The wide layouts of a [`super::TriangleBvh`]: a [`WideBvh`] over SIMD triangle packs, and
//! its ray queries compiled once per instruction set.
//!
//! The whole traversal — box tests, stack, leaf packs — is monomorphised inside one
//! `#[target_feature]` function per [`Isa`], so every lane operation inlines to one instruction
//! of that ISA. A batch of rays enters that function once; a single-ray query enters it per ray
//! (one predictable `match` and a call).

use crate::bvh::collapse::{CollapseScratch, SolvedTable, collapse_into_with};
use crate::bvh::{
    Bvh2, CollapseError, CollapseOptions, QuantizedNode, WideBvh, WideBvhStats, WideNodeRead,
    quantize,
};
use crate::intersect::{PackHit, PackKernel, PackRay, TrianglePack, Watertight};
use crate::memory::reserve_huge;
use crate::traverse::{
    Counters, LeafQuery, SortedStack, Stack, WalkStack, WideTraversal, traverse_wide,
};
use crate::{Hit, Ray, TriangleMesh};
#[cfg(all(
    any(target_arch = "x86", target_arch = "x86_64"),
    target_feature = "sse2"
))]
use envoy_math::Isa;
use envoy_math::{AvailableIsa, Float, Vec3};
use rayon::prelude::*;

/// A `W`-wide tree whose leaves are `P`-wide watertight triangle packs.
#[derive(Clone, Debug)]
pub(crate) struct WideTriangles<const W: usize, const P: usize> {
    pub(crate) tree: WideBvh<W>,
    pub(crate) packs: Vec<TrianglePack<P>>,
    /// The collapse's buffers, kept for [`Self::rebuild`].
    pub(crate) scratch: CollapseScratch<W>,
}

impl<const W: usize, const P: usize> WideTriangles<W, P> {
    /// Collapses `bvh` (built over `mesh`'s triangles) and packs the leaves' triangles; with
    /// the collapse's DP table when its builder `solved` it.
    pub(crate) fn new(
        bvh: &Bvh2,
        mesh: &TriangleMesh<'_>,
        options: &CollapseOptions,
        solved: Option<SolvedTable<'_>>,
    ) -> Result<Self, CollapseError> {
        let mut wide = Self::empty();
        wide.rebuild(bvh, mesh, options, solved)?;
        Ok(wide)
    }

    /// An empty tree, to build into (the build sets its bounds).
    pub(crate) fn empty() -> Self {
        Self {
            tree: WideBvh {
                nodes: Vec::new(),
                pack_width: P,
                pack_prims: Vec::new(),
                bounds: envoy_math::Aabb::EMPTY,
            },
            packs: Vec::new(),
            scratch: CollapseScratch::default(),
        }
    }

    /// [`Self::new`] into this one's memory: a rebuild every frame writes into pages it
    /// already has (fresh ones cost the kernel a clearing first).
    pub(crate) fn rebuild(
        &mut self,
        bvh: &Bvh2,
        mesh: &TriangleMesh<'_>,
        options: &CollapseOptions,
        solved: Option<SolvedTable<'_>>,
    ) -> Result<(), CollapseError> {
        let options = CollapseOptions {
            pack_width: P,
            ..*options
        };
        self.packs.clear();
        collapse_into_with::<W>(bvh, &options, solved, &mut self.tree, &mut self.scratch)?;
        let count = self.tree.pack_count();
        assert_eq!(
            self.tree.pack_prims.len(),
            count * P,
            "packs are padded to P ids"
        );
        write_packs(mesh, &self.tree.pack_prims, &mut self.packs);
        Ok(())
    }

    /// Bytes of nodes and packs.
    pub(crate) fn memory_bytes(&self) -> usize {
        std::mem::size_of_val(self.tree.nodes.as_slice())
            + std::mem::size_of_val(self.packs.as_slice())
    }

    /// Bytes kept beside what queries read: the leaves' primitive ids and the collapse's
    /// buffers.
    pub(crate) fn kept_bytes(&self) -> usize {
        std::mem::size_of_val(self.tree.pack_prims.as_slice()) + self.scratch.held_bytes()
    }

    /// Frees the collapse's buffers kept for [`Self::rebuild`].
    pub(crate) fn release_build_memory(&mut self) {
        self.scratch = CollapseScratch::default();
    }
}

/// Replaces `packs` with one pack per `P` ids of `slots` (each pack's ids first, then
/// `u32::MAX` padding), holding those triangles of `mesh`, in parallel.
pub(crate) fn write_packs<const P: usize>(
    mesh: &TriangleMesh<'_>,
    slots: &[u32],
    packs: &mut Vec<TrianglePack<P>>,
) {
    assert_eq!(slots.len() % P, 0, "packs are padded to P ids");
    let count = slots.len() / P;
    reserve_huge(packs, count);
    // Each pack is written straight into its slot: collecting through an iterator moved
    // every 192-byte pack once more (measured on the 1M sphere, one thread, warm: 38 → 29
    // ms for the packs).
    const PER_TASK: usize = 1 << 10;
    packs.spare_capacity_mut()[..count]
        .par_chunks_mut(PER_TASK)
        .zip(slots.par_chunks(P * PER_TASK))
        .for_each(|(out, task_ids)| {
            for (j, (slot, ids)) in out.iter_mut().zip(task_ids.chunks_exact(P)).enumerate() {
                prefetch_triangles(mesh, task_ids, j, P);
                let ids: &[u32; P] = ids.try_into().expect("chunks of P ids");
                TrianglePack::gather_into(slot, ids, |i| mesh.triangle(i as usize));
            }
        });
    // SAFETY: `slots` holds exactly `count · P` ids, so the zip above gave every one of the
    // `count` slots its chunk of `P` ids and wrote it (`write` initialises it); `count` is
    // within the capacity `reserve_huge` made.
    unsafe { packs.set_len(count) };
}

/// Asks for what writing pack `j` of `ids` (`p` ids a pack) will load a few packs later: the
/// index triples of pack `j + 8`, and the vertex positions of pack `j + 4`, whose triples were
/// asked for four packs ago. In leaf order the triangles are scattered over the mesh's arrays,
/// and the loads stalled: on the 1M sphere (one thread, warm rebuild into BVH8) the packs took
/// 17.4–18.5 ms without, 15.2–15.7 ms with (alternated runs).
#[inline(always)]
fn prefetch_triangles(mesh: &TriangleMesh<'_>, ids: &[u32], j: usize, p: usize) {
    let (indices, positions) = (mesh.indices(), mesh.positions());
    let pack = |k: usize| ids.get(k * p..(k + 1) * p).unwrap_or(&[]);
    for &i in pack(j + 8) {
        if let Some(t) = indices.get(i as usize) {
            envoy_math::prefetch(t);
        }
    }
    for &i in pack(j + 4) {
        if let Some(t) = indices.get(i as usize) {
            for &v in t {
                if let Some(x) = positions.get(v as usize) {
                    envoy_math::prefetch(x);
                }
            }
        }
    }
}

/// The compressed form of a [`WideTriangles`] (the `bvh8q` layout): the same tree and packs,
/// its nodes' boxes quantised to 8 bits per plane ([`QuantizedNode`]).
#[derive(Clone, Debug)]
pub(crate) struct QuantizedTriangles<const W: usize, const P: usize> {
    pub(crate) nodes: Vec<QuantizedNode<W>>,
    pub(crate) packs: Vec<TrianglePack<P>>,
    /// The shape of the tree, its `node_bytes` those of the compressed nodes.
    pub(crate) stats: WideBvhStats,
}

impl<const W: usize, const P: usize> QuantizedTriangles<W, P> {
    /// Collapses `bvh` (with the DP table its builder `solved`, if any), packs the leaves'
    /// triangles and compresses the nodes.
    pub(crate) fn new(
        bvh: &Bvh2,
        mesh: &TriangleMesh<'_>,
        options: &CollapseOptions,
        solved: Option<SolvedTable<'_>>,
    ) -> Result<Self, CollapseError> {
        Ok(Self::from_wide(WideTriangles::<W, P>::new(
            bvh, mesh, options, solved,
        )?))
    }

    /// Compresses the nodes of `wide` and keeps its packs.
    pub(crate) fn from_wide(wide: WideTriangles<W, P>) -> Self {
        let nodes = quantize(&wide.tree);
        let stats = WideBvhStats {
            node_bytes: std::mem::size_of_val(nodes.as_slice()),
            ..wide.tree.stats()
        };
        Self {
            nodes,
            packs: wide.packs,
            stats,
        }
    }

    /// Bytes of nodes and packs.
    pub(crate) fn memory_bytes(&self) -> usize {
        std::mem::size_of_val(self.nodes.as_slice()) + std::mem::size_of_val(self.packs.as_slice())
    }
}

/// The leaf test over packs: closest hit (`ANY = false`) or first hit (`ANY = true`).
///
/// Of two triangles hit at the same `t`, the one later in leaf order (pack index, then lane)
/// wins, whatever order the leaves are visited in: so single rays and packets, which visit
/// leaves in different orders, report the same triangle.
pub(crate) struct PackQuery<'a, L: Float, const P: usize, const ANY: bool> {
    /// The packs leaves refer to.
    pub(crate) packs: &'a [TrianglePack<P>],
    /// The ray in the pack kernel's form, made when the first leaf is reached: most camera
    /// rays of a scene with background miss every box of the root, and for them the
    /// watertight frame (a division, the axis permutation, thirteen broadcasts) would be made
    /// for nothing.
    pub(crate) ray: Option<PackRay<L>>,
    /// The ray as given (its `tmax` unused: see `tmax`).
    pub(crate) source: Ray,
    /// The far end of the ray, shrunk to the closest hit so far.
    pub(crate) tmax: f32,
    pub(crate) hit: Option<PackHit>,
    /// The hit's place in leaf order, `pack · P + lane` (meaningless without a hit).
    pub(crate) key: u32,
}

/// A leaf query that a batch restarts for each of its rays and reads the hit from: triangle
/// packs ([`PackQuery`]) or clusters ([`crate::cluster`]).
pub(crate) trait BatchQuery: LeafQuery {
    /// Starts over for `ray` (valid), in place.
    fn restart(&mut self, ray: &Ray);
    /// The finished query's hit; work it counted on the side is added to `counters`.
    fn finish<C: Counters>(&mut self, counters: &mut C) -> Hit;
}

impl<L: Float<Array = [f32; P]>, const P: usize, const ANY: bool> BatchQuery
    for PackQuery<'_, L, P, ANY>
{
    #[inline(always)]
    fn restart(&mut self, ray: &Ray) {
        self.ray = None;
        self.source = *ray;
        self.tmax = ray.tmax;
        self.hit = None;
        self.key = 0;
    }

    #[inline(always)]
    fn finish<C: Counters>(&mut self, _counters: &mut C) -> Hit {
        match self.hit {
            Some(h) => Hit {
                t: h.t,
                prim: h.prim,
                u: h.u,
                v: h.v,
            },
            None => Hit::MISS,
        }
    }
}

impl<L: Float<Array = [f32; P]>, const P: usize, const ANY: bool> LeafQuery
    for PackQuery<'_, L, P, ANY>
{
    const ANY_HIT: bool = ANY;

    #[inline(always)]
    fn tmax(&self) -> f32 {
        self.tmax
    }

    #[inline(always)]
    fn leaf(&mut self, first: u32, count: u32) -> bool {
        let mut found = false;
        let packs = &self.packs[first as usize..(first + count) as usize];
        if self.ray.is_none() {
            let r = &self.source;
            self.ray = Some(PackRay::new(r.origin, r.dir, r.tmin));
        }
        let Some(ray) = &self.ray else {
            unreachable!("prepared above")
        };
        for (k, pack) in (first..).zip(packs) {
            if let Some(h) = Watertight::intersect(ray, pack, self.tmax) {
                let key = k * P as u32 + h.lane;
                // A tie with an earlier-found hit that comes later in leaf order: keep that
                // one. (Another lane of this pack cannot be nearer: `h` is its nearest.)
                if !ANY && h.t == self.tmax && self.hit.is_some() && key < self.key {
                    continue;
                }
                self.tmax = h.t;
                self.hit = Some(h);
                self.key = key;
                found = true;
                if ANY {
                    break;
                }
            }
        }
        found
    }

    #[inline(always)]
    fn prefetch_leaf(&self, first: u32) {
        if let Some(p) = self.packs.get(first as usize) {
            envoy_math::prefetch(p);
        }
    }

    #[inline(always)]
    fn leaf_primitives(&self, first: u32, count: u32) -> u32 {
        self.packs[first as usize..(first + count) as usize]
            .iter()
            .map(|p| p.len)
            .sum()
    }
}

/// Rays a batch keeps in flight: while one waits for its next node to arrive from memory, the
/// others are worked on. Their hot stack tops and rays still fit in L1.
///
/// Measured on a 2-core Zen 5 EPYC (binned BVH8, 3·10^5 rays per set, closest-hit, one thread,
/// two alternating runs), 8 → 16 in flight: 1M sphere incoherent 5.11–5.24 → 5.48–5.77 Mrays/s,
/// centre 4.73–5.00 → 5.62–5.76, shadow 5.66–5.83 → 5.98–6.13, bounce 6.51–6.84 → 6.97–7.20;
/// dragon incoherent 6.23–6.38 → 6.61–6.72, shadow 4.82–4.84 → 5.24–5.29, bounce 4.21–4.24 →
/// 4.47–4.52; primary rays and the dragon's centre rays within ±2%. With two threads, the same
/// gains or none. 24 and 32 were 1–4% slower than 16. On the Zen 3 machine before it, 12 and
/// 16 were within the noise of 8 (−3 to +7%).
const IN_FLIGHT: usize = 16;

/// Trees smaller than this are walked one ray at a time whatever the rays: they stay in the
/// last-level cache, where a miss costs too little for interleaving to repay its overhead
/// (sponza, 66k triangles, 5 MiB, incoherent rays: 3.52 Mrays/s one by one, 3.28
/// interleaved; the 1M-triangle sphere, 70 MiB: 1.92 one by one, 3.15 interleaved).
const INTERLEAVE_MIN_BYTES: usize = 16 << 20;

/// Trees smaller than this are walked one ray at a time when the rays are [`coherent`], as
/// camera rays and shadow rays towards one light are: consecutive walks then follow nearly the
/// same path, so a tree that fits in the last-level cache (32 MiB on the machine measured)
/// serves them from it, and interleaving would only add its overhead. Larger trees miss the
/// cache even on those paths, and interleaving pays as it does for incoherent rays. Measured
/// (binned BVH8, one thread, 3·10^5 rays per set, closest-hit, one by one → interleaved, two
/// alternating runs, 2-core EPYC with a 32 MiB L3): the 202K-triangle dragon (16 MiB)
/// primary 11.6 / 11.8 → 11.1 / 10.9 Mrays/s, shadow 4.00 / 3.98 → 3.93 / 3.92; a 360K
/// sphere (26 MiB) about even; a 640K sphere (46 MiB) primary 10.2 / 9.8 → 10.4 / 10.2,
/// shadow 3.89 / 3.65 → 4.17 / 4.08; the 1M sphere (70 MiB) primary 10.2 → 10.6, shadow
/// 3.73 → 4.16; the 871K dragon (71 MiB) primary 10.1 → 10.8, shadow 3.21 → 3.56 (two threads:
/// 19.6 → 20.7, 5.93 → 6.98); the 3.5M dragon (LBVH, 332 MiB) primary 6.91 → 8.46, shadow
/// 2.08 → 2.74. (When coherent rays were first kept one at a time, interleaving cost them
/// far more: 12.4 → 7.8 Mrays/s on the 1M sphere's primary rays. The interleaved walk has been
/// reworked since; which change turned the balance was not measured.)
const COHERENT_INTERLEAVE_MIN_BYTES: usize = 32 << 20;

/// True when neighbouring rays of `rays` point in nearly the same direction (within about
/// 25°) nearly everywhere, as camera rays and shadow rays towards one light do (see
/// [`COHERENT_INTERLEAVE_MIN_BYTES`]): every fourth pair of neighbours is tested, and at least
/// 7 in 8 of them must pass. A batch of camera rays that wraps from one image row to the next
/// has one break and stays coherent; random directions pass about one pair in twenty.
///
/// (Comparing every ray with the first, as before, classed a quarter of the 1M sphere's
/// camera-ray chunks as incoherent, those holding a row's end and the next row's start, and
/// tested four times as many rays.)
#[inline(always)]
fn coherent(rays: &[Ray]) -> bool {
    let mut pairs = 0usize;
    let mut close = 0usize;
    for pair in rays.windows(2).step_by(4) {
        let (a, b) = (pair[0].dir, pair[1].dir);
        // cos ≥ 0.9 without square roots: a·b ≥ 0 and (a·b)² ≥ 0.81·|a|²·|b|². NaN or zero
        // directions fail the comparisons.
        let dot = a.dot(b);
        pairs += 1;
        close +=
            (dot >= 0.0 && dot * dot >= 0.81 * a.length_squared() * b.length_squared()) as usize;
    }
    close * 8 >= pairs * 7
}

/// The leaf query for `ray` (valid) over `packs`.
#[inline(always)]
pub(crate) fn start_query<'a, L: Float<Array = [f32; P]>, const P: usize, const ANY: bool>(
    packs: &'a [TrianglePack<P>],
    ray: &Ray,
) -> PackQuery<'a, L, P, ANY> {
    PackQuery {
        packs,
        ray: None,
        source: *ray,
        tmax: ray.tmax,
        hit: None,
        key: 0,
    }
}

/// How a batch walks its rays (see [`BatchMode::choose`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BatchMode {
    /// One ray at a time, each to the end, with [`WideTraversal::step`].
    OneByOne,
    /// [`IN_FLIGHT`] rays interleaved, each advanced one [`WideTraversal::step`] in turn.
    Interleaved,
    /// [`IN_FLIGHT`] rays interleaved with [`WideTraversal::step_sorted`].
    Sorted,
}

impl BatchMode {
    /// The mode for `rays` through a wide tree of `tree_bytes` (nodes and leaves), in box
    /// lanes that sort in registers or not ([`Float::SORTS_IN_REGISTERS`]). The per-ISA entry
    /// points choose it first (in their ISA's code) and then call a function compiled for the
    /// sorted mode alone or one for the others, so that the sorted walk is not inlined into
    /// the same function as the walks it does not replace.
    ///
    /// Single rays, small trees (which stay in cache, see [`INTERLEAVE_MIN_BYTES`]) and
    /// coherent rays in trees under [`COHERENT_INTERLEAVE_MIN_BYTES`] go one by one; other
    /// coherent rays are interleaved; incoherent rays in large trees take the sorted step
    /// where it runs in registers. Closest hits are the same in every mode, bit for bit.
    ///
    /// The sorted step, against [`WideTraversal::step`], both interleaved 16 at a time (2-core
    /// Zen 5 EPYC, binned BVH8, 10^6 rays per set, one thread, closest / any hit, Mrays/s):
    /// 1M sphere incoherent 5.56 / 6.73 → 6.48 / 7.17, centre 5.50 / 6.72 → 5.76 / 6.54,
    /// bounce 7.06 / 6.98 → 6.59 / 6.63; dragon (871K) incoherent 6.64 / 7.83 → 7.81 / 8.75,
    /// centre 3.95 / 4.92 → 4.69 / 5.53, bounce 4.41 / 5.17 → 4.70 / 4.84. Two threads: the
    /// same gains (dragon centre 7.72 → 9.06). Coherent rays (primary, shadow) ran even or
    /// slower with it, and one ray at a time it is much slower everywhere (sponza incoherent
    /// 4.86 → 4.23, the 10k-triangle sphere's primary rays 26.4 → 17.1): the network's
    /// latency is then on the critical path, where interleaving hides it. Interleaving the
    /// cache-resident trees with it helped their incoherent rays (sponza 4.86 → 5.53, four in
    /// flight) but cost their centre and bounce rays as much, so they stay one ray at a time.
    #[inline(always)]
    pub(crate) fn choose(tree_bytes: usize, rays: &[Ray], sorts_in_registers: bool) -> Self {
        if rays.len() <= 1 || tree_bytes < INTERLEAVE_MIN_BYTES {
            BatchMode::OneByOne
        } else if coherent(rays) {
            if tree_bytes < COHERENT_INTERLEAVE_MIN_BYTES {
                BatchMode::OneByOne
            } else {
                BatchMode::Interleaved
            }
        } else if sorts_in_registers {
            BatchMode::Sorted
        } else {
            BatchMode::Interleaved
        }
    }
}

/// Rays `rays` into `hits` in `mode` (one the caller chose by [`BatchMode::choose`]), in box
/// lanes `B` and pack lanes `L` (whatever ISA the caller was compiled for): [`query_batch`]
/// over packs. With `SORTED` the sorted mode alone is compiled (and must be the mode), without
/// it every other.
#[inline(always)]
fn query_chunk<B, L, const W: usize, const P: usize, const ANY: bool, N, C, const SORTED: bool>(
    mode: BatchMode,
    nodes: &[N],
    packs: &[TrianglePack<P>],
    rays: &[Ray],
    hits: &mut [Hit],
    counters: &mut C,
) where
    B: Float<Array = [f32; W]>,
    L: Float<Array = [f32; P]>,
    N: WideNodeRead<W>,
    C: Counters,
{
    debug_assert_eq!(SORTED, mode == BatchMode::Sorted);
    let mode = if SORTED {
        BatchMode::Sorted
    } else if mode == BatchMode::Sorted {
        BatchMode::Interleaved
    } else {
        mode
    };
    query_batch::<B, W, N, _, C>(mode, nodes, rays, hits, counters, |ray| {
        start_query::<L, P, ANY>(packs, ray)
    });
}

/// Rays `rays` into `hits` through the wide tree `nodes`, in `mode`, with the leaf queries
/// `new_query` makes, in box lanes `B`. Every ray's walk gives the same closest hit in every
/// mode; an any-hit query may report another of its hits in the sorted mode.
#[inline(always)]
pub(crate) fn query_batch<B, const W: usize, N, Q, C>(
    mode: BatchMode,
    nodes: &[N],
    rays: &[Ray],
    hits: &mut [Hit],
    counters: &mut C,
    new_query: impl Fn(&Ray) -> Q,
) where
    B: Float<Array = [f32; W]>,
    N: WideNodeRead<W>,
    Q: BatchQuery,
    C: Counters,
{
    // One CPU check per chunk; every other `B` value derives from this one.
    let proof = B::splat(0.0);
    if nodes.is_empty() || mode == BatchMode::OneByOne {
        return one_by_one(proof, nodes, rays, hits, counters, new_query);
    }
    if mode == BatchMode::Sorted {
        return interleaved::<B, W, N, Q, C, SortedStack>(
            proof, nodes, rays, hits, counters, new_query,
        );
    }
    interleaved::<B, W, N, Q, C, Stack>(proof, nodes, rays, hits, counters, new_query)
}

/// [`query_batch`] one ray at a time, each walked to the end with [`WideTraversal::step`].
#[inline(always)]
fn one_by_one<B, const W: usize, N, Q, C>(
    proof: B,
    nodes: &[N],
    rays: &[Ray],
    hits: &mut [Hit],
    counters: &mut C,
    new_query: impl Fn(&Ray) -> Q,
) where
    B: Float<Array = [f32; W]>,
    N: WideNodeRead<W>,
    Q: BatchQuery,
    C: Counters,
{
    for (ray, hit) in rays.iter().zip(hits) {
        counters.ray_traced();
        *hit = Hit::MISS;
        if ray.is_valid() && !nodes.is_empty() {
            let mut q = new_query(ray);
            traverse_wide(proof, nodes, ray, &mut q, counters);
            *hit = q.finish(counters);
        }
    }
}

/// [`query_batch`] with [`IN_FLIGHT`] walks interleaved, each with a stack `S` and its step.
/// `nodes` must not be empty.
#[inline(always)]
fn interleaved<B, const W: usize, N, Q, C, S: WalkStack>(
    proof: B,
    nodes: &[N],
    rays: &[Ray],
    hits: &mut [Hit],
    counters: &mut C,
    new_query: impl Fn(&Ray) -> Q,
) where
    B: Float<Array = [f32; W]>,
    N: WideNodeRead<W>,
    Q: BatchQuery,
    C: Counters,
{
    // Per in-flight slot: the ray index (or one of the two markers), its walk, its query and
    // its stack, each in its own array and rewritten field by field, so that starting a ray
    // moves no large value (a move of a few hundred bytes becomes an out-of-line `memcpy`).
    /// The slot's ray has finished; start the next one in it.
    const NEEDS_RAY: usize = usize::MAX;
    /// No ray is left for the slot.
    const DRAINED: usize = usize::MAX - 1;
    let mut stacks: [S; IN_FLIGHT] = [const { S::NEW }; IN_FLIGHT];
    let idle = Ray::new(Vec3::ZERO, Vec3::new(0.0, 0.0, 1.0));
    let mut index = [NEEDS_RAY; IN_FLIGHT];
    let mut walks: [WideTraversal<B>; IN_FLIGHT] =
        std::array::from_fn(|_| WideTraversal::new(proof, &idle));
    let mut queries: [Q; IN_FLIGHT] = std::array::from_fn(|_| new_query(&idle));
    let mut next = 0;
    let mut busy = IN_FLIGHT;
    for k in (0..IN_FLIGHT).cycle() {
        if index[k] == NEEDS_RAY {
            // Start the next valid ray here (invalid rays are answered on the way: a miss).
            loop {
                let Some(ray) = rays.get(next) else {
                    busy -= 1;
                    index[k] = DRAINED;
                    break;
                };
                counters.ray_traced();
                next += 1;
                if ray.is_valid() {
                    index[k] = next - 1;
                    walks[k].restart(proof, ray);
                    queries[k].restart(ray);
                    break;
                }
                hits[next - 1] = Hit::MISS;
            }
            if busy == 0 {
                break;
            }
        }
        let i = index[k];
        if i == DRAINED {
            continue;
        }
        if !S::step(
            &mut walks[k],
            nodes,
            &mut queries[k],
            counters,
            &mut stacks[k],
        ) {
            hits[i] = queries[k].finish(counters);
            index[k] = NEEDS_RAY;
        }
    }
}

/// Per-ISA entry points for one `(W, P)` pair: the box lane type and the pack lane type of
/// each level, for any node encoding `N`. The feature lists must match what
/// `Isa::is_available` checks.
macro_rules! wide_dispatch {
    ($name:ident, $w:literal, $p:literal, $box_portable:ty, $box_sse:ty, $box_avx2:ty,
     $pack_portable:ty, $pack_sse:ty, $pack_avx2:ty) => {
        /// Closest (`ANY = false`) or any hits of `rays` into `hits` under `isa`, over the
        /// tree `nodes` with leaves `packs`.
        fn $name<N: WideNodeRead<$w>, const ANY: bool, C: Counters>(
            isa: AvailableIsa,
            nodes: &[N],
            packs: &[TrianglePack<$p>],
            rays: &[Ray],
            hits: &mut [Hit],
            counters: &mut C,
        ) {
            let tree_bytes = std::mem::size_of_val(nodes) + std::mem::size_of_val(packs);
            #[cfg(all(
                any(target_arch = "x86", target_arch = "x86_64"),
                target_feature = "sse2"
            ))]
            {
                /// # Safety
                /// The CPU must support SSE4.2.
                #[target_feature(enable = "sse4.2")]
                unsafe fn sse42<N: WideNodeRead<$w>, const ANY: bool, C: Counters>(
                    mode: BatchMode,
                    nodes: &[N],
                    packs: &[TrianglePack<$p>],
                    rays: &[Ray],
                    hits: &mut [Hit],
                    counters: &mut C,
                ) {
                    query_chunk::<$box_sse, $pack_sse, $w, $p, ANY, N, C, false>(
                        mode, nodes, packs, rays, hits, counters,
                    )
                }
                /// # Safety
                /// The CPU must support AVX2 and FMA.
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2<
                    N: WideNodeRead<$w>,
                    const ANY: bool,
                    C: Counters,
                    const SORTED: bool,
                >(
                    mode: BatchMode,
                    nodes: &[N],
                    packs: &[TrianglePack<$p>],
                    rays: &[Ray],
                    hits: &mut [Hit],
                    counters: &mut C,
                ) {
                    query_chunk::<$box_avx2, $pack_avx2, $w, $p, ANY, N, C, SORTED>(
                        mode, nodes, packs, rays, hits, counters,
                    )
                }
                /// # Safety
                /// The CPU must support AVX-512 F/BW/DQ/VL, AVX2 and FMA.
                #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                unsafe fn avx512<
                    N: WideNodeRead<$w>,
                    const ANY: bool,
                    C: Counters,
                    const SORTED: bool,
                >(
                    mode: BatchMode,
                    nodes: &[N],
                    packs: &[TrianglePack<$p>],
                    rays: &[Ray],
                    hits: &mut [Hit],
                    counters: &mut C,
                ) {
                    query_chunk::<$box_avx2, $pack_avx2, $w, $p, ANY, N, C, SORTED>(
                        mode, nodes, packs, rays, hits, counters,
                    )
                }
                // The mode is chosen in the ISA's code too: `coherent`, compiled for the
                // baseline ISA, ran 22 instructions per camera ray (callgrind).
                /// # Safety
                /// The CPU must support AVX2 and FMA.
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2_mode(tree_bytes: usize, rays: &[Ray]) -> BatchMode {
                    BatchMode::choose(tree_bytes, rays, <$box_avx2>::SORTS_IN_REGISTERS)
                }
                /// # Safety
                /// The CPU must support AVX-512 F/BW/DQ/VL, AVX2 and FMA.
                #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                unsafe fn avx512_mode(tree_bytes: usize, rays: &[Ray]) -> BatchMode {
                    BatchMode::choose(tree_bytes, rays, <$box_avx2>::SORTS_IN_REGISTERS)
                }
                // The walk with the sorted step or without, as the mode says: each is its own
                // instantiation, so neither carries the other's code.
                macro_rules! walk {
                    ($walk:ident, $mode:expr) => {{
                        let mode = $mode;
                        if mode == BatchMode::Sorted {
                            $walk::<N, ANY, C, true>(mode, nodes, packs, rays, hits, counters)
                        } else {
                            $walk::<N, ANY, C, false>(mode, nodes, packs, rays, hits, counters)
                        }
                    }};
                }
                match isa.get() {
                    Isa::Sse42 => {
                        // The SSE box lanes do not sort in registers: never the sorted mode.
                        let mode = BatchMode::choose(tree_bytes, rays, false);
                        // SAFETY: an `AvailableIsa` is only made for a level the CPU has.
                        return unsafe {
                            sse42::<N, ANY, C>(mode, nodes, packs, rays, hits, counters)
                        };
                    }
                    // SAFETY: as above (AVX2 + FMA detected).
                    Isa::Avx2 => return unsafe { walk!(avx2, avx2_mode(tree_bytes, rays)) },
                    // SAFETY: as above (AVX-512 F/BW/DQ/VL, AVX2, FMA detected).
                    Isa::Avx512 => return unsafe { walk!(avx512, avx512_mode(tree_bytes, rays)) },
                    Isa::Scalar => {}
                }
            }
            let _ = isa;
            // The portable lanes sort by the trait's loop: never the sorted mode.
            let mode = BatchMode::choose(tree_bytes, rays, false);
            query_chunk::<$box_portable, $pack_portable, $w, $p, ANY, N, C, false>(
                mode, nodes, packs, rays, hits, counters,
            )
        }
    };
}

/// `query_chunk` methods for the stored forms, each calling its width's entry point.
macro_rules! wide_queries {
    ($ty:ident, $w:literal, $p:literal, $dispatch:ident, |$s:ident| $nodes:expr) => {
        impl $ty<$w, $p> {
            /// Closest (`ANY = false`) or any hits of `rays` into `hits` under `isa`.
            pub(crate) fn query_chunk<const ANY: bool, C: Counters>(
                &self,
                isa: AvailableIsa,
                rays: &[Ray],
                hits: &mut [Hit],
                counters: &mut C,
            ) {
                let $s = self;
                $dispatch::<_, ANY, C>(isa, $nodes, &$s.packs, rays, hits, counters)
            }
        }
    };
}

#[cfg(all(
    any(target_arch = "x86", target_arch = "x86_64"),
    target_feature = "sse2"
))]
use envoy_math::x86::{F32x4Sse, F32x8Avx};
use envoy_math::{F32x4, F32x8};

wide_dispatch!(
    dispatch_w8p4,
    8,
    4,
    F32x8,
    F32x8,
    F32x8Avx,
    F32x4,
    F32x4Sse,
    F32x4Sse
);
wide_dispatch!(
    dispatch_w4p4,
    4,
    4,
    F32x4,
    F32x4Sse,
    F32x4Sse,
    F32x4,
    F32x4Sse,
    F32x4Sse
);
wide_queries!(WideTriangles, 8, 4, dispatch_w8p4, |s| &s.tree.nodes);
wide_queries!(WideTriangles, 4, 4, dispatch_w4p4, |s| &s.tree.nodes);
wide_queries!(QuantizedTriangles, 8, 4, dispatch_w8p4, |s| &s.nodes);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::{BuildOptions, build_bvh2};
    use crate::bvh::WideNode;
    use crate::rays::{RayKind, generate_rays};
    use envoy_math::Aabb;

    /// `rays` through `wide` by [`query_batch`] in `mode`, in box lanes `B` (and the portable
    /// pack lanes).
    fn batch<B: Float<Array = [f32; 8]>, const ANY: bool>(
        wide: &WideTriangles<8, 4>,
        rays: &[Ray],
        mode: BatchMode,
    ) -> Vec<Hit> {
        let mut hits = vec![Hit::MISS; rays.len()];
        query_batch::<B, 8, WideNode<8>, _, ()>(
            mode,
            &wide.tree.nodes,
            rays,
            &mut hits,
            &mut (),
            |ray| start_query::<F32x4, 4, ANY>(&wide.packs, ray),
        );
        hits
    }

    /// Every mode answers every ray as the walk of one ray at a time does: the same closest
    /// hit, bit for bit, for coherent and incoherent batches, with invalid rays among them and
    /// batches shorter than the walks kept in flight; the same any-hit answers when
    /// interleaved, and in the sorted mode (whose order of visits differs) a hit exactly where
    /// there is one, on a triangle the ray does hit there. The sorted mode runs both the
    /// trait's sorting loop (portable lanes) and the AVX network where the CPU has it.
    #[test]
    fn every_batch_mode_matches_one_ray_at_a_time() {
        let mesh = crate::procedural::sphere(40, 80);
        let boxes: Vec<Aabb> = (0..mesh.triangle_count())
            .map(|i| mesh.triangle_bounds(i))
            .collect();
        let bvh = build_bvh2(&boxes, &BuildOptions::default());
        let options = CollapseOptions::for_pack_width(4);
        let wide = WideTriangles::<8, 4>::new(&bvh, &mesh, &options, None).unwrap();
        let check = |rays: &[Ray], closest: &[Hit], any: &[Hit], what: &str| {
            for ((ray, c), a) in rays.iter().zip(closest).zip(any) {
                assert_eq!(c.is_hit(), a.is_hit(), "{what}: {ray:?}");
                if a.is_hit() {
                    let tri = mesh.triangle(a.prim as usize);
                    let own = crate::intersect::intersect_watertight(ray, &tri);
                    assert_eq!(own.map(|h| h.t), Some(a.t), "{what}: {ray:?} {a:?}");
                    assert!(a.t >= c.t, "{what}: any {a:?} before closest {c:?}");
                }
            }
        };
        for kind in RayKind::ALL {
            let mut rays = generate_rays(kind, &bvh.bounds(), 700, 11);
            for i in (5..rays.len()).step_by(41) {
                rays[i] = Ray::new(Vec3::new(0.0, 0.0, -5.0), Vec3::ZERO);
            }
            let total = rays.len();
            for n in [1, 3, IN_FLIGHT, IN_FLIGHT + 1, total] {
                let rays = &rays[..n];
                let what = format!("{kind:?}, {n} rays");
                let closest = batch::<F32x8, false>(&wide, rays, BatchMode::OneByOne);
                let any = batch::<F32x8, true>(&wide, rays, BatchMode::OneByOne);
                if n == total {
                    assert!(closest.iter().any(|h| h.is_hit()), "{what}: no hit");
                }
                check(rays, &closest, &any, &what);
                let interleaved = BatchMode::Interleaved;
                assert_eq!(
                    closest,
                    batch::<F32x8, false>(&wide, rays, interleaved),
                    "{what}"
                );
                assert_eq!(
                    any,
                    batch::<F32x8, true>(&wide, rays, interleaved),
                    "{what}"
                );
                let sorted = BatchMode::Sorted;
                let any_sorted = batch::<F32x8, true>(&wide, rays, sorted);
                assert_eq!(
                    closest,
                    batch::<F32x8, false>(&wide, rays, sorted),
                    "{what}"
                );
                check(rays, &closest, &any_sorted, &format!("{what}, sorted"));
                #[cfg(all(
                    any(target_arch = "x86", target_arch = "x86_64"),
                    target_feature = "sse2"
                ))]
                if Isa::Avx2.is_available() {
                    use envoy_math::x86::F32x8Avx;
                    assert_eq!(
                        closest,
                        batch::<F32x8Avx, false>(&wide, rays, sorted),
                        "{what}"
                    );
                    // The network orders as the loop does: the same any-hit answers.
                    assert_eq!(
                        any_sorted,
                        batch::<F32x8Avx, true>(&wide, rays, sorted),
                        "{what}, AVX"
                    );
                }
            }
        }
    }

    /// Which walk a batch gets: one by one for single rays and cached trees (and coherent
    /// rays in mid-sized ones), the sorted step for incoherent rays in large trees where it
    /// runs in registers, interleaved otherwise.
    #[test]
    fn batch_modes_by_tree_size_and_coherence() {
        let b = Aabb::new(Vec3::ZERO, Vec3::ONE);
        // A row's worth of camera rays of a 1000-pixel image: within 12° of each other.
        let cam = crate::rays::Camera::looking_at(&b);
        let coherent: Vec<Ray> = (0..256).map(|x| cam.ray(x, 500, 1000, 1000)).collect();
        // The end of one row and the start of the next: still coherent.
        let wrapped: Vec<Ray> = (872..1128)
            .map(|i| cam.ray(i % 1000, 500 + i / 1000, 1000, 1000))
            .collect();
        let incoherent = generate_rays(RayKind::Incoherent, &b, 256, 1);
        let (small, mid, large) = (1 << 20, 24 << 20, 64 << 20);
        use BatchMode::*;
        for sorts in [false, true] {
            for (bytes, rays, want) in [
                (large, &coherent[..1], OneByOne),
                (small, &coherent[..], OneByOne),
                (small, &incoherent[..], OneByOne),
                (mid, &coherent[..], OneByOne),
                (large, &coherent[..], Interleaved),
                (large, &wrapped[..], Interleaved),
                (mid, &wrapped[..], OneByOne),
                (
                    mid,
                    &incoherent[..],
                    if sorts { Sorted } else { Interleaved },
                ),
                (
                    large,
                    &incoherent[..],
                    if sorts { Sorted } else { Interleaved },
                ),
            ] {
                assert_eq!(
                    BatchMode::choose(bytes, rays, sorts),
                    want,
                    "{bytes} {sorts}"
                );
            }
        }
    }
}
