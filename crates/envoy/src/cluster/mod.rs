//! Pre-partitioned clusters: triangles grouped into compact packs of at most `K`, and BVHs built
//! over the clusters instead of over single triangles.
//!
//! A radix tree's shape is fixed by its keys, so an LBVH has no room for heuristics; instead the
//! triangles are first partitioned into spatially compact clusters that act as primitives, and
//! the tree (any [`crate::Builder`]) is built over the clusters' boxes. The same clusters are
//! the unit that a streaming renderer pages in and out (page-sized packs, as in Disney's
//! Hyperion: Eisenacher et al., "Sorted Deferred Shading for Production Path Tracing", 2013),
//! so each is self-contained and position-independent ([`Cluster`]).
//!
//! Three partitioners, one module each:
//!
//! | [`Partition`] | module | algorithm |
//! |---|---|---|
//! | `bvh` | [`by_bvh`] | a binned-SAH BVH over the triangles, cut at the topmost nodes with ≤ `K` triangles |
//! | `morton` | [`by_morton`] | sort by Morton code (Z-order curve), cut at the radix tree's splits into runs of ≤ `K` |
//! | `metis` | [`by_metis`] | METIS k-way partition of the mesh's dual graph into ⌈n/K⌉ parts (cargo feature `metis`) |
//!
//! Inside a cluster the triangles keep the partitioner's order (along the Z-curve for
//! `morton` and `metis`, depth-first leaf order for `bvh`), are cut by the SAH in that order
//! into a small 8-wide tree over watertight SIMD packs of four, the wide layouts' leaves
//! ([`set`]). The tree over clusters is collapsed to BVH8 with one cluster per leaf, and for
//! tracing each cluster's inner tree is spliced in under its leaf's slot (laid out as in a
//! [`ClusterSet`], with absolute references), so that the same wide traversal
//! ([`crate::traverse`]) walks both levels in one go.

pub mod by_bvh;
pub mod by_metis;
pub mod by_morton;
pub mod metrics;
pub mod set;

pub use metrics::ClusterStats;
pub use set::{Cluster, ClusterSet};

use crate::TriangleMesh;
use crate::build::{BuildOptions, BuildScratch, build_bvh2_into_checked, collect_valid_ids};
use crate::bvh::{Bvh2, CollapseOptions, collapse};
use crate::triangle_bvh::wide::WideTriangles;
use envoy_math::Aabb;
use rayon::prelude::*;
use std::fmt;
use std::str::FromStr;

/// How triangles are grouped into clusters before the tree is built.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Partition {
    /// No clusters: the tree is built over single triangles (the default).
    #[default]
    None,
    /// Recursive binned-SAH splits until a node holds at most `K` triangles ([`by_bvh`]).
    Bvh,
    /// Runs of `K` triangles along the Morton (Z-order) curve ([`by_morton`]).
    Morton,
    /// METIS graph partition of the mesh's dual graph ([`by_metis`]). Without the `metis`
    /// cargo feature it falls back to [`Partition::Morton`] (see [`Partition::available`]).
    Metis,
}

impl Partition {
    /// Every partition, in the order the CLI lists them.
    pub const ALL: &'static [Partition] = &[
        Partition::None,
        Partition::Bvh,
        Partition::Morton,
        Partition::Metis,
    ];

    /// The name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Partition::None => "none",
            Partition::Bvh => "bvh",
            Partition::Morton => "morton",
            Partition::Metis => "metis",
        }
    }

    /// True when this build can run the partition (METIS needs the `metis` feature).
    pub const fn available(self) -> bool {
        !matches!(self, Partition::Metis) || cfg!(feature = "metis")
    }
}

impl fmt::Display for Partition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A partition name that no partitioner answers to, or one not compiled in.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UnknownPartition {
    /// No partition has this name.
    #[error("unknown partition '{0}' (available: none, bvh, morton, metis)")]
    Unknown(String),
    /// METIS was asked for but this build has no `metis` feature.
    #[error("partition 'metis' needs envoy built with the `metis` cargo feature")]
    NotCompiled,
}

impl FromStr for Partition {
    type Err = UnknownPartition;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let p = Partition::ALL
            .iter()
            .copied()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownPartition::Unknown(s.to_string()))?;
        if p.available() {
            Ok(p)
        } else {
            Err(UnknownPartition::NotCompiled)
        }
    }
}

/// The largest cluster size accepted (larger values are clamped to it).
pub const MAX_CLUSTER_SIZE: u32 = 1024;

/// The size of one memory page that [`ClusterSize::Page`] fills.
pub const PAGE_BYTES: usize = 4096;

/// How many triangles a cluster holds at most (`K`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ClusterSize {
    /// At most this many (clamped to `1..=MAX_CLUSTER_SIZE`).
    Triangles(u32),
    /// As many as fit, with the cluster's inner tree, in one [`PAGE_BYTES`] page
    /// ([`set::page_triangles`]).
    Page,
}

