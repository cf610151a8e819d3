//! [`Cluster`]: up to `K` triangles as SIMD packs under a small 8-wide tree, self-contained and
//! position-independent; [`ClusterSet`]: many of them in three flat arrays.
//!
//! A cluster's triangles come in the partitioner's order (spatially coherent: along the
//! Z-curve, or in a BVH's leaf order), and are packed four at a time into watertight
//! [`TrianglePack`]s (the wide layouts' leaves) under a small tree of [`WideNode<8>`]s, in one
//! of two shapes:
//!
//! * **SAH-collapsed** (the default): top-down SAH cuts of the cluster's triangles *in that
//!   order* (a sweep over prefix and suffix boxes finds each node's best cut among its `n − 1`
//!   positions; no sorting), collapsed to 8-wide nodes and leaves of one to four packs by the
//!   SAH dynamic programme of [`crate::bvh::collapse()`] (as the unclustered layouts are). Before,
//!   the list was halved in whole packs regardless of the boxes: on the 1M sphere a ray
//!   tested 2.7 triangles per primary ray in `bvh` clusters of 64, now 1.5, as many as in the
//!   unclustered SAH tree;
//! * **fixed** (page mode, whose size must be known before building): `p ≤ 24` packs are one
//!   node whose `min(p, 8)` slots are leaves of one to three consecutive packs; more are one
//!   node over 8 subtrees of equal shares. 80 triangles (20 packs) are then one 256-byte node
//!   and 3840 bytes of packs: one 4 KiB page.
//!
//! Child references inside a cluster count from the cluster's own first node and first pack,
//! so its nodes and packs can be copied (or paged from disk) anywhere as they are.

use super::Partitioning;
use crate::TriangleMesh;
use crate::build::simd_box::SimdBox;
use crate::bvh::{Bvh2, Bvh2Node, ChildRef, CollapseOptions, WideBvh, WideNode, collapse_into};
use crate::intersect::TrianglePack;
use crate::triangle_bvh::wide::{WideTriangles, write_packs};
use envoy_math::Aabb;
use rayon::prelude::*;

/// Triangles per pack.
pub const PACK: usize = 4;

/// The most packs one inner leaf holds.
const LEAF_PACKS: usize = 3;

/// Where one cluster's data lies in a [`ClusterSet`], and its bounds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cluster {
    /// Bounds of its triangles.
    pub bounds: Aabb,
    /// Its first node in [`ClusterSet::nodes`]; its inner references count from here.
    pub first_node: u32,
    /// Its nodes (at least one: the root).
    pub node_count: u32,
    /// Its first pack in [`ClusterSet::packs`]; its inner leaves count from here.
    pub first_pack: u32,
    /// Its packs.
    pub pack_count: u32,
    /// Its triangles.
    pub triangles: u32,
}

/// Clusters and their nodes and packs, each cluster's stored contiguously.
#[derive(Clone, Debug, Default)]
pub struct ClusterSet {
    /// The clusters.
    pub clusters: Vec<Cluster>,
    /// Every cluster's inner nodes, cluster after cluster.
    pub nodes: Vec<WideNode<8>>,
    /// Every cluster's packs, cluster after cluster; pack lanes hold the caller's triangle ids.
    pub packs: Vec<TrianglePack<PACK>>,
}

/// Inner nodes of a cluster with `packs` packs.
pub fn inner_node_count(packs: usize) -> usize {
    if packs <= 8 * LEAF_PACKS {
        return 1;
    }
    1 + (0..8)
        .map(|j| {
            let share = (j + 1) * packs / 8 - j * packs / 8;
            if share <= LEAF_PACKS {
                0
            } else {
                inner_node_count(share)
            }
        })
        .sum::<usize>()
}

/// Bytes of a cluster of `k` triangles: its nodes and packs.
pub fn cluster_bytes(k: usize) -> usize {
    let packs = k.div_ceil(PACK);
    inner_node_count(packs) * std::mem::size_of::<WideNode<8>>()
        + packs * std::mem::size_of::<TrianglePack<PACK>>()
}

