//! The linear BVH builder after Karras, "Maximizing Parallelism in the Construction of BVHs,
//! Octrees, and k-d Trees" (HPG 2012) (`--builder lbvh`).
//!
//! 1. **Morton codes** of the box centres ([`super::morton`]), in parallel.
//! 2. **Radix sort** of (code, primitive) pairs ([`super::radix_sort`]), in parallel.
//! 3. **Binary radix tree**: with `n` sorted keys there are `n − 1` internal nodes, and node `i`
//!    can find its own key range and split *independently of every other node*, so all are built
//!    at once. `δ(i, j)` is the length of the common prefix of keys `i` and `j` (−1 outside the
//!    array); equal keys fall back to comparing the indices `i` and `j` themselves, which makes
//!    every key distinct (the paper's §4 tie-break). Node `i`'s range extends in direction
//!    `d = sign(δ(i, i+1) − δ(i, i−1))`; its far end is found by exponential then binary search
//!    for the last `j` with `δ(i, j) > δ(i, i−d)`, and its split by binary search for where the
//!    prefix `δ(i, j)` of the whole range ends.
//! 4. **Bounds, bottom-up**: every leaf walks towards the root; at each node an atomic counter
//!    lets the first arriving child stop and the second compute the node's box (both children are
//!    then done). No locks. The same pass computes the SAH cost of each subtree, for:
//! 5. **Leaf collapse**: a radix tree has one primitive per leaf; a subtree of at most
//!    `max_leaf_size` primitives becomes one leaf when the SAH says a leaf is cheaper
//!    (`C_isect·N·A ≤ C_trav·A + cost(L) + cost(R)`).
//! 6. **Emission** into the flat [`Bvh2`] layout, in parallel over disjoint subranges.
//!
//! Every phase is deterministic, so one thread and many give the same tree.

use super::BuildOptions;
use super::morton::{centroid_bounds, morton_codes};
use super::radix_sort::radix_sort_pairs_with;
use crate::bvh::{Bvh2, Bvh2Node};
use envoy_math::{Aabb, Vec3};
use std::sync::atomic::{AtomicU32, Ordering};

/// A child reference in the radix tree: a leaf (sorted primitive position) or an internal node.
const LEAF_BIT: u32 = 1 << 31;
/// Subtrees with at least this many emitted nodes are emitted as separate rayon tasks.
const PARALLEL_EMIT: usize = 1 << 12;

/// Phase timings of one LBVH build, in milliseconds (for the build benchmark).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LbvhTimings {
    /// Centroid bounds and Morton codes.
    pub morton_ms: f64,
    /// Radix sort of (code, id) pairs.
    pub sort_ms: f64,
    /// Binary radix tree (internal node ranges and splits).
    pub tree_ms: f64,
    /// Bottom-up bounds and SAH costs.
    pub bounds_ms: f64,
    /// Leaf collapse and emission into the flat layout.
    pub collapse_ms: f64,
}

/// The LBVH's reusable buffers (see [`super::BuildScratch`]).
#[derive(Default)]
pub(crate) struct LbvhScratch {
    keys: Vec<u64>,
    keys_tmp: Vec<u64>,
    /// Primitive boxes in sorted (Morton) order.
    sorted_boxes: Vec<Aabb>,
    ids_tmp: Vec<u32>,
    radix_nodes: Vec<RadixNode>,
    parents: Vec<AtomicU32>,
    states: Vec<NodeState>,
    visits: Vec<AtomicU32>,
}

/// Grows `v` to at least `n` entries; existing entries keep their (stale) values.
fn ensure_len<T: Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize_with(n, T::default);
    }
}

