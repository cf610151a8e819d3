//! Parallel binned SAH builder (`--builder binned`), after Wald, "On fast Construction of
//! SAH-based Bounding Volume Hierarchies" (IEEE RT 2007).
//!
//! Top-down like the reference [`super::sah`] builder, but a node's split is chosen among 31
//! planes per axis instead of every primitive boundary: primitive centres are dropped into 32
//! equal bins over the node's centroid bounds, each bin accumulates a box and a count, and one
//! sweep over the bins scores every plane with the SAH
//!
//! ```text
//!   cost(split) = C_trav + C_isect · (SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉) / SA(node),
//!   cost(leaf)  = C_isect · ⌈n/P⌉,
//! ```
//!
//! That makes each node O(n) with a small constant and no sorting. Parallelism comes from two
//! places: large nodes bin their primitives in parallel chunks (bins merge exactly: min/max),
//! and the two children of a large node are built as separate rayon tasks. Each task returns
//! its part of the tree as a fragment; one final pass lays all fragments out in the flat
//! [`Bvh2`] layout, so every node is copied once and the result does not depend on the number
//! of threads.
//!
//! Nodes of at most `EXACT_SPLIT_UP_TO` primitives are not binned: every division of them in
//! two is scored (`exact_small_split`), which is exact and, for so few primitives, cheaper.
//!
//! ## Measured (tree of the 1M-triangle sphere, one thread, warm, 2-core EPYC, medians of 5)
//!
//! Where a build's time goes (`perf`, before the changes below): partitioning 33%, filling
//! the bins 26%, choosing the split (mostly the sweep over the bins) 23%. 78% of the nodes
//! have fewer than 8 primitives, so the per-node costs weigh as much as the per-primitive ones.
//! - Exact splits for nodes of up to 4 primitives: 348 → 313 ms; up to 5 or 6: no faster.
//!   Making every node of up to 4 primitives a leaf instead was faster still (295 ms), but
//!   cost sponza 4–6% of its trace rate (BVH8: the collapse could no longer split them).
//! - The partition's centre bounds in registers (see `partition`): 313 → 263 ms.
//! - Fragments laid out in parallel, straight into memory sized up front (`flatten`): a
//!   whole fresh `TriangleBvh::build` into BVH8 403–419 → 336–347 ms on one thread and
//!   236–259 → 198–219 ms on two (three alternating runs each). In the benchmark's build
//!   table (fresh builds alternating with Embree's) two alternating runs showed the gain on
//!   two threads (209 / 263 → 190 / 230 ms) but not on one (394 / 428 → 405 / 447 ms).
//! - Tried and dropped: a block partition after Edelkamp & Weiß's BlockQuicksort (branch-free
//!   classification of 64-primitive blocks, then swaps of the misplaced ones; the dragon's
//!   partition mispredicts about 30% of its side branches): no faster on the sphere or the
//!   dragon.
//! - Tried and dropped, each within noise: the count kept in the box's spare lane (one store
//!   fewer per bin update); four sets of bins instead of two; binning with 256-bit AVX2 boxes
//!   (one load, add, minimum and store per update; 261 → 276 ms, slower); transposing each bin
//!   once for both sweeps (more instructions: the scratch array's initialisation).

use super::BuildOptions;
use super::simd_box::{F4, SimdBox};
use crate::bvh::{Bvh2, Bvh2Node, SahCost};
use envoy_math::{Aabb, Float, Lane, Mask};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Bins per axis of a large node.
const BINS: usize = 32;
/// Bins per axis of a node with fewer than [`FULL_BINS_FROM`] primitives. Below that size the
/// per-node sweep over the bins costs as much as binning the primitives, and halving the bins
/// changed the SAH cost by −0.1% to +0.7% (sphere, sponza, dragon) where 8 bins cost up to 4%.
const SMALL_NODE_BINS: usize = 16;
/// Nodes with at least this many primitives use all [`BINS`] bins.
const FULL_BINS_FROM: usize = 1024;
/// Nodes with at least this many primitives fill two sets of bins (see `Bins::fill`).
/// Measured on the 1M-triangle sphere (same process, alternating builds, medians of 10): tree
/// 544.2 → 533.6 ms on one thread, 290.9 → 284.3 ms on two; from 64 or 2048: no difference.
const TWO_SETS_FROM: usize = 256;
/// Nodes with at most this many primitives are split exactly, by trying every way of dividing
/// them in two (`exact_small_split`), instead of by binning: on the 1M-triangle sphere, 78% of
/// the nodes have fewer than 8 primitives, and for them clearing, filling and sweeping the bins
/// cost several times more than their few primitives.
const EXACT_SPLIT_UP_TO: usize = 4;
/// Nodes with at least this many primitives bin in parallel chunks.
const PARALLEL_BINNING: usize = 1 << 15;
/// Nodes with at least this many primitives build their children as separate tasks.
const PARALLEL_SUBTREES: usize = 1 << 12;

/// Inputs with at least this many primitives are sorted along the Morton curve first when
/// their order is incoherent (see [`curve_order_pays`]).
const CURVE_ORDER_FROM: usize = 1 << 14;
/// [`super::morton::order_incoherence`] above which the input is sorted along the curve.
const CURVE_ORDER_ABOVE: f32 = 0.02;

