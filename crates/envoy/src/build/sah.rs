//! The reference builder: recursive top-down SAH with a full sweep (`--builder sah`).
//!
//! At every node, for each axis, the primitives are taken in order of their box centres and
//! every one of the `n − 1` cut positions is scored with the surface area heuristic
//!
//! ```text
//!   cost(split) = C_trav + C_isect · (SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉) / SA(node),
//!   cost(leaf)  = C_isect · ⌈n/P⌉,
//! ```
//!
//! (MacDonald & Booth 1990; the sweep as in Wald, Boulos & Shirley, "Ray Tracing Deformable
//! Scenes Using Dynamic Bounding Volume Hierarchies", TOG 2007). The best cut wins; the node
//! stays a leaf when that is cheaper and it holds at most `max_leaf_size` primitives.
//!
//! Sorting at every node would cost O(n log² n). Instead the primitives are sorted once per axis
//! and each split *stably partitions* the three sorted lists, so every level is O(n) and the
//! whole build O(n log n) — the classic trick for exact sweep builders. Serial on purpose: this
//! is the quality baseline that the parallel builders are measured against.

use super::BuildOptions;
use crate::bvh::{Bvh2, Bvh2Node};
use envoy_math::{Aabb, Vec3};

/// Builds the tree over primitives `ids` (valid boxes only; the options clamped).
pub(crate) fn build(ids: &[u32], boxes: &[Aabb], options: &BuildOptions) -> Bvh2 {
    let n = ids.len();
    let centers: Vec<Vec3> = boxes.iter().map(|b| b.center()).collect();
    let order = [0, 1, 2].map(|axis| {
        let mut ids = ids.to_vec();
        // Ties broken by id, so the tree does not depend on the sort's internals.
        ids.sort_unstable_by(|&a, &b| {
            let (ca, cb) = (centers[a as usize][axis], centers[b as usize][axis]);
            ca.total_cmp(&cb).then(a.cmp(&b))
        });
        ids
    });
    let mut sweep = Sweep {
        boxes,
        options,
        order,
        scratch: vec![0; n],
        right_area: vec![0.0; n],
        goes_left: vec![false; boxes.len()],
        nodes: Vec::with_capacity(2 * n),
    };
    sweep.nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1)); // the root, filled in below
    sweep.subdivide(0, 0, n, 1);
    let [prim_indices, _, _] = sweep.order;
    Bvh2 {
        nodes: sweep.nodes,
        prim_indices,
    }
}

struct Sweep<'a> {
    boxes: &'a [Aabb],
    options: &'a BuildOptions,
    /// Primitive ids sorted by centre along x, y, z; a node owns the same range in all three.
    order: [Vec<u32>; 3],
    scratch: Vec<u32>,
    /// `right_area[i]`: half-area of the box of the node's primitives `i..` in the current axis.
    right_area: Vec<f32>,
    /// Per primitive id: does it go to the left child of the split being applied?
    goes_left: Vec<bool>,
    nodes: Vec<Bvh2Node>,
}

/// The best cut found at a node: `left` primitives (in `axis` order) go to the left child.
struct Cut {
    axis: usize,
    left: usize,
    /// `SA(L)·⌈|L|/P⌉ + SA(R)·⌈|R|/P⌉` in half-areas.
    weighted_area: f32,
}

