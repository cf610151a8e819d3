//! Treelet restructuring after Karras & Aila, "Fast Parallel Construction of High-Quality
//! Bounding Volume Hierarchies" (HPG 2013) (`--builder trbvh`), applied to the LBVH.
//!
//! The LBVH ([`super::lbvh`]) is built with one primitive per leaf, then improved in a few
//! passes. Each pass walks the tree bottom-up (the two children of a node are separate rayon
//! tasks near the root) and, at every node with at least [`MIN_TREELET_PRIMS`] primitives
//! below it, forms a *treelet*: starting from the node's two children, the treelet leaf with
//! the largest surface area is repeatedly replaced by its children until there are
//! [`TREELET_LEAVES`] (7). The best binary tree over those leaves is then found exactly by
//! dynamic programming over the 127 subsets: in increasing order (every proper subset of a set
//! is numerically smaller),
//!
//! ```text
//!   C(S) = min( C_isect · A(S) · ⌈N(S)/P⌉  [if N(S) ≤ max_leaf_size],
//!               C_trav · A(S) + min over partitions S = P ∪ Q of C(P) + C(Q) ),
//! ```
//!
//! with `C` of a single treelet leaf its subtree's cost, already optimal from below; a set of
//! 7 has 63 partitions and all subsets together 966. Including the leaf option makes the cost
//! the one the final leaf collapse (`leaf_collapse`) realises. When the best tree is
//! cheaper than the current one, the treelet's internal nodes are rebuilt in place: the
//! treelet's 6 children pairs are reused, so only records inside the node's subtree move and
//! sibling subtrees never interfere. A restructuring that would make the tree deeper than
//! [`super::MAX_TREE_DEPTH`] is skipped.
//!
//! Passes need each subtree's nodes contiguous (children pair first, then the left child's
//! descendants, then the right's), so the tree is laid out that way before each pass
//! (`leaf_collapse` with leaves of one primitive) and collapsed by SAH after the last.
//! Every step is deterministic: one thread and many give the same tree.

use super::BuildOptions;
use super::lbvh::half_area;
use crate::bvh::{Bvh2, Bvh2Node, SahCost};
use envoy_math::Aabb;

/// Leaves per treelet (the paper's 7: 3^7 work per treelet, most of the quality).
pub const TREELET_LEAVES: usize = 7;
/// Restructuring passes over the tree. The paper makes 3; on the 1M-triangle sphere the SAH
/// cost was +4.2% over binned's after 1 pass, +2.7% after 2, +2.3% after 3, each pass about
/// as long as the first, so 2 it is.
///
/// Fewer treelets trade quality for time (1M sphere, one thread, tree from boxes, single
/// runs; SAH cost against binned's 47.30): treelet roots from 7 primitives up, 1 / 2 passes:
/// 49.20 in 916 ms / 48.49 in 1330 ms; from 32 up: 50.50 in 494 ms / 49.97 in 764 ms; from 128
/// up: 51.40 in 354 ms / 51.00 in 368 ms. At 128 and 1 pass the treelets are 7% of the build's
/// `perf` samples and the relayout passes around them (the leaf collapse, `leaf_collapse.rs`)
/// 30%.
pub const PASSES: usize = 2;
/// Smallest subtree, in primitives, whose root is a treelet root (smaller ones are left to the
/// leaf collapse).
pub const MIN_TREELET_PRIMS: u32 = 7;
/// Nodes this close to the root process their children as separate rayon tasks.
const PARALLEL_DEPTH: u32 = 10;
/// Subsets of a treelet's leaves.
const SUBSETS: usize = 1 << TREELET_LEAVES;

/// Partitions of every subset, listed once each: for subset `s`, `PARTS[PART_START[s] ..
/// PART_START[s + 1]]` are the parts `p` holding its lowest member (`p = low | q` for every
/// `q ⊊ s \ low`; the other part is `s ^ p`). A table rather than enumerating subsets in the
/// loop, whose `q = (q − 1) & rest` chain would serialise the dynamic programming's inner loop.
static PARTS: [u8; PARTITIONS] = partitions().0;
static PART_START: [u16; SUBSETS + 1] = partitions().1;
/// Partitions of all subsets of 7: `(3^7 − 2^8 + 1) / 2`.
const PARTITIONS: usize = 966;

