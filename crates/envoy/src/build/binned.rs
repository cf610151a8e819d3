//! Parallel binned SAH builder (`--builder binned`), after Wald, "On fast Construction of
//! SAH-based Bounding Volume Hierarchies" (IEEE RT 2007).
//!
//! Top-down like the reference [`super::sah`] builder, but a node's split is chosen among 31
//! planes per axis instead of every primitive boundary: primitive centres are dropped into 32
//! equal bins over the node's centroid bounds, each bin accumulates a box and a count, and one
//! sweep over the bins scores every plane with the SAH
//!
//! ```text
//!   cost(split) = C_trav + C_isect · (SA(L)·|L| + SA(R)·|R|) / SA(node),   cost(leaf) = C_isect · n.
//! ```
//!
//! That makes each node O(n) with a small constant and no sorting. Parallelism comes from two
//! places: large nodes bin their primitives in parallel chunks (bins merge exactly: min/max),
//! and the two children of a large node are built as separate rayon tasks. Each task returns
//! its part of the tree as a fragment; one final pass lays all fragments out in the flat
//! [`Bvh2`] layout, so every node is copied once and the result does not depend on the number
//! of threads.

use super::BuildOptions;
use crate::bvh::{Bvh2, Bvh2Node};
use envoy_math::{Aabb, Vec3};
use rayon::prelude::*;

/// Bins per axis.
const BINS: usize = 32;
/// Nodes with at least this many primitives bin in parallel chunks.
const PARALLEL_BINNING: usize = 1 << 15;
/// Nodes with at least this many primitives build their children as separate tasks.
const PARALLEL_SUBTREES: usize = 1 << 12;

/// Builds into `out` over primitives `ids` (valid boxes only; options clamped). `ids` is
/// reordered into leaf order and swapped into `out.prim_indices`.
pub(crate) fn build_into(
    boxes: &[Aabb],
    options: &BuildOptions,
    ids: &mut Vec<u32>,
    out: &mut Bvh2,
) {
    // Work on references that carry their box, so that every pass over a node reads memory
    // in order (looking boxes up by id at the deep levels is a cache miss per primitive).
    let mut prims: Vec<Prim> = ids
        .par_iter()
        .with_min_len(1 << 12)
        .map(|&id| Prim {
            bounds: boxes[id as usize],
            id,
        })
        .collect();
    let ctx = Context { options };
    let tree = ctx.subtree(&mut prims, 0, 1);
    for (slot, p) in ids.iter_mut().zip(&prims) {
        *slot = p.id;
    }
    out.nodes.clear();
    flatten(tree, &mut out.nodes);
    std::mem::swap(&mut out.prim_indices, ids);
}

/// A built part of the tree: either a flat run of nodes with local indices (root at 0), or a
/// split whose two children were built by separate tasks.
enum Fragment {
    Nodes(Vec<Bvh2Node>),
    Split {
        bounds: Aabb,
        children: Box<[Fragment; 2]>,
    },
}

/// Lays the fragment tree out in the flat layout: one copy of every node.
fn flatten(root: Fragment, out: &mut Vec<Bvh2Node>) {
    out.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1)); // the root's slot
    place(root, 0, out);
}

/// Writes `fragment`'s root into `out[slot]` and appends everything below it.
fn place(fragment: Fragment, slot: usize, out: &mut Vec<Bvh2Node>) {
    match fragment {
        Fragment::Nodes(nodes) => {
            // Local index j ≥ 1 goes to base + j − 1.
            let base = out.len() as u32;
            let remap = |mut n: Bvh2Node| {
                if !n.is_leaf() {
                    n.first = base + n.first - 1;
                }
                n
            };
            out[slot] = remap(nodes[0]);
            out.extend(nodes[1..].iter().map(|&n| remap(n)));
        }
        Fragment::Split { bounds, children } => {
            let pair = out.len();
            out[slot] = Bvh2Node::internal(bounds, pair as u32);
            out.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
            out.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
            let [left, right] = *children;
            place(left, pair, out);
            place(right, pair + 1, out);
        }
    }
}

struct Context<'a> {
    options: &'a BuildOptions,
}

/// A primitive reference with its box (32 bytes with alignment).
#[derive(Clone, Copy)]
#[repr(align(32))]
struct Prim {
    bounds: Aabb,
    id: u32,
}

impl Prim {
    #[inline(always)]
    fn center(&self) -> Vec3 {
        self.bounds.center()
    }
}