/// Whether sorting `ids` along the Morton curve before the build (see
/// [`super::lbvh::sort_along_curve`]) makes the build faster: true for large inputs whose
/// consecutive primitives lie far apart.
///
/// The tree does not depend on the input order (the bins are sums and unions), but the build's
/// speed does: a node's primitives are partitioned by a branch per primitive, and in an input
/// whose neighbours in memory are far apart in space those branches are close to random. In
/// curve order, long runs of primitives go the same way. Tree alone, one thread, 2-core EPYC,
/// medians of 9 alternating builds, file order → sorted (the sort included): the armadillo
/// (incoherence 0.30) 40.9 → 32.4 ms, the bunny (0.14) 28.1 → 24.1 ms, the 202K dragon (0.11)
/// 89.1 → 76.1 ms, the 871K dragon (0.043) 368 → 337 ms, the 3.5M dragon (0.041, 7 builds)
/// 1497 → 1269 ms; the same triangles shuffled, the 1M sphere 496 → 381 ms. Inputs already
/// walked in small steps lose the sort's time and gain nothing (sorted, they were slower:
/// sponza, 0.004, 18.8 → 21.0 ms; the sphere's rows of triangles, 0.002, 311 → 356 ms), so they
/// are left as they are.
pub(crate) fn curve_order_pays(boxes: &[Aabb], ids: &[u32]) -> bool {
    ids.len() >= CURVE_ORDER_FROM
        && super::morton::order_incoherence(boxes, ids) > CURVE_ORDER_ABOVE
}

/// Buffers the binned builder keeps between builds (see [`super::BuildScratch`]).
#[derive(Default)]
pub(crate) struct BinnedScratch {
    prims: Vec<SimdBox>,
}

impl BinnedScratch {
    /// Bytes these buffers hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        crate::memory::capacity_bytes(&self.prims)
    }
}

/// Builds into `out` over primitives `ids` (valid boxes only; options clamped). `ids` is
/// reordered into leaf order and swapped into `out.prim_indices`.
pub(crate) fn build_into(
    boxes: &[Aabb],
    options: &BuildOptions,
    ids: &mut Vec<u32>,
    scratch: &mut BinnedScratch,
    out: &mut Bvh2,
) {
    // The primitives' boxes, copied in the order of `ids` and permuted with them, so that
    // every pass over a node reads memory in order (looking boxes up by id at the deep levels
    // is a cache miss per primitive). Reused from build to build: fresh pages cost more than
    // filling them.
    let prims = &mut scratch.prims;
    crate::memory::reserve_huge(prims, ids.len());
    ids.par_iter()
        .with_min_len(1 << 12)
        .map(|&id| SimdBox::from_aabb(&boxes[id as usize]))
        .collect_into_vec(prims);
    let node = NodeInfo::of(prims);
    let ctx = Context { options };
    let tree = ctx.subtree(Prims { boxes: prims, ids }, node, 0, 1);
    flatten(tree, &mut out.nodes);
    std::mem::swap(&mut out.prim_indices, ids);
}

/// Builds, on the calling thread, the binned subtree over `boxes` and `ids` (same order, both
/// reordered into leaf order) whose root is `nodes[index]` (already pushed), at `depth`; the
/// rest of its nodes are appended, and its leaves index from `offset`. The spatial-split
/// builder hands its small nodes, where it no longer tries spatial splits, to this.
pub(crate) fn build_serial(
    boxes: &mut [SimdBox],
    ids: &mut [u32],
    options: &BuildOptions,
    depth: u32,
    offset: u32,
    index: usize,
    nodes: &mut Vec<Bvh2Node>,
) {
    let node = NodeInfo::of(boxes);
    let ctx = Context { options };
    let mut bins = Bins::new();
    ctx.serial(
        Prims { boxes, ids },
        node,
        offset,
        depth,
        index,
        nodes,
        &mut bins,
    );
}

/// A built part of the tree: either a flat run of nodes with local indices (root at 0), or a
/// split whose two children were built by separate tasks.
enum Fragment {
    Nodes(Vec<Bvh2Node>),
    Split {
        bounds: Aabb,
        /// Nodes in this fragment tree, the split's own included.
        nodes: usize,
        children: Box<[Fragment; 2]>,
    },
}

impl Fragment {
    /// A split over two built children.
    fn split(bounds: Aabb, left: Fragment, right: Fragment) -> Self {
        Fragment::Split {
            bounds,
            nodes: 1 + left.node_count() + right.node_count(),
            children: Box::new([left, right]),
        }
    }

    /// Nodes in the fragment and all below it.
    fn node_count(&self) -> usize {
        match self {
            Fragment::Nodes(nodes) => nodes.len(),
            Fragment::Split { nodes, .. } => *nodes,
        }
    }
}

/// Lays the fragment tree out in the flat layout, one copy of every node, straight into
/// `out`'s memory and with the fragments copied in parallel: the same layout as placing them
/// one after another (each fragment's nodes after its parent split's pair, left subtree
/// first), whose position is known from the node counts alone.
///
/// Written serially into fresh memory, this copy was one of the build's last serial steps,
/// and the kernel cleared the array's new pages on one thread (and, grown by doubling, five or
/// six times over).
fn flatten(root: Fragment, out: &mut Vec<Bvh2Node>) {
    let total = root.node_count();
    crate::memory::reserve_huge(out, total);
    let (root_slot, rest) = out.spare_capacity_mut()[..total]
        .split_first_mut()
        .expect("a tree has a root");
    place(root, root_slot, rest, 1);
    // SAFETY: `place` writes its root slot and every slot of its region (it asserts that
    // each fragment's region has exactly the size of what it writes, and splits regions into
    // disjoint parts that cover them), so all `total` slots are initialised. (Had it panicked,
    // `out` would still be empty.)
    unsafe { out.set_len(total) };
}