/// Builds the LBVH over the primitives `ids` (valid boxes only; options clamped) into `out`,
/// reusing `scratch` and `out`'s memory. `ids` is consumed: it comes back holding the previous
/// primitive order's buffer. Returns the phase timings.
pub(crate) fn build_into(
    boxes: &[Aabb],
    options: &BuildOptions,
    ids: &mut Vec<u32>,
    scratch: &mut LbvhScratch,
    out: &mut Bvh2,
) -> LbvhTimings {
    use rayon::prelude::*;
    let mut timings = LbvhTimings::default();
    let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;

    let t = std::time::Instant::now();
    let bits = options.morton_bits;
    let bounds = centroid_bounds(boxes, ids);
    morton_codes(boxes, ids, &bounds, bits, &mut scratch.keys);
    timings.morton_ms = ms(t);

    let t = std::time::Instant::now();
    radix_sort_pairs_with(
        &mut scratch.keys,
        ids,
        bits.total_bits(),
        &mut scratch.keys_tmp,
        &mut scratch.ids_tmp,
    );
    timings.sort_ms = ms(t);

    let n = ids.len();
    out.nodes.clear();
    if n == 1 {
        out.nodes.push(Bvh2Node::leaf(boxes[ids[0] as usize], 0, 1));
        std::mem::swap(&mut out.prim_indices, ids);
        return timings;
    }

    let t = std::time::Instant::now();
    ensure_len(&mut scratch.parents, 2 * n - 1);
    let tree = RadixTree::build(&scratch.keys, &mut scratch.radix_nodes, &scratch.parents);
    timings.tree_ms = ms(t);

    let t = std::time::Instant::now();
    // Gather the boxes into curve order once: the bottom-up pass and the emission then read
    // them in near-sequential order instead of chasing `boxes[ids[k]]` across memory.
    ids.par_iter()
        .with_min_len(1 << 12)
        .map(|&i| boxes[i as usize])
        .collect_into_vec(&mut scratch.sorted_boxes);
    let boxes = &scratch.sorted_boxes[..];
    ensure_len(&mut scratch.states, n - 1);
    ensure_len(&mut scratch.visits, n - 1);
    scratch.visits[..n - 1]
        .par_iter()
        .with_min_len(1 << 14)
        .for_each(|v| v.store(0, Ordering::Relaxed));
    let info = SubtreeInfo {
        states: &scratch.states[..n - 1],
        visits: &scratch.visits[..n - 1],
    };
    info.compute(&tree, boxes, options);
    timings.bounds_ms = ms(t);

    let t = std::time::Instant::now();
    emit(&tree, &info, boxes, &mut out.nodes);
    std::mem::swap(&mut out.prim_indices, ids);
    timings.collapse_ms = ms(t);
    timings
}

/// One internal node of the radix tree.
#[derive(Clone, Copy, Debug)]
struct RadixNode {
    /// Children (with [`LEAF_BIT`] for leaves).
    children: [u32; 2],
    /// First and last sorted position covered.
    range: [u32; 2],
}

/// The binary radix tree over `n` sorted keys: `n − 1` internal nodes, root at 0.
struct RadixTree<'a> {
    nodes: &'a [RadixNode],
    /// Parent of each internal node `i` at `i`, of each leaf `k` at `n − 1 + k` (the root's
    /// entry is unused).
    parents: &'a [AtomicU32],
}

impl<'a> RadixTree<'a> {
    /// Builds the tree for `keys` into the reused buffers (`parents` holds at least `2n − 1`).
    fn build(keys: &[u64], nodes: &'a mut Vec<RadixNode>, parents: &'a [AtomicU32]) -> Self {
        use rayon::prelude::*;
        let n = keys.len();
        (0..n - 1)
            .into_par_iter()
            .with_min_len(1 << 10)
            .map(|i| {
                let node = Self::node(keys, i);
                for c in node.children {
                    let slot = if c & LEAF_BIT != 0 {
                        n - 1 + (c & !LEAF_BIT) as usize
                    } else {
                        c as usize
                    };
                    // Every node has exactly one parent, so each slot is stored once.
                    parents[slot].store(i as u32, Ordering::Relaxed);
                }
                node
            })
            .collect_into_vec(nodes);
        Self { nodes, parents }
    }

    fn leaf_parent(&self, leaf: usize) -> usize {
        self.parents[self.nodes.len() + leaf].load(Ordering::Relaxed) as usize
    }

    fn internal_parent(&self, node: usize) -> usize {
        self.parents[node].load(Ordering::Relaxed) as usize
    }

