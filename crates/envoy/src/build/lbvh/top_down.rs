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
//!
//! **The wide collapse's DP, on the way.** When the tree is to be collapsed into a wide layout
//! ([`crate::bvh::collapse`]), the collapse's dynamic programme needs, at every binary node,
//! the costs of its children: exactly what this pass has in hand when it closes a node. So the
//! pass takes the DP's step there too ([`CollapseDp`]) and writes each node's split decision
//! beside it, and the collapse skips its own walk over the binary tree, which was most of its
//! time (the same table, bit for bit: tested).

use super::{INTERNAL, LbvhKey, LbvhTimings, PREFETCH, Sub, half_area, ms, prefetch};
use crate::bvh::collapse::{CollapseDp, Splits};
use crate::bvh::{Bvh2, Bvh2Node, SahCost};
use envoy_math::Aabb;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// The LBVH top-down pass's reusable buffers.
#[derive(Default)]
pub(crate) struct TopDownScratch {
    /// One node buffer per parallel subtree.
    parts: Vec<Vec<Bvh2Node>>,
    /// The collapse DP's entries of those nodes, when the pass solves it.
    part_tables: Vec<Vec<Splits>>,
}

impl TopDownScratch {
    /// Bytes these buffers hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        nested_bytes(&self.parts) + nested_bytes(&self.part_tables)
    }
}

/// Bytes the vectors `v` hold, and `v` itself (capacities).
fn nested_bytes<T>(v: &Vec<Vec<T>>) -> usize {
    v.iter().map(crate::memory::capacity_bytes).sum::<usize>() + crate::memory::capacity_bytes(v)
}

/// Costs and limits of the collapse decision.
struct Collapse {
    max_leaf: u32,
    sah: SahCost,
}

/// The serial recursion over one contiguous range of sorted keys.
struct Subtree<'a, K, D> {
    keys: &'a [K],
    boxes: &'a [Aabb],
    collapse: &'a Collapse,
    dp: &'a D,
}

/// A finished subtree: the binary tree's record of it and the wide collapse's.
#[derive(Clone, Copy)]
struct Done<S> {
    sub: Sub,
    /// Its answer in the collapse DP.
    dp: S,
    /// Its DP table entry (0 for a leaf).
    split: u64,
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
    gamma: usize,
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

/// The node that stands for finished subtree `s` over primitives from `lo`.
#[inline(always)]
fn node_of(s: &Sub, lo: usize) -> Bvh2Node {
    if s.tag & INTERNAL != 0 {
        Bvh2Node::internal(s.bounds, s.tag & !INTERNAL)
    } else {
        Bvh2Node::leaf(s.bounds, lo as u32, s.tag)
    }
}

/// How many nodes ahead of the output cursor the scan asks for lines.
const WRITE_AHEAD: usize = 64;

/// Asks for the cache line at `p` in a state ready for writing. Any address will do: a
/// prefetch never faults and never dereferences.
#[inline(always)]
fn prefetch_write<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_ET0, _mm_prefetch};
        // SAFETY: `_mm_prefetch` only hints the cache (an invalid address is ignored), and
        // SSE, its target feature, is part of every x86_64 target.
        unsafe { _mm_prefetch::<_MM_HINT_ET0>(p.cast()) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// The nodes a pass writes and, in lockstep when it solves the collapse DP (`active`), their
/// DP table entries.
struct Output<'a> {
    nodes: &'a mut Vec<Bvh2Node>,
    table: &'a mut Vec<Splits>,
    active: bool,
}

impl Output<'_> {
    #[inline(always)]
    fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Appends `count` placeholder nodes (filled when their parent closes).
    #[inline(always)]
    fn push_empty(&mut self, count: usize) {
        for _ in 0..count {
            self.nodes.push(Bvh2Node::internal(Aabb::EMPTY, 0));
            if self.active {
                self.table.push(AtomicU64::new(0));
            }
        }
    }

    /// Makes room for `count` placeholder nodes at once.
    fn grow(&mut self, count: usize) {
        let len = self.nodes.len() + count;
        self.nodes.resize(len, Bvh2Node::internal(Aabb::EMPTY, 0));
        if self.active {
            self.table.resize_with(len, || AtomicU64::new(0));
        }
    }

    #[inline(always)]
    fn truncate(&mut self, len: usize) {
        self.nodes.truncate(len);
        if self.active {
            self.table.truncate(len);
        }
    }

    /// Writes node `i` and its table entry.
    #[inline(always)]
    fn set<S>(&mut self, i: usize, done: &Done<S>, lo: usize) {
        self.nodes[i] = node_of(&done.sub, lo);
        if self.active {
            *self.table[i].get_mut() = done.split;
        }
    }
}

