//! [`WideBvh`]: a BVH whose nodes have up to `W` children (BVH4, BVH8), boxes stored SoA.
//!
//! A wide node keeps its children's boxes as six rows of `W` floats (`min x`, `min y`, `min z`,
//! `max x`, `max y`, `max z`), so one ray is tested against all `W` boxes with one SIMD
//! operation per row (the layout of Embree's `BVH4`/`BVH8` and of Wald et al., "Getting Rid of
//! Packets", 2008). Unused slots hold the empty box (`min = +inf`, `max = -inf`), which no ray
//! enters, so traversal needs no per-slot validity mask.
//!
//! Leaves are not nodes: a child slot refers either to another node or to a run of triangle
//! packs ([`ChildRef`]). Pack `k` holds the primitives `pack_prims[k·P .. k·P + P]`
//! (`u32::MAX` marks padding), where `P` is the pack width chosen at collapse time. The tree is
//! made from any [`super::Bvh2`] by [`super::collapse`], or straight from sorted Morton keys by
//! [`crate::Builder::Morton`].

use super::{Bvh2, Bvh2Node};
use envoy_math::{Aabb, Float};

/// A reference from a wide node's slot to what is below it: a node, a leaf (a run of packs),
/// or nothing.
///
/// Encoded in 32 bits so a traversal stack entry stays 8 bytes with its distance: bit 31 set
/// marks a leaf, whose bits 27–30 hold the pack count minus one and bits 0–26 the first pack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(transparent)]
pub struct ChildRef(pub u32);

impl ChildRef {
    /// The most packs one leaf holds.
    pub const MAX_LEAF_PACKS: u32 = 16;
    /// The most packs a tree can address (the first-pack field's range).
    pub const MAX_PACKS: u32 = 1 << 27;
    /// The most nodes a tree can address.
    pub const MAX_NODES: u32 = 1 << 31;
    /// An unused slot.
    pub const EMPTY: ChildRef = ChildRef(u32::MAX);

    const LEAF_BIT: u32 = 1 << 31;
    const COUNT_SHIFT: u32 = 27;
    const FIRST_MASK: u32 = (1 << 27) - 1;

    /// A reference to node `index` (`index < MAX_NODES`).
    #[inline]
    pub fn node(index: u32) -> Self {
        debug_assert!(index < Self::MAX_NODES);
        ChildRef(index)
    }

    /// A leaf of `count` packs starting at pack `first` (`1 ≤ count ≤ MAX_LEAF_PACKS`,
    /// `first + count ≤ MAX_PACKS`).
    #[inline]
    pub fn leaf(first: u32, count: u32) -> Self {
        debug_assert!((1..=Self::MAX_LEAF_PACKS).contains(&count));
        debug_assert!(first < Self::MAX_PACKS);
        ChildRef(Self::LEAF_BIT | ((count - 1) << Self::COUNT_SHIFT) | first)
    }

    /// True for a leaf (an [`ChildRef::EMPTY`] slot also has the leaf bit; it is never
    /// reached because its box is empty).
    #[inline(always)]
    pub fn is_leaf(self) -> bool {
        self.0 & Self::LEAF_BIT != 0
    }

    /// For a node reference, the node's index.
    #[inline(always)]
    pub fn index(self) -> usize {
        self.0 as usize
    }

    /// For a leaf, its first pack and its pack count.
    #[inline(always)]
    pub fn packs(self) -> (usize, usize) {
        (
            (self.0 & Self::FIRST_MASK) as usize,
            (((self.0 >> Self::COUNT_SHIFT) & 0xF) + 1) as usize,
        )
    }
}