    /// Karras's per-node step: the children and key range of internal node `i`.
    #[inline]
    fn node(keys: &[u64], i: usize) -> RadixNode {
        let ii = i as i64;
        let ki = keys[i];
        let delta = |j: i64| -> i32 {
            // A negative `j` wraps to a huge index: `get` answers both bounds at once.
            match keys.get(j as usize) {
                None => -1,
                Some(&kj) if kj != ki => (ki ^ kj).leading_zeros() as i32,
                Some(_) => 64 + ((i as u32) ^ (j as u32)).leading_zeros() as i32,
            }
        };
        // Direction of the range, and the prefix length that the sibling side has.
        let d: i64 = if delta(ii + 1) > delta(ii - 1) { 1 } else { -1 };
        let delta_min = delta(ii - d);
        // Exponential search for an upper bound on the range length, then binary search.
        let mut l_max: i64 = 2;
        while delta(ii + l_max * d) > delta_min {
            l_max *= 2;
        }
        let mut l = 0;
        let mut t = l_max / 2;
        while t >= 1 {
            if delta(ii + (l + t) * d) > delta_min {
                l += t;
            }
            t /= 2;
        }
        let j = ii + l * d;
        // Binary search for the split: the last position sharing more than the range's prefix.
        // Steps are ⌈l/2⌉, ⌈l/4⌉, …, 1 (shifts, not divisions: this loop is the phase's core).
        let delta_node = delta(j);
        let mut s = 0;
        let mut shift = 1;
        loop {
            let t = (l + (1 << shift) - 1) >> shift;
            if delta(ii + (s + t) * d) > delta_node {
                s += t;
            }
            if t <= 1 {
                break;
            }
            shift += 1;
        }
        let gamma = ii + s * d + d.min(0);
        let (lo, hi) = (ii.min(j), ii.max(j));
        let left = if lo == gamma {
            gamma as u32 | LEAF_BIT
        } else {
            gamma as u32
        };
        let right = if hi == gamma + 1 {
            (gamma + 1) as u32 | LEAF_BIT
        } else {
            (gamma + 1) as u32
        };
        RadixNode {
            children: [left, right],
            range: [lo as u32, hi as u32],
        }
    }
}

/// What the bottom-up pass records for one internal node, in one 32-byte record so that the
/// walk touches one cache line per node.
#[derive(Default)]
#[repr(C, align(32))]
struct NodeState {
    /// The box as six `f32` bit patterns (min xyz, max xyz).
    bounds: [AtomicU32; 6],
    /// SAH cost of the subtree (in un-normalised half-area units), as `f32` bits.
    cost: AtomicU32,
    /// Nodes this subtree takes in the flat layout; 1 when it collapses into a leaf.
    size: AtomicU32,
}

/// Per internal node: box, SAH cost and emitted size, filled in by the bottom-up pass.
struct SubtreeInfo<'a> {
    states: &'a [NodeState],
    /// Arrivals so far (0, 1, 2) of each node's children in the bottom-up walk; all 0 at start.
    visits: &'a [AtomicU32],
}