/// Writes `fragment`'s root into `slot` and everything below it into `region`, whose first
/// slot has index `base` in the flat array.
fn place(
    fragment: Fragment,
    slot: &mut MaybeUninit<Bvh2Node>,
    region: &mut [MaybeUninit<Bvh2Node>],
    base: u32,
) {
    match fragment {
        Fragment::Nodes(nodes) => {
            assert_eq!(region.len(), nodes.len() - 1, "a fragment's region fits it");
            // Local index j ≥ 1 goes to base + j − 1.
            let remap = |mut n: Bvh2Node| {
                if !n.is_leaf() {
                    n.first = base + n.first - 1;
                }
                n
            };
            slot.write(remap(nodes[0]));
            for (dst, &n) in region.iter_mut().zip(&nodes[1..]) {
                dst.write(remap(n));
            }
        }
        Fragment::Split {
            bounds,
            nodes,
            children,
        } => {
            assert_eq!(region.len(), nodes - 1, "a split's region fits it");
            slot.write(Bvh2Node::internal(bounds, base));
            let [left, right] = *children;
            let (pair, below) = region.split_at_mut(2);
            let (left_slot, right_slot) = pair.split_at_mut(1);
            let (left_region, right_region) = below.split_at_mut(left.node_count() - 1);
            let right_base = base + 2 + left_region.len() as u32;
            let small = nodes < PARALLEL_PLACE;
            let place_left = || place(left, &mut left_slot[0], left_region, base + 2);
            let place_right = || place(right, &mut right_slot[0], right_region, right_base);
            if small {
                place_left();
                place_right();
            } else {
                rayon::join(place_left, place_right);
            }
        }
    }
}

/// Fragment trees of at least this many nodes place their two children as separate tasks.
const PARALLEL_PLACE: usize = 1 << 14;

struct Context<'a> {
    options: &'a BuildOptions,
}

/// A node's primitives: their boxes and, in the same order, their ids.
struct Prims<'a> {
    boxes: &'a mut [SimdBox],
    ids: &'a mut [u32],
}

impl<'a> Prims<'a> {
    fn len(&self) -> usize {
        self.boxes.len()
    }

    fn split_at(self, mid: usize) -> (Prims<'a>, Prims<'a>) {
        let (lb, rb) = self.boxes.split_at_mut(mid);
        let (li, ri) = self.ids.split_at_mut(mid);
        (Prims { boxes: lb, ids: li }, Prims { boxes: rb, ids: ri })
    }
}

/// What a node knows about its primitives before it is split: the bounds of their boxes and of
/// their (doubled) centres. A parent computes both for its children while it partitions, so
/// no node needs a pass of its own to find them.
#[derive(Clone, Copy)]
struct NodeInfo {
    bounds: SimdBox,
    centres: SimdBox,
}

impl NodeInfo {
    /// Both bounds by a pass over the boxes (in parallel chunks for large inputs).
    fn of(boxes: &[SimdBox]) -> Self {
        let fold = |mut acc: NodeInfo, b: &SimdBox| {
            acc.bounds = acc.bounds.union(*b);
            acc.centres.grow(b.centre2());
            acc
        };
        let empty = NodeInfo {
            bounds: SimdBox::empty(),
            centres: SimdBox::empty(),
        };
        let merge = |a: NodeInfo, b: NodeInfo| NodeInfo {
            bounds: a.bounds.union(b.bounds),
            centres: a.centres.union(b.centres),
        };
        if boxes.len() >= PARALLEL_BINNING {
            boxes
                .par_chunks(PARALLEL_BINNING / 4)
                .map(|c| c.iter().fold(empty, fold))
                .reduce(|| empty, merge)
        } else {
            boxes.iter().fold(empty, fold)
        }
    }
}

/// The bins of the three axes: per bin the box and count of the primitives whose centre falls
/// in it. Only the first `used` bins of each axis are cleared and read.
#[derive(Clone)]
struct Bins {
    boxes: [[SimdBox; BINS]; 3],
    counts: [[u32; BINS]; 3],
}

impl Bins {
    fn new() -> Box<Self> {
        Box::new(Self {
            boxes: [[SimdBox::empty(); BINS]; 3],
            counts: [[0; BINS]; 3],
        })
    }

    fn clear(&mut self, used: usize) {
        for axis in 0..3 {
            self.boxes[axis][..used].fill(SimdBox::empty());
            self.counts[axis][..used].fill(0);
        }
    }

    /// Adds the primitives in `boxes` to the (cleared) bins.
    ///
    /// Neighbouring primitives are usually neighbours in space too, so they fall in the same
    /// bins: with one set of bins, each update would wait for the previous primitive's store
    /// to the same bin (a load-after-store chain through memory). Large nodes therefore fill
    /// two sets, even and odd primitives, and merge them at the end.
    fn fill(&mut self, boxes: &[SimdBox], binner: &Binner) {
        if boxes.len() < TWO_SETS_FROM {
            for b in boxes {
                self.add(b, binner);
            }
            return;
        }
        let mut odd = Bins {
            boxes: [[SimdBox::empty(); BINS]; 3],
            counts: [[0; BINS]; 3],
        };
        let mut pairs = boxes.chunks_exact(2);
        for pair in &mut pairs {
            self.add(&pair[0], binner);
            odd.add(&pair[1], binner);
        }
        for b in pairs.remainder() {
            self.add(b, binner);
        }
        self.merge(&odd, binner.count);
    }

    /// Adds one primitive to its bin on each axis.
    #[inline(always)]
    fn add(&mut self, b: &SimdBox, binner: &Binner) {
        let bin = binner.bins(b.centre2());
        for (axis, &k) in bin.iter().enumerate() {
            let slot = &mut self.boxes[axis][k];
            *slot = slot.union(*b);
            self.counts[axis][k] += 1;
        }
    }

    /// Adds `o`'s first `used` bins to these (bins merge exactly: union and sum).
    fn merge(&mut self, o: &Bins, used: usize) {
        for axis in 0..3 {
            for b in 0..used {
                self.boxes[axis][b] = self.boxes[axis][b].union(o.boxes[axis][b]);
                self.counts[axis][b] += o.counts[axis][b];
            }
        }
    }
}

