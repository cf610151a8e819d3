//! Per-tree statistics: the numbers a BVH design is judged by.

use super::{Bvh2, Bvh2Node};

/// The constants of the surface area heuristic.
///
/// The SAH cost of a tree is
///
/// ```text
///   cost = ( C_trav · Σ_internal SA(n)  +  C_isect · Σ_leaf SA(l) · ⌈N(l) / P⌉ ) / SA(root)
/// ```
///
/// the expected cost of a random ray that hits the root box (MacDonald & Booth 1990; Goldsmith &
/// Salmon 1987), where a leaf's primitives are tested `P` at a time (`pack_width`; Embree's
/// builders call it the block size). Envoy's default, used by every report, is `C_trav = 1`,
/// `C_isect = 1`, `P = 1`: the textbook formula.
///
/// Every builder weighs its leaves and splits with these constants (the clusters' small inner
/// trees, [`crate::cluster`], have fixed costs of their own), so a `pack_width` above 1
/// makes leaves of up to `P` primitives as cheap as leaves of one: fewer, fuller leaves and
/// fewer nodes, which is what the wide layouts' packs of 4 triangles test in one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SahCost {
    /// Cost of visiting one internal node (testing its children's boxes).
    pub traversal: f32,
    /// Cost of testing one primitive, or one pack of `pack_width` primitives.
    pub intersection: f32,
    /// Primitives a leaf tests in one step (`P`, at least 1; 0 counts as 1).
    pub pack_width: u32,
}

impl Default for SahCost {
    fn default() -> Self {
        Self {
            traversal: 1.0,
            intersection: 1.0,
            pack_width: 1,
        }
    }
}

impl SahCost {
    /// Packs that `n` primitives fill: `⌈n / P⌉`.
    #[inline(always)]
    pub fn packs(&self, n: u32) -> u32 {
        match self.pack_width {
            0 | 1 => n,
            p => n.div_ceil(p),
        }
    }

    /// The SAH term of a leaf of `n` primitives whose box has half-area `area`:
    /// `C_isect · area · ⌈n / P⌉`, multiplied in that order (the bottom-up builders all use
    /// it, so that their costs agree bit for bit).
    #[inline(always)]
    pub(crate) fn leaf_term(&self, area: f32, n: u32) -> f32 {
        self.intersection * area * self.packs(n) as f32
    }

    /// A leaf's cost per unit of its area: `C_isect · ⌈n / P⌉`.
    #[inline(always)]
    pub fn leaf_cost(&self, n: u32) -> f32 {
        self.intersection * self.packs(n) as f32
    }
}

/// Shape and cost of one tree, from [`Bvh2::stats`].
#[derive(Clone, Debug, PartialEq)]
pub struct BvhStats {
    /// All nodes, internal and leaf.
    pub nodes: usize,
    /// Internal nodes.
    pub internal_nodes: usize,
    /// Leaves.
    pub leaves: usize,
    /// Primitive references in leaves.
    pub primitives: usize,
    /// Longest root-to-leaf path, counted in nodes (1 for a single leaf).
    pub depth: usize,
    /// `leaf_size_histogram[k]` = number of leaves holding `k` primitives.
    pub leaf_size_histogram: Vec<usize>,
    /// SAH cost with [`SahCost::default`] constants.
    pub sah_cost: f64,
    /// Bytes of the node array plus the primitive-index array.
    pub memory_bytes: usize,
}

impl BvhStats {
    /// Mean primitives per leaf.
    pub fn mean_leaf_size(&self) -> f64 {
        if self.leaves == 0 {
            0.0
        } else {
            self.primitives as f64 / self.leaves as f64
        }
    }
}

/// One node's term of [`Bvh2::sah_cost`] before normalisation: `C_trav · SA` for an internal
/// node, `C_isect · SA · ⌈N / P⌉` for a leaf (half-areas).
pub(crate) fn node_cost(n: &Bvh2Node, c: SahCost) -> f64 {
    let a = n.bounds.half_area() as f64;
    if n.is_leaf() {
        c.intersection as f64 * a * c.packs(n.count) as f64
    } else {
        c.traversal as f64 * a
    }
}

impl Bvh2 {
    /// The tree's SAH cost with the given constants (0 for an empty tree).
    pub fn sah_cost(&self, c: SahCost) -> f64 {
        let Some(root) = self.nodes.first() else {
            return 0.0;
        };
        let root_area = root.bounds.half_area() as f64;
        let sum: f64 = self.nodes.iter().map(|n| node_cost(n, c)).sum();
        if root_area > 0.0 {
            sum / root_area
        } else {
            // A flat root box (all primitives in one plane point): count leaves' packs.
            self.nodes
                .iter()
                .filter(|n| n.is_leaf())
                .map(|n| c.intersection as f64 * c.packs(n.count) as f64)
                .sum()
        }
    }

    /// Node counts, depth, leaf-size histogram, SAH cost and memory of this tree.
    pub fn stats(&self) -> BvhStats {
        let leaves: Vec<_> = self.nodes.iter().filter(|n| n.is_leaf()).collect();
        let max_leaf = leaves.iter().map(|n| n.count as usize).max().unwrap_or(0);
        let mut hist = vec![0usize; max_leaf + 1];
        for n in &leaves {
            hist[n.count as usize] += 1;
        }
        BvhStats {
            nodes: self.nodes.len(),
            internal_nodes: self.nodes.len() - leaves.len(),
            leaves: leaves.len(),
            primitives: leaves.iter().map(|n| n.count as usize).sum(),
            depth: self.depth(),
            leaf_size_histogram: hist,
            sah_cost: self.sah_cost(SahCost::default()),
            memory_bytes: std::mem::size_of_val(self.nodes.as_slice())
                + std::mem::size_of_val(self.prim_indices.as_slice()),
        }
    }
}
