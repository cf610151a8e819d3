//! The linear BVH builder after Karras, "Maximizing Parallelism in the Construction of BVHs,
//! Octrees, and k-d Trees" (HPG 2012) (`--builder lbvh`).
//!
//! 1. **Keys**: one pass finds the bounds of the box centres (and that every box is valid), a
//!    second computes each primitive's Morton code ([`super::morton`]) and packs it with the
//!    primitive's id into one integer, `code << 32 | id` (`u64` for 30-bit codes, `u128` for
//!    63-bit ones).
//! 2. **Radix sort** of those keys ([`super::radix_sort`]), in parallel. The ids are ascending
//!    before the sort and the sort is stable, so the sorted keys are strictly increasing: the id
//!    in the low bits is the paper's §4 tie-break for equal codes, and the common prefix of
//!    keys `i` and `j` is simply `leading_zeros(key_i ^ key_j)`, with no branch for duplicates.
//! 3. **Binary radix tree** (Karras §3–4): with `n` sorted keys there are `n − 1` internal
//!    nodes, and node `i` finds its own key range and split *independently of every other
//!    node*, so all are built at once. Node `i`'s range extends in direction
//!    `d = sign(δ(i, i+1) − δ(i, i−1))`; its far end is found by exponential then binary search
//!    for the last `j` with `δ(i, j) > δ(i, i−d)`, and its split `γ` by binary search for where
//!    the prefix `δ(i, j)` of the whole range ends. Comparisons of prefix lengths are done on
//!    the xors themselves (`δ(i, j) > δ(i, k)` ⇔ `x_ij < highest_bit(x_ik)`), so a search
//!    step is one load, one xor and one compare. Each node is stored *at its split* `γ`
//!    (splits are distinct, one per node): that is where its children pair will live in the
//!    output.
//! 4. **Bottom-up pass**: every leaf walks towards the root. At each internal node the first
//!    arriving child leaves its box, SAH cost and shape in the node's child slot and stops; the
//!    second finds both children done, computes the node's box and cost, decides whether the
//!    subtree collapses into one leaf (at most `max_leaf_size` primitives and
//!    `C_isect·⌈N/P⌉·A ≤ C_trav·A + cost(L) + cost(R)`, `P` the [`SahCost`]'s pack width),
//!    writes the finished children pair in its output form and goes on up. Who arrives second
//!    is decided by an atomic swap on a per-node flag (no locks; skipping the swap for nodes
//!    that one thread's chunk of leaves reaches from both sides, whose arrival order is known,
//!    was measured and made no difference:
//!    uncontended swaps are cheap here). A node whose children are two leaves (40% of the
//!    internal nodes on the sphere) is joined straight away by the walk over its leaves,
//!    without slots or flag (measured 20% off this phase). The node-to-parent step uses the
//!    range alone (the parent's split is `hi` for a left child, `lo − 1` for a right one), as in
//!    Apetrei, "Fast and Simple Agglomerative LBVH Construction" (CGVC 2014), so no parent
//!    pointers are stored.
//! 5. **Emission**: the children pair of the node split at `γ` is pair `γ` of an array of
//!    `n − 1` pairs, i.e. the radix tree is already laid out like the flat [`Bvh2`]. Pairs
//!    inside collapsed subtrees are dropped by one parallel prefix sum over "pair is live" flags
//!    and one parallel copy, which also turns child split numbers into node indices. The
//!    result is an in-order layout: each subtree's nodes are contiguous.
//!
//! Steps 3–5 are Karras's GPU-style construction ([`LbvhTree::Karras`]). By default
//! ([`LbvhTree::TopDown`]) they are replaced by **one pass** over the sorted keys that makes the
//! *same* tree, bit for bit (tested): the radix tree is the Cartesian tree of the xors of
//! neighbouring keys, which a left-to-right scan with a stack builds with no search at all,
//! closing nodes (bounds, cost, collapse) in post-order and writing each children pair in split
//! order, so there is no emission step (`top_down`). On two or more threads the top of the
//! tree is split serially into whole subtrees, one group of them per thread.
//!
//! Every phase is deterministic, so one thread and many give the same tree.
//!
//! ## Measured: top-down against Karras (1M-triangle sphere, 2-core Xeon, `build_phases`)
//!
//! Tree from boxes, medians of 9, warm buffers, the two paths run one after the other on a
//! quiet machine: Karras 88.1 ms on one thread (tree 24.6 + bottom-up 29.6 + emission 9.6)
//! and 44.9 ms on two; top-down 45.0 ms (its one pass 21.2) and 25.4 ms (pass 11.0, copy of
//! the second thread's parts 1.8). Morton keys (13 ms) and sort (12 ms) are common to both.
//! Tried on the way: a recursive top-down build with a binary search per split (30.4 ms for
//! its pass, branch-free search 29.2) before the scan (22.4); copying every part into place
//! (2.9 ms on two threads) before group 0 was built in place (1.8); prefetching the output
//! for writing (22.1 → 21.2); a longer box prefetch distance (32, 64): no difference.
//!
//! ## Measured (1M-triangle sphere, 2-core EPYC, `--example build_phases`, medians)
//!
//! Per-phase times are printed by `build_phases`. What was tried and kept or dropped:
//! - radix digits of 8 / 10 / 11 bits: 10 is fastest ([`super::radix_sort::DIGIT_BITS`]);
//!   MSD-first sorting beats plain LSD at 10^6 keys, most on two threads (no recount
//!   passes); below `radix_sort::MSD_MIN_KEYS` (786K) plain LSD is the faster, on one thread
//!   and on two;
//! - the own sort against `rayon`'s `par_sort_unstable` on 10^6 packed keys
//!   (`--example sort_compare`): 10.8 vs 24.9 ms on one thread, 4.9 vs 12.0 ms on two;
//! - branch-free (conditional-move) Karras searches: 30% slower (they serialise on load
//!   latency); one copy of the searches per direction instead of multiplying by `d`: 20%
//!   faster; returning at once for two-leaf ranges: 5% faster;
//! - keeping a chunk's pending left children on a local stack instead of in their pair slot:
//!   slower (the slot's line is written for the pair anyway); skipping the atomic swap for
//!   nodes inside one chunk: no difference; prefetching the next leaves' boxes: 3–6 ms faster;
//!   plain (non-atomic) slot stores through raw pointers: no measurable gain, so none;
//! - buffers allocated on huge pages (`MADV_HUGEPAGE`): cold builds (fresh buffers) 110 → 67 ms
//!   on one thread, 81 → 42 ms on two; warm ones unchanged or slightly faster.
//!
//! ## The leaf cost ([`LBVH_SAH`])
//!
//! The wide layouts test a leaf's triangles 4 at a time, and their collapse
//! (`bvh/collapse.rs`) already costs leaves per pack. Costing the LBVH's own leaves the
//! same way (`P = 4`) makes fuller binary leaves, so the tree, the collapse's DP and its
//! emission all have fewer nodes; but the collapse can only keep a binary leaf whole, so it
//! also loses choices. `C_isect = 3` per pack keeps most of the gain in build time and almost
//! none of the loss in trace speed. Measured with `envoy-bench --peers envoy-lbvh` (BVH8, one
//! thread, 10^6 rays per set, 2-core Zen 5 EPYC, textbook costs and the packed ones alternated,
//! two runs each):
//! - `C_isect = 3`, `P = 4`: fresh build of the 1M sphere 71.2 / 70.8 → 61.4 / 62.3 ms (two
//!   threads 49.0 / 43.7 → 40.6 / 38.9), dragon 89.2 / 89.8 → 72.2 / 71.5 ms, sponza 5.5 /
//!   5.7 → 5.1 / 5.3 ms; memory of the sphere's tree 83.1 → 75.7 MiB; trace rates within 1.3%
//!   on every ray set of the three meshes (sphere: primary −0.5%, incoherent −1%, bounce −1.3%),
//!   and within 3% on two threads (sphere centre rays −2.8%, sponza incoherent and shadow −3%);
//! - `C_isect = 2`: sphere build −21%, but incoherent and centre rays −3 to −5%;
//! - `C_isect = 1`: sphere build −25%, incoherent rays −12%, centre rays −14%.
//!
//! The binned builder with the same constants built the sphere and the dragon 21–23% faster,
//! but traced sponza's incoherent and centre rays 4–7% slower, so it keeps the textbook costs.