/// One node of a [`WideBvh`]: up to `W` children's boxes, SoA, and their references.
///
/// `bounds[0]` holds the rows `min x`, `min y`, `min z`; `bounds[1]` the rows `max x`, `max y`,
/// `max z`. A ray picks, per axis, the row it enters by (`min` for a positive direction) with an
/// index instead of a branch. For `W = 8` the node is 224 bytes, padded to 256 (four cache
/// lines); for `W = 4`, 112 padded to 128.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(64))]
pub struct WideNode<const W: usize> {
    /// `bounds[side][axis][slot]`: side 0 = min corner, 1 = max corner.
    pub bounds: [[[f32; W]; 3]; 2],
    /// What each slot refers to.
    pub children: [ChildRef; W],
}

impl<const W: usize> WideNode<W> {
    /// A node with every slot empty.
    pub const EMPTY: Self = Self {
        bounds: [[[f32::INFINITY; W]; 3], [[f32::NEG_INFINITY; W]; 3]],
        children: [ChildRef::EMPTY; W],
    };

    /// Slot `i`'s box.
    #[inline]
    pub fn child_bounds(&self, i: usize) -> Aabb {
        let b = &self.bounds;
        Aabb::new(
            envoy_math::Vec3::new(b[0][0][i], b[0][1][i], b[0][2][i]),
            envoy_math::Vec3::new(b[1][0][i], b[1][1][i], b[1][2][i]),
        )
    }

    /// Puts `child` with box `bounds` in slot `i`.
    #[inline]
    pub fn set_child(&mut self, i: usize, bounds: &Aabb, child: ChildRef) {
        let (lo, hi) = (bounds.min.to_array(), bounds.max.to_array());
        for a in 0..3 {
            self.bounds[0][a][i] = lo[a];
            self.bounds[1][a][i] = hi[a];
        }
        self.children[i] = child;
    }

    /// Slots in use.
    pub fn child_count(&self) -> usize {
        self.children
            .iter()
            .filter(|c| **c != ChildRef::EMPTY)
            .count()
    }
}

/// A node's used slots, in order: each child's box and reference (the first `n` of `W`).
fn used_slots<const W: usize>(node: &WideNode<W>) -> ([(Aabb, ChildRef); W], usize) {
    let mut out = [(Aabb::EMPTY, ChildRef::EMPTY); W];
    let mut n = 0;
    for i in (0..W).filter(|&i| node.children[i] != ChildRef::EMPTY) {
        out[n] = (node.child_bounds(i), node.children[i]);
        n += 1;
    }
    (out, n)
}

/// One of a wide node's six rows of planes: a `side` (0 = min corners, 1 = max corners) and an
/// `axis`, valid by construction, so that a node reads the row without a bounds check. A ray
/// picks its entry and exit rows once, from the signs of its direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlaneRow {
    side: u8,
    axis: u8,
    /// `side · 3 + axis`: the row in the node's planes as one array of six.
    row: u8,
}

impl PlaneRow {
    /// The row of `side` on `axis`. Panics unless `side < 2` and `axis < 3`.
    #[inline(always)]
    pub fn new(side: usize, axis: usize) -> Self {
        assert!(side < 2 && axis < 3, "no plane row ({side}, {axis})");
        Self {
            side: side as u8,
            axis: axis as u8,
            row: (side * 3 + axis) as u8,
        }
    }

    /// 0 for the min corners, 1 for the max corners.
    #[inline(always)]
    pub fn side(self) -> usize {
        self.side as usize
    }

    /// The axis (0 = x, 1 = y, 2 = z).
    #[inline(always)]
    pub fn axis(self) -> usize {
        self.axis as usize
    }
}

/// What traversal reads from a wide node, whatever its encoding: the children's box planes as
/// lanes, and the child references. Implemented by [`WideNode`] (planes stored as `f32`) and
/// [`super::QuantizedNode`] (8-bit codes decoded on load), so one traversal serves both.
pub trait WideNodeRead<const W: usize> {
    /// The `W` children's planes of `side` (0 = min, 1 = max) on `axis`, in lanes of `B`; each
    /// decoded plane lies on or outside the child's true box. `proof` is any value of `B` (it
    /// proves `B`'s ISA usable, as in [`Float::load_array_like`]).
    fn plane<B: Float<Array = [f32; W]>>(&self, proof: B, side: usize, axis: usize) -> B;
    /// [`WideNodeRead::plane`] of `row`.
    #[inline(always)]
    fn plane_row<B: Float<Array = [f32; W]>>(&self, proof: B, row: PlaneRow) -> B {
        self.plane(proof, row.side(), row.axis())
    }
    /// What each slot refers to.
    fn children(&self) -> &[ChildRef; W];
    /// Bit `i` set where slot `i` may be entered. All bits for [`WideNode`], whose unused
    /// slots hold the empty box, which no ray enters.
    #[inline(always)]
    fn slot_mask(&self) -> u64 {
        u64::MAX
    }
}