/// The chosen split: primitives whose centre's bin on `axis` is below `bin` go left. With
/// `axis == usize::MAX` it is a split by position: the first `bin` primitives go left.
struct Split {
    axis: usize,
    bin: usize,
    /// `SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉` in half-areas.
    weighted_area: f32,
    /// The two sides' boxes (exact: the union of their bins).
    left: SimdBox,
    right: SimdBox,
}

/// Where a centre falls among the bins of one node.
#[derive(Clone, Copy)]
struct Binner {
    min: F4,
    /// Bins per unit length per axis (0 on a flat axis).
    scale: F4,
    /// The last bin, as a float: indices are clamped to it before conversion.
    last: F4,
    /// Bins in use: [`BINS`], or fewer for a small node ([`SMALL_NODE_BINS`], or as many as it
    /// has primitives), whose fixed per-node cost of clearing and sweeping the bins would
    /// otherwise dominate.
    count: usize,
}

impl Binner {
    fn new(centres: &SimdBox, prims: usize) -> Self {
        let count = if prims >= FULL_BINS_FROM {
            BINS
        } else {
            prims.clamp(2, SMALL_NODE_BINS)
        };
        let e = centres.extent().to_array();
        // Slightly under `count` so the largest centre lands in the last bin, not past it.
        let k = count as f32 * (1.0 - 1e-6);
        let s = |x: f32| {
            let s = k / x;
            if x > 0.0 && s.is_finite() { s } else { 0.0 }
        };
        Self {
            min: centres.lo,
            scale: F4::from_array([s(e[0]), s(e[1]), s(e[2]), 0.0]),
            last: F4::splat((count - 1) as f32),
            count,
        }
    }

    /// The bin of a (doubled) centre on each axis. Binning and partitioning both call this, so
    /// they agree on every primitive and the bins' boxes are exactly the children's boxes.
    #[inline(always)]
    fn bins(&self, c: F4) -> [usize; 3] {
        // Clamped to [0, last] (a NaN would become `last`; none reaches here), so the
        // conversion below is exact, and every index is below BINS.
        let t = ((c - self.min) * self.scale)
            .fast_min(self.last)
            .fast_max(F4::splat(0.0))
            .to_array();
        [bin_index(t[0]), bin_index(t[1]), bin_index(t[2])]
    }

    /// [`Binner::bins`] on one axis only, computed the same way lane by lane (IEEE `−`, `×`,
    /// and the same clamps), so the two always agree.
    #[inline(always)]
    fn bin(&self, c: F4, axis: usize) -> usize {
        let (c, min, scale) = (c.to_array(), self.min.to_array(), self.scale.to_array());
        let t = (c[axis] - min[axis]) * scale[axis];
        let last = (self.count - 1) as f32;
        // `fast_min`/`fast_max` rules: a NaN would become `last`, as in the vector form.
        let t = if t < last { t } else { last };
        bin_index(if t > 0.0 { t } else { 0.0 })
    }
}

/// A clamped bin coordinate (finite, in `[0, BINS − 1]`) as an index.
#[inline(always)]
fn bin_index(x: f32) -> usize {
    debug_assert!((0.0..BINS as f32).contains(&x));
    // SAFETY: callers pass a finite value in [0, BINS − 1] (they clamp it just before), which
    // u32 represents; this skips the saturating conversion's range checks (measured hot).
    unsafe { x.to_int_unchecked::<u32>() as usize & (BINS - 1) }
}

