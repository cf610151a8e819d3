//! Traversal kernels: walk a BVH with a ray and hand leaves to a primitive test.
//!
//! Each kernel is generic over a `LeafQuery` (what to do with a leaf's primitives: keep the
//! closest hit, or stop at the first) and a [`Counters`] sink. With `()` as the sink every count
//! compiles away; with [`RayStats`] the kernel reports nodes visited and primitives tested.

mod bvh2_stack;
mod bvh2_stackless;
mod wide_stack;

#[cfg(test)]
pub(crate) use bvh2_stack::BoxRay;
pub(crate) use bvh2_stack::traverse_bvh2;
pub(crate) use bvh2_stackless::{PathIndex, traverse_bvh2_stackless};
pub(crate) use wide_stack::{
    SortedStack, Stack, WalkStack, WideTraversal, new_stack, traverse_wide,
};

/// Where a traversal reports its work. `()` ignores everything at no cost.
pub trait Counters {
    /// True for a sink that keeps its counts (so a nested traversal, such as the one inside a
    /// cluster, knows whether counting is worth its cost).
    const COUNTS: bool = false;
    /// One ray query started.
    fn ray_traced(&mut self) {}
    /// One node entered (its box was hit and its children or primitives are examined next).
    fn node_visited(&mut self) {}
    /// `n` primitives tested against the ray.
    fn primitives_tested(&mut self, n: u32) {
        let _ = n;
    }
    /// Adds the work counted elsewhere (by a nested traversal) to this sink.
    fn add(&mut self, work: &RayStats) {
        let _ = work;
    }
}

impl Counters for () {}

/// Work done by a set of queries: the per-ray figures a BVH is judged by.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RayStats {
    /// Rays traced.
    pub rays: u64,
    /// Nodes entered, internal and leaf (a node is entered when its box is hit).
    pub nodes_visited: u64,
    /// Primitive (triangle) tests.
    pub primitives_tested: u64,
}

impl Counters for RayStats {
    const COUNTS: bool = true;
    #[inline(always)]
    fn ray_traced(&mut self) {
        self.rays += 1;
    }
    #[inline(always)]
    fn node_visited(&mut self) {
        self.nodes_visited += 1;
    }
    #[inline(always)]
    fn primitives_tested(&mut self, n: u32) {
        self.primitives_tested += n as u64;
    }
    #[inline(always)]
    fn add(&mut self, work: &RayStats) {
        *self = self.merge(*work);
    }
}

impl RayStats {
    /// Adds another set of counts to this one.
    pub fn merge(self, o: RayStats) -> RayStats {
        RayStats {
            rays: self.rays + o.rays,
            nodes_visited: self.nodes_visited + o.nodes_visited,
            primitives_tested: self.primitives_tested + o.primitives_tested,
        }
    }
    /// Mean nodes entered per ray.
    pub fn nodes_per_ray(&self) -> f64 {
        self.nodes_visited as f64 / self.rays.max(1) as f64
    }
    /// Mean primitive tests per ray.
    pub fn primitives_per_ray(&self) -> f64 {
        self.primitives_tested as f64 / self.rays.max(1) as f64
    }
}

/// What a traversal does with the primitives of a leaf.
pub(crate) trait LeafQuery {
    /// True for occlusion queries: traversal ends at the first hit.
    const ANY_HIT: bool;
    /// The current far end of the ray (shrinks as closer hits are found).
    fn tmax(&self) -> f32;
    /// Tests the primitives in slots `first..first + count`; true when one was hit.
    fn leaf(&mut self, first: u32, count: u32) -> bool;
    /// How many primitives `leaf(first, count)` tests (for [`Counters`]; only called when
    /// counting, and free otherwise once inlined).
    fn leaf_primitives(&self, first: u32, count: u32) -> u32 {
        let _ = first;
        count
    }
    /// Hints that the leaf starting at `first` will be tested soon (default: nothing).
    fn prefetch_leaf(&self, first: u32) {
        let _ = first;
    }
}