/// The largest `K` whose clusters fit in one [`super::PAGE_BYTES`] page (80 triangles: one
/// 256-byte node and twenty 192-byte packs).
pub fn page_triangles() -> usize {
    (1..=super::MAX_CLUSTER_SIZE as usize)
        .rev()
        .find(|&k| cluster_bytes(k) <= super::PAGE_BYTES)
        .unwrap_or(1)
}

/// Writes the fixed-shape inner tree over packs with boxes `boxes` (the cluster's packs
/// `first..`) as a node at the end of `nodes` and its descendants after it; returns that
/// node's local index.
fn emit_fixed(boxes: &[Aabb], first: usize, nodes: &mut Vec<WideNode<8>>) -> u32 {
    let m = boxes.len();
    let me = nodes.len();
    nodes.push(WideNode::EMPTY);
    let slots = if m <= 8 * LEAF_PACKS { m.min(8) } else { 8 };
    for j in 0..slots {
        let (lo, hi) = (j * m / slots, (j + 1) * m / slots);
        let bounds = boxes[lo..hi].iter().fold(Aabb::EMPTY, |b, x| b.union(*x));
        let child = if hi - lo <= LEAF_PACKS {
            ChildRef::leaf((first + lo) as u32, (hi - lo) as u32)
        } else {
            ChildRef::node(emit_fixed(&boxes[lo..hi], first + lo, nodes))
        };
        nodes[me].set_child(j, &bounds, child);
    }
    me as u32
}

/// A cluster's inner tree: its nodes, and per pack slot the cluster-local triangle index
/// (`u32::MAX` for padding), `PACK` slots per pack.
type Inner = (Vec<WideNode<8>>, Vec<u32>);

/// The fixed-shape inner tree (see the module documentation) over `ids` in their order.
fn fixed_inner(boxes: &[Aabb], ids: &[u32]) -> Inner {
    let pack_boxes: Vec<Aabb> = ids
        .chunks(PACK)
        .map(|c| {
            c.iter()
                .fold(Aabb::EMPTY, |b, &i| b.union(boxes[i as usize]))
        })
        .collect();
    let mut nodes = Vec::with_capacity(inner_node_count(pack_boxes.len()));
    emit_fixed(&pack_boxes, 0, &mut nodes);
    let mut slots: Vec<u32> = (0..ids.len() as u32).collect();
    slots.resize(pack_boxes.len() * PACK, u32::MAX);
    (nodes, slots)
}

/// Working buffers for the inner trees of one task's clusters, reused cluster to cluster.
#[derive(Default)]
struct InnerScratch {
    boxes: Vec<SimdBox>,
    /// `suffix_area[i]`: half-area of the box of the current node's boxes `i..`.
    suffix_area: Vec<f32>,
    bvh: Bvh2,
    wide: WideBvh<8>,
}

/// The SAH-collapsed inner tree, into `scratch.wide`: top-down SAH splits of the cluster's
/// triangles *in the partitioner's order* (a spatially coherent order: the Z-curve, or a
/// BVH's leaf order), each node cut where the surface area heuristic says among its `n − 1`
/// positions in that order (one sweep over prefix and suffix boxes, no sorting), then
/// collapsed to 8-wide nodes and leaves of one to four packs by [`crate::bvh::collapse()`]'s
/// SAH dynamic programme, as the unclustered layouts are. Its pack slots hold cluster-local
/// indices. False (nothing written) if the collapse fails, which at most `MAX_CLUSTER_SIZE`
/// triangles cannot make it do.
fn sah_inner(scratch: &mut InnerScratch, boxes: &[Aabb], ids: &[u32]) -> bool {
    let n = ids.len();
    scratch.boxes.clear();
    scratch
        .boxes
        .extend(ids.iter().map(|&i| SimdBox::from_aabb(&boxes[i as usize])));
    scratch.suffix_area.resize(n, 0.0);
    let bvh = &mut scratch.bvh;
    bvh.nodes.clear();
    bvh.prim_indices.clear();
    bvh.prim_indices.extend(0..n as u32);
    bvh.nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1)); // the root, filled in below
    let bounds = scratch
        .boxes
        .iter()
        .fold(SimdBox::empty(), |b, x| b.union(*x));
    subdivide(
        &scratch.boxes,
        &mut scratch.suffix_area,
        &mut bvh.nodes,
        0,
        0,
        n,
        bounds,
    );
    collapse_into::<8>(
        bvh,
        &CollapseOptions::for_pack_width(PACK),
        &mut scratch.wide,
    )
    .is_ok()
}

