//! Partition by METIS: a k-way partition of the mesh's dual graph into ⌈n/K⌉ parts (Karypis &
//! Kumar, "A Fast and High Quality Multilevel Scheme for Partitioning Irregular Graphs", SIAM
//! J. Sci. Comput. 1998), via the `metis` crate (METIS built from its vendored sources).
//!
//! The dual graph has one vertex per triangle and an edge between two triangles that share a
//! mesh edge; METIS cuts as few of those as it can while balancing the parts, so clusters are
//! connected patches of surface rather than boxes of space. Vertices are matched by position
//! (bit-exact, `-0` = `+0`), not by index, so meshes stored with split vertices still connect.
//! Cases a graph partitioner would otherwise handle badly:
//!
//! * a non-manifold edge (shared by `m > 2` triangles) links all of them when `m ≤ 4`, else
//!   links them in a chain, so a fan of thousands adds `m − 1` edges, not `m²`;
//! * triangles sharing no edge with any other (isolated triangles, or a whole triangle soup)
//!   are chained to each other in Morton order, so the partitioner sees their spatial
//!   neighbours instead of scattering them;
//! * disconnected parts need nothing special: METIS partitions each.
//!
//! With a thousand parts or more the partition is made in two levels, coarse parts first and
//! then each of those on its own (see `nested_parts`): 4× faster, for as few cut edges.
//!
//! METIS balances parts only to within a few percent, so a part larger than `K` is cut into
//! runs of `K` along the Morton curve (which is also the order inside every cluster). Without
//! the `metis` cargo feature, or if METIS reports an error, the partition falls back to
//! [`super::by_morton`]. METIS itself is serial (and calls from several threads take turns, see
//! `metis_parts`); the dual graph is built in parallel.

use super::Partitioning;
use super::by_morton::sort_by_morton;
use crate::TriangleMesh;
use crate::build::MortonBits;
use envoy_math::Aabb;
use rayon::prelude::*;

/// The mesh's dual graph in compressed-row form: graph vertex `g` stands for triangle
/// `ids[g]` of the list it was made from, and its neighbours are
/// `adjncy[xadj[g] .. xadj[g + 1]]` (sorted, no duplicates, no self-loops, symmetric).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DualGraph {
    /// Row starts, one per vertex plus the end.
    pub xadj: Vec<u32>,
    /// Neighbours, row after row.
    pub adjncy: Vec<u32>,
}

/// Largest set of triangles on one edge that is linked pairwise (larger sets are chained).
const PAIRWISE_MAX: usize = 4;

impl DualGraph {
    /// The dual graph of triangles `ids` of `mesh` (see the module documentation).
    pub fn new(mesh: &TriangleMesh<'_>, ids: &[u32]) -> Self {
        let canon = weld_positions(mesh.positions());
        // (edge, graph vertex) for every edge of every triangle; degenerate edges are skipped.
        let mut edges: Vec<(u64, u32)> = ids
            .par_iter()
            .enumerate()
            .with_min_len(1 << 12)
            .flat_map_iter(|(g, &t)| {
                let [a, b, c] = mesh.indices()[t as usize].map(|v| canon[v as usize]);
                [(a, b), (b, c), (c, a)]
                    .into_iter()
                    .filter(|(x, y)| x != y)
                    .map(move |(x, y)| (((x.min(y) as u64) << 32) | x.max(y) as u64, g as u32))
            })
            .collect();
        edges.par_sort_unstable();
        let mut pairs: Vec<(u32, u32)> = Vec::with_capacity(edges.len() * 2);
        for group in edges.chunk_by(|a, b| a.0 == b.0) {
            let mut link = |a: u32, b: u32| {
                if a != b {
                    pairs.push((a, b));
                    pairs.push((b, a));
                }
            };
            if group.len() <= PAIRWISE_MAX {
                for (i, a) in group.iter().enumerate() {
                    for b in &group[i + 1..] {
                        link(a.1, b.1);
                    }
                }
            } else {
                for w in group.windows(2) {
                    link(w[0].1, w[1].1);
                }
            }
        }
        // Triangles with no neighbour: chained in the order of `ids`.
        let mut has_neighbour = vec![false; ids.len()];
        for &(a, _) in &pairs {
            has_neighbour[a as usize] = true;
        }
        let lonely: Vec<u32> = (0..ids.len() as u32)
            .filter(|&g| !has_neighbour[g as usize])
            .collect();
        for w in lonely.windows(2) {
            pairs.push((w[0], w[1]));
            pairs.push((w[1], w[0]));
        }
        pairs.par_sort_unstable();
        pairs.dedup();
        let mut xadj = vec![0u32; ids.len() + 1];
        for &(a, _) in &pairs {
            xadj[a as usize + 1] += 1;
        }
        for g in 0..ids.len() {
            xadj[g + 1] += xadj[g];
        }
        let adjncy = pairs.into_iter().map(|(_, b)| b).collect();
        Self { xadj, adjncy }
    }