/// A node of the scan whose left child is finished and whose right child is being built.
struct Open<K, S> {
    /// The xor of the keys either side of the node's split (larger: higher in the tree).
    x: K,
    /// The finished left child.
    left: Done<S>,
    /// The node's first key.
    lo: usize,
    /// Where the node's subtree began in the output (its left child's first pair).
    start: usize,
    /// The node's children pair in the output.
    slot: usize,
}

impl<K: LbvhKey, D: CollapseDp> Subtree<'_, K, D> {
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
    /// left child. Closing a node is the post-order step: bounds, cost, collapse (and the
    /// wide collapse's DP step).
    fn build(
        &self,
        lo: usize,
        hi: usize,
        out: &mut Output<'_>,
        ids: &mut [u32],
        id0: usize,
    ) -> Done<D::Solved> {
        let keys = self.keys;
        let c = self.collapse;
        let mut stack: Vec<Open<K, D::Solved>> =
            Vec::with_capacity(super::super::MAX_TREE_DEPTH as usize);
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
                let bounds = top.left.sub.bounds.union_finite(cur.sub.bounds);
                let area = half_area(&bounds);
                let count = (k - top.lo + 1) as u32;
                let split_cost = c.sah.traversal * area + top.left.sub.cost + cur.sub.cost;
                let leaf_cost = c.sah.leaf_term(area, count);
                if count <= c.max_leaf && leaf_cost <= split_cost {
                    // The whole subtree becomes one leaf: drop every pair written below it.
                    out.truncate(top.start);
                    cur = Done {
                        sub: Sub {
                            bounds,
                            cost: leaf_cost,
                            tag: count,
                        },
                        dp: self.dp.leaf(area, count),
                        split: 0,
                    };
                } else {
                    out.set(top.slot, &top.left, top.lo);
                    out.set(top.slot + 1, &cur, cur_lo);
                    let (dp, split) = self.dp.internal(area, &top.left.dp, &cur.dp);
                    cur = Done {
                        sub: Sub {
                            bounds,
                            cost: split_cost,
                            tag: INTERNAL | top.slot as u32,
                        },
                        dp,
                        split,
                    };
                }
                (cur_lo, cur_start) = (top.lo, top.start);
            }
            if k == hi {
                return cur;
            }
            let slot = out.len();
            // The output is written in one forward sweep (with small rewinds): ask for its
            // lines ahead, for writing.
            prefetch_write(out.nodes.as_ptr().wrapping_add(slot + WRITE_AHEAD));
            // The pair's place, filled when the node closes.
            out.push_empty(2);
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
    fn leaf(&self, k: usize, ids: &mut [u32], id0: usize) -> Done<D::Solved> {
        let id = self.keys[k].id();
        ids[k - id0] = id;
        if let Some(next) = self.keys.get(k + PREFETCH) {
            prefetch(&self.boxes[next.id() as usize]);
        }
        let b = self.boxes[id as usize];
        let area = half_area(&b);
        Done {
            sub: Sub {
                bounds: b,
                cost: self.collapse.sah.intersection * area,
                tag: 1,
            },
            dp: self.dp.leaf(area, 1),
            split: 0,
        }
    }
}

/// Splits `[lo, hi]` serially down to ranges of at most `part` keys, which become the parallel
/// subtrees (`parts`, in key order, each with the number of top nodes before it in split
/// order); returns the child that stands for the range.
fn split_top<K: LbvhKey>(
    keys: &[K],
    (lo, hi): (usize, usize),
    part: usize,
    tops: &mut Vec<TopNode>,
    parts: &mut Vec<Part>,
) -> Child {
    if hi - lo < part {
        // Counted once all top nodes are known (see `build`).
        parts.push(Part {
            lo,
            hi,
            tops_before: 0,
        });
        return Child::Part(parts.len() - 1);
    }
    let gamma = split(keys, lo, hi);
    let left = split_top(keys, (lo, gamma), part, tops, parts);
    let right = split_top(keys, (gamma + 1, hi), part, tops, parts);
    tops.push(TopNode {
        lo,
        hi,
        gamma,
        left,
        right,
    });
    Child::Top(tops.len() - 1)
}

/// A subtree built by one task: its keys `[lo, hi]` and how many top nodes' pairs come before
/// it in split order.
#[derive(Clone, Copy)]
struct Part {
    lo: usize,
    hi: usize,
    tops_before: usize,
}