impl Context<'_> {
    /// Builds the subtree over `prims`, whose first element sits at leaf-order position `offset`.
    fn subtree(&self, prims: Prims<'_>, node: NodeInfo, offset: u32, depth: u32) -> Fragment {
        let n = prims.len();
        if n >= PARALLEL_SUBTREES && depth < self.options.max_depth {
            let mut bins = Bins::new();
            if let Some(split) = self.choose_split(prims.boxes, &node, &mut bins) {
                let (mid, children) = partition(prims.boxes, prims.ids, &node, &split);
                let (l, r) = prims.split_at(mid);
                let (left, right) = rayon::join(
                    || self.subtree(l, children[0], offset, depth + 1),
                    || self.subtree(r, children[1], offset + mid as u32, depth + 1),
                );
                return Fragment::split(node.bounds.to_aabb(), left, right);
            }
        }
        let mut nodes = Vec::with_capacity(2 * n.div_ceil(2));
        nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
        let mut bins = Bins::new();
        self.serial(prims, node, offset, depth, 0, &mut nodes, &mut bins);
        Fragment::Nodes(nodes)
    }

    /// The serial recursion below the task level: writes node `index` and its subtree.
    #[allow(clippy::too_many_arguments)]
    fn serial(
        &self,
        prims: Prims<'_>,
        node: NodeInfo,
        offset: u32,
        depth: u32,
        index: usize,
        nodes: &mut Vec<Bvh2Node>,
        bins: &mut Bins,
    ) {
        let n = prims.len();
        let bounds = node.bounds.to_aabb();
        if n <= EXACT_SPLIT_UP_TO {
            return self.serial_small(prims, node, offset, depth, index, nodes);
        }
        let split = if depth < self.options.max_depth {
            self.choose_split(prims.boxes, &node, bins)
        } else {
            None
        };
        let Some(split) = split else {
            nodes[index] = Bvh2Node::leaf(bounds, offset, n as u32);
            return;
        };
        let (mid, children) = partition(prims.boxes, prims.ids, &node, &split);
        let first = nodes.len();
        nodes[index] = Bvh2Node::internal(bounds, first as u32);
        nodes.push(Bvh2Node::leaf(bounds, 0, 1));
        nodes.push(Bvh2Node::leaf(bounds, 0, 1));
        let (l, r) = prims.split_at(mid);
        self.serial(l, children[0], offset, depth + 1, first, nodes, bins);
        let right_offset = offset + mid as u32;
        self.serial(
            r,
            children[1],
            right_offset,
            depth + 1,
            first + 1,
            nodes,
            bins,
        );
    }

    /// [`Context::serial`] for a node of at most [`EXACT_SPLIT_UP_TO`] primitives, split by
    /// [`exact_small_split`] all the way down.
    fn serial_small(
        &self,
        prims: Prims<'_>,
        node: NodeInfo,
        offset: u32,
        depth: u32,
        index: usize,
        nodes: &mut Vec<Bvh2Node>,
    ) {
        let n = prims.len();
        let bounds = node.bounds.to_aabb();
        let split = if n > 1 && depth < self.options.max_depth {
            exact_small_split(prims.boxes, self.options.sah)
        } else {
            None
        };
        let area = node.bounds.half_area();
        let split = split.filter(|s| self.split_beats_leaf(n, area, s.weighted_area));
        let Some(split) = split else {
            nodes[index] = Bvh2Node::leaf(bounds, offset, n as u32);
            return;
        };
        // Left members first, each side in its original order.
        let mid = split.left_mask.count_ones() as usize;
        let (mut boxes, mut ids) = (
            [SimdBox::empty(); EXACT_SPLIT_UP_TO],
            [0; EXACT_SPLIT_UP_TO],
        );
        boxes[..n].copy_from_slice(prims.boxes);
        ids[..n].copy_from_slice(prims.ids);
        let goes_left = |i: &usize| split.left_mask & (1 << i) != 0;
        let order = (0..n)
            .filter(goes_left)
            .chain((0..n).filter(|i| !goes_left(i)));
        for (k, i) in order.enumerate() {
            prims.boxes[k] = boxes[i];
            prims.ids[k] = ids[i];
        }
        let info = |boxes: &[SimdBox], bounds: SimdBox| NodeInfo {
            bounds,
            centres: boxes.iter().fold(SimdBox::empty(), |mut c, b| {
                c.grow(b.centre2());
                c
            }),
        };
        let children = [
            info(&prims.boxes[..mid], split.left),
            info(&prims.boxes[mid..], split.right),
        ];
        let first = nodes.len();
        nodes[index] = Bvh2Node::internal(bounds, first as u32);
        nodes.push(Bvh2Node::leaf(bounds, 0, 1));
        nodes.push(Bvh2Node::leaf(bounds, 0, 1));
        let (lp, rp) = prims.split_at(mid);
        self.serial_small(lp, children[0], offset, depth + 1, first, nodes);
        let right_offset = offset + mid as u32;
        self.serial_small(rp, children[1], right_offset, depth + 1, first + 1, nodes);
    }

    /// Whether a split of `n` primitives with weighted area `SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉`
    /// is kept for a node of half-area `area`: always when the node is too large for a leaf,
    /// else when its SAH cost is below the leaf's (a node without area cannot be judged: a
    /// leaf).
    fn split_beats_leaf(&self, n: usize, area: f32, weighted_area: f32) -> bool {
        let sah = self.options.sah;
        n > self.options.max_leaf_size as usize
            || (area > 0.0
                && sah.traversal + sah.intersection * weighted_area / area
                    < sah.leaf_cost(n as u32))
    }

    /// The best binned SAH split, or `None` when a leaf is better (or the only choice).
    fn choose_split(&self, boxes: &[SimdBox], node: &NodeInfo, bins: &mut Bins) -> Option<Split> {
        let n = boxes.len();
        if n == 1 {
            return None;
        }
        let max_leaf = self.options.max_leaf_size as usize;
        let binner = Binner::new(&node.centres, n);
        if n >= PARALLEL_BINNING {
            *bins = boxes
                .par_chunks(PARALLEL_BINNING / 4)
                .map(|chunk| {
                    let mut b = Bins::new();
                    b.fill(chunk, &binner);
                    b
                })
                .reduce(Bins::new, |mut a, b| {
                    a.merge(&b, binner.count);
                    a
                })
                .as_ref()
                .clone();
        } else {
            bins.clear(binner.count);
            bins.fill(boxes, &binner);
        }
        let best = best_split(bins, binner.count, self.options.sah);
        let area = node.bounds.half_area();
        match best {
            Some(s) if area > 0.0 => self.split_beats_leaf(n, area, s.weighted_area).then_some(s),
            // All centres in one bin (or a flat node box): split by position if too large.
            _ if n > max_leaf => Some(Split {
                axis: usize::MAX,
                bin: n / 2,
                weighted_area: 0.0,
                left: SimdBox::empty(),
                right: SimdBox::empty(),
            }),
            _ => None,
        }
    }
}

/// The exact SAH split of a small node: which primitives go left, the two sides' boxes and
/// `SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉` in half-areas.
struct SmallSplit {
    left_mask: u32,
    left: SimdBox,
    right: SimdBox,
    weighted_area: f32,
}