/// Makes node `index` of `nodes` over `boxes[lo..hi]`, whose union is `bounds`: a leaf of at
/// most one pack when that is no dearer than the best cut (SAH with unit costs), else the
/// best cut in order, recursively.
#[allow(clippy::too_many_arguments)]
fn subdivide(
    boxes: &[SimdBox],
    suffix_area: &mut [f32],
    nodes: &mut Vec<Bvh2Node>,
    index: usize,
    lo: usize,
    hi: usize,
    bounds: SimdBox,
) {
    let count = hi - lo;
    let leaf = Bvh2Node::leaf(bounds.to_aabb(), lo as u32, count as u32);
    if count == 1 {
        nodes[index] = leaf;
        return;
    }
    let mut acc = SimdBox::empty();
    for i in (lo + 1..hi).rev() {
        acc = acc.union(boxes[i]);
        suffix_area[i] = acc.half_area();
    }
    // `count ≥ 2`, so the loop runs and, the boxes being finite, sets `left` at least once.
    let (mut best, mut best_cost, mut left) = (lo + count / 2, f32::INFINITY, SimdBox::empty());
    let mut acc = SimdBox::empty();
    for i in lo + 1..hi {
        acc = acc.union(boxes[i - 1]);
        let cost = acc.half_area() * (i - lo) as f32 + suffix_area[i] * (hi - i) as f32;
        if cost < best_cost {
            (best, best_cost, left) = (i, cost, acc);
        }
    }
    let area = bounds.half_area();
    let split_cost = if area > 0.0 {
        1.0 + best_cost / area
    } else {
        f32::INFINITY
    };
    if count <= PACK && count as f32 <= split_cost {
        nodes[index] = leaf;
        return;
    }
    let right = boxes[best..hi]
        .iter()
        .fold(SimdBox::empty(), |b, x| b.union(*x));
    let first = nodes.len();
    nodes[index] = Bvh2Node::internal(bounds.to_aabb(), first as u32);
    nodes.extend([leaf; 2]); // placeholders for the two children
    subdivide(boxes, suffix_area, nodes, first, lo, best, left);
    subdivide(boxes, suffix_area, nodes, first + 1, best, hi, right);
}

/// The inner trees of a run of consecutive clusters, one after another: their nodes, their
/// pack slots (the caller's triangle ids, `u32::MAX` for padding, `PACK` per pack) and each
/// cluster's node and pack counts.
#[derive(Default)]
struct InnerRun {
    nodes: Vec<WideNode<8>>,
    slots: Vec<u32>,
    /// Per cluster: nodes, packs.
    counts: Vec<(u32, u32)>,
}

impl InnerRun {
    /// Appends a cluster of triangles `ids` whose inner tree is `nodes` with cluster-local
    /// slots `local`.
    fn push(&mut self, ids: &[u32], nodes: &[WideNode<8>], local: &[u32]) {
        self.nodes.extend_from_slice(nodes);
        self.slots.extend(
            local
                .iter()
                .map(|&i| if i == u32::MAX { i } else { ids[i as usize] }),
        );
        self.counts
            .push((nodes.len() as u32, (local.len() / PACK) as u32));
    }
}