impl SubtreeInfo<'_> {
    /// `boxes` are in sorted order (`boxes[k]` is leaf `k`'s).
    fn compute(&self, tree: &RadixTree<'_>, boxes: &[Aabb], options: &BuildOptions) {
        use rayon::prelude::*;
        let info = self;
        let sah = options.sah;
        let max_leaf = options.max_leaf_size;
        (0..boxes.len())
            .into_par_iter()
            .with_min_len(1 << 10)
            .for_each(|leaf| {
                let mut node = tree.leaf_parent(leaf);
                loop {
                    // The first child to arrive stops; the second finds both children done.
                    // AcqRel: the first child's results (written before its increment) are
                    // visible to the second after its increment.
                    if info.visits[node].fetch_add(1, Ordering::AcqRel) == 0 {
                        return;
                    }
                    let RadixNode {
                        children: [l, r],
                        range: [lo, hi],
                    } = tree.nodes[node];
                    let (bl, cl, sl) = info.child(l, boxes, sah.intersection);
                    let (br, cr, sr) = info.child(r, boxes, sah.intersection);
                    let b = bl.union_finite(br);
                    let area = b.half_area();
                    let count = hi - lo + 1;
                    let split_cost = sah.traversal * area + cl + cr;
                    let leaf_cost = sah.intersection * area * count as f32;
                    let (cost, size) = if count <= max_leaf && leaf_cost <= split_cost {
                        (leaf_cost, 1)
                    } else {
                        (split_cost, 1 + sl + sr)
                    };
                    info.store(node, &b, cost, size);
                    if node == 0 {
                        return;
                    }
                    node = tree.internal_parent(node);
                }
            });
    }

    fn store(&self, node: usize, b: &Aabb, cost: f32, size: u32) {
        let s = &self.states[node];
        let vals = [b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z];
        for (slot, v) in s.bounds.iter().zip(vals) {
            slot.store(v.to_bits(), Ordering::Relaxed);
        }
        s.cost.store(cost.to_bits(), Ordering::Relaxed);
        s.size.store(size, Ordering::Relaxed);
    }

    fn bounds_of(&self, node: usize) -> Aabb {
        let v = self.states[node]
            .bounds
            .each_ref()
            .map(|a| f32::from_bits(a.load(Ordering::Relaxed)));
        Aabb::new(Vec3::new(v[0], v[1], v[2]), Vec3::new(v[3], v[4], v[5]))
    }

    fn size_of(&self, child: u32) -> u32 {
        if child & LEAF_BIT != 0 {
            1
        } else {
            self.states[child as usize].size.load(Ordering::Relaxed)
        }
    }

    /// Box, subtree cost and emitted size of a child reference.
    #[inline]
    fn child(&self, c: u32, boxes: &[Aabb], c_isect: f32) -> (Aabb, f32, u32) {
        if c & LEAF_BIT != 0 {
            let b = boxes[(c & !LEAF_BIT) as usize];
            (b, c_isect * b.half_area(), 1)
        } else {
            let i = c as usize;
            let s = &self.states[i];
            (
                self.bounds_of(i),
                f32::from_bits(s.cost.load(Ordering::Relaxed)),
                s.size.load(Ordering::Relaxed),
            )
        }
    }
}

/// Writes the collapsed tree into `nodes` in the flat layout: root at 0, each internal node's
/// children in a pair, the left child's descendants right after the pair, then the right's.
fn emit(tree: &RadixTree<'_>, info: &SubtreeInfo<'_>, boxes: &[Aabb], nodes: &mut Vec<Bvh2Node>) {
    let total = info.size_of(0) as usize;
    nodes.clear();
    nodes.resize(total, Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
    let ctx = Emit { tree, info, boxes };
    nodes[0] = ctx.flat_node(0, 1);
    if total > 1 {
        ctx.descendants(0, &mut nodes[1..], 1);
    }
}

struct Emit<'a> {
    tree: &'a RadixTree<'a>,
    info: &'a SubtreeInfo<'a>,
    /// Boxes in sorted order.
    boxes: &'a [Aabb],
}

