//! SAH leaf collapse of a finished binary tree, written out in the flat depth-first layout.
//!
//! Builders that first make a tree with one primitive per leaf ([`super::ploc`],
//! [`super::trbvh`]) and optimizers that move subtrees around ([`crate::optimize`]) finish
//! here. The rule is the one the LBVH's bottom-up pass applies on the fly
//! ([`super::lbvh`], step 4): a subtree becomes one leaf when it holds at most
//! `max_leaf_size` primitives and
//!
//! ```text
//!   C_isect · ⌈N / P⌉ · A  ≤  C_trav · A + cost(L) + cost(R),
//! ```
//!
//! with `cost` the best (collapsed or not) cost of each child and `P` the
//! [`SahCost`](crate::bvh::SahCost)'s pack width, so the result's SAH cost is never
//! above the input's (keeping every node is one of the options weighed).
//!
//! Two passes, both recursive and split into rayon tasks near the root: one bottom-up for every
//! node's primitive count, optimal cost and output size, one top-down that writes each subtree
//! into its own stretch of the output (children pair first, then the left child's
//! descendants, then the right's), so the layout, like the LBVH's and the binned builder's, keeps
//! every subtree contiguous. Neither depends on the thread count. Recursion depth is the tree's
//! depth, which every caller bounds by [`super::MAX_TREE_DEPTH`].

use super::BuildOptions;
use crate::bvh::{Bvh2, Bvh2Node, SahCost};
use envoy_math::Aabb;
use std::sync::atomic::{AtomicU32, Ordering};

/// Nodes this close to the root process their two children as separate rayon tasks.
const PARALLEL_DEPTH: u32 = 10;

/// Per source node: primitives below it and nodes its subtree has in the output (1 when it
/// becomes a leaf). Atomics because sibling subtrees are filled by different tasks (relaxed
/// stores and loads are plain moves; `rayon::join` orders the passes). Kept between calls:
/// touching fresh pages costs about as much as the passes themselves.
#[derive(Default)]
pub(crate) struct CollapseScratch {
    count: Vec<AtomicU32>,
    size: Vec<AtomicU32>,
}

impl CollapseScratch {
    /// Bytes these buffers hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        crate::memory::capacity_bytes(&self.count) + crate::memory::capacity_bytes(&self.size)
    }
}

/// Writes `src` (a valid, non-empty tree no deeper than [`super::MAX_TREE_DEPTH`]) into `out`
/// with SAH leaf collapse (see the module documentation). `options` are clamped.
pub(crate) fn collapse_into(
    src: &Bvh2,
    options: &BuildOptions,
    scratch: &mut CollapseScratch,
    out: &mut Bvh2,
) {
    debug_assert!(!src.is_empty());
    let n = src.nodes.len();
    // Every entry read is written first in this call.
    for v in [&mut scratch.count, &mut scratch.size] {
        if v.len() < n {
            v.resize_with(n, AtomicU32::default);
        }
    }
    let ctx = Ctx {
        src,
        info: scratch,
        max_leaf: options.max_leaf_size,
        sah: options.sah,
    };
    ctx.costs(0, 0);
    let total = scratch.size[0].load(Ordering::Relaxed) as usize;
    let prims = scratch.count[0].load(Ordering::Relaxed) as usize;
    out.nodes.clear();
    out.nodes.resize(total, Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
    out.prim_indices.clear();
    out.prim_indices.resize(prims, 0);
    let (root, rest) = out.nodes.split_at_mut(1);
    root[0] = ctx.emit(0, rest, 1, &mut out.prim_indices, 0, 0);
}

struct Ctx<'a> {
    src: &'a Bvh2,
    info: &'a CollapseScratch,
    max_leaf: u32,
    sah: SahCost,
}