/// The inner trees of the clusters `order[0], order[1], …` of `part` (SAH-collapsed, or of
/// the fixed shape when `fixed`), in parallel: runs of consecutive clusters, each run into its
/// own buffers.
fn inner_runs(boxes: &[Aabb], part: &Partitioning, order: &[u32], fixed: bool) -> Vec<InnerRun> {
    const CLUSTERS_PER_TASK: usize = 64;
    order
        .par_chunks(CLUSTERS_PER_TASK)
        .map_init(InnerScratch::default, |scratch, chunk| {
            let mut run = InnerRun::default();
            for &c in chunk {
                let ids = part.cluster(c as usize);
                if !fixed && sah_inner(scratch, boxes, ids) {
                    run.push(ids, &scratch.wide.nodes, &scratch.wide.pack_prims);
                } else {
                    let (nodes, local) = fixed_inner(boxes, ids);
                    run.push(ids, &nodes, &local);
                }
            }
            run
        })
        .collect()
}

/// The in-core form that rays walk: `top` (a BVH8 whose leaf `ChildRef::leaf(k, 1)` is the
/// cluster `top.pack_prims[k]` of `part`, whose bounds are `cluster_boxes`) with each
/// cluster's inner tree spliced in under its leaf's
/// slot, the inner references made absolute. One walk then goes through both levels exactly as
/// through an unclustered tree (same kernels, same batching of rays, same packets); walking
/// each cluster's tree as a nested query instead restarted the walk, and broke the batch's
/// interleaving of rays, at every cluster entered. Each cluster's nodes and packs are still
/// contiguous, in the top tree's leaf order. `None` when the tree has more nodes or packs
/// than child references address.
pub(crate) fn spliced(
    mesh: &TriangleMesh<'_>,
    boxes: &[Aabb],
    part: &Partitioning,
    cluster_boxes: &[Aabb],
    fixed: bool,
    top: &WideBvh<8>,
) -> Option<WideTriangles<8, PACK>> {
    let order = &top.pack_prims;
    let runs = inner_runs(boxes, part, order, fixed);
    // Each cluster's first node and first pack in the spliced arrays (the top tree's nodes
    // first), and its bounds.
    let mut firsts = Vec::with_capacity(order.len());
    let (mut node_total, mut pack_total) = (top.nodes.len(), 0usize);
    let counts = runs.iter().flat_map(|r| r.counts.iter());
    for (&c, &(nodes, packs)) in order.iter().zip(counts) {
        firsts.push((
            node_total as u32,
            pack_total as u32,
            cluster_boxes[c as usize],
        ));
        node_total += nodes as usize;
        pack_total += packs as usize;
    }
    // A leaf of the top tree holds one cluster, except where its builder could not split
    // (clusters with identical boxes, or the depth limit): such a leaf gets nodes of its own
    // over its clusters' roots, after all the clusters' nodes.
    let mut nodes: Vec<WideNode<8>> = crate::memory::huge_vec(node_total);
    let mut extra = Vec::new();
    for n in &top.nodes {
        let mut n = *n;
        for r in n.children.iter_mut().filter(|r| **r != ChildRef::EMPTY) {
            if r.is_leaf() {
                let (k, count) = r.packs();
                *r = group_clusters(&firsts, k, k + count, node_total, &mut extra);
            }
        }
        nodes.push(n);
    }
    if node_total + extra.len() > ChildRef::MAX_NODES as usize
        || pack_total >= ChildRef::MAX_PACKS as usize
    {
        return None;
    }
    let mut pack_prims = crate::memory::huge_vec(pack_total * PACK);
    let mut k = 0;
    for run in &runs {
        let mut own = run.nodes.as_slice();
        for &(count, _) in &run.counts {
            let (node_base, pack_base, _) = firsts[k];
            k += 1;
            let (mine, rest) = own.split_at(count as usize);
            own = rest;
            nodes.extend(mine.iter().map(|n| {
                let mut n = *n;
                for r in n.children.iter_mut().filter(|r| **r != ChildRef::EMPTY) {
                    *r = if r.is_leaf() {
                        let (first, count) = r.packs();
                        ChildRef::leaf(pack_base + first as u32, count as u32)
                    } else {
                        ChildRef::node(node_base + r.index() as u32)
                    };
                }
                n
            }));
        }
        pack_prims.extend_from_slice(&run.slots);
    }
    drop(runs);
    nodes.extend_from_slice(&extra);
    let mut packs = Vec::new();
    write_packs(mesh, &pack_prims, &mut packs);
    Some(WideTriangles {
        tree: WideBvh {
            nodes,
            pack_width: PACK,
            pack_prims,
            bounds: top.bounds,
        },
        packs,
        scratch: Default::default(),
    })
}