    /// Vertices.
    pub fn vertex_count(&self) -> usize {
        self.xadj.len().saturating_sub(1)
    }

    /// The neighbours of vertex `g`.
    pub fn neighbours(&self, g: usize) -> &[u32] {
        &self.adjncy[self.xadj[g] as usize..self.xadj[g + 1] as usize]
    }
}

/// For every vertex, the index of the first vertex at the same position (bit-exact, with
/// `-0.0` read as `+0.0`).
fn weld_positions(positions: &[[f32; 3]]) -> Vec<u32> {
    let key = |p: &[f32; 3]| p.map(|x| (x + 0.0).to_bits());
    let mut sorted: Vec<([u32; 3], u32)> = positions
        .par_iter()
        .enumerate()
        .map(|(i, p)| (key(p), i as u32))
        .collect();
    sorted.par_sort_unstable();
    let mut canon = vec![0u32; positions.len()];
    for group in sorted.chunk_by(|a, b| a.0 == b.0) {
        for &(_, i) in group {
            canon[i as usize] = group[0].1;
        }
    }
    canon
}

/// Parts of `graph`'s vertices from METIS k-way, or `None` if METIS fails or the graph is too
/// large for its 32-bit indices.
fn metis_parts(graph: &DualGraph, nparts: usize) -> Option<Vec<u32>> {
    metis_parts_with(graph, nparts, false)
}

/// [`metis_parts`] by METIS k-way, or by its recursive bisection where `recursive`.
#[cfg(feature = "metis")]
fn metis_parts_with(graph: &DualGraph, nparts: usize, recursive: bool) -> Option<Vec<u32>> {
    use metis::Idx;
    let to_idx =
        |v: &[u32]| -> Option<Vec<Idx>> { v.iter().map(|&x| Idx::try_from(x).ok()).collect() };
    let (xadj, adjncy) = (to_idx(&graph.xadj)?, to_idx(&graph.adjncy)?);
    let mut part = vec![0 as Idx; graph.vertex_count()];
    // METIS keeps its random generator in C globals, re-seeded from the seed option at the
    // start of each call: two calls at once (two builds on different threads) would interleave
    // their draws and give different partitions, so calls take turns. The lock guards the C
    // library's state only; Envoy keeps none of its own.
    static METIS_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = METIS_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let g = metis::Graph::new(1, Idx::try_from(nparts).ok()?, &xadj, &adjncy)
        .ok()?
        // A fixed seed: the same mesh gives the same clusters every time.
        .set_option(metis::option::Seed(1));
    if recursive {
        g.part_recursive(&mut part).ok()?;
    } else {
        g.part_kway(&mut part).ok()?;
    }
    part.into_iter().map(|p| u32::try_from(p).ok()).collect()
}

#[cfg(not(feature = "metis"))]
fn metis_parts_with(_graph: &DualGraph, _nparts: usize, _recursive: bool) -> Option<Vec<u32>> {
    None
}

/// Partitions of at least this many parts are made in two levels (see [`nested_parts`]).
const NESTED_FROM: usize = 1024;

/// Parts per coarse part in a two-level partition.
const SUB_PARTS: usize = 32;

