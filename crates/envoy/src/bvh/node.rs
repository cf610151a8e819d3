//! [`Bvh2Node`]: one 32-byte node of the flat binary layout.

use envoy_math::Aabb;

/// A node of a [`crate::bvh::Bvh2`]: its box, and either two children or a leaf range.
///
/// 32 bytes, aligned to 32: a node never straddles a cache line, and a sibling pair (always in
/// adjacent slots) spans one or two 64-byte lines.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(32))]
pub struct Bvh2Node {
    /// Bounds of everything below this node.
    pub bounds: Aabb,
    /// Internal node: index of the first child (the second is `first + 1`).
    /// Leaf: index of the first primitive in the tree's primitive-index array.
    pub first: u32,
    /// Number of primitives for a leaf; 0 for an internal node.
    pub count: u32,
}

impl Bvh2Node {
    /// A leaf over `count` primitives starting at `first`.
    #[inline]
    pub fn leaf(bounds: Aabb, first: u32, count: u32) -> Self {
        debug_assert!(count > 0);
        Self {
            bounds,
            first,
            count,
        }
    }

    /// An internal node whose children are `first` and `first + 1`.
    #[inline]
    pub fn internal(bounds: Aabb, first: u32) -> Self {
        Self {
            bounds,
            first,
            count: 0,
        }
    }

    /// True for a leaf.
    #[inline(always)]
    pub fn is_leaf(&self) -> bool {
        self.count > 0
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn node_is_32_bytes() {
        assert_eq!(core::mem::size_of::<super::Bvh2Node>(), 32);
        assert_eq!(core::mem::align_of::<super::Bvh2Node>(), 32);
    }
}