/// The reference that a top-tree leaf of clusters `lo..hi` becomes: the root of its one
/// cluster, or a node (appended to `extra`, whose first entry will be node `extra_base`) over
/// up to 8 groups of them. `firsts[k]` holds cluster `k`'s root node and bounds.
fn group_clusters(
    firsts: &[(u32, u32, Aabb)],
    lo: usize,
    hi: usize,
    extra_base: usize,
    extra: &mut Vec<WideNode<8>>,
) -> ChildRef {
    if hi - lo == 1 {
        return ChildRef::node(firsts[lo].0);
    }
    let me = extra.len();
    extra.push(WideNode::EMPTY);
    let parts = (hi - lo).min(8);
    for j in 0..parts {
        let (a, b) = (lo + j * (hi - lo) / parts, lo + (j + 1) * (hi - lo) / parts);
        let bounds = firsts[a..b].iter().fold(Aabb::EMPTY, |x, f| x.union(f.2));
        let child = group_clusters(firsts, a, b, extra_base, extra);
        extra[me].set_child(j, &bounds, child);
    }
    ChildRef::node((extra_base + me) as u32)
}

impl ClusterSet {
    /// The clusters `order[0], order[1], …` of `part`, over `mesh`'s triangles with boxes
    /// `boxes`; `cluster_boxes[c]` is the bounds of cluster `c` of `part`. Inner trees are
    /// SAH-collapsed, or of the fixed shape when `fixed` (whose size is known in advance: the
    /// page mode). In parallel: the inner trees of runs of clusters, then every pack written
    /// once.
    pub fn build(
        mesh: &TriangleMesh<'_>,
        boxes: &[Aabb],
        part: &Partitioning,
        cluster_boxes: &[Aabb],
        order: &[u32],
        fixed: bool,
    ) -> Self {
        let runs = inner_runs(boxes, part, order, fixed);
        let mut clusters = Vec::with_capacity(order.len());
        let (mut node_total, mut pack_total) = (0u32, 0u32);
        let counts = runs.iter().flat_map(|r| r.counts.iter());
        for (&c, &(node_count, pack_count)) in order.iter().zip(counts) {
            clusters.push(Cluster {
                bounds: cluster_boxes[c as usize],
                first_node: node_total,
                node_count,
                first_pack: pack_total,
                pack_count,
                triangles: part.cluster(c as usize).len() as u32,
            });
            node_total += node_count;
            pack_total += pack_count;
        }
        let mut nodes = crate::memory::huge_vec(node_total as usize);
        let mut slots = crate::memory::huge_vec(pack_total as usize * PACK);
        for run in &runs {
            nodes.extend_from_slice(&run.nodes);
            slots.extend_from_slice(&run.slots);
        }
        drop(runs);
        let mut packs = Vec::new();
        write_packs(mesh, &slots, &mut packs);
        ClusterSet {
            clusters,
            nodes,
            packs,
        }
    }