/// The least `SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉` over *every* division of 2 to
/// [`EXACT_SPLIT_UP_TO`] primitives into two non-empty sides (1, 3 and 7 of them for 2, 3 and
/// 4 primitives; the last primitive stays right, so each division is tried once), the first on
/// ties. At least as good as any set of planes, and for so few primitives cheaper than binning
/// them.
fn exact_small_split(boxes: &[SimdBox], sah: SahCost) -> Option<SmallSplit> {
    let n = boxes.len();
    debug_assert!((2..=EXACT_SPLIT_UP_TO).contains(&n));
    let mut best: Option<SmallSplit> = None;
    for mask in 1..1u32 << (n - 1) {
        let (mut left, mut right) = (SimdBox::empty(), SimdBox::empty());
        for (i, b) in boxes.iter().enumerate() {
            if mask & (1 << i) != 0 {
                left = left.union(*b);
            } else {
                right = right.union(*b);
            }
        }
        let nl = mask.count_ones();
        let (pl, pr) = (sah.packs(nl) as f32, sah.packs(n as u32 - nl) as f32);
        let w = left.half_area() * pl + right.half_area() * pr;
        if best.as_ref().is_none_or(|b| w < b.weighted_area) {
            best = Some(SmallSplit {
                left_mask: mask,
                left,
                right,
                weighted_area: w,
            });
        }
    }
    best
}

/// Moves the primitives going left (and their ids) to the front; returns how many they are
/// and what each child needs to know of its primitives.
fn partition(
    boxes: &mut [SimdBox],
    ids: &mut [u32],
    node: &NodeInfo,
    split: &Split,
) -> (usize, [NodeInfo; 2]) {
    if split.axis == usize::MAX {
        // A split by position: the children's bounds need a pass of their own.
        let mid = split.bin;
        return (
            mid,
            [NodeInfo::of(&boxes[..mid]), NodeInfo::of(&boxes[mid..])],
        );
    }
    let binner = Binner::new(&node.centres, boxes.len());
    let (axis, bin) = (split.axis, split.bin);
    let goes_left = |c: F4| binner.bin(c, axis) < bin;
    // Hoare-style in-place partition (unstable, deterministic): each primitive's centre joins
    // its side's centre bounds once, in the scan that passes it or at the swap. The two bounds
    // are plain locals, so they stay in registers; joined through an array indexed by the side
    // they were stored and reloaded for every primitive, and that store-to-load chain was where
    // most of this function's time went (`perf`).
    // Its side branches are data-dependent, but a branch-free Lomuto partition (every
    // primitive swapped with the boundary, centres joined by masked minimums) measured worse:
    // 79.7M → 160.8M instructions in this function for 410K → 10K mispredicted branches
    // (callgrind with branch simulation, tree of a 160K-triangle sphere).
    let (mut left, mut right) = (SimdBox::empty(), SimdBox::empty());
    let (mut i, mut j) = (0, boxes.len());
    loop {
        while i < j {
            let c = boxes[i].centre2();
            if !goes_left(c) {
                break;
            }
            left.grow(c);
            i += 1;
        }
        while i < j {
            let c = boxes[j - 1].centre2();
            if goes_left(c) {
                break;
            }
            right.grow(c);
            j -= 1;
        }
        if i >= j {
            break;
        }
        // `boxes[i]` goes right and `boxes[j − 1]` left: swap them.
        left.grow(boxes[j - 1].centre2());
        right.grow(boxes[i].centre2());
        boxes.swap(i, j - 1);
        ids.swap(i, j - 1);
        i += 1;
        j -= 1;
    }
    let children = [
        NodeInfo {
            bounds: split.left,
            centres: left,
        },
        NodeInfo {
            bounds: split.right,
            centres: right,
        },
    ];
    (i, children)
}

/// The boxes and counts of one bin index on all three axes, transposed so that lane `a` of
/// every vector belongs to axis `a`: the sweep then scores the planes of the three axes in
/// the same instructions (three box unions and areas for the price of one).
#[derive(Clone, Copy)]
struct AxisBoxes {
    /// `lo[c]`, lane `a`: the minimum corner's coordinate `c` of axis `a`'s bin.
    lo: [F4; 3],
    /// As `lo`, for the negated maximum corner.
    neg_hi: [F4; 3],
}

impl AxisBoxes {
    #[inline(always)]
    fn empty() -> Self {
        let inf = F4::splat(f32::INFINITY);
        Self {
            lo: [inf; 3],
            neg_hi: [inf; 3],
        }
    }

    /// Bin `b` of each axis, and the three counts (lane = axis).
    #[inline(always)]
    fn of(bins: &Bins, b: usize) -> (Self, F4) {
        let (x, y, z) = (&bins.boxes[0][b], &bins.boxes[1][b], &bins.boxes[2][b]);
        let (xl, yl, zl) = (x.lo.to_array(), y.lo.to_array(), z.lo.to_array());
        let (xh, yh, zh) = (
            x.neg_hi.to_array(),
            y.neg_hi.to_array(),
            z.neg_hi.to_array(),
        );
        let boxes = Self {
            lo: [
                F4::from_array([xl[0], yl[0], zl[0], 0.0]),
                F4::from_array([xl[1], yl[1], zl[1], 0.0]),
                F4::from_array([xl[2], yl[2], zl[2], 0.0]),
            ],
            neg_hi: [
                F4::from_array([xh[0], yh[0], zh[0], 0.0]),
                F4::from_array([xh[1], yh[1], zh[1], 0.0]),
                F4::from_array([xh[2], yh[2], zh[2], 0.0]),
            ],
        };
        // Through i32: one conversion instruction where u32 → f32 takes several. (A bin of
        // 2^31 primitives, 64 GiB of boxes, would only have its cost misjudged.)
        let c = |a: usize| bins.counts[a][b] as i32 as f32;
        let counts = F4::from_array([c(0), c(1), c(2), 0.0]);
        (boxes, counts)
    }

    #[inline(always)]
    fn union(self, o: &Self) -> Self {
        let m = |a: [F4; 3], b: [F4; 3]| {
            [
                a[0].fast_min(b[0]),
                a[1].fast_min(b[1]),
                a[2].fast_min(b[2]),
            ]
        };
        Self {
            lo: m(self.lo, o.lo),
            neg_hi: m(self.neg_hi, o.neg_hi),
        }
    }

