//! BVH builders. Each lives in its own module and turns primitive boxes into a [`Bvh2`].
//!
//! Builders see only boxes, never triangles, so the same code builds trees over triangles,
//! clusters of triangles or instances of other BVHs. Primitives whose box is empty or not finite
//! (e.g. a triangle with a NaN vertex) are left out of the tree.
//!
//! | name  | module   | algorithm |
//! |-------|----------|-----------|
//! | `sah` | [`sah`]  | reference top-down full-sweep SAH, serial |

pub mod sah;

use crate::bvh::{Bvh2, SahCost};
use envoy_math::{Aabb, Vec3};
use std::fmt;
use std::str::FromStr;

/// Which builder to run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Builder {
    /// Reference recursive top-down SAH with a full sweep over sorted centroids ([`sah`]).
    #[default]
    Sah,
}

impl Builder {
    /// Every builder, in the order the CLI lists them.
    pub const ALL: &'static [Builder] = &[Builder::Sah];

    /// The builder used when none is named: the best one available.
    pub const fn best() -> Builder {
        Builder::Sah
    }

    /// The builder's name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Builder::Sah => "sah",
        }
    }
}

impl fmt::Display for Builder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A builder name that no builder answers to.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown builder '{0}' (available: {list})", list = Builder::ALL.iter().map(|b| b.name()).collect::<Vec<_>>().join(", "))]
pub struct UnknownBuilder(pub String);

impl FromStr for Builder {
    type Err = UnknownBuilder;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Builder::ALL
            .iter()
            .copied()
            .find(|b| b.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownBuilder(s.to_string()))
    }
}

/// Settings shared by every builder.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BuildOptions {
    /// The algorithm.
    pub builder: Builder,
    /// Largest leaf: a node with more primitives is always split.
    pub max_leaf_size: u32,
    /// Deepest tree (in nodes, root = 1). At this depth a node becomes a leaf whatever its size.
    /// At most [`MAX_DEPTH`].
    pub max_depth: u32,
    /// SAH constants used to decide splits and leaves.
    pub sah: SahCost,
}

/// The deepest tree any builder makes; traversal stacks are sized by it.
pub const MAX_DEPTH: u32 = 64;

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            builder: Builder::best(),
            max_leaf_size: 8,
            max_depth: MAX_DEPTH,
            sah: SahCost::default(),
        }
    }
}

impl BuildOptions {
    /// Default options with the given builder.
    pub fn with_builder(builder: Builder) -> Self {
        Self {
            builder,
            ..Self::default()
        }
    }
}

/// The primitives a builder works on: boxes and centres of those with finite, non-empty bounds.
pub(crate) struct BuildPrims {
    /// Ids (indices into the caller's box array) of the primitives kept.
    pub ids: Vec<u32>,
    /// Box per primitive id (indexed by id, including the ones left out).
    pub boxes: Vec<Aabb>,
    /// Box centre per primitive id.
    pub centers: Vec<Vec3>,
}

impl BuildPrims {
    fn new(boxes: &[Aabb]) -> Self {
        let ids = (0..boxes.len() as u32)
            .filter(|&i| {
                let b = &boxes[i as usize];
                b.is_valid() && b.is_finite()
            })
            .collect();
        Self {
            ids,
            boxes: boxes.to_vec(),
            centers: boxes.iter().map(|b| b.center()).collect(),
        }
    }
}

/// Builds a BVH2 over primitives given by their boxes (`boxes[i]` is primitive `i`).
pub fn build_bvh2(boxes: &[Aabb], options: &BuildOptions) -> Bvh2 {
    let prims = BuildPrims::new(boxes);
    if prims.ids.is_empty() {
        return Bvh2::empty();
    }
    let options = BuildOptions {
        max_leaf_size: options.max_leaf_size.max(1),
        max_depth: options.max_depth.clamp(1, MAX_DEPTH),
        ..*options
    };
    match options.builder {
        Builder::Sah => sah::build(prims, &options),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builder_names_round_trip() {
        for &b in Builder::ALL {
            assert_eq!(b.name().parse::<Builder>().unwrap(), b);
        }
        let err = "nope".parse::<Builder>().unwrap_err();
        assert!(err.to_string().contains("available: sah"));
    }
}