    /// Cluster `c`'s nodes (its root first).
    pub fn nodes_of(&self, c: usize) -> &[WideNode<8>] {
        let k = &self.clusters[c];
        &self.nodes[k.first_node as usize..(k.first_node + k.node_count) as usize]
    }

    /// Cluster `c`'s packs.
    pub fn packs_of(&self, c: usize) -> &[TrianglePack<PACK>] {
        let k = &self.clusters[c];
        &self.packs[k.first_pack as usize..(k.first_pack + k.pack_count) as usize]
    }

    /// Triangles in all clusters.
    pub fn triangle_count(&self) -> usize {
        self.clusters.iter().map(|c| c.triangles as usize).sum()
    }

    /// Bytes of clusters, nodes and packs.
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of_val(self.clusters.as_slice())
            + std::mem::size_of_val(self.nodes.as_slice())
            + std::mem::size_of_val(self.packs.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedural::sphere;

    #[test]
    fn page_clusters_fill_one_page() {
        let k = page_triangles();
        assert!(cluster_bytes(k) <= crate::cluster::PAGE_BYTES);
        assert!(cluster_bytes(k + 1) > crate::cluster::PAGE_BYTES);
        assert_eq!(inner_node_count(16), 1);
        assert_eq!(inner_node_count(32), 9);
    }

    #[test]
    fn inner_trees_reference_only_their_own_cluster() {
        let mesh = sphere(20, 30);
        let n = mesh.triangle_count();
        for k in [1, 5, 64, 97, 128, 300] {
            let part = Partitioning::runs((0..n as u32).collect(), k);
            let order: Vec<u32> = (0..part.len() as u32).rev().collect();
            let boxes: Vec<Aabb> = (0..n).map(|i| mesh.triangle_bounds(i)).collect();
            let cluster_boxes: Vec<Aabb> = (0..part.len())
                .map(|c| {
                    part.cluster(c)
                        .iter()
                        .fold(Aabb::EMPTY, |b, &i| b.union(boxes[i as usize]))
                })
                .collect();
            for fixed in [false, true] {
                let set = ClusterSet::build(&mesh, &boxes, &part, &cluster_boxes, &order, fixed);
                assert_eq!(set.triangle_count(), n);
                let mut all = Vec::new();
                for c in 0..set.clusters.len() {
                    let (nodes, packs) = (set.nodes_of(c), set.packs_of(c));
                    if fixed {
                        assert_eq!(nodes.len(), inner_node_count(packs.len()));
                    }
                    assert_eq!(set.clusters[c].bounds, cluster_boxes[order[c] as usize]);
                    for p in packs {
                        all.extend_from_slice(&p.prim[..p.len()]);
                    }
                    // Every pack is reached exactly once from the root, through local references,
                    // inside boxes that hold it.
                    let mut seen = vec![0; packs.len()];
                    let mut stack = vec![0usize];
                    while let Some(i) = stack.pop() {
                        for (s, r) in nodes[i].children.iter().enumerate() {
                            if *r == ChildRef::EMPTY {
                                continue;
                            }
                            let b = nodes[i].child_bounds(s);
                            if r.is_leaf() {
                                let (f, cnt) = r.packs();
                                for p in f..f + cnt {
                                    seen[p] += 1;
                                    for t in 0..packs[p].len() {
                                        let tri = packs[p].triangle(t);
                                        assert!(b.contains(&Aabb::from_points(tri)));
                                    }
                                }
                            } else {
                                assert!(r.index() < nodes.len());
                                stack.push(r.index());
                            }
                        }
                    }
                    assert!(seen.iter().all(|&s| s == 1), "k={k} cluster {c}");
                }
                // The packs hold the caller's ids, every triangle once.
                all.sort_unstable();
                assert_eq!(
                    all,
                    (0..n as u32).collect::<Vec<_>>(),
                    "k={k} fixed={fixed}"
                );
            }
        }
    }
}