/// One bin: the box and count of the primitives whose centre falls in it.
#[derive(Clone, Copy)]
struct Bin {
    bounds: Aabb,
    count: u32,
}

const EMPTY_BIN: Bin = Bin {
    bounds: Aabb::EMPTY,
    count: 0,
};

/// Bins of the three axes.
type Bins = [[Bin; BINS]; 3];

/// The chosen split: primitives whose centre's bin on `axis` is below `bin` go left.
struct Split {
    axis: usize,
    bin: usize,
    /// `SA(L)·|L| + SA(R)·|R|` in half-areas.
    weighted_area: f32,
}

/// Where a centre falls among the bins of one node.
#[derive(Clone, Copy)]
struct Binner {
    min: Vec3,
    /// Bins per unit length per axis (0 on a flat axis).
    scale: Vec3,
    /// Bins in use: [`BINS`], or fewer for a small node (as many as it has primitives), whose
    /// fixed per-node cost of clearing and sweeping 3 × 32 bins would otherwise dominate.
    count: usize,
}

impl Binner {
    fn new(centroids: &Aabb, prims: usize) -> Self {
        let count = prims.clamp(2, BINS);
        let e = centroids.extent();
        // Slightly under `count` so the largest centre lands in the last bin, not past it.
        let k = count as f32 * (1.0 - 1e-6);
        let s = |x: f32| if x > 0.0 { k / x } else { 0.0 };
        Self {
            min: centroids.min,
            scale: Vec3::new(s(e.x), s(e.y), s(e.z)),
            count,
        }
    }

    #[inline(always)]
    fn bin(&self, c: Vec3, axis: usize) -> usize {
        let b = ((c[axis] - self.min[axis]) * self.scale[axis]) as usize;
        b.min(self.count - 1)
    }
}