    /// Half areas of the three boxes. The extents are used negated (`−hi − lo` as
    /// `neg_hi + lo`): the area is a sum of products of two extents, so the signs cancel and
    /// the result is bit for bit that of [`SimdBox::half_area`]. Only called on non-empty boxes.
    #[inline(always)]
    fn half_areas(&self) -> F4 {
        let (ex, ey) = (self.neg_hi[0] + self.lo[0], self.neg_hi[1] + self.lo[1]);
        let ez = self.neg_hi[2] + self.lo[2];
        ex * ey + ey * ez + ez * ex
    }
}

/// Sweeps the first `used` bins of every axis; the plane with the least weighted area wins
/// (earlier axis and plane on ties). Only planes with primitives on both sides are considered.
fn best_split(bins: &Bins, used: usize, sah: SahCost) -> Option<Split> {
    // Scratch arrays sized to the bins in use: a small node does not clear 32 entries.
    if used <= SMALL_NODE_BINS {
        best_split_in::<SMALL_NODE_BINS>(bins, used, sah)
    } else {
        best_split_in::<BINS>(bins, used, sah)
    }
}

/// `⌈count / P⌉` lane by lane (`count` holds whole numbers).
#[inline(always)]
fn packs4(count: F4, sah: SahCost) -> F4 {
    if sah.pack_width <= 1 {
        count
    } else {
        F4::from_array(count.to_array().map(|c| sah.packs(c as u32) as f32))
    }
}

/// [`best_split`] with room for `N ≥ used` bins.
#[inline(always)]
fn best_split_in<const N: usize>(bins: &Bins, used: usize, sah: SahCost) -> Option<Split> {
    // Right to left: the area and count of everything right of each plane.
    let zero = F4::splat(0.0);
    let mut right_area = [zero; N];
    let mut right_count = [zero; N];
    let mut right_packs = [zero; N];
    let (mut acc, mut count) = (AxisBoxes::empty(), zero);
    for b in (1..used).rev() {
        let (boxes, n) = AxisBoxes::of(bins, b);
        acc = acc.union(&boxes);
        count = count + n;
        right_area[b] = acc.half_areas();
        right_count[b] = count;
        right_packs[b] = packs4(count, sah);
    }
    // Left to right: score each plane on all three axes at once, keeping per axis the first
    // plane of least weighted area.
    let (mut acc, mut count) = (AxisBoxes::empty(), zero);
    let mut best_w = F4::splat(f32::INFINITY);
    let mut best_bin = zero;
    let mut found = <F4 as Float>::Mask::splat(false);
    for b in 1..used {
        let (boxes, n) = AxisBoxes::of(bins, b - 1);
        acc = acc.union(&boxes);
        count = count + n;
        let both_sides = count.simd_gt(zero) & right_count[b].simd_gt(zero);
        let w = acc.half_areas() * packs4(count, sah) + right_area[b] * right_packs[b];
        let better = both_sides & (w.simd_lt(best_w) | !found);
        best_w = F4::select(better, w, best_w);
        best_bin = F4::select(better, F4::splat(b as f32), best_bin);
        found = found | better;
    }
    let (w, bin) = (best_w.to_array(), best_bin.to_array());
    let mut best: Option<usize> = None;
    for axis in 0..3 {
        if found.test(axis) && best.is_none_or(|a| w[axis] < w[a]) {
            best = Some(axis);
        }
    }
    let axis = best?;
    let bin = bin[axis] as usize;
    let side = |range: std::ops::Range<usize>| {
        bins.boxes[axis][range]
            .iter()
            .fold(SimdBox::empty(), |a, &b| a.union(b))
    };
    Some(Split {
        axis,
        bin,
        weighted_area: w[axis],
        left: side(0..bin),
        right: side(bin..used),
    })
}

#[cfg(test)]
mod tests {
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{BuildOptions, Builder, build_bvh2};
    use envoy_math::{Aabb, Vec3};

    #[test]
    fn two_sets_of_bins_fill_exactly_like_one() {
        use super::{Binner, Bins, NodeInfo, SimdBox, TWO_SETS_FROM};
        for n in [TWO_SETS_FROM - 1, TWO_SETS_FROM, 1001, 4096] {
            let boxes: Vec<SimdBox> = random_boxes(n, 3).iter().map(SimdBox::from_aabb).collect();
            let node = NodeInfo::of(&boxes);
            let binner = Binner::new(&node.centres, n);
            let mut two = Bins::new();
            two.fill(&boxes, &binner);
            let mut one = Bins::new();
            for b in &boxes {
                one.add(b, &binner);
            }
            assert_eq!(two.counts, one.counts, "{n} boxes");
            for axis in 0..3 {
                for k in 0..binner.count {
                    let (a, b) = (two.boxes[axis][k].to_aabb(), one.boxes[axis][k].to_aabb());
                    assert_eq!(a, b, "{n} boxes, axis {axis}, bin {k}");
                }
            }
        }
    }

