//! The LBVH's radix tree, bounds and leaf collapse in one top-down pass over the sorted keys
//! ([`LbvhTree::TopDown`](crate::build::LbvhTree::TopDown), the default).
//!
//! The binary radix tree of distinct sorted keys is unique: the node over the key range
//! `[lo, hi]` splits where the highest bit in which `key[lo]` and `key[hi]` differ turns from
//! 0 to 1 (Karras 2012, §3). Karras finds every node's range *independently*, which a GPU
//! needs; on a CPU with a few cores the same tree comes cheaper by recursing from the root:
//! - a node's split is one binary search inside its own range, and the ranges below it are
//!   searched while they are still in cache;
//! - the leaves are reached in key order, so the primitive boxes (scattered over the input)
//!   are read in one forward sweep that the prefetcher and a software prefetch keep ahead of;
//! - bounds, SAH costs and the collapse decision are made on the way back up (post-order),
//!   so there are no arrival flags, no child slots and no second pass over the tree.
//!
//! **Output order.** Each node's children pair is written after its left subtree's pairs and
//! before its right subtree's, i.e. pairs are in split order — exactly the layout that the
//! Karras path emits, so both paths give the same [`Bvh2`] bit for bit (tested). A subtree
//! that collapses into a leaf rewinds the output to where it began.
//!
//! **Parallelism.** Ranges above a size threshold are split serially (a few hundred nodes);
//! the subtrees below, each a contiguous range of keys, are built in parallel into their own
//! buffers, which are then copied into place with their child indices offset. The threshold
//! changes the work split, never the tree. On one thread the whole tree is built straight into
//! the output, with no copy.

use super::{INTERNAL, LbvhKey, LbvhTimings, PREFETCH, Sub, half_area, ms, prefetch};
use crate::bvh::{Bvh2, Bvh2Node};
use envoy_math::Aabb;
use rayon::prelude::*;

/// The LBVH top-down pass's reusable buffers.
#[derive(Default)]
pub(crate) struct TopDownScratch {
    /// One node buffer per parallel subtree.
    parts: Vec<Vec<Bvh2Node>>,
}

/// Costs and limits of the collapse decision.
struct Collapse {
    max_leaf: u32,
    c_trav: f32,
    c_isect: f32,
}

/// The serial recursion over one contiguous range of sorted keys.
struct Subtree<'a, K> {
    keys: &'a [K],
    boxes: &'a [Aabb],
    collapse: &'a Collapse,
}

/// Where a node of the serially split top of the tree points.
#[derive(Clone, Copy)]
enum Child {
    /// Another top node, by index.
    Top(usize),
    /// A parallel subtree, by index.
    Part(usize),
}

/// A node of the serially split top of the tree.
struct TopNode {
    lo: usize,
    hi: usize,
    left: Child,
    right: Child,
}

/// The split of the range `[lo, hi]` (`lo < hi`) of sorted, distinct keys: the last position
/// whose key has the range's highest differing bit clear (children cover `[lo, γ]` and
/// `[γ + 1, hi]`).
#[inline(always)]
fn split<K: LbvhKey>(keys: &[K], lo: usize, hi: usize) -> usize {
    let first = keys[lo];
    let bit = (first ^ keys[hi]).high_bit();
    // Invariant: key `a` has the bit clear, key `b` has it set. Branch-free steps (the
    // comparison picks the half by a conditional move): the searched keys are in cache, and a
    // branch on them would be mispredicted half the time.
    let (mut a, mut len) = (lo, hi - lo);
    while len > 1 {
        let half = len / 2;
        let mid = a + half;
        a = if (keys[mid] ^ first) < bit { mid } else { a };
        len -= half;
    }
    a
}

/// The node that stands for finished subtree `s` over primitives from `lo`; `base` is added to
/// an internal node's child index.
#[inline(always)]
fn node_of(s: &Sub, lo: usize, base: u32) -> Bvh2Node {
    if s.tag & INTERNAL != 0 {
        Bvh2Node::internal(s.bounds, (s.tag & !INTERNAL) + base)
    } else {
        Bvh2Node::leaf(s.bounds, lo as u32, s.tag)
    }
}

