//! [`Layout`]: which node layout a [`crate::TriangleBvh`] traces.

use std::fmt;
use std::str::FromStr;

/// The node layout traversal reads. The builders make a [`super::Bvh2`]; the wide layouts are
/// collapsed from it by SAH ([`super::collapse()`]), or made straight by the Morton builder
/// ([`crate::Builder::Morton`]), and keep their leaves as SIMD triangle packs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Layout {
    /// The binary tree itself, leaves of single triangles tested one by one.
    Bvh2,
    /// The binary tree traversed without a stack (Binder & Keller 2016: a path key and a bit
    /// trail per ray, constant-time backtracking through a perfect hash of the path keys built
    /// beside the tree). Same nodes, visit order and hits as [`Layout::Bvh2`]; 36 bytes of
    /// traversal state per ray instead of a 1 KiB stack, at some cost in speed on a CPU.
    Bvh2Stackless,
    /// 4-wide nodes (one SSE box test per node), leaves of 4-wide triangle packs.
    Bvh4,
    /// 8-wide nodes (one AVX box test per node), leaves of 4-wide triangle packs; the default,
    /// the fastest on every ray set measured.
    #[default]
    Bvh8,
    /// [`Layout::Bvh8`] with each node's child boxes quantised to 8 bits per plane relative to
    /// the node ([`super::QuantizedNode`], 128 bytes a node instead of 256), decoded in SIMD by
    /// traversal.
    Bvh8q,
}

impl Layout {
    /// Every layout, in the order the CLI lists them.
    pub const ALL: &'static [Layout] = &[
        Layout::Bvh2,
        Layout::Bvh2Stackless,
        Layout::Bvh4,
        Layout::Bvh8,
        Layout::Bvh8q,
    ];

    /// The layout's name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Layout::Bvh2 => "bvh2",
            Layout::Bvh2Stackless => "bvh2-stackless",
            Layout::Bvh4 => "bvh4",
            Layout::Bvh8 => "bvh8",
            Layout::Bvh8q => "bvh8q",
        }
    }
}

impl fmt::Display for Layout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A layout name that no layout answers to.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown layout '{0}' (available: {list})", list = Layout::ALL.iter().map(|l| l.name()).collect::<Vec<_>>().join(", "))]
pub struct UnknownLayout(pub String);

impl FromStr for Layout {
    type Err = UnknownLayout;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Layout::ALL
            .iter()
            .copied()
            .find(|l| l.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownLayout(s.to_string()))
    }
}