const fn partitions() -> ([u8; PARTITIONS], [u16; SUBSETS + 1]) {
    let mut parts = [0u8; PARTITIONS];
    let mut start = [0u16; SUBSETS + 1];
    let mut k = 0;
    let mut s = 0;
    while s < SUBSETS {
        start[s] = k as u16;
        if s != 0 && s & (s - 1) != 0 {
            let low = s & s.wrapping_neg();
            let rest = s ^ low;
            let mut q = rest;
            loop {
                q = q.wrapping_sub(1) & rest;
                parts[k] = (low | q) as u8;
                k += 1;
                if q == 0 {
                    break;
                }
            }
        }
        s += 1;
    }
    start[SUBSETS] = k as u16;
    assert!(k == PARTITIONS);
    (parts, start)
}

/// What a pass knows about the subtree under one node slot.
#[derive(Clone, Copy, Default)]
struct Aux {
    /// Optimal SAH cost (un-normalised half-area units), leaf collapse included.
    cost: f32,
    /// Primitives below.
    count: u32,
    /// Height in nodes (1 for a leaf).
    height: u32,
}

/// Improves `tree` (valid, non-empty, no deeper than [`super::MAX_TREE_DEPTH`]; typically an
/// LBVH with one primitive per leaf) by treelet restructuring and writes it, leaves collapsed
/// by SAH, into `out`. `options` are clamped.
pub(crate) fn optimize_into(
    tree: &Bvh2,
    options: &BuildOptions,
    scratch: &mut TrbvhScratch,
    out: &mut Bvh2,
) {
    let fine = BuildOptions {
        max_leaf_size: 1,
        ..*options
    };
    let TrbvhScratch {
        cur, aux, collapse, ..
    } = scratch;
    super::leaf_collapse::collapse_into(tree, &fine, collapse, cur);
    let pass = Pass {
        sah: options.sah,
        max_leaf: options.max_leaf_size,
    };
    // Every entry a pass reads is written by it first.
    aux.resize(cur.nodes.len(), Aux::default());
    for p in 0..PASSES {
        if p > 0 {
            super::leaf_collapse::collapse_into(cur, &fine, collapse, out);
            std::mem::swap(cur, out);
        }
        let root = cur.nodes[0];
        pass.subtree(root, &mut cur.nodes[1..], &mut aux[1..], 1, 1);
    }
    super::leaf_collapse::collapse_into(cur, options, collapse, out);
}

/// The TRBVH's reusable buffers (see [`super::BuildScratch`]).
#[derive(Default)]
pub(crate) struct TrbvhScratch {
    /// The LBVH it starts from.
    pub(crate) input: Bvh2,
    /// The tree being restructured.
    cur: Bvh2,
    aux: Vec<Aux>,
    collapse: super::leaf_collapse::CollapseScratch,
}

impl TrbvhScratch {
    /// Bytes these buffers hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        self.input.held_bytes()
            + self.cur.held_bytes()
            + crate::memory::capacity_bytes(&self.aux)
            + self.collapse.held_bytes()
    }
}

struct Pass {
    sah: SahCost,
    max_leaf: u32,
}

impl Pass {
    /// Processes the subtree of `me`, whose descendants are `desc` (slots `base ..`, laid out
    /// depth first) with their `aux`, at depth `depth`; returns `me`'s [`Aux`].
    fn subtree(
        &self,
        me: Bvh2Node,
        desc: &mut [Bvh2Node],
        aux: &mut [Aux],
        base: usize,
        depth: u32,
    ) -> Aux {
        let area = half_area(&me.bounds);
        if me.is_leaf() {
            return Aux {
                cost: self.sah.leaf_term(area, me.count),
                count: me.count,
                height: 1,
            };
        }
        debug_assert_eq!(me.first as usize, base, "depth-first layout");
        let (l, r) = (desc[0], desc[1]);
        let (al, ar) = {
            let (_, rest) = desc.split_at_mut(2);
            let (_, arest) = aux.split_at_mut(2);
            // The right child's pair starts its part of the stretch.
            let split = if r.is_leaf() {
                rest.len()
            } else {
                r.first as usize - base - 2
            };
            let (dl, dr) = rest.split_at_mut(split);
            let (xl, xr) = arest.split_at_mut(split);
            let (bl, br) = (base + 2, base + 2 + split);
            if depth < PARALLEL_DEPTH {
                rayon::join(
                    || self.subtree(l, dl, xl, bl, depth + 1),
                    || self.subtree(r, dr, xr, br, depth + 1),
                )
            } else {
                (
                    self.subtree(l, dl, xl, bl, depth + 1),
                    self.subtree(r, dr, xr, br, depth + 1),
                )
            }
        };
        aux[0] = al;
        aux[1] = ar;
        let count = al.count + ar.count;
        let split_cost = self.sah.traversal * area + al.cost + ar.cost;
        let mut mine = Aux {
            cost: self.best_of(area, count, split_cost),
            count,
            height: 1 + al.height.max(ar.height),
        };
        if count >= MIN_TREELET_PRIMS {
            self.restructure(&me, desc, aux, base, depth, split_cost, &mut mine);
        }
        mine
    }