impl Sweep<'_> {
    fn bounds_of(&self, begin: usize, end: usize) -> Aabb {
        self.order[0][begin..end]
            .iter()
            .fold(Aabb::EMPTY, |b, &id| {
                b.union_finite(self.boxes[id as usize])
            })
    }

    fn subdivide(&mut self, index: usize, begin: usize, end: usize, depth: u32) {
        let count = end - begin;
        let bounds = self.bounds_of(begin, end);
        let leaf = Bvh2Node::leaf(bounds, begin as u32, count as u32);
        if count == 1 || depth >= self.options.max_depth {
            self.nodes[index] = leaf;
            return;
        }

        let cut = self.best_cut(begin, end);
        let sah = self.options.sah;
        let area = bounds.half_area();
        let split_cost = if area > 0.0 {
            sah.traversal + sah.intersection * cut.weighted_area / area
        } else {
            // Every box is a point or a line: SAH says nothing, so only size decides.
            f32::INFINITY
        };
        let leaf_cost = sah.leaf_cost(count as u32);
        if count <= self.options.max_leaf_size as usize && leaf_cost <= split_cost {
            self.nodes[index] = leaf;
            return;
        }

        self.partition(begin, end, &cut);
        let first = self.nodes.len();
        self.nodes[index] = Bvh2Node::internal(bounds, first as u32);
        self.nodes.push(leaf); // placeholders for the two children
        self.nodes.push(leaf);
        let mid = begin + cut.left;
        self.subdivide(first, begin, mid, depth + 1);
        self.subdivide(first + 1, mid, end, depth + 1);
    }

    /// Sweeps every axis and returns the cut with the least weighted area. Among equal costs the
    /// cut nearest the middle wins (then the earlier axis), so stacks of identical boxes split
    /// into balanced halves rather than a chain, and the result is deterministic.
    fn best_cut(&mut self, begin: usize, end: usize) -> Cut {
        let count = end - begin;
        let sah = self.options.sah;
        let packs = |n: usize| sah.packs(n as u32) as f32;
        let mut best = Cut {
            axis: 0,
            left: count / 2,
            weighted_area: f32::INFINITY,
        };
        for axis in 0..3 {
            let ids = &self.order[axis][begin..end];
            let mut acc = Aabb::EMPTY;
            for i in (1..count).rev() {
                acc = acc.union_finite(self.boxes[ids[i] as usize]);
                self.right_area[i] = acc.half_area();
            }
            let mut acc = Aabb::EMPTY;
            for i in 1..count {
                acc = acc.union_finite(self.boxes[ids[i - 1] as usize]);
                let w = acc.half_area() * packs(i) + self.right_area[i] * packs(count - i);
                let off_centre = i.abs_diff(count / 2);
                if w < best.weighted_area
                    || (w == best.weighted_area && off_centre < best.left.abs_diff(count / 2))
                {
                    best = Cut {
                        axis,
                        left: i,
                        weighted_area: w,
                    };
                }
            }
        }
        best
    }

    /// Applies `cut`: the cut axis's list is already split by position; the other two are
    /// partitioned stably, so they stay sorted on both sides.
    fn partition(&mut self, begin: usize, end: usize, cut: &Cut) {
        let mid = begin + cut.left;
        for (i, &id) in self.order[cut.axis][begin..end].iter().enumerate() {
            self.goes_left[id as usize] = begin + i < mid;
        }
        for axis in (0..3).filter(|&a| a != cut.axis) {
            let list = &mut self.order[axis][begin..end];
            let scratch = &mut self.scratch[..list.len()];
            let (mut l, mut r) = (0, cut.left);
            for &id in list.iter() {
                if self.goes_left[id as usize] {
                    scratch[l] = id;
                    l += 1;
                } else {
                    scratch[r] = id;
                    r += 1;
                }
            }
            debug_assert_eq!(l, cut.left);
            list.copy_from_slice(scratch);
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::build::{BuildOptions, build_bvh2};
    use envoy_math::{Aabb, Vec3};

    fn unit_boxes(n: usize) -> Vec<Aabb> {
        (0..n)
            .map(|i| {
                let p = Vec3::new((i * 7 % 13) as f32, (i * 3 % 5) as f32, i as f32 * 0.5);
                Aabb::new(p, p + Vec3::splat(0.4))
            })
            .collect()
    }

    #[test]
    fn small_counts_give_valid_trees() {
        for n in [0, 1, 2, 3, 4, 9, 100, 1000] {
            let boxes = unit_boxes(n);
            let bvh = build_bvh2(&boxes, &BuildOptions::default());
            bvh.validate(Some(&boxes)).unwrap();
            assert_eq!(bvh.prim_indices.len(), n);
        }
    }

    #[test]
    fn identical_boxes_split_by_size() {
        let boxes = vec![Aabb::from_point(Vec3::ONE); 100];
        let opts = BuildOptions::default();
        let bvh = build_bvh2(&boxes, &opts);
        bvh.validate(Some(&boxes)).unwrap();
        assert!(bvh.nodes.iter().all(|n| n.count <= opts.max_leaf_size));
    }

    #[test]
    fn depth_limit_is_respected() {
        let boxes = unit_boxes(5000);
        let opts = BuildOptions {
            max_depth: 4,
            ..BuildOptions::default()
        };
        let bvh = build_bvh2(&boxes, &opts);
        bvh.validate(Some(&boxes)).unwrap();
        assert!(bvh.depth() <= 4);
    }

    #[test]
    fn invalid_boxes_are_left_out() {
        let mut boxes = unit_boxes(10);
        boxes[3] = Aabb::EMPTY;
        boxes[5].min.x = f32::NAN;
        boxes[7].max.y = f32::INFINITY;
        let bvh = build_bvh2(&boxes, &BuildOptions::default());
        bvh.validate(Some(&boxes)).unwrap();
        let mut ids = bvh.prim_indices.clone();
        ids.sort();
        assert_eq!(ids, vec![0, 1, 2, 4, 6, 8, 9]);
    }
}