/// A finished part: its root and its place in the output.
#[derive(Clone, Copy)]
struct PartOut<S> {
    root: Done<S>,
    /// The part's first node in the output.
    offset: usize,
    /// Its number of nodes.
    len: usize,
}

/// Builds `parts` (consecutive, in key order) one after the other onto `out`, leaving room for
/// the top nodes' pairs that come between them; `ids` holds the primitive ids from key `id0`
/// on. Returns each part's root and first node, both as indices within `out`.
fn build_group<K: LbvhKey, D: CollapseDp>(
    whole: &Subtree<'_, K, D>,
    parts: &[Part],
    out: &mut Output<'_>,
    ids: &mut [u32],
    id0: usize,
) -> Vec<PartOut<D::Solved>> {
    let mut done = Vec::with_capacity(parts.len());
    for (i, p) in parts.iter().enumerate() {
        if i > 0 {
            out.grow(2 * (p.tops_before - parts[i - 1].tops_before));
        }
        let offset = out.len();
        let root = whole.build(p.lo, p.hi, out, ids, id0);
        let len = out.len() - offset;
        done.push(PartOut { root, offset, len });
    }
    done
}

/// Builds the tree over the sorted, distinct `keys` (at least 2) into `out`, recording the
/// pass in `timings.tree_ms` (tree, bounds and collapse together) and the copy of the other
/// threads' parts into place in `timings.collapse_ms`. When `dp` is active, `table` receives
/// the wide collapse's DP entry of every node of `out` (by node index).
///
/// The parts are dealt to one group per thread (consecutive parts, equal key counts). Group 0
/// starts the output, so it builds straight into it; the others build into their own buffers,
/// appended afterwards with their child indices offset. Every top node's pair has a fixed
/// place between the parts (top nodes hold more primitives than a leaf may, so they never
/// collapse), which is left free and filled last.
#[allow(clippy::too_many_arguments)]
pub(super) fn build<K: LbvhKey, D: CollapseDp>(
    keys: &[K],
    boxes: &[Aabb],
    max_leaf: u32,
    sah: SahCost,
    dp: &D,
    scratch: &mut TopDownScratch,
    out: &mut Bvh2,
    table: &mut Vec<Splits>,
    timings: &mut LbvhTimings,
) {
    let n = keys.len();
    let collapse = Collapse { max_leaf, sah };
    let whole = Subtree {
        keys,
        boxes,
        collapse: &collapse,
        dp,
    };
    let t = std::time::Instant::now();
    let threads = rayon::current_num_threads();
    // Parts small enough to deal out evenly, large enough that the serial top stays small and
    // that no top node could be a leaf.
    let part = if threads == 1 {
        n
    } else {
        (n / (8 * threads)).max(1 << 12).max(max_leaf as usize)
    };
    let mut tops = Vec::new();
    let mut parts = Vec::new();
    let root = split_top(keys, (0, n - 1), part, &mut tops, &mut parts);
    // A top node's pair comes after every leaf of its left subtree (split order).
    for p in &mut parts {
        p.tops_before = tops.iter().filter(|t| t.gamma < p.lo).count();
    }

    // Consecutive parts per group, cut where the key count passes g·n/groups.
    let groups = threads.min(parts.len());
    let mut cuts = vec![0];
    for (i, p) in parts.iter().enumerate().skip(1) {
        if p.lo * groups >= cuts.len() * n && cuts.len() < groups {
            cuts.push(i);
        }
    }
    cuts.push(parts.len());
    let groups = cuts.len() - 1;
    // Buffers for groups 1.. (index 0 unused: group 0 builds in place).
    scratch.parts.resize_with(groups, Vec::new);
    scratch.part_tables.resize_with(groups, Vec::new);
    let other_bufs = &mut scratch.parts[1..];
    let other_tables = &mut scratch.part_tables[1..];
    let mut id_slices = Vec::with_capacity(groups);
    let mut rest = &mut out.prim_indices[..n];
    for g in 0..groups {
        let keys_in = parts[cuts[g + 1] - 1].hi + 1 - parts[cuts[g]].lo;
        let (a, b) = rest.split_at_mut(keys_in);
        id_slices.push(a);
        rest = b;
    }
    let mut id_slices = id_slices.into_iter();
    let first_ids = id_slices.next().expect("at least one group");
    let nodes = &mut out.nodes;
    nodes.clear();
    table.clear();
    super::reserve_fresh(nodes, 2 * n);
    if D::ACTIVE {
        super::reserve_fresh(table, 2 * n);
    }
    let mut first_out = Output {
        nodes,
        table,
        active: D::ACTIVE,
    };
    // The root's place.
    first_out.push_empty(1);
    let (first_done, other_done) = rayon::join(
        || build_group(&whole, &parts[..cuts[1]], &mut first_out, first_ids, 0),
        || {
            other_bufs[..groups - 1]
                .par_iter_mut()
                .zip(other_tables[..groups - 1].par_iter_mut())
                .zip(id_slices.collect::<Vec<_>>())
                .enumerate()
                .map(|(g, ((buf, tbuf), ids))| {
                    let group = &parts[cuts[g + 1]..cuts[g + 2]];
                    let len = 2 * (group[group.len() - 1].hi + 1 - group[0].lo);
                    buf.clear();
                    tbuf.clear();
                    super::reserve_fresh(buf, len);
                    if D::ACTIVE {
                        super::reserve_fresh(tbuf, len);
                    }
                    let mut out = Output {
                        nodes: buf,
                        table: tbuf,
                        active: D::ACTIVE,
                    };
                    build_group(&whole, group, &mut out, ids, group[0].lo)
                })
                .collect::<Vec<_>>()
        },
    );
    timings.tree_ms = ms(t);

    let t = std::time::Instant::now();
    // Append the other groups, each after the room for the top pairs before its first part.
    let mut done = first_done;
    for (g, group_done) in other_done.into_iter().enumerate() {
        let (prev, next) = (&parts[cuts[g + 1] - 1], &parts[cuts[g + 1]]);
        first_out.grow(2 * (next.tops_before - prev.tops_before));
        let base = first_out.len();
        let buf = &other_bufs[g];
        first_out
            .nodes
            .par_extend(buf.par_iter().with_min_len(1 << 12).map(|n| {
                let mut n = *n;
                if n.count == 0 {
                    n.first += base as u32;
                }
                n
            }));
        if D::ACTIVE {
            first_out.table.par_extend(
                other_tables[g]
                    .par_iter()
                    .with_min_len(1 << 12)
                    .map(|s| AtomicU64::new(s.load(Ordering::Relaxed))),
            );
        }
        done.extend(group_done.into_iter().map(|mut d| {
            d.offset += base;
            if d.root.sub.tag & INTERNAL != 0 {
                d.root.sub.tag += base as u32;
            }
            d
        }));
    }
    // What is left after the last part: room for the top pairs that come later.
    let last = &parts[parts.len() - 1];
    first_out.grow(2 * (tops.len() - last.tops_before));
    timings.collapse_ms = ms(t);

    let t = std::time::Instant::now();
    let top = Top {
        tops: &tops,
        parts: &parts,
        done: &done,
        collapse: &collapse,
        dp,
    };
    let root = top.join(root, &mut first_out);
    first_out.set(0, &root, 0);
    timings.tree_ms += ms(t);
}