    /// The cost of a node: as a leaf when allowed and cheaper, else `split_cost`.
    #[inline(always)]
    fn best_of(&self, area: f32, count: u32, split_cost: f32) -> f32 {
        let leaf = self.sah.leaf_term(area, count);
        if count <= self.max_leaf && leaf <= split_cost {
            leaf
        } else {
            split_cost
        }
    }

    /// Restructures the treelet under `me` (see the module documentation) when that lowers its
    /// cost; `split_cost` is its current cost as an internal node.
    #[allow(clippy::too_many_arguments)]
    fn restructure(
        &self,
        me: &Bvh2Node,
        desc: &mut [Bvh2Node],
        aux: &mut [Aux],
        base: usize,
        depth: u32,
        split_cost: f32,
        mine: &mut Aux,
    ) {
        // Form the treelet: slots of its leaves, and the pairs its internal nodes own.
        let mut leaves = [0usize; TREELET_LEAVES];
        let mut areas = [0f32; TREELET_LEAVES];
        let mut pairs = [0usize; TREELET_LEAVES - 1];
        let (mut k, mut np) = (2, 1);
        pairs[0] = me.first as usize;
        for c in 0..2 {
            leaves[c] = base + c;
            areas[c] = half_area(&desc[c].bounds);
        }
        while k < TREELET_LEAVES {
            let mut pick = None;
            let mut best = -1.0f32;
            for (i, &s) in leaves[..k].iter().enumerate() {
                if !desc[s - base].is_leaf() && areas[i] > best {
                    (best, pick) = (areas[i], Some(i));
                }
            }
            let Some(i) = pick else { break };
            let first = desc[leaves[i] - base].first as usize;
            pairs[np] = first;
            np += 1;
            leaves[i] = first;
            areas[i] = half_area(&desc[first - base].bounds);
            leaves[k] = first + 1;
            areas[k] = half_area(&desc[first + 1 - base].bounds);
            k += 1;
        }
        if k < 3 {
            return;
        }

        // Dynamic programming over the subsets of the k leaves.
        let full = (1usize << k) - 1;
        let mut boxes = [Aabb::EMPTY; SUBSETS];
        let mut cost = [0f32; SUBSETS];
        let mut count = [0u32; SUBSETS];
        let mut part = [0u8; SUBSETS];
        for i in 0..k {
            let s = 1 << i;
            boxes[s] = desc[leaves[i] - base].bounds;
            let a = aux[leaves[i] - base];
            cost[s] = a.cost;
            count[s] = a.count;
        }
        for s in 3..=full {
            let low = s & s.wrapping_neg();
            if low == s {
                continue;
            }
            let rest = s ^ low;
            boxes[s] = boxes[low].union_finite(boxes[rest]);
            count[s] = count[low] + count[rest];
            // Four independent minima (a single one is a chain of dependent compares, 4–5
            // cycles a partition), each with selects rather than a branch: which partition
            // wins is unpredictable. Ties go to the earlier minimum, so the result is fixed.
            let parts = &PARTS[PART_START[s] as usize..PART_START[s + 1] as usize];
            let mut b4 = [f32::INFINITY; 4];
            let mut p4 = [low; 4];
            let mut chunks = parts.chunks_exact(4);
            for ch in &mut chunks {
                for l in 0..4 {
                    let p = ch[l] as usize;
                    let c = cost[p] + cost[s ^ p];
                    let better = c < b4[l];
                    b4[l] = if better { c } else { b4[l] };
                    p4[l] = if better { p } else { p4[l] };
                }
            }
            for (l, &p) in chunks.remainder().iter().enumerate() {
                let p = p as usize;
                let c = cost[p] + cost[s ^ p];
                if c < b4[l] {
                    (b4[l], p4[l]) = (c, p);
                }
            }
            let (mut best, mut best_p) = (b4[0], p4[0]);
            for l in 1..4 {
                if b4[l] < best {
                    (best, best_p) = (b4[l], p4[l]);
                }
            }
            let area = half_area(&boxes[s]);
            cost[s] = self.best_of(area, count[s], self.sah.traversal * area + best);
            part[s] = best_p as u8;
        }
        let new_split = {
            let p = part[full] as usize;
            self.sah.traversal * half_area(&me.bounds) + cost[p] + cost[full ^ p]
        };
        // Keep the tree unless the new one is clearly cheaper (rounding alone can favour either).
        if new_split >= split_cost * (1.0 - 1e-6) {
            return;
        }
        let mut height = [1u32; SUBSETS];
        for s in 3..=full {
            if s & (s - 1) != 0 {
                let p = part[s] as usize;
                height[s] = 1 + height[p].max(height[s ^ p]);
            }
        }
        if depth + height[full] - 1 > super::MAX_TREE_DEPTH {
            return;
        }

        // Rebuild in place: the leaves' records and aux are copied out, then every subset of
        // the new tree is written into a pair of the treelet, the root's pair first.
        let mut leaf_rec = [(Bvh2Node::leaf(Aabb::EMPTY, 0, 1), Aux::default()); TREELET_LEAVES];
        for i in 0..k {
            leaf_rec[i] = (desc[leaves[i] - base], aux[leaves[i] - base]);
        }
        let mut stack = [(0usize, 0usize); TREELET_LEAVES];
        let mut top = 1;
        stack[0] = (full, pairs[0]);
        let mut used = 1;
        while top > 0 {
            top -= 1;
            let (s, pair) = stack[top];
            let p = part[s] as usize;
            for (slot, c) in [(pair, p), (pair + 1, s ^ p)] {
                let i = slot - base;
                if c & (c - 1) == 0 {
                    let (rec, a) = leaf_rec[c.trailing_zeros() as usize];
                    desc[i] = rec;
                    aux[i] = a;
                } else {
                    let q = pairs[used];
                    used += 1;
                    desc[i] = Bvh2Node::internal(boxes[c], q as u32);
                    aux[i] = Aux {
                        cost: cost[c],
                        count: count[c],
                        height: height[c],
                    };
                    stack[top] = (c, q);
                    top += 1;
                }
            }
        }
        debug_assert_eq!(used, np);
        mine.cost = cost[full];
        mine.height = height[full];
    }
}