mod top_down;

/// The SAH constants [`BuildOptions::with_builder`] gives the LBVH: leaves costed per pack of
/// 4 primitives, a pack test at 3 node visits (see the module documentation).
pub const LBVH_SAH: SahCost = SahCost {
    traversal: 1.0,
    intersection: 3.0,
    pack_width: 4,
};

use super::BuildOptions;
use super::morton::{MortonBits, spread_bits_10_lookup, spread_bits_21};
use super::radix_sort::{RadixKey, radix_sort_keys};
use crate::bvh::collapse::{CollapseOptions, Dp, NoDp, SolvedTable, Splits};
use crate::bvh::{Bvh2, Bvh2Node, SahCost};
use envoy_math::{Aabb, Vec3};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU8, AtomicU32, AtomicU64, Ordering};

/// Leaves per task of the bottom-up pass (see the module documentation, step 4).
const CHUNK: usize = 1 << 12;
/// Splits per block of the emission's prefix sum and copy.
const EMIT_BLOCK: usize = 1 << 14;
/// Set in a subtree's tag when it stays an internal node (the low bits are then its split).
const INTERNAL: u32 = 1 << 31;
/// The most primitives an LBVH holds: node tags keep one bit for [`INTERNAL`].
pub(crate) const MAX_PRIMS: usize = (1 << 31) - 1;

/// How the LBVH makes its binary radix tree from the sorted keys. Both give the same tree, bit
/// for bit; they differ in speed and in how they use the cores.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum LbvhTree {
    /// Recursion from the root: each node's split by binary search inside its range, bounds
    /// and leaf collapse on the way back up, subtrees in parallel (`top_down`). Fastest on
    /// CPUs (measured: see the module documentation).
    #[default]
    TopDown,
    /// Karras's fully parallel construction: every internal node's range and split found
    /// independently, then a bottom-up pass with atomic arrival flags for the bounds and the
    /// collapse, then emission (steps 3–5 above). The GPU-style algorithm of the paper.
    Karras,
}

/// Phase timings of one LBVH build, in milliseconds (for the build benchmark).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LbvhTimings {
    /// Centroid bounds and Morton keys.
    pub morton_ms: f64,
    /// Radix sort of the keys.
    pub sort_ms: f64,
    /// Binary radix tree (every internal node's range and split). With [`LbvhTree::TopDown`]
    /// this one pass also makes the bounds and the leaf collapse.
    pub tree_ms: f64,
    /// The bottom-up pass: bounds, SAH costs, leaf collapse and the nodes in output form
    /// ([`LbvhTree::Karras`] only; 0 for the top-down pass, which does this in `tree_ms`).
    pub bounds_ms: f64,
    /// Emission: dropping collapsed pairs and writing the flat node array (top-down: copying
    /// the parallel subtrees into place; 0 on one thread, which builds in place).
    pub collapse_ms: f64,
}

/// A sorted LBVH key: a Morton code in the high bits, the primitive id in the low 32.
pub(crate) trait LbvhKey: RadixKey + std::ops::BitXor<Output = Self> {
    /// Code length.
    const BITS: MortonBits;
    /// Stands for the xor with a key outside the array: larger than every xor of two keys
    /// (their top bit is never set), so `δ` there is smaller than anywhere inside, like the
    /// paper's `δ = −1`.
    const OUTSIDE: Self;
    /// The key of primitive `id` whose centre lies in grid cell `q` (`q` < 2^bits-per-axis).
    fn pack(q: [u32; 3], id: u32) -> Self;
    /// The primitive id.
    fn id(self) -> u32;
    /// The highest set bit alone (`self` ≠ 0): `x < y.high_bit()` ⇔ `x` has more leading
    /// zeros than `y`, i.e. a longer common prefix.
    fn high_bit(self) -> Self;
}

impl LbvhKey for u64 {
    const BITS: MortonBits = MortonBits::Bits30;
    const OUTSIDE: Self = u64::MAX;
    #[inline(always)]
    fn pack(q: [u32; 3], id: u32) -> Self {
        let code = spread_bits_10_lookup(q[0])
            | (spread_bits_10_lookup(q[1]) << 1)
            | (spread_bits_10_lookup(q[2]) << 2);
        ((code as u64) << 32) | id as u64
    }
    #[inline(always)]
    fn id(self) -> u32 {
        self as u32
    }
    #[inline(always)]
    fn high_bit(self) -> Self {
        1 << (63 - self.leading_zeros())
    }
}

impl LbvhKey for u128 {
    const BITS: MortonBits = MortonBits::Bits63;
    const OUTSIDE: Self = u128::MAX;
    #[inline(always)]
    fn pack(q: [u32; 3], id: u32) -> Self {
        let s = |v: u32| spread_bits_21(v as u64);
        let code = s(q[0]) | (s(q[1]) << 1) | (s(q[2]) << 2);
        ((code as u128) << 32) | id as u128
    }
    #[inline(always)]
    fn id(self) -> u32 {
        self as u32
    }
    #[inline(always)]
    fn high_bit(self) -> Self {
        1 << (127 - self.leading_zeros())
    }
}

/// A subtree as the bottom-up pass passes it on: box, SAH cost (un-normalised half-area units)
/// and tag (`INTERNAL | split` for an internal node, else the primitive count of a leaf).
#[derive(Clone, Copy)]
struct Sub {
    bounds: Aabb,
    cost: f32,
    tag: u32,
}