impl Default for ClusterSize {
    /// 64 triangles: the best trace rate of 32, 64 and 128 for the Morton-clustered LBVH on the
    /// 1M-triangle sphere and the dragon (see the crate's benchmark report).
    fn default() -> Self {
        ClusterSize::Triangles(64)
    }
}

impl ClusterSize {
    /// `K` in triangles.
    pub fn triangles(self) -> usize {
        match self {
            ClusterSize::Triangles(k) => k.clamp(1, MAX_CLUSTER_SIZE) as usize,
            ClusterSize::Page => set::page_triangles(),
        }
    }
}

impl fmt::Display for ClusterSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ClusterSize::Triangles(k) => write!(f, "{k}"),
            ClusterSize::Page => f.write_str("page"),
        }
    }
}

/// A cluster size that is neither a positive number nor `page`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("bad cluster size '{0}' (a number of triangles from 1 to {MAX_CLUSTER_SIZE}, or 'page')")]
pub struct BadClusterSize(pub String);

impl FromStr for ClusterSize {
    type Err = BadClusterSize;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("page") {
            return Ok(ClusterSize::Page);
        }
        match s.parse::<u32>() {
            Ok(k) if (1..=MAX_CLUSTER_SIZE).contains(&k) => Ok(ClusterSize::Triangles(k)),
            _ => Err(BadClusterSize(s.to_string())),
        }
    }
}

/// A partition of triangles into clusters: cluster `c` holds the triangles
/// `order[offsets[c] .. offsets[c + 1]]`, in the order its packs will hold them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Partitioning {
    /// Triangle ids, cluster after cluster.
    pub order: Vec<u32>,
    /// Start of each cluster in `order`, plus one final entry `order.len()`.
    pub offsets: Vec<u32>,
}

impl Partitioning {
    /// Cuts `order` into consecutive runs of `k` (the last one shorter).
    pub fn runs(order: Vec<u32>, k: usize) -> Self {
        let k = k.max(1);
        let n = order.len();
        let mut offsets: Vec<u32> = (0..n.div_ceil(k)).map(|c| (c * k) as u32).collect();
        offsets.push(n as u32);
        Self { order, offsets }
    }

    /// Clusters.
    pub fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// True when there is no cluster.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The triangles of cluster `c`.
    pub fn cluster(&self, c: usize) -> &[u32] {
        &self.order[self.offsets[c] as usize..self.offsets[c + 1] as usize]
    }

    /// The largest cluster.
    pub fn max_cluster(&self) -> usize {
        self.offsets
            .windows(2)
            .map(|w| (w[1] - w[0]) as usize)
            .max()
            .unwrap_or(0)
    }
}

/// Partitions the triangles of `mesh` whose `boxes` are valid and finite (the hittable ones)
/// into clusters of at most `k` with `partition`; `Partition::None` gives one triangle per
/// cluster. Runs on the current rayon pool; the result depends only on the input.
pub fn partition_triangles(
    mesh: &TriangleMesh<'_>,
    boxes: &[Aabb],
    partition: Partition,
    k: usize,
    options: &BuildOptions,
) -> Partitioning {
    let mut ids = Vec::new();
    collect_valid_ids(boxes, None, &mut ids);
    let k = k.max(1);
    match partition {
        Partition::None => Partitioning::runs(ids, 1),
        Partition::Bvh => by_bvh::partition(boxes, &ids, k),
        Partition::Morton => by_morton::partition(boxes, ids, k, options.morton_bits),
        Partition::Metis => by_metis::partition(mesh, boxes, ids, k, options.morton_bits),
    }
}

/// A BVH8 over clusters with the clusters spliced in (`set::spliced`): what a
/// [`crate::TriangleBvh`] with a partition traces.
#[derive(Clone, Debug)]
pub(crate) struct ClusteredTriangles {
    /// The tree over clusters, each cluster's inner tree under its leaf's slot, over the
    /// clusters' packs.
    pub(crate) traced: WideTriangles<8, 4>,
    /// Triangles in clusters.
    pub(crate) triangles: usize,
    pub(crate) stats: ClusterStats,
}