impl<const W: usize> WideNodeRead<W> for WideNode<W> {
    #[inline(always)]
    fn plane<B: Float<Array = [f32; W]>>(&self, proof: B, side: usize, axis: usize) -> B {
        proof.load_array_like(&self.bounds[side][axis])
    }

    /// One load at an offset the ray computed once: indexing by `side` on every plane cost two
    /// instructions per plane to scale it (12 per node; 594 → 564 instructions per primary ray
    /// on the 1M sphere, callgrind).
    #[inline(always)]
    fn plane_row<B: Float<Array = [f32; W]>>(&self, proof: B, row: PlaneRow) -> B {
        let rows = self.bounds.as_flattened();
        // SAFETY: `rows` holds 2 · 3 = 6 rows, and a `PlaneRow`'s `row` is `side · 3 + axis`
        // with `side < 2` and `axis < 3` (asserted when it was made), so below 6.
        proof.load_array_like(unsafe { rows.get_unchecked(row.row as usize) })
    }

    #[inline(always)]
    fn children(&self) -> &[ChildRef; W] {
        &self.children
    }
}

/// A BVH with `W`-wide nodes (root at index 0) and leaves made of `P`-wide primitive packs.
#[derive(Clone, Debug, Default)]
pub struct WideBvh<const W: usize> {
    /// All nodes; the root is `nodes[0]` unless the tree is empty.
    pub nodes: Vec<WideNode<W>>,
    /// Pack width `P`: leaves group primitives `P` at a time.
    pub pack_width: usize,
    /// Pack `k`'s primitive ids are `pack_prims[k·P .. (k+1)·P]`; `u32::MAX` is padding.
    pub pack_prims: Vec<u32>,
    /// Bounds of the whole tree.
    pub bounds: Aabb,
}

/// Shape and cost of a [`WideBvh`], from [`WideBvh::stats`].
#[derive(Clone, Debug, PartialEq)]
pub struct WideBvhStats {
    /// Nodes.
    pub nodes: usize,
    /// Leaves (runs of packs).
    pub leaves: usize,
    /// Packs.
    pub packs: usize,
    /// Primitives in packs.
    pub primitives: usize,
    /// Mean used slots per node.
    pub mean_children: f64,
    /// Mean fraction of pack lanes that hold a primitive.
    pub pack_fill: f64,
    /// Longest root-to-leaf path in nodes.
    pub depth: usize,
    /// Bytes of the node array (the packs are counted by their owner).
    pub node_bytes: usize,
}