/// A node of the scan whose left child is finished and whose right child is being built.
struct Open<K> {
    /// The xor of the keys either side of the node's split (larger: higher in the tree).
    x: K,
    /// The finished left child.
    left: Sub,
    /// The node's first key.
    lo: usize,
    /// Where the node's subtree began in the output (its left child's first pair).
    start: usize,
    /// The node's children pair in the output.
    slot: usize,
}

impl<K: LbvhKey> Subtree<'_, K> {
    /// Builds the subtree over keys `[lo, hi]` (a whole subtree of the radix tree), pushing its
    /// children pairs onto `out` and the primitive ids of its leaves into `ids` (`ids[0]` is
    /// key `id0`'s). Returns the subtree's root, whose tag names a child index within `out`
    /// when it is internal.
    ///
    /// One left-to-right scan over the leaves, no search: the radix tree is the Cartesian
    /// tree of the xors of neighbouring keys (a range splits where its neighbours differ in
    /// the highest bit, i.e. at its largest xor), and a Cartesian tree is built with a stack
    /// of the nodes still open on the right. Before the boundary between keys `k` and `k + 1`
    /// is opened as a node, every open node whose xor is smaller is closed (it sits below),
    /// with the subtree finished so far as its right child; what remains is the new node's
    /// left child. Closing a node is the post-order step: bounds, cost, collapse.
    fn build(
        &self,
        lo: usize,
        hi: usize,
        out: &mut Vec<Bvh2Node>,
        ids: &mut [u32],
        id0: usize,
    ) -> Sub {
        let keys = self.keys;
        let c = self.collapse;
        let mut stack: Vec<Open<K>> = Vec::with_capacity(super::super::MAX_TREE_DEPTH as usize);
        let mut k = lo;
        let (mut cur, mut cur_lo, mut cur_start) = (self.leaf(k, ids, id0), k, out.len());
        loop {
            // The ends of the range bound a whole subtree: nothing outside joins it.
            let x = if k == hi {
                K::OUTSIDE
            } else {
                keys[k] ^ keys[k + 1]
            };
            while let Some(top) = stack.last() {
                if top.x >= x {
                    break;
                }
                let top = stack.pop().expect("checked above");
                let bounds = top.left.bounds.union_finite(cur.bounds);
                let area = half_area(&bounds);
                let count = (k - top.lo + 1) as u32;
                let split_cost = c.c_trav * area + top.left.cost + cur.cost;
                let leaf_cost = c.c_isect * area * count as f32;
                if count <= c.max_leaf && leaf_cost <= split_cost {
                    // The whole subtree becomes one leaf: drop every pair written below it.
                    out.truncate(top.start);
                    cur = Sub {
                        bounds,
                        cost: leaf_cost,
                        tag: count,
                    };
                } else {
                    out[top.slot] = node_of(&top.left, top.lo, 0);
                    out[top.slot + 1] = node_of(&cur, cur_lo, 0);
                    cur = Sub {
                        bounds,
                        cost: split_cost,
                        tag: INTERNAL | top.slot as u32,
                    };
                }
                (cur_lo, cur_start) = (top.lo, top.start);
            }
            if k == hi {
                return cur;
            }
            let slot = out.len();
            // The pair's place, filled when the node closes.
            out.push(Bvh2Node::internal(Aabb::EMPTY, 0));
            out.push(Bvh2Node::internal(Aabb::EMPTY, 0));
            stack.push(Open {
                x,
                left: cur,
                lo: cur_lo,
                start: cur_start,
                slot,
            });
            k += 1;
            (cur, cur_lo, cur_start) = (self.leaf(k, ids, id0), k, out.len());
        }
    }

    /// The leaf over key `k`: writes its primitive id and asks for a box further along the
    /// curve, whose line will be wanted soon.
    #[inline(always)]
    fn leaf(&self, k: usize, ids: &mut [u32], id0: usize) -> Sub {
        let id = self.keys[k].id();
        ids[k - id0] = id;
        if let Some(next) = self.keys.get(k + PREFETCH) {
            prefetch(&self.boxes[next.id() as usize]);
        }
        let b = self.boxes[id as usize];
        Sub {
            bounds: b,
            cost: self.collapse.c_isect * half_area(&b),
            tag: 1,
        }
    }
}