impl Ctx<'_> {
    /// Fills the counts and output sizes of `node`'s subtree; returns its optimal SAH cost
    /// (un-normalised half-area units).
    fn costs(&self, node: u32, depth: u32) -> f32 {
        let nd = &self.src.nodes[node as usize];
        let area = nd.bounds.half_area();
        let i = node as usize;
        if nd.is_leaf() {
            self.info.count[i].store(nd.count, Ordering::Relaxed);
            self.info.size[i].store(1, Ordering::Relaxed);
            return self.sah.leaf_term(area, nd.count);
        }
        let (l, r) = (nd.first, nd.first + 1);
        let (cl, cr) = if depth < PARALLEL_DEPTH {
            rayon::join(|| self.costs(l, depth + 1), || self.costs(r, depth + 1))
        } else {
            (self.costs(l, depth + 1), self.costs(r, depth + 1))
        };
        let load = |v: &[AtomicU32], k: u32| v[k as usize].load(Ordering::Relaxed);
        let count = load(&self.info.count, l) + load(&self.info.count, r);
        let split_cost = self.sah.traversal * area + cl + cr;
        let leaf_cost = self.sah.leaf_term(area, count);
        self.info.count[i].store(count, Ordering::Relaxed);
        if count <= self.max_leaf && leaf_cost <= split_cost {
            self.info.size[i].store(1, Ordering::Relaxed);
            leaf_cost
        } else {
            let size = 1 + load(&self.info.size, l) + load(&self.info.size, r);
            self.info.size[i].store(size, Ordering::Relaxed);
            split_cost
        }
    }

    /// Writes `node`'s descendants into `desc` (output index `base` onwards) and its primitives
    /// into `prims` (from `prim_base`); returns `node`'s own output record.
    fn emit(
        &self,
        node: u32,
        desc: &mut [Bvh2Node],
        base: u32,
        prims: &mut [u32],
        prim_base: u32,
        depth: u32,
    ) -> Bvh2Node {
        let nd = &self.src.nodes[node as usize];
        if self.info.size[node as usize].load(Ordering::Relaxed) == 1 {
            let mut k = 0;
            self.gather(node, prims, &mut k);
            return Bvh2Node::leaf(nd.bounds, prim_base, prims.len() as u32);
        }
        let (l, r) = (nd.first, nd.first + 1);
        let size_l = self.info.size[l as usize].load(Ordering::Relaxed) as usize;
        let count_l = self.info.count[l as usize].load(Ordering::Relaxed) as usize;
        let (pair, rest) = desc.split_at_mut(2);
        let (desc_l, desc_r) = rest.split_at_mut(size_l - 1);
        let (prims_l, prims_r) = prims.split_at_mut(count_l);
        let (base_l, base_r) = (base + 2, base + 1 + size_l as u32);
        let (prim_l, prim_r) = (prim_base, prim_base + count_l as u32);
        let (a, b) = if depth < PARALLEL_DEPTH {
            rayon::join(
                || self.emit(l, desc_l, base_l, prims_l, prim_l, depth + 1),
                || self.emit(r, desc_r, base_r, prims_r, prim_r, depth + 1),
            )
        } else {
            (
                self.emit(l, desc_l, base_l, prims_l, prim_l, depth + 1),
                self.emit(r, desc_r, base_r, prims_r, prim_r, depth + 1),
            )
        };
        pair[0] = a;
        pair[1] = b;
        Bvh2Node::internal(nd.bounds, base)
    }

    /// Appends the primitives below `node`, left to right, to `prims` at `*k`.
    fn gather(&self, node: u32, prims: &mut [u32], k: &mut usize) {
        let nd = &self.src.nodes[node as usize];
        if nd.is_leaf() {
            let ids = &self.src.prim_indices[nd.first as usize..(nd.first + nd.count) as usize];
            prims[*k..*k + ids.len()].copy_from_slice(ids);
            *k += ids.len();
        } else {
            self.gather(nd.first, prims, k);
            self.gather(nd.first + 1, prims, k);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::test_support::random_boxes;
    use crate::build::{Builder, build_bvh2};

    #[test]
    fn collapse_never_raises_the_cost_and_keeps_the_tree_valid() {
        let boxes = random_boxes(20_000, 9);
        for builder in [Builder::Lbvh, Builder::Binned] {
            let fine = BuildOptions {
                max_leaf_size: 1,
                ..BuildOptions::with_builder(builder)
            };
            let src = build_bvh2(&boxes, &fine);
            for leaf in [1, 4, 8] {
                let opts = BuildOptions {
                    max_leaf_size: leaf,
                    ..fine
                };
                let mut out = Bvh2::empty();
                collapse_into(&src, &opts, &mut CollapseScratch::default(), &mut out);
                out.validate(Some(&boxes)).unwrap();
                assert_eq!(out.prim_indices.len(), boxes.len());
                assert!(out.nodes.iter().all(|n| n.count <= leaf));
                assert!(out.sah_cost(opts.sah) <= src.sah_cost(opts.sah) * (1.0 + 1e-9));
                if leaf == 1 {
                    assert_eq!(out.nodes.len(), src.nodes.len());
                }
            }
        }
    }
}