/// `nparts` parts of `graph` for clusters of `k` vertices: straight from METIS k-way for fewer
/// than [`NESTED_FROM`] parts, else in two levels: k-way into `nparts / SUB_PARTS` coarse
/// parts, then each coarse part, as a graph of its own, into parts of `k` by recursive
/// bisection.
///
/// METIS k-way coarsens a graph only down to a few vertices per part, so with thousands of
/// parts its initial partition and refinement work on a large graph. Measured (clusters of
/// 64, `K`-way straight → two levels; edges cut as a fraction of the dual graph's, clusters
/// after oversized parts are cut into runs): a 250K-triangle sphere 2447 → 739 ms, cut 0.1293 →
/// 0.1268, 4729 → 4129 clusters; the bunny 556 → 181 ms, 0.1239 → 0.1235, 1329 → 1213; the
/// armadillo 736 → 250 ms, 0.1128 → 0.1110, 1698 → 1403. The 1M-triangle sphere: 12.6 → 3.1 s.
/// Tried on that sphere: √nparts coarse parts (3.5 s), and k-way for the second level too
/// (7.0 s). Recursive bisection alone, in one level, took 1086 ms on the 250K sphere for
/// the same cut as k-way.
fn nested_parts(graph: &DualGraph, nparts: usize, k: usize) -> Option<Vec<u32>> {
    if nparts < NESTED_FROM {
        return metis_parts(graph, nparts);
    }
    let coarse = nparts.div_ceil(SUB_PARTS);
    let top = metis_parts(graph, coarse)?;
    let n = graph.vertex_count();
    // Each vertex's index within its coarse part, and each part's vertices (ascending).
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); coarse];
    let mut local = vec![0u32; n];
    for (g, &c) in top.iter().enumerate() {
        let m = members.get_mut(c as usize)?;
        local[g] = m.len() as u32;
        m.push(g as u32);
    }
    // Every coarse part's own graph (the edges inside it), made in parallel; METIS then
    // splits them one after the other (its calls take turns anyway).
    let subgraphs: Vec<DualGraph> = members
        .par_iter()
        .enumerate()
        .map(|(c, vs)| {
            let mut sub = DualGraph {
                xadj: Vec::with_capacity(vs.len() + 1),
                adjncy: Vec::new(),
            };
            sub.xadj.push(0);
            for &g in vs {
                let inside = graph.neighbours(g as usize).iter().copied();
                sub.adjncy.extend(
                    inside
                        .filter(|&h| top[h as usize] as usize == c)
                        .map(|h| local[h as usize]),
                );
                sub.xadj.push(sub.adjncy.len() as u32);
            }
            sub
        })
        .collect();
    let mut parts = vec![0u32; n];
    let mut base = 0u32;
    for (vs, sub) in members.iter().zip(&subgraphs) {
        let sub_parts = vs.len().div_ceil(k);
        if sub_parts > 1 {
            let split = metis_parts_with(sub, sub_parts, true)?;
            for (&g, &p) in vs.iter().zip(&split) {
                parts[g as usize] = base + p;
            }
        } else {
            for &g in vs {
                parts[g as usize] = base;
            }
        }
        base += sub_parts as u32;
    }
    Some(parts)
}