/// Splits `[lo, hi]` serially down to ranges of at most `part` keys, which become the parallel
/// subtrees (`parts`, in key order); returns the child that stands for the range.
fn split_top<K: LbvhKey>(
    keys: &[K],
    lo: usize,
    hi: usize,
    part: usize,
    tops: &mut Vec<TopNode>,
    parts: &mut Vec<(usize, usize)>,
) -> Child {
    if hi - lo < part {
        parts.push((lo, hi));
        return Child::Part(parts.len() - 1);
    }
    let gamma = split(keys, lo, hi);
    let left = split_top(keys, lo, gamma, part, tops, parts);
    let right = split_top(keys, gamma + 1, hi, part, tops, parts);
    tops.push(TopNode {
        lo,
        hi,
        left,
        right,
    });
    Child::Top(tops.len() - 1)
}

/// A finished parallel subtree: its root and where its buffer goes in the output.
struct PartRoot {
    root: Sub,
    offset: u32,
}

/// The top of the tree, laid out and joined over its finished parts.
struct Top<'a> {
    tops: &'a [TopNode],
    parts: &'a [(usize, usize)],
    roots: &'a mut [PartRoot],
    part_lens: &'a [usize],
    /// Per top node: its children pair's index in the output.
    slots: Vec<u32>,
    cursor: u32,
    collapse: &'a Collapse,
}

impl Top<'_> {
    /// Gives every part and every top node's pair its place, in split order.
    fn place(&mut self, c: Child) {
        match c {
            Child::Part(p) => {
                self.roots[p].offset = self.cursor;
                self.cursor += self.part_lens[p] as u32;
            }
            Child::Top(t) => {
                self.place(self.tops[t].left);
                self.slots[t] = self.cursor;
                self.cursor += 2;
                self.place(self.tops[t].right);
            }
        }
    }

    /// Joins the top node `c` from its children (top nodes never collapse: they hold more
    /// primitives than a leaf may) and writes its pair; returns its subtree and first
    /// primitive.
    fn join(&self, c: Child, nodes: &mut [Bvh2Node]) -> (Sub, usize) {
        match c {
            Child::Part(p) => {
                let mut s = self.roots[p].root;
                if s.tag & INTERNAL != 0 {
                    s.tag += self.roots[p].offset;
                }
                (s, self.parts[p].0)
            }
            Child::Top(t) => {
                let node = &self.tops[t];
                let (l, l_lo) = self.join(node.left, nodes);
                let (r, r_lo) = self.join(node.right, nodes);
                let bounds = l.bounds.union_finite(r.bounds);
                let cost = self.collapse.c_trav * half_area(&bounds) + l.cost + r.cost;
                debug_assert!(node.hi - node.lo + 1 > self.collapse.max_leaf as usize);
                let slot = self.slots[t] as usize;
                nodes[slot] = node_of(&l, l_lo, 0);
                nodes[slot + 1] = node_of(&r, r_lo, 0);
                let s = Sub {
                    bounds,
                    cost,
                    tag: INTERNAL | slot as u32,
                };
                (s, node.lo)
            }
        }
    }
}