/// The top of the tree, joined over its finished parts.
struct Top<'a, D: CollapseDp> {
    tops: &'a [TopNode],
    parts: &'a [Part],
    done: &'a [PartOut<D::Solved>],
    collapse: &'a Collapse,
    dp: &'a D,
}

impl<D: CollapseDp> Top<'_, D> {
    /// Joins the top node `c` from its children and writes its pair; returns its subtree.
    fn join(&self, c: Child, out: &mut Output<'_>) -> Done<D::Solved> {
        self.join_at(c, out).0
    }

    /// [`Top::join`], also returning the subtree's first primitive and the output index just
    /// past its last part: a top node's pair goes right there after its left subtree (split
    /// order).
    fn join_at(&self, c: Child, out: &mut Output<'_>) -> (Done<D::Solved>, usize, usize) {
        match c {
            Child::Part(p) => {
                let d = &self.done[p];
                (d.root, self.parts[p].lo, d.offset + d.len)
            }
            Child::Top(t) => {
                let node = &self.tops[t];
                let (l, l_lo, slot) = self.join_at(node.left, out);
                let (r, r_lo, end) = self.join_at(node.right, out);
                debug_assert_eq!(r_lo, node.gamma + 1);
                debug_assert!(node.hi - node.lo + 1 > self.collapse.max_leaf as usize);
                let bounds = l.sub.bounds.union_finite(r.sub.bounds);
                let area = half_area(&bounds);
                let cost = self.collapse.sah.traversal * area + l.sub.cost + r.sub.cost;
                out.set(slot, &l, l_lo);
                out.set(slot + 1, &r, r_lo);
                let (dp, split) = self.dp.internal(area, &l.dp, &r.dp);
                let s = Done {
                    sub: Sub {
                        bounds,
                        cost,
                        tag: INTERNAL | slot as u32,
                    },
                    dp,
                    split,
                };
                (s, node.lo, end)
            }
        }
    }
}