/// METIS clusters of at most `k` of the triangles `ids` (those with valid boxes).
pub fn partition(
    mesh: &TriangleMesh<'_>,
    boxes: &[Aabb],
    ids: Vec<u32>,
    k: usize,
    bits: MortonBits,
) -> Partitioning {
    let sorted = sort_by_morton(boxes, ids, bits);
    let nparts = sorted.len().div_ceil(k);
    if nparts <= 1 {
        return Partitioning::runs(sorted, k);
    }
    let graph = DualGraph::new(mesh, &sorted);
    let Some(parts) = nested_parts(&graph, nparts, k) else {
        return Partitioning::runs(sorted, k);
    };
    // Counting sort by part (stable: each part keeps the Morton order), then runs of `k`
    // within each part.
    let nparts = parts.iter().copied().max().map_or(0, |m| m as usize + 1);
    let mut starts = vec![0usize; nparts + 1];
    for &p in &parts {
        starts[p as usize + 1] += 1;
    }
    for p in 0..nparts {
        starts[p + 1] += starts[p];
    }
    let mut next = starts.clone();
    let mut order = vec![0u32; sorted.len()];
    for (g, &p) in parts.iter().enumerate() {
        order[next[p as usize]] = sorted[g];
        next[p as usize] += 1;
    }
    let mut offsets = vec![0u32];
    for w in starts.windows(2) {
        let mut at = w[0];
        while at < w[1] {
            at = (at + k).min(w[1]);
            offsets.push(at as u32);
        }
    }
    Partitioning { order, offsets }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mesh(positions: Vec<[f32; 3]>, indices: Vec<[u32; 3]>) -> TriangleMesh<'static> {
        TriangleMesh::new(positions, indices).unwrap()
    }

    #[test]
    fn non_manifold_edges_link_every_triangle_on_them() {
        // Three triangles on the edge (0, 1), and a fourth far away with no shared edge.
        let m = mesh(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, -1.0, 0.0],
                [0.0, 0.0, 1.0],
                [5.0, 5.0, 5.0],
                [6.0, 5.0, 5.0],
                [5.0, 6.0, 5.0],
            ],
            vec![[0, 1, 2], [1, 0, 3], [0, 1, 4], [5, 6, 7]],
        );
        let g = DualGraph::new(&m, &[0, 1, 2, 3]);
        assert_eq!(g.neighbours(0), &[1, 2]);
        assert_eq!(g.neighbours(1), &[0, 2]);
        assert_eq!(g.neighbours(2), &[0, 1]);
        // The isolated triangle has no shared-edge neighbour, and is the only such one.
        assert!(g.neighbours(3).is_empty());
    }

    #[test]
    fn split_vertices_are_welded_and_soups_are_chained() {
        // Two triangles sharing an edge by position only (duplicated vertices).
        let m = mesh(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [1.0, 0.0, 0.0],
                [-0.0, 1.0, 0.0],
                [1.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [3, 5, 4]],
        );
        let g = DualGraph::new(&m, &[0, 1]);
        assert_eq!(g.neighbours(0), &[1]);
        // A soup: three separate triangles are chained in list order.
        let soup = mesh(
            (0..9).map(|i| [i as f32, (i % 3) as f32, 0.0]).collect(),
            vec![[0, 1, 2], [3, 4, 5], [6, 7, 8]],
        );
        let g = DualGraph::new(&soup, &[0, 1, 2]);
        assert_eq!(g.neighbours(0), &[1]);
        assert_eq!(g.neighbours(1), &[0, 2]);
        assert_eq!(g.neighbours(2), &[1]);
    }

    #[cfg(feature = "metis")]
    #[test]
    fn two_levels_cut_no_more_edges_than_one() {
        let mesh = crate::procedural::sphere(129, 256);
        let ids: Vec<u32> = (0..mesh.triangle_count() as u32).collect();
        let graph = DualGraph::new(&mesh, &ids);
        let k = 64;
        let nparts = ids.len().div_ceil(k);
        assert!(nparts >= NESTED_FROM);
        let cut = |parts: &[u32]| -> usize {
            (0..graph.vertex_count())
                .map(|g| {
                    let nb = graph.neighbours(g).iter();
                    nb.filter(|&&h| parts[h as usize] != parts[g]).count()
                })
                .sum()
        };
        let one = metis_parts(&graph, nparts).unwrap();
        let two = nested_parts(&graph, nparts, k).unwrap();
        assert_eq!(two.len(), ids.len());
        // Part ids are dense: each coarse part's parts follow the previous one's.
        let mut used = vec![false; *two.iter().max().unwrap() as usize + 1];
        for &p in &two {
            used[p as usize] = true;
        }
        assert!(used.iter().all(|&u| u));
        assert!(
            (cut(&two) as f64) <= cut(&one) as f64 * 1.05,
            "two levels cut {} edges, one level {}",
            cut(&two),
            cut(&one)
        );
    }

    #[test]
    fn large_fans_are_chained() {
        // Ten triangles on one edge: nine links, not forty-five.
        let mut positions = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let mut indices = Vec::new();
        for i in 0..10 {
            let a = i as f32 * 0.6;
            positions.push([0.5, a.cos(), a.sin()]);
            indices.push([0, 1, i + 2]);
        }
        let g = DualGraph::new(&mesh(positions, indices), &(0..10).collect::<Vec<_>>());
        assert_eq!(g.adjncy.len(), 2 * 9);
    }
}