impl ClusteredTriangles {
    /// Partitions `mesh` (whose per-triangle `boxes` are given) with `options.partition`,
    /// builds the binary tree over the clusters into `top` with `options.builder` (binned SAH
    /// for a builder that splits primitives; its primitive ids are cluster numbers of the
    /// partition), collapses it to BVH8 and splices the clusters in. `None` when the tree is
    /// too large for the wide layout.
    pub(crate) fn build(
        mesh: &TriangleMesh<'_>,
        boxes: &[Aabb],
        options: &BuildOptions,
        scratch: &mut BuildScratch,
        top: &mut Bvh2,
    ) -> Option<Self> {
        let k = options.cluster_size.triangles();
        let t = std::time::Instant::now();
        let part = partition_triangles(mesh, boxes, options.partition, k, options);
        let partition_ms = t.elapsed().as_secs_f64() * 1e3;
        let cluster_boxes: Vec<Aabb> = (0..part.len())
            .into_par_iter()
            .with_min_len(64)
            .map(|c| {
                part.cluster(c)
                    .iter()
                    .fold(Aabb::EMPTY, |b, &i| b.union(boxes[i as usize]))
            })
            .collect();
        // One cluster per leaf: the cluster's own tree takes over below it. A cluster cannot
        // be clipped, and a spatial split would only reference the whole cluster twice (each
        // reference costing a full cluster test), so spatial splits give way to binned SAH.
        let builder = match options.builder {
            b if b.splits_primitives() => crate::build::Builder::Binned,
            b => b,
        };
        let top_options = BuildOptions {
            max_leaf_size: 1,
            builder,
            ..*options
        };
        build_bvh2_into_checked(&cluster_boxes, None, None, &top_options, scratch, top);
        let collapse_options = CollapseOptions {
            pack_width: 1,
            max_leaf_packs: 1,
            ..CollapseOptions::for_pack_width(1)
        };
        let tree = collapse::<8>(top, &collapse_options).ok()?;
        // Page-sized clusters need the fixed inner shape, whose size is known in advance.
        let fixed = options.cluster_size == ClusterSize::Page;
        let triangles = part.order.len();
        let stats = ClusterStats::measure(
            options.partition,
            k,
            &part,
            boxes,
            &cluster_boxes,
            top,
            partition_ms,
        );
        let traced = set::spliced(mesh, boxes, &part, &cluster_boxes, fixed, &tree)?;
        Some(Self {
            traced,
            triangles,
            stats,
        })
    }

    /// Bytes of the tree's nodes and packs.
    pub(crate) fn memory_bytes(&self) -> usize {
        self.traced.memory_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::Builder;

    /// The traced form of every partition is a valid wide tree over every triangle once,
    /// also when the tree over clusters has leaves of several clusters (identical
    /// triangles, which no builder can split apart by their boxes).
    #[test]
    fn spliced_trees_are_valid_and_hold_every_triangle_once() {
        let sphere = crate::procedural::sphere(20, 30);
        let tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let stacked = TriangleMesh::new(
            tri.repeat(40),
            (0..40u32).map(|t| [3 * t, 3 * t + 1, 3 * t + 2]).collect(),
        )
        .unwrap();
        for mesh in [&sphere, &stacked] {
            let n = mesh.triangle_count();
            let boxes: Vec<Aabb> = (0..n).map(|i| mesh.hittable_bounds(i)).collect();
            for &partition in Partition::ALL.iter().filter(|p| p.available()) {
                for builder in [Builder::Sah, Builder::Binned, Builder::Lbvh] {
                    for k in [1, 5, 64] {
                        let options = BuildOptions {
                            partition,
                            cluster_size: ClusterSize::Triangles(k),
                            ..BuildOptions::with_builder(builder)
                        };
                        let (mut scratch, mut top) = (BuildScratch::default(), Bvh2::empty());
                        let c = ClusteredTriangles::build(
                            mesh,
                            &boxes,
                            &options,
                            &mut scratch,
                            &mut top,
                        )
                        .unwrap();
                        let what = format!("{partition} {builder} K={k} n={n}");
                        c.traced.tree.validate(Some(&boxes)).expect(&what);
                        assert_eq!(c.traced.tree.stats().primitives, n, "{what}");
                        assert_eq!(c.triangles, n, "{what}");
                    }
                }
            }
        }
    }

    #[test]
    fn names_round_trip() {
        for &p in Partition::ALL {
            if p.available() {
                assert_eq!(p.name().parse::<Partition>().unwrap(), p);
            }
        }
        assert!("nope".parse::<Partition>().is_err());
        assert_eq!("page".parse::<ClusterSize>().unwrap(), ClusterSize::Page);
        assert_eq!(
            "32".parse::<ClusterSize>().unwrap(),
            ClusterSize::Triangles(32)
        );
        assert!("0".parse::<ClusterSize>().is_err());
        assert!("x".parse::<ClusterSize>().is_err());
    }

    #[test]
    fn runs_cut_evenly() {
        let p = Partitioning::runs((0..10).collect(), 4);
        assert_eq!(p.offsets, vec![0, 4, 8, 10]);
        assert_eq!(p.cluster(2), &[8, 9]);
        assert_eq!(p.max_cluster(), 4);
        assert!(Partitioning::runs(Vec::new(), 4).is_empty());
    }
}