/// One node slot of a children pair, as eight `u32`s: the first child's [`Sub`] while the
/// sibling is not done, then the finished [`Bvh2Node`] (whose `first` is still a split number
/// for internal nodes). Atomics (relaxed loads and stores are plain moves) because the two
/// children of a node may be finished by different threads; the flag swap orders them.
#[derive(Default)]
#[repr(C, align(32))]
struct Slot([AtomicU32; 8]);

/// The two children of one internal node, in one cache line.
#[derive(Default)]
#[repr(C, align(64))]
struct Pair([Slot; 2]);

impl Slot {
    #[inline(always)]
    fn store(&self, b: &Aabb, w6: u32, w7: u32) {
        let v = [
            b.min.x.to_bits(),
            b.min.y.to_bits(),
            b.min.z.to_bits(),
            b.max.x.to_bits(),
            b.max.y.to_bits(),
            b.max.z.to_bits(),
            w6,
            w7,
        ];
        for (s, v) in self.0.iter().zip(v) {
            s.store(v, Ordering::Relaxed);
        }
    }

    #[inline(always)]
    fn load(&self) -> (Aabb, u32, u32) {
        let v = self.0.each_ref().map(|a| a.load(Ordering::Relaxed));
        let f = |i: usize| f32::from_bits(v[i]);
        (
            Aabb::new(Vec3::new(f(0), f(1), f(2)), Vec3::new(f(3), f(4), f(5))),
            v[6],
            v[7],
        )
    }

    #[inline(always)]
    fn store_sub(&self, s: &Sub) {
        self.store(&s.bounds, s.cost.to_bits(), s.tag);
    }

    #[inline(always)]
    fn load_sub(&self) -> Sub {
        let (bounds, cost, tag) = self.load();
        Sub {
            bounds,
            cost: f32::from_bits(cost),
            tag,
        }
    }

    /// Stores child `s`, whose first primitive is `lo`, in output form.
    #[inline(always)]
    fn store_node(&self, s: &Sub, lo: u32) {
        if s.tag & INTERNAL != 0 {
            self.store(&s.bounds, s.tag & !INTERNAL, 0);
        } else {
            self.store(&s.bounds, lo, s.tag);
        }
    }
}

/// The LBVH's reusable buffers (see [`super::BuildScratch`]).
#[derive(Default)]
pub(crate) struct LbvhScratch {
    keys30: Vec<u64>,
    keys30_tmp: Vec<u64>,
    keys63: Vec<u128>,
    keys63_tmp: Vec<u128>,
    /// Per split: the range of the internal node split there, `lo | hi << 32`, with
    /// [`LEFT_CHILD`] set when the node is its parent's left child.
    splits: Vec<AtomicU64>,
    /// Per split: the bottom-up pass's arrival flag (see [`LbvhScratch::epoch`]).
    flags: Vec<AtomicU32>,
    /// This build's flag value: a node's flag holds it once a child has arrived, so the flags
    /// never need clearing between builds.
    epoch: u32,
    /// Per split: the children pair (one more at the end holds the root).
    pairs: Vec<Pair>,
    /// Per split: 1 when its pair is emitted.
    live: Vec<AtomicU8>,
    /// Per split: its pair's position among the live pairs.
    rank: Vec<u32>,
    /// The top-down pass's buffers.
    top_down: top_down::TopDownScratch,
    /// The wide collapse (width and options) whose DP this build solves as it goes, in the
    /// top-down pass; set by the caller for one build only (see `build::build_tree`).
    pub(crate) collapse: Option<(usize, CollapseOptions)>,
    /// The collapse DP table of the last build, by node index, when it solved one.
    collapse_table: Vec<Splits>,
    /// What `collapse_table` was solved for, when it belongs to the tree last built.
    pub(crate) collapse_solved: Option<(usize, CollapseOptions)>,
}

impl LbvhScratch {
    /// Bytes these buffers hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        use crate::memory::capacity_bytes;
        capacity_bytes(&self.keys30)
            + capacity_bytes(&self.keys30_tmp)
            + capacity_bytes(&self.keys63)
            + capacity_bytes(&self.keys63_tmp)
            + capacity_bytes(&self.splits)
            + capacity_bytes(&self.flags)
            + capacity_bytes(&self.pairs)
            + capacity_bytes(&self.live)
            + capacity_bytes(&self.rank)
            + self.top_down.held_bytes()
            + capacity_bytes(&self.collapse_table)
    }

    /// The collapse DP table that the last build solved, if it solved one.
    pub(crate) fn solved_collapse(&self) -> Option<SolvedTable<'_>> {
        self.collapse_solved.map(|(width, options)| SolvedTable {
            width,
            options,
            table: &self.collapse_table,
        })
    }
}

/// Set in a split's packed range when the node is its parent's left child.
const LEFT_CHILD: u64 = 1 << 63;

/// The `(lo, hi)` of a packed split range.
#[inline(always)]
fn unpack_range(range: u64) -> (usize, usize) {
    (
        range as u32 as usize,
        ((range & !LEFT_CHILD) >> 32) as usize,
    )
}

/// Makes room for `n` entries in `v`. When it must allocate, the old contents are dropped and
/// the new memory is advised onto huge pages ([`crate::memory`]): first touching fresh pages is
/// most of a cold build's extra time, and a 2 MiB page faults once where 4 KiB pages fault 512
/// times (measured: see the module documentation).
pub(crate) fn reserve_fresh<T>(v: &mut Vec<T>, n: usize) {
    if v.capacity() < n {
        *v = crate::memory::huge_vec(n);
    }
}

/// Grows `v` to at least `n` entries; existing entries keep their (stale) values, or are reset
/// to the default when the buffer has to grow.
fn ensure_len<T: Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        reserve_fresh(v, n);
        v.resize_with(n, T::default);
    }
}