#[cfg(test)]
mod tests {
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{BuildOptions, Builder, build_bvh2};
    use envoy_math::{Aabb, Vec3};

    #[test]
    fn trbvh_trees_are_valid_for_small_and_odd_inputs() {
        for leaf in [1, 4, 8] {
            for n in [0, 1, 2, 3, 5, 7, 8, 17, 1000, 20_000] {
                let boxes = random_boxes(n, n as u64 + 2);
                let opts = BuildOptions {
                    max_leaf_size: leaf,
                    ..BuildOptions::with_builder(Builder::Trbvh)
                };
                let bvh = build_bvh2(&boxes, &opts);
                bvh.validate(Some(&boxes)).unwrap();
                assert_eq!(bvh.prim_indices.len(), n);
                assert!(bvh.nodes.iter().all(|n| n.count <= leaf));
            }
        }
        let same = vec![Aabb::from_point(Vec3::ONE); 500];
        let bvh = build_bvh2(&same, &BuildOptions::with_builder(Builder::Trbvh));
        bvh.validate(Some(&same)).unwrap();
    }

    #[test]
    fn restructuring_lowers_the_lbvh_cost_towards_binned() {
        let boxes = random_boxes(50_000, 6);
        let cost =
            |b| build_bvh2(&boxes, &BuildOptions::with_builder(b)).sah_cost(Default::default());
        let (tr, lbvh, binned) = (
            cost(Builder::Trbvh),
            cost(Builder::Lbvh),
            cost(Builder::Binned),
        );
        assert!(tr < lbvh, "trbvh {tr} lbvh {lbvh}");
        assert!(tr < binned * 1.10, "trbvh {tr} binned {binned}");
    }

    #[test]
    fn one_and_two_threads_give_the_same_tree() {
        assert_same_tree_on_one_and_two_threads(&random_boxes(100_000, 3), Builder::Trbvh);
    }
}