    #[test]
    fn exact_small_splits_are_no_worse_than_any_plane() {
        use super::{EXACT_SPLIT_UP_TO, SimdBox, exact_small_split};
        let area = |boxes: &[SimdBox]| {
            let b = boxes.iter().fold(SimdBox::empty(), |a, &b| a.union(b));
            b.half_area() * boxes.len() as f32
        };
        for seed in 0..500u64 {
            for n in 2..=EXACT_SPLIT_UP_TO {
                let aabbs = random_boxes(n, seed * 7 + n as u64);
                let boxes: Vec<SimdBox> = aabbs.iter().map(SimdBox::from_aabb).collect();
                let s = exact_small_split(&boxes, crate::bvh::SahCost::default())
                    .expect("two or more boxes always split");
                // The mask names a proper, non-empty left side, and its boxes are the sides'.
                let left: Vec<SimdBox> = (0..n)
                    .filter(|&i| s.left_mask & (1 << i) != 0)
                    .map(|i| boxes[i])
                    .collect();
                let right: Vec<SimdBox> = (0..n)
                    .filter(|&i| s.left_mask & (1 << i) == 0)
                    .map(|i| boxes[i])
                    .collect();
                assert!(!left.is_empty() && !right.is_empty(), "seed {seed}, n {n}");
                let union = |v: &[SimdBox]| v.iter().fold(SimdBox::empty(), |a, &b| a.union(b));
                assert_eq!(s.left.to_aabb(), union(&left).to_aabb());
                assert_eq!(s.right.to_aabb(), union(&right).to_aabb());
                assert_eq!(s.weighted_area, area(&left) + area(&right));
                // Every split by a plane between sorted centres (what the full sweep tries).
                for axis in 0..3 {
                    let mut sorted = aabbs.clone();
                    sorted.sort_by(|a, b| a.center()[axis].total_cmp(&b.center()[axis]));
                    let sorted: Vec<SimdBox> = sorted.iter().map(SimdBox::from_aabb).collect();
                    for k in 1..n {
                        let w = area(&sorted[..k]) + area(&sorted[k..]);
                        assert!(s.weighted_area <= w, "seed {seed}, n {n}, axis {axis}");
                    }
                }
            }
        }
    }

    #[test]
    fn trees_are_valid_for_small_large_and_odd_inputs() {
        for leaf in [1, 4, 8] {
            for n in [1, 2, 3, 5, 17, 1000, 50_000] {
                let boxes = random_boxes(n, n as u64);
                let opts = BuildOptions {
                    builder: Builder::Binned,
                    max_leaf_size: leaf,
                    ..BuildOptions::default()
                };
                let bvh = build_bvh2(&boxes, &opts);
                bvh.validate(Some(&boxes)).unwrap();
                assert!(
                    bvh.nodes.iter().all(|n| n.count <= leaf),
                    "leaf {leaf}, n {n}"
                );
                assert!(bvh.depth() <= 64);
            }
        }
        // Identical boxes: no plane separates them, so splits go by position.
        let same = vec![Aabb::from_point(Vec3::ONE); 10_000];
        let bvh = build_bvh2(&same, &BuildOptions::with_builder(Builder::Binned));
        bvh.validate(Some(&same)).unwrap();
        assert!(bvh.nodes.iter().all(|n| n.count <= 8));
    }

    #[test]
    fn depth_limit_is_respected() {
        let boxes = random_boxes(20_000, 1);
        let opts = BuildOptions {
            builder: Builder::Binned,
            max_depth: 5,
            ..BuildOptions::default()
        };
        let bvh = build_bvh2(&boxes, &opts);
        bvh.validate(Some(&boxes)).unwrap();
        assert!(bvh.depth() <= 5);
    }

    #[test]
    fn inputs_in_curve_order_or_not_give_trees_of_the_same_cost() {
        use super::{CURVE_ORDER_FROM, curve_order_pays};
        let shuffled = random_boxes(CURVE_ORDER_FROM * 3, 11);
        let all: Vec<u32> = (0..shuffled.len() as u32).collect();
        assert!(
            curve_order_pays(&shuffled, &all),
            "random order is sorted first"
        );
        // The same boxes built without the sort (straight into the builder, in their order).
        let opts = BuildOptions::with_builder(Builder::Binned);
        let a = build_bvh2(&shuffled, &opts);
        let mut b = crate::bvh::Bvh2::empty();
        let mut ids = all.clone();
        super::build_into(
            &shuffled,
            &opts.clamped(),
            &mut ids,
            &mut Default::default(),
            &mut b,
        );
        a.validate(Some(&shuffled)).unwrap();
        b.validate(Some(&shuffled)).unwrap();
        assert_ne!(
            a.prim_indices, b.prim_indices,
            "the sort reordered the leaves"
        );
        let (ca, cb) = (a.stats().sah_cost, b.stats().sah_cost);
        assert!(
            (ca - cb).abs() <= 1e-3 * cb,
            "SAH {ca} (sorted first) vs {cb} (input order)"
        );
        // Invalid boxes are left out before the sort (the list of ids is then not all of them).
        let mut holes = shuffled.clone();
        for i in (0..holes.len()).step_by(97) {
            holes[i] = Aabb::EMPTY;
        }
        holes[5].min.x = f32::NAN;
        let c = build_bvh2(&holes, &opts);
        c.validate(Some(&holes)).unwrap();
        let kept = holes
            .iter()
            .filter(|b| b.is_valid() && b.is_finite())
            .count();
        assert_eq!(c.prim_indices.len(), kept);
    }

    #[test]
    fn one_and_two_threads_give_the_same_tree() {
        assert_same_tree_on_one_and_two_threads(&random_boxes(200_000, 3), Builder::Binned);
    }

    #[test]
    fn sah_cost_is_close_to_the_full_sweep() {
        let mesh = crate::procedural::sphere(101, 200);
        let boxes: Vec<Aabb> = (0..mesh.triangle_count())
            .map(|i| mesh.triangle_bounds(i))
            .collect();
        let sweep = build_bvh2(&boxes, &BuildOptions::with_builder(Builder::Sah));
        let binned = build_bvh2(&boxes, &BuildOptions::with_builder(Builder::Binned));
        let (a, b) = (sweep.stats().sah_cost, binned.stats().sah_cost);
        assert!(b < a * 1.1, "binned SAH {b} vs sweep {a}");
    }
}