/// Milliseconds since `t`.
fn ms(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Builds the LBVH over the primitives with valid boxes into `out`, reusing `scratch` and
/// `out`'s memory. `ids` lists those primitives ascending, or is `None` when every box is valid
/// (then no id list is made at all); `centre_sums` bounds `min + max` of their boxes (twice
/// the centres: it saves halving every centre). `options` are clamped; there are between 1 and
/// [`MAX_PRIMS`] primitives. Returns the phase timings.
pub(crate) fn build_into(
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    options: &BuildOptions,
    scratch: &mut LbvhScratch,
    out: &mut Bvh2,
) -> LbvhTimings {
    match options.morton_bits {
        MortonBits::Bits30 => {
            let mut keys = std::mem::take(&mut scratch.keys30);
            let mut tmp = std::mem::take(&mut scratch.keys30_tmp);
            let t = build_with(
                boxes,
                ids,
                centre_sums,
                options,
                &mut keys,
                &mut tmp,
                scratch,
                out,
            );
            (scratch.keys30, scratch.keys30_tmp) = (keys, tmp);
            t
        }
        MortonBits::Bits63 => {
            let mut keys = std::mem::take(&mut scratch.keys63);
            let mut tmp = std::mem::take(&mut scratch.keys63_tmp);
            let t = build_with(
                boxes,
                ids,
                centre_sums,
                options,
                &mut keys,
                &mut tmp,
                scratch,
                out,
            );
            (scratch.keys63, scratch.keys63_tmp) = (keys, tmp);
            t
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn build_with<K: LbvhKey>(
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    options: &BuildOptions,
    keys: &mut Vec<K>,
    keys_tmp: &mut Vec<K>,
    scratch: &mut LbvhScratch,
    out: &mut Bvh2,
) -> LbvhTimings {
    let mut timings = LbvhTimings::default();
    let t = std::time::Instant::now();
    morton_keys(boxes, ids, centre_sums, keys);
    timings.morton_ms = ms(t);

    let t = std::time::Instant::now();
    let code_bits = K::BITS.total_bits();
    reserve_fresh(keys_tmp, keys.len());
    radix_sort_keys(keys, keys_tmp, 32, 32 + code_bits);
    timings.sort_ms = ms(t);

    let n = keys.len();
    debug_assert!((1..=MAX_PRIMS).contains(&n));
    crate::memory::par_resize(&mut out.prim_indices, n, 0);
    if n == 1 {
        out.nodes.clear();
        let id = keys[0].id();
        out.nodes.push(Bvh2Node::leaf(boxes[id as usize], 0, 1));
        out.prim_indices[0] = id;
        return timings;
    }

    if options.lbvh_tree == LbvhTree::TopDown {
        let (max_leaf, sah) = (options.max_leaf_size, options.sah);
        let (td, table) = (&mut scratch.top_down, &mut scratch.collapse_table);
        let t = &mut timings;
        // The pass solves the wide collapse's DP too when asked, for the widths there are.
        scratch.collapse_solved = match scratch.collapse {
            Some((8, o)) => {
                let dp = Dp::<8>::new(&o);
                top_down::build(keys, boxes, max_leaf, sah, &dp, td, out, table, t);
                scratch.collapse
            }
            Some((4, o)) => {
                let dp = Dp::<4>::new(&o);
                top_down::build(keys, boxes, max_leaf, sah, &dp, td, out, table, t);
                scratch.collapse
            }
            _ => {
                top_down::build(keys, boxes, max_leaf, sah, &NoDp, td, out, table, t);
                None
            }
        };
        return timings;
    }

    let t = std::time::Instant::now();
    ensure_len(&mut scratch.splits, n - 1);
    let splits = &scratch.splits[..n - 1];
    build_radix_tree(keys, splits);
    timings.tree_ms = ms(t);

    let t = std::time::Instant::now();
    ensure_len(&mut scratch.flags, n - 1);
    ensure_len(&mut scratch.pairs, n);
    ensure_len(&mut scratch.live, n - 1);
    scratch.epoch = scratch.epoch.wrapping_add(1);
    if scratch.epoch == 0 {
        // Once in 2^32 builds: stale flags could now equal the epoch.
        scratch
            .flags
            .par_iter()
            .for_each(|f| f.store(0, Ordering::Relaxed));
        scratch.epoch = 1;
    }
    let up = BottomUp {
        keys,
        boxes,
        splits,
        flags: &scratch.flags[..n - 1],
        pairs: &scratch.pairs[..n],
        live: &scratch.live[..n - 1],
        epoch: scratch.epoch,
        max_leaf: options.max_leaf_size,
        sah: options.sah,
    };
    out.prim_indices
        .par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, ids)| up.chunk(c * CHUNK, ids));
    timings.bounds_ms = ms(t);

    let t = std::time::Instant::now();
    ensure_len(&mut scratch.rank, n - 1);
    emit(
        &scratch.pairs[..n],
        &scratch.live[..n - 1],
        &mut scratch.rank[..n - 1],
        &mut out.nodes,
    );
    timings.collapse_ms = ms(t);
    timings
}

/// The keys of the primitives `ids` (valid boxes), sorted along the Morton curve (equal codes
/// by id): the LBVH's first two phases, for the partitioners that cut the curve
/// ([`crate::cluster::by_morton`]).
pub(crate) fn sorted_keys<K: LbvhKey>(boxes: &[Aabb], ids: &[u32], keys: &mut Vec<K>) {
    let centre_sums = super::morton::centre_sum_bounds(boxes, ids);
    sort_keys(boxes, Some(ids), &centre_sums, keys, &mut Vec::new());
}

/// Reorders `ids` (valid boxes) along the Morton curve (30-bit codes; equal codes in id
/// order), with the LBVH's key buffers: the LBVH's first two phases, for a top-down builder
/// whose passes run faster over primitives in curve order (see [`super::binned`]).
/// `check`, when known, is that of `boxes` ([`super::collect_boxes`]): `ids` are then all
/// the valid ones, and their centre bounds are known.
pub(crate) fn sort_along_curve(
    boxes: &[Aabb],
    ids: &mut Vec<u32>,
    check: Option<super::BoxCheck>,
    scratch: &mut LbvhScratch,
) {
    let (list, centre_sums) = match check {
        Some(c) if c.all(boxes.len()) => (None, c.centre_sums),
        Some(c) => (Some(&ids[..]), c.centre_sums),
        None => (Some(&ids[..]), super::morton::centre_sum_bounds(boxes, ids)),
    };
    let keys = &mut scratch.keys30;
    sort_keys::<u64>(boxes, list, &centre_sums, keys, &mut scratch.keys30_tmp);
    ids_in_key_order(keys, ids);
}

/// The keys of the primitives (`ids`, or all of `boxes`), `centre_sums` bounding `min + max`
/// of their boxes, sorted along the Morton curve (equal codes by id) into `keys`, with `tmp` as
/// the sort's second buffer.
pub(crate) fn sort_keys<K: LbvhKey>(
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    keys: &mut Vec<K>,
    tmp: &mut Vec<K>,
) {
    morton_keys(boxes, ids, centre_sums, keys);
    reserve_fresh(tmp, keys.len());
    radix_sort_keys(keys, tmp, 32, 32 + K::BITS.total_bits());
}

/// The primitive ids of `keys`, in the keys' order, into `ids` (whose memory is reused).
pub(crate) fn ids_in_key_order<K: LbvhKey>(keys: &[K], ids: &mut Vec<u32>) {
    keys.par_iter()
        .with_min_len(1 << 12)
        .map(|k| k.id())
        .collect_into_vec(ids);
}

/// The keys of the primitives (`ids`, or all of `boxes`), in id order, into `keys`.
pub(crate) fn morton_keys<K: LbvhKey>(
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    keys: &mut Vec<K>,
) {
    let cells = (1u32 << K::BITS.bits_per_axis()) - 1;
    let e = centre_sums.extent();
    // Grid cells per unit of `min + max`; a flat axis (all centres in a plane) maps to cell 0
    // rather than dividing by zero.
    let scale = |x: f32| {
        if x > 0.0 { cells as f32 / x } else { 0.0 }
    };
    let (o, s) = (
        centre_sums.min,
        Vec3::new(scale(e.x), scale(e.y), scale(e.z)),
    );
    let max = cells as f32;
    // `move`: the constants are held by value (captured by reference, each was loaded again
    // for every key).
    let key = move |b: &Aabb, id: u32| {
        let c = b.min + b.max;
        K::pack(
            [
                grid_cell(c.x, o.x, s.x, max),
                grid_cell(c.y, o.y, s.y, max),
                grid_cell(c.z, o.z, s.z, max),
            ],
            id,
        )
    };
    let n = ids.map_or(boxes.len(), <[u32]>::len);
    // Written once, in parallel (see `par_fill`); `move`, so that each task holds the
    // constants by value.
    const KEY_CHUNK: usize = 1 << 12;
    match ids {
        None => crate::memory::par_fill(
            keys,
            n,
            KEY_CHUNK,
            || (),
            move |i, _| key(&boxes[i], i as u32),
            |_, _| (),
        ),
        Some(ids) => crate::memory::par_fill(
            keys,
            n,
            KEY_CHUNK,
            || (),
            move |i, _| {
                let id = ids[i];
                key(&boxes[id as usize], id)
            },
            |_, _| (),
        ),
    }
}

/// The grid cell `(v − o)·s` of one centre coordinate, clamped to `[0, max]` (`max` < 2^24).
/// Compare-and-select keeps rounding at the top edge inside the grid and maps NaN to 0 (both
/// comparisons fail); each compiles to one `maxss`/`minss`, and the clamped value converts
/// with one `cvttss2si` instead of a saturating cast's compares and branches (measured with
/// the constants copied into the loop: 79 → 54 instructions per key under callgrind; key pass
/// on the 1M sphere 9.6–9.9 → 8.5 ms on one thread, Zen 3, where memory bounds it).
#[inline(always)]
fn grid_cell(v: f32, o: f32, s: f32, max: f32) -> u32 {
    let q = (v - o) * s;
    let q = if q > 0.0 { q } else { 0.0 };
    let q = if q < max { q } else { max };
    // SAFETY: `q` is finite and in `[0, max]` (NaN became 0 above), and `max` < 2^24 fits
    // in an `i32`, so the truncation is exact and in range.
    (unsafe { q.to_int_unchecked::<i32>() }) as u32
}

/// Karras's per-node step for internal node `i` of the sorted, distinct `keys`: its range
/// `[lo, hi]`, its split `γ` (children cover `[lo, γ]` and `[γ + 1, hi]`) and whether it is
/// its parent's left child (the range extends to the left of `i`, `d = −1`).
#[inline(always)]
fn radix_node<K: LbvhKey>(keys: &[K], i: usize) -> (u32, u32, u32, bool) {
    let ki = keys[i];
    // The xor with key `j`; `i − 1` wraps to a huge index for `i = 0`, so `get` answers both
    // ends of the array.
    let x = |j: usize| keys.get(j).map_or(K::OUTSIDE, |&kj| ki ^ kj);
    let x_next = x(i + 1);
    let x_prev = x(i.wrapping_sub(1));
    // Distinct sorted keys never share as long a prefix with both neighbours, so plain xor
    // order decides the direction. Each direction gets its own copy of the searches (no
    // multiplications by `d`: measured 20% faster for this phase).
    if x_next < x_prev {
        let (hi, gamma) = search::<K, true>(keys, i, x_prev);
        (i as u32, hi as u32, gamma as u32, false)
    } else {
        let (lo, gamma) = search::<K, false>(keys, i, x_next);
        (lo as u32, i as u32, gamma as u32, true)
    }
}

/// The searches of [`radix_node`] for a range that extends to the right of `i` (`RIGHT`) or to
/// the left, whose sibling side shares the xor `x_min` with `i`: the far end of the range and
/// the split.
#[inline(always)]
fn search<K: LbvhKey, const RIGHT: bool>(keys: &[K], i: usize, x_min: K) -> (usize, usize) {
    let ki = keys[i];
    let at = |l: usize| {
        if RIGHT {
            i.wrapping_add(l)
        } else {
            i.wrapping_sub(l)
        }
    };
    let x = |l: usize| keys.get(at(l)).map_or(K::OUTSIDE, |&kj| ki ^ kj);
    // δ(i, j) > δ_min ⇔ x(j) < thr.
    let thr = x_min.high_bit();
    // Exponential search for an upper bound on the range length, then binary search.
    // The range always holds `i + d`; when it stops there (half of all nodes), the split is
    // between the two and no search is needed (measured 5% off this phase).
    if x(2) >= thr {
        let gamma = if RIGHT { i } else { i - 1 };
        return (at(1), gamma);
    }
    let mut l_max = 2;
    while x(l_max) < thr {
        l_max *= 2;
    }
    let mut l = 0;
    let mut t = l_max / 2;
    while t >= 1 {
        if x(l + t) < thr {
            l += t;
        }
        t /= 2;
    }
    // Binary search for the split: the last position sharing more than the range's prefix.
    // Steps are ⌈l/2⌉, ⌈l/4⌉, …, 1.
    let thr_node = x(l).high_bit();
    let mut s = 0;
    let mut t = l;
    loop {
        t = t.div_ceil(2);
        if x(s + t) < thr_node {
            s += t;
        }
        if t <= 1 {
            break;
        }
    }
    // The left child ends at γ: `i + s` going right, `i − s − 1` going left.
    let gamma = if RIGHT { i + s } else { i - s - 1 };
    (at(l), gamma)
}

/// Builds the radix tree over `keys` (sorted, distinct, at least 2): every internal node's range
/// is stored at its split.
fn build_radix_tree<K: LbvhKey>(keys: &[K], splits: &[AtomicU64]) {
    (0..keys.len() - 1)
        .into_par_iter()
        .with_min_len(1 << 12)
        .for_each(|i| {
            let (lo, hi, gamma, left) = radix_node(keys, i);
            let packed = lo as u64 | (hi as u64) << 32 | if left { LEFT_CHILD } else { 0 };
            // Splits are distinct (one per node), so every slot is stored exactly once.
            splits[gamma as usize].store(packed, Ordering::Relaxed);
        });
}

/// The bottom-up pass's shared state (module documentation, step 4).
struct BottomUp<'a, K> {
    keys: &'a [K],
    boxes: &'a [Aabb],
    splits: &'a [AtomicU64],
    flags: &'a [AtomicU32],
    pairs: &'a [Pair],
    live: &'a [AtomicU8],
    epoch: u32,
    max_leaf: u32,
    sah: SahCost,
}

impl<K: LbvhKey> BottomUp<'_, K> {
    /// Walks up from the leaves `start .. start + ids.len()`, writing their primitive ids.
    fn chunk(&self, start: usize, ids: &mut [u32]) {
        let end = start + ids.len();
        let xor = |a: usize, b: usize| match self.keys.get(b) {
            Some(&kb) => self.keys[a] ^ kb,
            None => K::OUTSIDE,
        };
        let leaf = |k: usize, id_out: &mut u32| {
            let id = self.keys[k].id();
            *id_out = id;
            if let Some(next) = self.keys.get(k + PREFETCH) {
                prefetch(&self.boxes[next.id() as usize]);
            }
            let b = self.boxes[id as usize];
            Sub {
                bounds: b,
                cost: self.sah.intersection * half_area(&b),
                tag: 1,
            }
        };
        let mut k = start;
        // The xor of key k with key k − 1 (carried over from the previous step).
        let mut prev = if k == 0 { K::OUTSIDE } else { xor(k, k - 1) };
        while k < end {
            let cur = leaf(k, &mut ids[k - start]);
            let next = xor(k, k + 1);
            // Leaf k is the left child of split k when it shares more with key k + 1 than
            // with key k − 1 (Karras's direction test); the parent's split is the boundary
            // with the longer prefix.
            if next >= prev {
                self.walk(k - 1, true, cur);
                prev = next;
                k += 1;
                continue;
            }
            let after = xor(k + 1, k + 2);
            if k + 1 < end && after >= next {
                // Leaves k and k + 1 are the two children of split k (40% of all internal
                // nodes on the sphere): join them here, without their slots and flag.
                let sib = leaf(k + 1, &mut ids[k + 1 - start]);
                self.up_from(k, self.splits[k].load(Ordering::Relaxed), &cur, &sib);
                prev = after;
                k += 2;
            } else {
                self.walk(k, false, cur);
                prev = next;
                k += 1;
            }
        }
    }

    /// Hands finished subtree `cur` to split `p` as its right (or left) child, and goes on up
    /// while it arrives second.
    #[inline(always)]
    fn walk(&self, mut p: usize, mut right: bool, mut cur: Sub) {
        loop {
            let range = self.splits[p].load(Ordering::Relaxed);
            let pair = &self.pairs[p];
            pair.0[right as usize].store_sub(&cur);
            // AcqRel: the first child's slot (stored before its swap) is visible to the
            // second after its swap.
            if self.flags[p].swap(self.epoch, Ordering::AcqRel) != self.epoch {
                return;
            }
            let sib = pair.0[!right as usize].load_sub();
            let (l, r) = if right { (sib, cur) } else { (cur, sib) };
            let Some(up) = self.step(p, range, &l, &r, &mut cur) else {
                return;
            };
            (p, right) = up;
        }
    }

    /// Joins children `l` and `r` at split `p` and walks on from there.
    #[inline(always)]
    fn up_from(&self, p: usize, range: u64, l: &Sub, r: &Sub) {
        let mut cur = *l;
        if let Some((p, right)) = self.step(p, range, l, r, &mut cur) {
            self.walk(p, right, cur);
        }
    }

    /// Joins `l` and `r` at split `p` (packed `range`) into `cur`; returns where `cur` goes
    /// next (split, right child?), or `None` at the root.
    #[inline(always)]
    fn step(&self, p: usize, range: u64, l: &Sub, r: &Sub, cur: &mut Sub) -> Option<(usize, bool)> {
        let n = self.keys.len();
        let (lo, hi) = unpack_range(range);
        *cur = self.join(p, lo, hi, l, r);
        if lo == 0 && hi == n - 1 {
            // The root: its record goes in the extra pair at the end.
            self.pairs[n - 1].0[0].store_sub(cur);
            return None;
        }
        Some(if range & LEFT_CHILD != 0 {
            (hi, false)
        } else {
            (lo - 1, true)
        })
    }

    /// The node split at `p` over `[lo, hi]` from its finished children: box, cost, collapse
    /// decision, and (unless it collapses) its children pair in output form.
    #[inline(always)]
    fn join(&self, p: usize, lo: usize, hi: usize, l: &Sub, r: &Sub) -> Sub {
        let bounds = l.bounds.union_finite(r.bounds);
        let area = half_area(&bounds);
        let count = (hi - lo + 1) as u32;
        let split_cost = self.sah.traversal * area + l.cost + r.cost;
        let leaf_cost = self.sah.leaf_term(area, count);
        if count <= self.max_leaf && leaf_cost <= split_cost {
            // The whole subtree becomes one leaf: none of the pairs below it (splits lo..hi)
            // is emitted, whatever its own node decided. They were all decided before this
            // (the walk goes up), so nothing overwrites this later.
            for s in &self.live[lo..hi] {
                s.store(0, Ordering::Relaxed);
            }
            Sub {
                bounds,
                cost: leaf_cost,
                tag: count,
            }
        } else {
            let pair = &self.pairs[p];
            pair.0[0].store_node(l, lo as u32);
            pair.0[1].store_node(r, p as u32 + 1);
            self.live[p].store(1, Ordering::Relaxed);
            Sub {
                bounds,
                cost: split_cost,
                tag: INTERNAL | p as u32,
            }
        }
    }
}

