//! The flat BVH2 layout that the builders produce (the wide layouts are collapsed from it, or
//! made straight by the Morton builder), and the wide ones.
//!
//! Nodes live in one array, root first. An internal node names its first child; the second
//! child is always the next slot, so both children's boxes sit in one 64-byte line and are
//! loaded together. A leaf names a contiguous range of the primitive-index array.
//!
//! Traversal reads faster from wide trees: [`collapse()`] turns any `Bvh2` into a [`WideBvh`]
//! (BVH4, BVH8) whose leaves are SIMD triangle packs, and [`quantize`] compresses its nodes'
//! boxes to 8 bits per plane ([`QuantizedNode`], the `bvh8q` layout).

pub mod collapse;
mod layout;
mod node;
mod stats;
mod wide;
mod wide_quantized;

pub use collapse::{CollapseError, CollapseOptions, collapse, collapse_into};
pub use layout::{Layout, UnknownLayout};
pub use node::Bvh2Node;
pub(crate) use stats::node_cost;
pub use stats::{BvhStats, SahCost};
pub use wide::{ChildRef, PlaneRow, WideBvh, WideBvhStats, WideNode, WideNodeRead};
pub use wide_quantized::{QuantizedNode, quantize, validate_quantized};

use envoy_math::Aabb;

/// A binary BVH in the flat layout: nodes (root at index 0) and the primitive order of leaves.
#[derive(Clone, Debug, Default)]
pub struct Bvh2 {
    /// All nodes; the root is `nodes[0]` unless the tree is empty.
    pub nodes: Vec<Bvh2Node>,
    /// Primitive ids in leaf order: leaf `n` holds `prim_indices[n.first .. n.first + n.count]`.
    pub prim_indices: Vec<u32>,
}

impl Bvh2 {
    /// Bytes its two arrays hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        crate::memory::capacity_bytes(&self.nodes)
            + crate::memory::capacity_bytes(&self.prim_indices)
    }

    /// The tree with no nodes; every query on it misses.
    pub fn empty() -> Self {
        Self::default()
    }

    /// True when the tree holds no primitive.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Bounds of the whole tree (empty box for an empty tree).
    pub fn bounds(&self) -> Aabb {
        self.nodes.first().map_or(Aabb::EMPTY, |n| n.bounds)
    }

    /// Depth of the tree: 1 for a single leaf, 0 when empty.
    pub fn depth(&self) -> usize {
        if self.is_empty() {
            return 0;
        }
        let mut max = 0;
        let mut stack = vec![(0u32, 1usize)];
        while let Some((i, d)) = stack.pop() {
            let n = &self.nodes[i as usize];
            max = max.max(d);
            if !n.is_leaf() {
                stack.push((n.first, d + 1));
                stack.push((n.first + 1, d + 1));
            }
        }
        max
    }

    /// Checks the structural invariants: every node reachable once, child boxes inside their
    /// parent, leaf ranges in bounds and covering every entry of `prim_indices` exactly once,
    /// and each leaf's box holding its primitives' boxes (when `prim_bounds` is given).
    /// Returns a description of the first violation. Used by tests of every builder.
    pub fn validate(&self, prim_bounds: Option<&[Aabb]>) -> Result<(), String> {
        self.check(prim_bounds, false)
    }

    /// [`Bvh2::validate`] for a builder that splits primitives
    /// ([`crate::Builder::splits_primitives`]): a leaf's box need only overlap each of its
    /// primitives' boxes (it holds a clipped part), and one primitive may be in several leaves.
    /// That the parts cover each primitive is for the caller to check (see the test suites).
    pub fn validate_clipped(&self, prim_bounds: Option<&[Aabb]>) -> Result<(), String> {
        self.check(prim_bounds, true)
    }

    fn check(&self, prim_bounds: Option<&[Aabb]>, clipped: bool) -> Result<(), String> {
        if self.is_empty() {
            return if self.prim_indices.is_empty() {
                Ok(())
            } else {
                Err("empty tree with primitive indices".into())
            };
        }
        let mut seen_node = vec![false; self.nodes.len()];
        let mut seen_slot = vec![false; self.prim_indices.len()];
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let n = self
                .nodes
                .get(i as usize)
                .ok_or_else(|| format!("node index {i} out of range"))?;
            if std::mem::replace(&mut seen_node[i as usize], true) {
                return Err(format!("node {i} reached twice"));
            }
            if n.is_leaf() {
                let range = n.first as usize..n.first as usize + n.count as usize;
                if range.end > self.prim_indices.len() {
                    return Err(format!("leaf {i} range {range:?} out of bounds"));
                }
                for slot in range {
                    if std::mem::replace(&mut seen_slot[slot], true) {
                        return Err(format!("primitive slot {slot} in two leaves"));
                    }
                    if let Some(pb) = prim_bounds {
                        let p = self.prim_indices[slot] as usize;
                        let b = pb
                            .get(p)
                            .ok_or_else(|| format!("primitive {p} out of range"))?;
                        if clipped && !n.bounds.intersection(*b).is_valid() {
                            return Err(format!("leaf {i} box does not meet primitive {p}"));
                        }
                        if !clipped && !n.bounds.contains(b) {
                            return Err(format!("leaf {i} box does not hold primitive {p}"));
                        }
                    }
                }
            } else {
                for c in [n.first, n.first + 1] {
                    let child = self
                        .nodes
                        .get(c as usize)
                        .ok_or_else(|| format!("child {c} of node {i} out of range"))?;
                    if !n.bounds.contains(&child.bounds) {
                        return Err(format!("child {c} box not inside parent {i}"));
                    }
                    stack.push(c);
                }
            }
        }
        if let Some(i) = seen_node.iter().position(|s| !s) {
            return Err(format!("node {i} unreachable"));
        }
        if let Some(s) = seen_slot.iter().position(|s| !s) {
            return Err(format!("primitive slot {s} in no leaf"));
        }
        Ok(())
    }
}