impl<const W: usize> WideBvh<W> {
    /// The binary tree with the same leaves: each node's used slots made a balanced binary
    /// subtree in slot order, each leaf one binary leaf over its packs' primitives (in pack
    /// order). For the statistics of a wide tree built with no binary tree behind it
    /// ([`crate::Builder::Morton`]); the internal nodes it adds inside each wide node are its
    /// own choice, so its SAH cost and depth are those of this form, not of a builder's tree.
    pub fn to_bvh2(&self) -> Bvh2 {
        let mut out = Bvh2::empty();
        if let Some(root) = self.nodes.first() {
            out.nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1)); // the root, set below
            let (slots, n) = used_slots(root);
            self.expand(&slots[..n], 0, &mut out);
        }
        out
    }

    /// Makes binary node `at` of `out` a subtree over `slots` (at least one).
    fn expand(&self, slots: &[(Aabb, ChildRef)], at: usize, out: &mut Bvh2) {
        if let [(bounds, child)] = *slots {
            if child.is_leaf() {
                let (first, count) = child.packs();
                let p = self.pack_width;
                let start = out.prim_indices.len();
                out.prim_indices.extend(
                    self.pack_prims[first * p..(first + count) * p]
                        .iter()
                        .filter(|&&id| id != u32::MAX),
                );
                let n = out.prim_indices.len() - start;
                out.nodes[at] = Bvh2Node::leaf(bounds, start as u32, n as u32);
            } else {
                let (inner, n) = used_slots(&self.nodes[child.index()]);
                self.expand(&inner[..n], at, out);
            }
            return;
        }
        let bounds = slots.iter().fold(Aabb::EMPTY, |b, s| b.union(s.0));
        let first = out.nodes.len();
        out.nodes[at] = Bvh2Node::internal(bounds, first as u32);
        out.nodes.extend([Bvh2Node::leaf(Aabb::EMPTY, 0, 1); 2]);
        let (left, right) = slots.split_at(slots.len() / 2);
        self.expand(left, first, out);
        self.expand(right, first + 1, out);
    }

    /// Packs in the tree.
    pub fn pack_count(&self) -> usize {
        self.pack_prims
            .len()
            .checked_div(self.pack_width)
            .unwrap_or(0)
    }

    /// True when the tree holds nothing.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Node, leaf and pack counts, fill, depth and memory.
    pub fn stats(&self) -> WideBvhStats {
        let mut leaves = 0;
        let mut slots = 0;
        let mut depth = 0;
        let mut stack = Vec::new();
        if !self.nodes.is_empty() {
            stack.push((0usize, 1usize));
        }
        while let Some((i, d)) = stack.pop() {
            depth = depth.max(d);
            for c in self.nodes[i].children {
                if c == ChildRef::EMPTY {
                    continue;
                }
                slots += 1;
                if c.is_leaf() {
                    leaves += 1;
                } else {
                    stack.push((c.index(), d + 1));
                }
            }
        }
        let packs = self.pack_count();
        let primitives = self.pack_prims.iter().filter(|&&p| p != u32::MAX).count();
        WideBvhStats {
            nodes: self.nodes.len(),
            leaves,
            packs,
            primitives,
            mean_children: slots as f64 / self.nodes.len().max(1) as f64,
            pack_fill: primitives as f64 / self.pack_prims.len().max(1) as f64,
            depth,
            node_bytes: std::mem::size_of_val(self.nodes.as_slice()),
        }
    }

    /// Checks the structural invariants: every node reached once from the root, every pack in
    /// exactly one leaf, child boxes inside their parent's slot box, leaf boxes holding their
    /// primitives' boxes (when `prim_bounds` is given), and every primitive id in range and
    /// present once. Returns the first violation found. Used by the tests.
    pub fn validate(&self, prim_bounds: Option<&[Aabb]>) -> Result<(), String> {
        self.check(prim_bounds, false)
    }

    /// [`WideBvh::validate`] for a tree collapsed from one whose builder splits primitives
    /// ([`crate::Builder::splits_primitives`]): a leaf's box need only overlap its primitives'
    /// boxes, and a primitive may be in several packs (but only once per leaf).
    pub fn validate_clipped(&self, prim_bounds: Option<&[Aabb]>) -> Result<(), String> {
        self.check(prim_bounds, true)
    }

    fn check(&self, prim_bounds: Option<&[Aabb]>, clipped: bool) -> Result<(), String> {
        if self.nodes.is_empty() {
            return if self.pack_prims.is_empty() {
                Ok(())
            } else {
                Err("empty tree with packs".into())
            };
        }
        if self.pack_width == 0 || !self.pack_prims.len().is_multiple_of(self.pack_width) {
            return Err("pack_prims is not a whole number of packs".into());
        }
        let mut seen_node = vec![false; self.nodes.len()];
        let mut seen_pack = vec![false; self.pack_count()];
        let mut stack = vec![(0usize, self.bounds)];
        while let Some((i, parent_box)) = stack.pop() {
            let node = self
                .nodes
                .get(i)
                .ok_or_else(|| format!("node {i} out of range"))?;
            if std::mem::replace(&mut seen_node[i], true) {
                return Err(format!("node {i} reached twice"));
            }
            for (s, &c) in node.children.iter().enumerate() {
                let b = node.child_bounds(s);
                if c == ChildRef::EMPTY {
                    if b.min.x != f32::INFINITY || b.max.x != f32::NEG_INFINITY {
                        return Err(format!("node {i} slot {s} is empty with a non-empty box"));
                    }
                    continue;
                }
                if !parent_box.contains(&b) {
                    return Err(format!("node {i} slot {s} box outside its parent's"));
                }
                if !c.is_leaf() {
                    stack.push((c.index(), b));
                    continue;
                }
                let (first, count) = c.packs();
                if clipped {
                    let lanes = self
                        .pack_prims
                        .get(first * self.pack_width..(first + count) * self.pack_width)
                        .ok_or_else(|| format!("node {i} slot {s}: packs out of range"))?;
                    let mut ids: Vec<u32> =
                        lanes.iter().copied().filter(|&p| p != u32::MAX).collect();
                    ids.sort_unstable();
                    if ids.windows(2).any(|w| w[0] == w[1]) {
                        return Err(format!("node {i} slot {s}: a primitive twice in one leaf"));
                    }
                }
                for k in first..first + count {
                    let seen = seen_pack
                        .get_mut(k)
                        .ok_or_else(|| format!("node {i} slot {s}: pack {k} out of range"))?;
                    if std::mem::replace(seen, true) {
                        return Err(format!("pack {k} in two leaves"));
                    }
                    let lanes = &self.pack_prims[k * self.pack_width..(k + 1) * self.pack_width];
                    if lanes[0] == u32::MAX {
                        return Err(format!("pack {k} is empty"));
                    }
                    if let Some(pb) = prim_bounds {
                        for &p in lanes.iter().filter(|&&p| p != u32::MAX) {
                            let pbox = pb
                                .get(p as usize)
                                .ok_or_else(|| format!("primitive {p} out of range"))?;
                            if clipped && !b.intersection(*pbox).is_valid() {
                                return Err(format!("leaf box does not meet primitive {p}"));
                            }
                            if !clipped && !b.contains(pbox) {
                                return Err(format!("leaf box does not hold primitive {p}"));
                            }
                        }
                    }
                }
            }
        }
        if let Some(i) = seen_node.iter().position(|s| !s) {
            return Err(format!("node {i} unreachable"));
        }
        if let Some(k) = seen_pack.iter().position(|s| !s) {
            return Err(format!("pack {k} in no leaf"));
        }
        let mut ids: Vec<u32> = self
            .pack_prims
            .iter()
            .copied()
            .filter(|&p| p != u32::MAX)
            .collect();
        ids.sort_unstable();
        if !clipped && ids.windows(2).any(|w| w[0] == w[1]) {
            return Err("a primitive is in two packs".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn node_sizes() {
        assert_eq!(std::mem::size_of::<WideNode<8>>(), 256);
        assert_eq!(std::mem::size_of::<WideNode<4>>(), 128);
    }

    #[test]
    fn child_refs_round_trip() {
        for (first, count) in [(0, 1), (5, 16), (ChildRef::MAX_PACKS - 16, 16), (77, 3)] {
            let c = ChildRef::leaf(first, count);
            assert!(c.is_leaf());
            assert_eq!(c.packs(), (first as usize, count as usize));
        }
        let n = ChildRef::node(ChildRef::MAX_NODES - 1);
        assert!(!n.is_leaf());
        assert_eq!(n.index(), (ChildRef::MAX_NODES - 1) as usize);
        assert!(ChildRef::EMPTY.is_leaf());
    }
}