impl Emit<'_> {
    /// The flat node for child reference `c`, whose children pair (if any) starts at `first`.
    fn flat_node(&self, c: u32, first: u32) -> Bvh2Node {
        if c & LEAF_BIT != 0 {
            let pos = c & !LEAF_BIT;
            return Bvh2Node::leaf(self.boxes[pos as usize], pos, 1);
        }
        let b = self.info.bounds_of(c as usize);
        if self.info.size_of(c) == 1 {
            let [lo, hi] = self.tree.nodes[c as usize].range;
            Bvh2Node::leaf(b, lo, hi - lo + 1)
        } else {
            Bvh2Node::internal(b, first)
        }
    }

    /// Fills `region` (starting at flat index `base`) with internal node `node`'s descendants.
    fn descendants(&self, node: u32, region: &mut [Bvh2Node], base: u32) {
        let [l, r] = self.tree.nodes[node as usize].children;
        let parallel = region.len() >= PARALLEL_EMIT;
        let (size_l, size_r) = (self.info.size_of(l), self.info.size_of(r));
        let (pair, rest) = region.split_at_mut(2);
        let (region_l, region_r) = rest.split_at_mut(size_l as usize - 1);
        let (base_l, base_r) = (base + 2, base + 2 + size_l - 1);
        pair[0] = self.flat_node(l, base_l);
        pair[1] = self.flat_node(r, base_r);
        let go_l = |reg: &mut [Bvh2Node]| {
            if size_l > 1 {
                self.descendants(l, reg, base_l)
            }
        };
        let go_r = |reg: &mut [Bvh2Node]| {
            if size_r > 1 {
                self.descendants(r, reg, base_r)
            }
        };
        if parallel {
            rayon::join(|| go_l(region_l), || go_r(region_r));
        } else {
            go_l(region_l);
            go_r(region_r);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{BuildOptions, Builder, MortonBits, build_bvh2};
    use crate::rays::Pcg32;

    /// Checks the radix tree: every leaf reached once, ranges nest, children split the range.
    fn check_tree(keys: &[u64]) {
        let n = keys.len();
        if n < 2 {
            return;
        }
        let mut nodes = Vec::new();
        let parents: Vec<AtomicU32> = (0..2 * n - 1).map(|_| AtomicU32::new(0)).collect();
        let t = RadixTree::build(keys, &mut nodes, &parents);
        let mut seen = vec![0u32; n];
        let mut stack = vec![0u32];
        let mut internal_seen = vec![false; n - 1];
        while let Some(i) = stack.pop() {
            assert!(!std::mem::replace(&mut internal_seen[i as usize], true));
            let [lo, hi] = t.nodes[i as usize].range;
            let [l, r] = t.nodes[i as usize].children;
            let range_of = |c: u32| {
                if c & LEAF_BIT != 0 {
                    [c & !LEAF_BIT; 2]
                } else {
                    t.nodes[c as usize].range
                }
            };
            let (rl, rr) = (range_of(l), range_of(r));
            assert_eq!(rl[0], lo, "left child starts the range");
            assert_eq!(rr[1], hi, "right child ends the range");
            assert_eq!(rl[1] + 1, rr[0], "children are adjacent");
            for c in [l, r] {
                if c & LEAF_BIT != 0 {
                    seen[(c & !LEAF_BIT) as usize] += 1;
                    assert_eq!(t.leaf_parent((c & !LEAF_BIT) as usize), i as usize);
                } else {
                    assert_eq!(t.internal_parent(c as usize), i as usize);
                    stack.push(c);
                }
            }
        }
        assert!(seen.iter().all(|&s| s == 1), "every leaf exactly once");
        assert!(internal_seen.iter().all(|&s| s));
    }

    #[test]
    fn radix_tree_invariants() {
        let mut rng = Pcg32::new(11);
        let mut random: Vec<u64> = (0..5000).map(|_| (rng.next_u32() >> 2) as u64).collect();
        random.sort();
        check_tree(&random);
        check_tree(&[7; 1000]); // all equal
        check_tree(&[1, 1, 1, 2, 2, 2, 2]); // two distinct keys
        check_tree(&[3, 9]);
        check_tree(&[0, 1, 2]);
        check_tree(&[5]);
        check_tree(&[]);
        let mut dup: Vec<u64> = (0..3000).map(|_| (rng.next_u32() % 5) as u64).collect();
        dup.sort();
        check_tree(&dup);
    }

    #[test]
    fn lbvh_trees_are_valid_for_small_and_odd_inputs() {
        for bits in [MortonBits::Bits30, MortonBits::Bits63] {
            for leaf in [1, 4, 8] {
                for n in [1, 2, 3, 4, 5, 17, 1000, 20_000] {
                    let boxes = random_boxes(n, n as u64);
                    let opts = BuildOptions {
                        builder: Builder::Lbvh,
                        max_leaf_size: leaf,
                        morton_bits: bits,
                        ..BuildOptions::default()
                    };
                    let bvh = build_bvh2(&boxes, &opts);
                    bvh.validate(Some(&boxes)).unwrap();
                    assert!(bvh.nodes.iter().all(|n| n.count <= leaf));
                }
            }
        }
        let same = vec![Aabb::from_point(Vec3::ONE); 500];
        let bvh = build_bvh2(&same, &BuildOptions::with_builder(Builder::Lbvh));
        bvh.validate(Some(&same)).unwrap();
    }

    #[test]
    fn one_and_two_threads_give_the_same_tree() {
        assert_same_tree_on_one_and_two_threads(&random_boxes(100_000, 3), Builder::Lbvh);
    }
}