/// How many leaves ahead the bottom-up pass prefetches primitive boxes (they are read in
/// curve order, i.e. scattered over the input).
const PREFETCH: usize = 16;

/// Asks for the cache line holding `b`.
#[inline(always)]
fn prefetch<T>(b: &T) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        // SAFETY: `prefetch` only hints the cache, never dereferences, and SSE (its target
        // feature) is part of every x86_64 target.
        unsafe { _mm_prefetch::<_MM_HINT_T0>((b as *const T).cast()) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = b;
}

/// Half the surface area of a valid box (the builders' boxes are).
#[inline(always)]
pub(crate) fn half_area(b: &Aabb) -> f32 {
    let e = b.extent();
    e.x * e.y + e.y * e.z + e.z * e.x
}

/// Writes the live pairs, in split order, after the root into `nodes`, turning child splits
/// into node indices. `pairs[n − 1]` holds the root's record.
fn emit(pairs: &[Pair], live: &[AtomicU8], rank: &mut [u32], nodes: &mut Vec<Bvh2Node>) {
    let m = live.len();
    let counts: Vec<u32> = live
        .par_chunks(EMIT_BLOCK)
        .map(|c| c.iter().map(|s| s.load(Ordering::Relaxed) as u32).sum())
        .collect();
    let mut offsets = Vec::with_capacity(counts.len());
    let mut total = 0u32;
    for &c in &counts {
        offsets.push(total);
        total += c;
    }
    rank.par_chunks_mut(EMIT_BLOCK)
        .zip(live.par_chunks(EMIT_BLOCK))
        .zip(offsets.par_iter())
        .for_each(|((rank, live), &off)| {
            let mut r = off;
            for (rk, s) in rank.iter_mut().zip(live) {
                *rk = r;
                r += s.load(Ordering::Relaxed) as u32;
            }
        });

    let len = 1 + 2 * total as usize;
    // Every entry is overwritten below, so an old tree's nodes only need truncating.
    if nodes.len() >= len {
        nodes.truncate(len);
    } else {
        reserve_fresh(nodes, len);
        nodes.resize(len, Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
    }
    let rank = &*rank;
    let node = |(b, first, count): (Aabb, u32, u32)| {
        if count == 0 {
            Bvh2Node::internal(b, 1 + 2 * rank[first as usize])
        } else {
            Bvh2Node::leaf(b, first, count)
        }
    };
    let root = pairs[m].0[0].load_sub();
    let (root_out, rest) = nodes.split_at_mut(1);
    root_out[0] = if root.tag & INTERNAL != 0 {
        node((root.bounds, root.tag & !INTERNAL, 0))
    } else {
        Bvh2Node::leaf(root.bounds, 0, root.tag)
    };
    // Each block's live pairs go to their own stretch of the output.
    let mut regions = Vec::with_capacity(counts.len());
    let mut rest = rest;
    for &c in &counts {
        let (a, b) = rest.split_at_mut(2 * c as usize);
        regions.push(a);
        rest = b;
    }
    regions
        .into_par_iter()
        .zip(live.par_chunks(EMIT_BLOCK))
        .zip(pairs[..m].par_chunks(EMIT_BLOCK))
        .for_each(|((out, live), pairs)| {
            let mut out = out.chunks_exact_mut(2);
            for (s, p) in live.iter().zip(pairs) {
                if s.load(Ordering::Relaxed) != 0 {
                    let o = out.next().expect("one output pair per live pair");
                    o[0] = node(p.0[0].load());
                    o[1] = node(p.0[1].load());
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{BuildOptions, Builder, MortonBits, build_bvh2};
    use crate::rays::Pcg32;

    /// The radix tree of `keys` (sorted, distinct) by definition: split each range where the
    /// highest bit in which its first and last keys differ turns from 0 to 1. Returns
    /// `(lo, hi, split)` per internal node, sorted by split.
    fn reference_tree(keys: &[u64]) -> Vec<(u32, u32, u32)> {
        let mut out = Vec::new();
        let mut stack = vec![(0usize, keys.len() - 1)];
        while let Some((lo, hi)) = stack.pop() {
            if lo == hi {
                continue;
            }
            let bit = (keys[lo] ^ keys[hi]).high_bit();
            let split = (lo..hi).rev().find(|&i| keys[i] & bit == 0).unwrap();
            out.push((lo as u32, hi as u32, split as u32));
            stack.push((lo, split));
            stack.push((split + 1, hi));
        }
        out.sort_by_key(|t| t.2);
        out
    }

    /// Checks the radix tree of sorted `codes` (ids = positions appended as the tie-break):
    /// every split stored once, equal to the reference tree, and each node's "left child"
    /// flag and the leaves' direction test agreeing with the reference parent.
    fn check_tree(codes: &[u64]) {
        let keys: Vec<u64> = codes
            .iter()
            .enumerate()
            .map(|(i, &c)| (c << 32) | i as u64)
            .collect();
        let n = keys.len();
        if n < 2 {
            return;
        }
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        let splits: Vec<AtomicU64> = (0..n - 1).map(|_| AtomicU64::new(u64::MAX)).collect();
        build_radix_tree(&keys, &splits);
        let reference = reference_tree(&keys);
        assert_eq!(reference.len(), n - 1);
        let mut left_of = std::collections::HashMap::new();
        for &(lo, hi, s) in &reference {
            left_of.insert((lo, s), true);
            left_of.insert((s + 1, hi), false);
        }
        for (g, &(lo, hi, s)) in reference.iter().enumerate() {
            assert_eq!(g as u32, s, "one node per split");
            let v = splits[g].load(Ordering::Relaxed);
            assert_ne!(v, u64::MAX, "split {g} stored");
            assert_eq!(
                unpack_range(v),
                (lo as usize, hi as usize),
                "range at split {g}"
            );
            if (lo, hi) != (0, n as u32 - 1) {
                let is_left = left_of[&(lo, hi)];
                assert_eq!(v & LEFT_CHILD != 0, is_left, "side of split {g}");
                // Apetrei's parent step agrees.
                let xor = |a: usize, b: usize| keys.get(b).map_or(u64::MAX, |&kb| keys[a] ^ kb);
                let prev = if lo == 0 {
                    u64::MAX
                } else {
                    xor(lo as usize, lo as usize - 1)
                };
                assert_eq!(xor(hi as usize, hi as usize + 1) < prev, is_left);
            }
        }
    }

    #[test]
    fn grid_cells_clamp_every_input_into_the_grid() {
        // The unchecked conversion in `grid_cell` relies on the clamps: every input, however
        // odd, lands in `[0, max]`.
        for max in [1023.0, ((1u32 << 21) - 1) as f32] {
            let cases = [
                (f32::NAN, 0.0),
                (f32::INFINITY, max),
                (f32::NEG_INFINITY, 0.0),
                (f32::MAX, max),
                (-f32::MAX, 0.0),
                (-1.0, 0.0),
                (0.0, 0.0),
                (0.5, 0.0),
                (1.0, 1.0),
                (max - 0.5, max - 1.0),
                (max, max),
                (max + 1.0, max),
            ];
            for (v, want) in cases {
                assert_eq!(
                    grid_cell(v, 0.0, 1.0, max),
                    want as u32,
                    "{v} in [0, {max}]"
                );
            }
            // A NaN scale or origin also maps to cell 0.
            assert_eq!(grid_cell(1.0, 0.0, f32::NAN, max), 0);
            assert_eq!(grid_cell(1.0, f32::NAN, 1.0, max), 0);
        }
    }

    #[test]
    fn radix_tree_invariants() {
        let mut rng = Pcg32::new(11);
        let mut random: Vec<u64> = (0..5000).map(|_| (rng.next_u32() >> 2) as u64).collect();
        random.sort();
        check_tree(&random);
        check_tree(&[7; 1000]); // all equal
        check_tree(&[1, 1, 1, 2, 2, 2, 2]); // two distinct keys
        check_tree(&[0, (1 << 30) - 1]); // two distinct keys, far apart
        check_tree(&[3, 9]);
        check_tree(&[3, 3]);
        check_tree(&[0, 1, 2]);
        check_tree(&[5, 5, 5]);
        check_tree(&[5]);
        check_tree(&[]);
        let mut dup: Vec<u64> = (0..3000).map(|_| (rng.next_u32() % 5) as u64).collect();
        dup.sort();
        check_tree(&dup);
    }

    #[test]
    fn lbvh_trees_are_valid_for_small_and_odd_inputs() {
        for bits in [MortonBits::Bits30, MortonBits::Bits63] {
            for leaf in [1, 2, 4, 8] {
                for n in [0, 1, 2, 3, 4, 5, 17, 1000, 5000, 20_000] {
                    let boxes = random_boxes(n, n as u64);
                    let opts = BuildOptions {
                        builder: Builder::Lbvh,
                        max_leaf_size: leaf,
                        morton_bits: bits,
                        ..BuildOptions::default()
                    };
                    let bvh = build_bvh2(&boxes, &opts);
                    bvh.validate(Some(&boxes)).unwrap();
                    assert_eq!(bvh.prim_indices.len(), n);
                    assert!(bvh.nodes.iter().all(|n| n.count <= leaf));
                    if leaf == 1 && n > 0 {
                        assert_eq!(bvh.nodes.len(), 2 * n - 1, "no collapse with leaves of 1");
                    }
                }
            }
        }
        let same = vec![Aabb::from_point(Vec3::ONE); 500];
        let bvh = build_bvh2(&same, &BuildOptions::with_builder(Builder::Lbvh));
        bvh.validate(Some(&same)).unwrap();
    }

    #[test]
    fn collapse_matches_the_sah_of_the_tree_it_emits() {
        // The cost the bottom-up pass minimises is the emitted tree's SAH cost.
        let boxes = random_boxes(30_000, 4);
        let opts = BuildOptions::with_builder(Builder::Lbvh);
        let bvh = build_bvh2(&boxes, &opts);
        let no_collapse = build_bvh2(
            &boxes,
            &BuildOptions {
                max_leaf_size: 1,
                ..opts
            },
        );
        assert!(bvh.sah_cost(opts.sah) < no_collapse.sah_cost(opts.sah));
        assert!(bvh.nodes.len() < no_collapse.nodes.len());
    }

    #[test]
    fn one_and_two_threads_give_the_same_tree() {
        assert_same_tree_on_one_and_two_threads(&random_boxes(100_000, 3), Builder::Lbvh);
    }

    #[test]
    fn only_a_tree_left_as_the_lbvh_built_it_gets_a_solved_collapse_table() {
        // The TRBVH restructures an LBVH tree and the reinsertion optimiser moves nodes, so
        // neither may hand on a table solved during the LBVH's pass; nor may a later build.
        use crate::build::BuildScratch;
        use crate::bvh::collapse::CollapseOptions;
        use crate::optimize::Reinsertion;
        let boxes = random_boxes(20_000, 21);
        let lbvh = BuildOptions::with_builder(Builder::Lbvh);
        let cases = [
            (lbvh, true),
            (BuildOptions::with_builder(Builder::Trbvh), false),
            (BuildOptions::with_builder(Builder::Binned), false),
            (
                BuildOptions {
                    optimize: Some(Reinsertion::default()),
                    ..lbvh
                },
                false,
            ),
        ];
        let mut scratch = BuildScratch::default();
        scratch.request_collapse(Some((8, CollapseOptions::for_pack_width(4))));
        let mut tree = Bvh2::empty();
        for (opts, solved) in cases {
            super::super::build_bvh2_into(&boxes, &opts, &mut scratch, &mut tree);
            assert_eq!(
                scratch.solved_collapse().is_some(),
                solved,
                "{}",
                opts.builder
            );
        }
    }

    #[test]
    fn the_collapse_table_solved_in_the_pass_is_the_collapses_own() {
        // Entry for entry against `solve` on the finished tree: both widths, one part (one
        // thread) and parts built apart and copied into place (two and three threads).
        use crate::build::BuildScratch;
        use crate::bvh::collapse::{CollapseOptions, solve};
        let mut clustered = random_boxes(30_000, 19);
        for b in clustered.iter_mut().step_by(3) {
            *b = Aabb::from_point(Vec3::splat(0.5));
        }
        let inputs = [
            random_boxes(2, 11),
            random_boxes(9, 12),
            random_boxes(70_000, 13),
            clustered,
        ];
        let options = CollapseOptions {
            max_leaf_packs: 3,
            ..CollapseOptions::for_pack_width(4)
        };
        for boxes in &inputs {
            for leaf in [1, 4] {
                for threads in [1, 2, 3] {
                    for width in [4, 8] {
                        let pool = rayon::ThreadPoolBuilder::new()
                            .num_threads(threads)
                            .build()
                            .unwrap();
                        let opts = BuildOptions {
                            builder: Builder::Lbvh,
                            max_leaf_size: leaf,
                            ..BuildOptions::default()
                        };
                        let mut scratch = BuildScratch::default();
                        scratch.request_collapse(Some((width, options)));
                        let mut tree = Bvh2::empty();
                        pool.install(|| {
                            super::super::build_bvh2_into(boxes, &opts, &mut scratch, &mut tree)
                        });
                        let solved = scratch.solved_collapse().expect("the pass solved it");
                        assert_eq!((solved.width, solved.options), (width, options));
                        let own = match width {
                            4 => solve::<4>(&tree, &options),
                            _ => solve::<8>(&tree, &options),
                        };
                        let entries = |t: &[Splits]| {
                            t.iter()
                                .map(|s| s.load(Ordering::Relaxed))
                                .collect::<Vec<_>>()
                        };
                        let what =
                            format!("n {} leaf {leaf} threads {threads} W {width}", boxes.len());
                        assert_eq!(entries(solved.table), entries(&own), "{what}");
                    }
                }
            }
        }
    }

    #[test]
    fn top_down_and_karras_give_the_same_tree() {
        // Bit for bit, on one thread (one part, built in place) and on two and three (parts
        // built apart and copied into place), with and without collapse (costed per primitive
        // and per pack of 4), for both key lengths.
        let same = vec![Aabb::from_point(Vec3::ONE); 9000];
        let mut clustered = random_boxes(30_000, 9);
        for b in clustered.iter_mut().step_by(3) {
            *b = Aabb::from_point(Vec3::splat(0.5));
        }
        let inputs = [
            random_boxes(2, 1),
            random_boxes(3, 2),
            random_boxes(9, 3),
            random_boxes(5000, 4),
            random_boxes(70_000, 5),
            same,
            clustered,
        ];
        for boxes in &inputs {
            for bits in [MortonBits::Bits30, MortonBits::Bits63] {
                for (leaf, pack_width) in [(1, 1), (4, 1), (8, 1), (4, 4), (8, 4)] {
                    for threads in [1, 2, 3] {
                        let pool = rayon::ThreadPoolBuilder::new()
                            .num_threads(threads)
                            .build()
                            .unwrap();
                        let build = |tree| {
                            let opts = BuildOptions {
                                builder: Builder::Lbvh,
                                max_leaf_size: leaf,
                                morton_bits: bits,
                                lbvh_tree: tree,
                                sah: SahCost {
                                    pack_width,
                                    ..SahCost::default()
                                },
                                ..BuildOptions::default()
                            };
                            pool.install(|| build_bvh2(boxes, &opts))
                        };
                        let (a, b) = (build(LbvhTree::TopDown), build(LbvhTree::Karras));
                        let what = format!(
                            "n {} leaf {leaf} pack {pack_width} threads {threads}",
                            boxes.len()
                        );
                        assert_eq!(a.nodes, b.nodes, "{what}");
                        assert_eq!(a.prim_indices, b.prim_indices, "{what}");
                        a.validate(Some(boxes)).unwrap();
                    }
                }
            }
        }
    }
}