impl Context<'_> {
    /// Builds the subtree over `prims`, whose first element sits at leaf-order position `offset`.
    fn subtree(&self, prims: &mut [Prim], offset: u32, depth: u32) -> Fragment {
        let n = prims.len();
        if n >= PARALLEL_SUBTREES && depth < self.options.max_depth {
            let (bounds, centroids) = self.bounds(prims);
            if let Some(split) = self.choose_split(prims, &bounds, &centroids) {
                let mid = self.partition(prims, &centroids, &split);
                let (l, r) = prims.split_at_mut(mid);
                let (left, right) = rayon::join(
                    || self.subtree(l, offset, depth + 1),
                    || self.subtree(r, offset + mid as u32, depth + 1),
                );
                return Fragment::Split {
                    bounds,
                    children: Box::new([left, right]),
                };
            }
        }
        let mut nodes = Vec::with_capacity(2 * n.div_ceil(2));
        nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
        self.serial(prims, offset, depth, 0, &mut nodes);
        Fragment::Nodes(nodes)
    }

    /// The serial recursion below the task level: writes node `index` and its subtree.
    fn serial(
        &self,
        prims: &mut [Prim],
        offset: u32,
        depth: u32,
        index: usize,
        nodes: &mut Vec<Bvh2Node>,
    ) {
        let n = prims.len();
        let (bounds, centroids) = self.bounds(prims);
        let leaf = Bvh2Node::leaf(bounds, offset, n as u32);
        let split = if depth < self.options.max_depth {
            self.choose_split(prims, &bounds, &centroids)
        } else {
            None
        };
        let Some(split) = split else {
            nodes[index] = leaf;
            return;
        };
        let mid = self.partition(prims, &centroids, &split);
        let first = nodes.len();
        nodes[index] = Bvh2Node::internal(bounds, first as u32);
        nodes.push(leaf);
        nodes.push(leaf);
        let (l, r) = prims.split_at_mut(mid);
        self.serial(l, offset, depth + 1, first, nodes);
        self.serial(r, offset + mid as u32, depth + 1, first + 1, nodes);
    }

    /// Bounds of the primitives' boxes and of their centres (in parallel for large nodes).
    fn bounds(&self, prims: &[Prim]) -> (Aabb, Aabb) {
        let fold = |(b, c): (Aabb, Aabb), p: &Prim| {
            (b.union_finite(p.bounds), c.grow_point_finite(p.center()))
        };
        let empty = (Aabb::EMPTY, Aabb::EMPTY);
        if prims.len() >= PARALLEL_BINNING {
            prims
                .par_chunks(PARALLEL_BINNING / 4)
                .map(|c| c.iter().fold(empty, fold))
                .reduce(
                    || empty,
                    |a, b| (a.0.union_finite(b.0), a.1.union_finite(b.1)),
                )
        } else {
            prims.iter().fold(empty, fold)
        }
    }

    /// The best binned SAH split, or `None` when a leaf is better (or the only choice).
    fn choose_split(&self, prims: &[Prim], bounds: &Aabb, centroids: &Aabb) -> Option<Split> {
        let n = prims.len();
        let max_leaf = self.options.max_leaf_size as usize;
        if n == 1 {
            return None;
        }
        let binner = Binner::new(centroids, n);
        let bins = self.fill_bins(prims, &binner);
        let best = best_split(&bins, binner.count);
        let sah = self.options.sah;
        let area = bounds.half_area();
        let leaf_cost = sah.intersection * n as f32;
        match best {
            Some(s) if area > 0.0 => {
                let split_cost = sah.traversal + sah.intersection * s.weighted_area / area;
                if n <= max_leaf && leaf_cost <= split_cost {
                    None
                } else {
                    Some(s)
                }
            }
            // All centres in one bin (or a flat node box): split by position if too large.
            _ if n > max_leaf => Some(Split {
                axis: usize::MAX,
                bin: n / 2,
                weighted_area: 0.0,
            }),
            _ => None,
        }
    }

    fn fill_bins(&self, prims: &[Prim], binner: &Binner) -> Bins {
        // Bins are updated in place: folding them by value would copy 3 KiB per primitive.
        let fill = |prims: &[Prim]| {
            let mut bins = [[EMPTY_BIN; BINS]; 3];
            for p in prims {
                let c = p.center();
                for (axis, axis_bins) in bins.iter_mut().enumerate() {
                    let bin = &mut axis_bins[binner.bin(c, axis)];
                    bin.bounds = bin.bounds.union_finite(p.bounds);
                    bin.count += 1;
                }
            }
            bins
        };
        if prims.len() >= PARALLEL_BINNING {
            prims.par_chunks(PARALLEL_BINNING / 4).map(fill).reduce(
                || [[EMPTY_BIN; BINS]; 3],
                |mut a, b| {
                    for (aa, ba) in a.iter_mut().zip(&b) {
                        for (x, y) in aa.iter_mut().zip(ba) {
                            x.bounds = x.bounds.union_finite(y.bounds);
                            x.count += y.count;
                        }
                    }
                    a
                },
            )
        } else {
            fill(prims)
        }
    }

    /// Moves the primitives going left to the front; returns how many they are.
    fn partition(&self, prims: &mut [Prim], centroids: &Aabb, split: &Split) -> usize {
        if split.axis == usize::MAX {
            return split.bin; // a split by position
        }
        let binner = Binner::new(centroids, prims.len());
        let goes_left = |p: &Prim| binner.bin(p.center(), split.axis) < split.bin;
        // Hoare-style in-place partition (unstable, deterministic).
        let (mut i, mut j) = (0, prims.len());
        loop {
            while i < j && goes_left(&prims[i]) {
                i += 1;
            }
            while i < j && !goes_left(&prims[j - 1]) {
                j -= 1;
            }
            if i >= j {
                break;
            }
            prims.swap(i, j - 1);
            i += 1;
            j -= 1;
        }
        i
    }
}

/// Sweeps the first `used` bins of every axis; the plane with the least weighted area wins
/// (earlier axis and plane on ties). Only planes with primitives on both sides are considered.
fn best_split(bins: &Bins, used: usize) -> Option<Split> {
    let mut best: Option<Split> = None;
    for (axis, axis_bins) in bins.iter().enumerate() {
        let mut right_area = [0f32; BINS];
        let mut right_count = [0u32; BINS];
        let (mut acc, mut count) = (Aabb::EMPTY, 0);
        for b in (1..used).rev() {
            acc = acc.union_finite(axis_bins[b].bounds);
            count += axis_bins[b].count;
            right_area[b] = acc.half_area();
            right_count[b] = count;
        }
        let (mut acc, mut count) = (Aabb::EMPTY, 0);
        for b in 1..used {
            acc = acc.union_finite(axis_bins[b - 1].bounds);
            count += axis_bins[b - 1].count;
            if count == 0 || right_count[b] == 0 {
                continue;
            }
            let w = acc.half_area() * count as f32 + right_area[b] * right_count[b] as f32;
            if best.as_ref().is_none_or(|s| w < s.weighted_area) {
                best = Some(Split {
                    axis,
                    bin: b,
                    weighted_area: w,
                });
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{BuildOptions, Builder, build_bvh2};
    use envoy_math::{Aabb, Vec3};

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