/// Builds the tree over the sorted, distinct `keys` (at least 2) into `out`, recording the
/// pass in `timings.tree_ms` (tree, bounds and collapse together) and the copy of the parallel
/// parts into place in `timings.collapse_ms`.
#[allow(clippy::too_many_arguments)]
pub(super) fn build<K: LbvhKey>(
    keys: &[K],
    boxes: &[Aabb],
    max_leaf: u32,
    c_trav: f32,
    c_isect: f32,
    scratch: &mut TopDownScratch,
    out: &mut Bvh2,
    timings: &mut LbvhTimings,
) {
    let n = keys.len();
    let collapse = Collapse {
        max_leaf,
        c_trav,
        c_isect,
    };
    let t = std::time::Instant::now();
    let threads = rayon::current_num_threads();
    // Parts small enough for every thread to get several (rayon balances them), large enough
    // that the serial top stays a few hundred nodes and no top node could be a leaf.
    let part = if threads == 1 {
        n
    } else {
        (n / (8 * threads)).max(1 << 12).max(max_leaf as usize)
    };
    let whole = Subtree {
        keys,
        boxes,
        collapse: &collapse,
    };
    if part >= n {
        // One part: build straight into the output, after the root's place.
        out.nodes.clear();
        super::reserve_fresh(&mut out.nodes, 2 * n - 1);
        out.nodes.push(Bvh2Node::internal(Aabb::EMPTY, 0));
        let root = whole.build(0, n - 1, &mut out.nodes, &mut out.prim_indices, 0);
        out.nodes[0] = node_of(&root, 0, 0);
        timings.tree_ms = ms(t);
        return;
    }

    let mut tops = Vec::new();
    let mut parts = Vec::new();
    let root = split_top(keys, 0, n - 1, part, &mut tops, &mut parts);
    scratch.parts.resize_with(parts.len(), Vec::new);
    let mut id_slices = Vec::with_capacity(parts.len());
    let mut rest = &mut out.prim_indices[..n];
    for &(lo, hi) in &parts {
        let (a, b) = rest.split_at_mut(hi - lo + 1);
        id_slices.push(a);
        rest = b;
    }
    let mut roots: Vec<PartRoot> = scratch.parts[..parts.len()]
        .par_iter_mut()
        .zip(id_slices)
        .zip(&parts)
        .map(|((buf, ids), &(lo, hi))| {
            buf.clear();
            super::reserve_fresh(buf, 2 * (hi - lo + 1));
            let root = whole.build(lo, hi, buf, ids, lo);
            PartRoot { root, offset: 0 }
        })
        .collect();
    let part_lens: Vec<usize> = scratch.parts[..parts.len()].iter().map(Vec::len).collect();
    let mut top = Top {
        tops: &tops,
        parts: &parts,
        roots: &mut roots,
        part_lens: &part_lens,
        slots: vec![0; tops.len()],
        cursor: 1,
        collapse: &collapse,
    };
    top.place(root);
    let len = top.cursor as usize;
    let top = top;
    // Every entry is overwritten below, so an old tree's nodes only need truncating.
    if out.nodes.len() >= len {
        out.nodes.truncate(len);
    } else {
        super::reserve_fresh(&mut out.nodes, len);
        out.nodes.resize(len, Bvh2Node::internal(Aabb::EMPTY, 0));
    }
    let (root_sub, _) = top.join(root, &mut out.nodes);
    out.nodes[0] = node_of(&root_sub, 0, 0);
    timings.tree_ms = ms(t);

    let t = std::time::Instant::now();
    // Each part's buffer goes to its own stretch of the output, child indices offset.
    let mut regions: Vec<(&mut [Bvh2Node], &Vec<Bvh2Node>, u32)> = Vec::new();
    let mut rest = &mut out.nodes[..];
    let mut at = 0usize;
    let mut order: Vec<usize> = (0..parts.len()).collect();
    order.sort_by_key(|&p| top.roots[p].offset);
    for p in order {
        let off = top.roots[p].offset as usize;
        let (_, tail) = rest.split_at_mut(off - at);
        let (region, tail) = tail.split_at_mut(part_lens[p]);
        regions.push((region, &scratch.parts[p], off as u32));
        rest = tail;
        at = off + part_lens[p];
    }
    regions.into_par_iter().for_each(|(region, buf, off)| {
        for (o, n) in region.iter_mut().zip(buf) {
            *o = *n;
            if n.count == 0 {
                o.first += off;
            }
        }
    });
    timings.collapse_ms = ms(t);
}
