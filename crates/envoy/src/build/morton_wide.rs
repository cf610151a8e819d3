//! The Morton builder (`--builder morton`): Morton-code splits straight into wide nodes and
//! triangle packs, with no binary tree in between, for scenes rebuilt every frame.
//!
//! This is the construction of Embree's low-quality builder (`RTC_BUILD_QUALITY_LOW`; Wald et
//! al., "Embree: A Kernel Framework for Efficient CPU Ray Tracing", SIGGRAPH 2014) and of
//! Lauterbach et al.'s LBVH ("Fast BVH Construction on GPUs", Eurographics 2009): sort the
//! primitives along the Z-curve (the LBVH's keys and radix sort, [`super::lbvh`]), then build
//! top-down over the sorted keys, splitting a range where its keys' highest differing bit
//! flips (the middle of the range's Morton cell), found by one binary search.
//!
//! A wide node is made by splitting its range, then repeatedly its largest part, until it has
//! `W` parts or no part holds more than a leaf (`max_leaf_size`, 8 by default). Slots still
//! free then take the leaves of more than one pack, split the same way, so that a ray tests
//! only the packs whose boxes it enters. Each part is a leaf, its triangles copied into packs
//! of 4 on the spot, or the next node. Boxes are made on the way back up; the leaves' come
//! from the corners being copied, so the per-triangle boxes are never read after the keys.
//!
//! Against [`super::lbvh`] (Karras's radix tree, its SAH leaf collapse, and the SAH-optimal
//! wide collapse of [`crate::bvh::collapse()`]), the tree has no surface-area choices: it is
//! built in one pass over the keys, and traces slower.
//!
//! Parallelism is over subtrees. The top of the tree is planned serially, down to parts of at
//! most [`TASK_PRIMS`] primitives. Each such subtree is planned in parallel: the parts of
//! every node, in the order the nodes will be written, which also counts its nodes and packs.
//! The counts place each subtree in the output arrays, and every subtree is then written in
//! parallel straight into its own place. The plan does not depend on the thread count, so
//! every thread count gives the same tree, laid out the same (tested).
//!
//! ## Measured (2-core Zen 5 EPYC, BVH8; the host was loaded, so figures are within one run)
//!
//! `envoy-bench --rays none --threads 1,2 --reps 7 --peers envoy-lbvh,envoy-morton,embree-low`,
//! fresh builds (before the free slots were filled, which costs about 3% and 4% more memory):
//! 1M sphere, one thread 73.3 ms (13.7 Mprims/s; the LBVH 126.7, Embree LOW 99.4), two threads
//! 33.6 ms (29.8; 62.8, 43.4); dragon (871K) 59.8 ms (96.4, 79.6) and 30.9 ms (59.5, 38.2).
//! Warm rebuilds on a calmer moment (`TriangleBvh::rebuild`, one thread): 42.8–43.5 ms against
//! the LBVH's 60.9–62.1; two threads 23.5 against 36.8.
//!
//! Trace, against Embree LOW on the same rays (10^5·3 per set, one thread; primary / incoherent
//! / centre / shadow / bounce): sphere 1.00 / 1.76 / 1.73 / 1.09 / 0.98×, dragon 0.95 / 1.61 /
//! 0.79 / 1.09 / 1.19×, sponza 0.89 / 0.80 / 0.90 / 0.91 / 0.88×. Filling the free slots cut
//! the triangles tested per ray (sphere primary 2.9 → 2.2, incoherent 7.3 → 5.4) with the same
//! nodes visited, and raised the sphere's and dragon's rates by 5–20% in that comparison.
//! Splitting the part of the largest Morton cell first instead of the largest count gave lower
//! SAH costs but no clear trace difference, and was dropped; leaves of at most 4 made twice the
//! nodes and built slower than Embree LOW.

use super::lbvh::{LbvhKey, sort_keys};
use crate::TriangleMesh;
use crate::bvh::{ChildRef, CollapseError, WideBvh, WideNode};
use crate::intersect::TrianglePack;
use crate::memory::reserve_huge;
use envoy_math::Aabb;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Triangles per pack.
const PACK: usize = 4;

/// The largest subtree planned serially into one parallel task.
pub(crate) const TASK_PRIMS: usize = 1 << 14;

/// Working buffers kept from one build to the next.
#[derive(Clone, Debug, Default)]
pub(crate) struct MortonScratch {
    keys: Vec<u64>,
    keys_tmp: Vec<u64>,
}

impl MortonScratch {
    /// Bytes held.
    pub(crate) fn held_bytes(&self) -> usize {
        crate::memory::capacity_bytes(&self.keys) + crate::memory::capacity_bytes(&self.keys_tmp)
    }
}

/// The first key of the second half of the sorted, strictly increasing `keys` (at least two):
/// where their highest differing bit turns from 0 to 1.
#[inline(always)]
fn split(keys: &[u64]) -> usize {
    let first = keys[0];
    let high = (first ^ keys[keys.len() - 1]).high_bit();
    keys.partition_point(|&k| (k ^ first) < high)
}

/// The parts of the range `lo..hi` (more than `leaf` keys) that become one wide node's
/// children, in key order, and how many there are (2 to `W`).
#[inline(always)]
fn parts<const W: usize>(keys: &[u64], lo: u32, hi: u32, leaf: u32) -> ([(u32, u32); W], usize) {
    let mut r = [(0u32, 0u32); W];
    r[0] = (lo, hi);
    let mut k = 1;
    // First every part more than a leaf, largest first; then, in the slots still free, the
    // leaves of more than one pack, so that a ray tests only the packs whose boxes it enters.
    let mut limit = leaf;
    while k < W {
        let (mut best, mut best_n) = (usize::MAX, limit);
        for (j, &(a, b)) in r[..k].iter().enumerate() {
            if b - a > best_n {
                (best, best_n) = (j, b - a);
            }
        }
        if best == usize::MAX {
            if limit > PACK as u32 {
                limit = PACK as u32;
                continue;
            }
            break;
        }
        let (a, b) = r[best];
        let s = a + split(&keys[a as usize..b as usize]) as u32;
        r.copy_within(best + 1..k, best + 2);
        r[best] = (a, s);
        r[best + 1] = (s, b);
        k += 1;
    }
    (r, k)
}

/// The leaf size both builds use: `leaf` brought into `1..=` the most triangles one wide leaf
/// holds, so that the wide tree's leaves refine the binary tree's.
fn leaf_limit(leaf: u32) -> u32 {
    leaf.clamp(1, ChildRef::MAX_LEAF_PACKS * PACK as u32)
}

/// Writes into `slot` the node over `kids` (a box and a reference per used slot) and returns
/// its box. Filled in place: a node built in a local is copied once more (256 bytes).
fn write_node<const W: usize>(
    slot: &mut MaybeUninit<WideNode<W>>,
    kids: &[(Aabb, ChildRef)],
) -> Aabb {
    let node = slot.write(WideNode::EMPTY);
    let mut bounds = Aabb::EMPTY;
    for (j, (b, c)) in kids.iter().enumerate() {
        node.set_child(j, b, *c);
        bounds = bounds.union(*b);
    }
    bounds
}

/// Packs of a leaf of `n` triangles.
#[inline(always)]
fn leaf_packs(n: u32) -> usize {
    (n as usize).div_ceil(PACK)
}

/// The parts of one node, as [`parts`] made them: the first key of each of its `k` parts
/// (the last part ends where the node's range does), and `k`.
type Parts<const W: usize> = ([u32; W], u32);

/// Appends the parts of every node of the subtree over `lo..hi` (more than `leaf` keys) to
/// `out`, in pre-order (the order the nodes are written in), and returns its pack count.
fn plan_subtree<const W: usize>(
    keys: &[u64],
    lo: u32,
    hi: u32,
    leaf: u32,
    out: &mut Vec<Parts<W>>,
) -> usize {
    let (r, k) = parts::<W>(keys, lo, hi, leaf);
    let mut starts = [hi; W];
    for (s, &(a, _)) in starts.iter_mut().zip(&r[..k]) {
        *s = a;
    }
    out.push((starts, k as u32));
    let mut packs = 0;
    for &(a, b) in &r[..k] {
        packs += if b - a <= leaf {
            leaf_packs(b - a)
        } else {
            plan_subtree::<W>(keys, a, b, leaf, out)
        };
    }
    packs
}

/// One subtree's output: its part of the node, pack and pack-id arrays, and the global
/// indices of their first entries.
struct Writer<'a, const W: usize> {
    keys: &'a [u64],
    mesh: &'a TriangleMesh<'a>,
    leaf: u32,
    /// The subtree's nodes' parts, in pre-order ([`plan_subtree`]).
    plan: &'a [Parts<W>],
    nodes: &'a mut [MaybeUninit<WideNode<W>>],
    packs: &'a mut [MaybeUninit<TrianglePack<PACK>>],
    prims: &'a mut [MaybeUninit<u32>],
    node_base: usize,
    pack_base: usize,
    next_node: usize,
    next_pack: usize,
}

impl<const W: usize> Writer<'_, W> {
    /// Writes the subtree over `lo..hi` (a node or a leaf) and returns its box and reference.
    fn subtree(&mut self, lo: u32, hi: u32) -> (Aabb, ChildRef) {
        if hi - lo <= self.leaf {
            self.leaf(lo, hi)
        } else {
            self.node(hi)
        }
    }

    /// Writes the next node of the plan (over a range ending at `hi`) and its subtree.
    fn node(&mut self, hi: u32) -> (Aabb, ChildRef) {
        let me = self.next_node;
        self.next_node += 1;
        let (starts, k) = self.plan[me];
        let k = k as usize;
        let mut kids = [(Aabb::EMPTY, ChildRef::EMPTY); W];
        for (j, kid) in kids[..k].iter_mut().enumerate() {
            let end = if j + 1 < k { starts[j + 1] } else { hi };
            *kid = self.subtree(starts[j], end);
        }
        let bounds = write_node(&mut self.nodes[me], &kids[..k]);
        (bounds, ChildRef::node((self.node_base + me) as u32))
    }

    /// Copies the triangles of `lo..hi` into the next packs.
    fn leaf(&mut self, lo: u32, hi: u32) -> (Aabb, ChildRef) {
        let first = self.next_pack;
        let packs = leaf_packs(hi - lo);
        self.next_pack += packs;
        // Grown by compare-and-select (`grow_point_finite`: one `minss`/`maxss` a coordinate),
        // as every corner of a hittable triangle is finite: `f32::min`'s NaN handling took five
        // instructions each, and measured 1–4% of the warm rebuild (1M sphere, BVH8, one and
        // two threads, alternated in one process).
        let mut bounds = Aabb::EMPTY;
        let positions = self.mesh.positions();
        let indices = self.mesh.indices();
        for p in 0..packs {
            let a = lo as usize + p * PACK;
            let b = (a + PACK).min(hi as usize);
            // Ask for the triangles a few packs on (leaves come in key order).
            prefetch_ahead(self.keys, indices, positions, a);
            let mut ids = [u32::MAX; PACK];
            for (slot, k) in ids.iter_mut().zip(&self.keys[a..b]) {
                *slot = k.id();
            }
            let mesh = self.mesh;
            TrianglePack::gather_into(&mut self.packs[first + p], &ids, |i| {
                let t = mesh.triangle(i as usize);
                // The triangle's own box first, off the running box's dependency chain.
                let own = Aabb::from_point(t[0])
                    .grow_point_finite(t[1])
                    .grow_point_finite(t[2]);
                bounds = bounds.union_finite(own);
                t
            });
            for (l, &id) in ids.iter().enumerate() {
                self.prims[(first + p) * PACK + l].write(id);
            }
        }
        (
            bounds,
            ChildRef::leaf((self.pack_base + first) as u32, packs as u32),
        )
    }
}

/// Starts loading the index triples of the triangles 32 keys after `at`, and the corners of
/// those 16 after it (whose triples were asked for earlier).
#[inline(always)]
fn prefetch_ahead(keys: &[u64], indices: &[[u32; 3]], positions: &[[f32; 3]], at: usize) {
    for k in keys.iter().skip(at + 32).take(PACK) {
        if let Some(t) = indices.get(k.id() as usize) {
            envoy_math::prefetch(t);
        }
    }
    for k in keys.iter().skip(at + 16).take(PACK) {
        if let Some(t) = indices.get(k.id() as usize) {
            for &v in t {
                if let Some(x) = positions.get(v as usize) {
                    envoy_math::prefetch(x);
                }
            }
        }
    }
}

/// A child of a planned node: another planned node, or a task's subtree.
#[derive(Clone, Copy)]
enum Planned {
    Top(usize),
    Task(usize),
}

/// The serially planned top of the tree: its nodes' children, and the tasks' ranges.
struct Plan<const W: usize> {
    top: Vec<([Planned; W], usize)>,
    tasks: Vec<(u32, u32)>,
}

impl<const W: usize> Plan<W> {
    /// Plans a top node over `lo..hi` and, below it, every part larger than a task.
    fn top(&mut self, keys: &[u64], lo: u32, hi: u32, leaf: u32) -> usize {
        let me = self.top.len();
        self.top.push(([Planned::Task(0); W], 0));
        let (r, k) = if hi - lo <= leaf {
            let mut r = [(0, 0); W];
            r[0] = (lo, hi);
            (r, 1)
        } else {
            parts::<W>(keys, lo, hi, leaf)
        };
        let mut kids = [Planned::Task(0); W];
        for (j, &(a, b)) in r[..k].iter().enumerate() {
            kids[j] = if (b - a) as usize <= TASK_PRIMS {
                self.tasks.push((a, b));
                Planned::Task(self.tasks.len() - 1)
            } else {
                Planned::Top(self.top(keys, a, b, leaf))
            };
        }
        self.top[me] = (kids, k);
        me
    }
}

/// Builds the `W`-wide tree and its packs over the triangles `ids` of `mesh` (or all of them;
/// each hittable, with box `boxes[i]`), `centre_sums` bounding `min + max` of those boxes, with
/// leaves of at most `leaf` triangles, into `tree` and `packs` (whose memory is reused).
#[allow(clippy::too_many_arguments)]
pub(crate) fn build<const W: usize>(
    mesh: &TriangleMesh<'_>,
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    leaf: u32,
    scratch: &mut MortonScratch,
    tree: &mut WideBvh<W>,
    packs: &mut Vec<TrianglePack<PACK>>,
) -> Result<(), CollapseError> {
    let leaf = leaf_limit(leaf);
    tree.pack_width = PACK;
    tree.nodes.clear();
    tree.pack_prims.clear();
    packs.clear();
    let n = ids.map_or(boxes.len(), <[u32]>::len);
    if n == 0 {
        tree.bounds = Aabb::EMPTY;
        return Ok(());
    }
    let keys = &mut scratch.keys;
    sort_keys::<u64>(boxes, ids, centre_sums, keys, &mut scratch.keys_tmp);
    let keys = &keys[..];
    let n = n as u32;

    // The plan: a lone subtree, or top nodes down to subtrees of at most a task's size.
    let mut plan = Plan::<W> {
        top: Vec::new(),
        tasks: Vec::new(),
    };
    if n > leaf && n as usize <= TASK_PRIMS {
        plan.tasks.push((0, n));
    } else {
        plan.top(keys, 0, n, leaf);
    }
    // Each task's nodes' parts, and so its node and pack counts.
    let task_plans: Vec<(Vec<Parts<W>>, usize)> = plan
        .tasks
        .par_iter()
        .with_max_len(1)
        .map(|&(lo, hi)| {
            let mut parts = Vec::new();
            let packs = if hi - lo <= leaf {
                leaf_packs(hi - lo)
            } else {
                plan_subtree::<W>(keys, lo, hi, leaf, &mut parts)
            };
            (parts, packs)
        })
        .collect();
    let top_nodes = plan.top.len();
    let node_total = top_nodes + task_plans.iter().map(|t| t.0.len()).sum::<usize>();
    let pack_total: usize = task_plans.iter().map(|t| t.1).sum();
    if node_total > ChildRef::MAX_NODES as usize || pack_total > ChildRef::MAX_PACKS as usize {
        return Err(CollapseError::TooLarge(pack_total));
    }
    reserve_huge(&mut tree.nodes, node_total);
    reserve_huge(packs, pack_total);
    reserve_huge(&mut tree.pack_prims, pack_total * PACK);

    // Every task's part of the three arrays.
    let results: Vec<(Aabb, ChildRef)> = {
        // The top nodes come first; they are written after the tasks.
        let mut node_rest = &mut tree.nodes.spare_capacity_mut()[top_nodes..node_total];
        let mut pack_rest = &mut packs.spare_capacity_mut()[..pack_total];
        let mut prim_rest = &mut tree.pack_prims.spare_capacity_mut()[..pack_total * PACK];
        let (mut node_base, mut pack_base) = (top_nodes, 0);
        let mut writers = Vec::with_capacity(plan.tasks.len());
        for (task_plan, task_packs) in &task_plans {
            let (nodes, pk) = (task_plan.len(), *task_packs);
            let (nodes_part, rest) = std::mem::take(&mut node_rest).split_at_mut(nodes);
            node_rest = rest;
            let (packs_part, rest) = std::mem::take(&mut pack_rest).split_at_mut(pk);
            pack_rest = rest;
            let (prims_part, rest) = std::mem::take(&mut prim_rest).split_at_mut(pk * PACK);
            prim_rest = rest;
            writers.push(Writer {
                keys,
                mesh,
                leaf,
                plan: task_plan,
                nodes: nodes_part,
                packs: packs_part,
                prims: prims_part,
                node_base,
                pack_base,
                next_node: 0,
                next_pack: 0,
            });
            node_base += nodes;
            pack_base += pk;
        }
        writers
            .into_par_iter()
            .zip(plan.tasks.par_iter())
            .with_max_len(1)
            .map(|(mut w, &(lo, hi))| {
                let r = w.subtree(lo, hi);
                // The writer followed the plan that sized its parts: it wrote every entry.
                assert!(
                    w.next_node == w.nodes.len() && w.next_pack == w.packs.len(),
                    "a subtree wrote as many nodes and packs as were counted"
                );
                r
            })
            .collect()
    };

    // The top nodes, children (later in the plan) before parents.
    let mut top_bounds = vec![Aabb::EMPTY; top_nodes];
    let top_part = &mut tree.nodes.spare_capacity_mut()[..top_nodes];
    for i in (0..top_nodes).rev() {
        let (planned, k) = plan.top[i];
        let mut kids = [(Aabb::EMPTY, ChildRef::EMPTY); W];
        for (kid, p) in kids.iter_mut().zip(&planned[..k]) {
            *kid = match *p {
                Planned::Top(t) => (top_bounds[t], ChildRef::node(t as u32)),
                Planned::Task(t) => results[t],
            };
        }
        top_bounds[i] = write_node(&mut top_part[i], &kids[..k]);
    }
    tree.bounds = if top_nodes > 0 {
        top_bounds[0]
    } else {
        results[0].0
    };
    // SAFETY: the top nodes were all written just above; each task's writer wrote every
    // entry of its parts (checked by the assertion after each task), and the parts tile
    // `0..node_total`, `0..pack_total` and `0..pack_total·PACK` (made by splitting off
    // consecutive counts); each total is within the capacity `reserve_huge` made.
    unsafe {
        tree.nodes.set_len(node_total);
        packs.set_len(pack_total);
        tree.pack_prims.set_len(pack_total * PACK);
    }
    Ok(())
}

/// The binary tree of the same splits ([`crate::build_bvh2`] with [`crate::Builder::Morton`],
/// and the layouts that trace a binary tree): every range of more than `leaf` keys split where
/// its highest differing bit flips, leaves of at most `leaf` primitives. The wide tree groups
/// these same splits `W` parts at a time (and splits some leaves further, in free slots).
/// Over the primitives `ids` (or all of `boxes`, each valid), `centre_sums` bounding
/// `min + max` of their boxes, into `out`. Serial: the wide build above is the fast path.
pub(crate) fn build_bvh2(
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    leaf: u32,
    scratch: &mut MortonScratch,
    out: &mut crate::bvh::Bvh2,
) {
    use crate::bvh::Bvh2Node;
    let leaf = leaf_limit(leaf);
    out.nodes.clear();
    out.prim_indices.clear();
    let n = ids.map_or(boxes.len(), <[u32]>::len);
    if n == 0 {
        return;
    }
    let keys = &mut scratch.keys;
    sort_keys::<u64>(boxes, ids, centre_sums, keys, &mut scratch.keys_tmp);
    out.prim_indices.extend(keys.iter().map(|k| k.id()));

    /// Makes node `at` over `lo..hi` and returns its box.
    fn node(
        keys: &[u64],
        boxes: &[Aabb],
        leaf: u32,
        lo: u32,
        hi: u32,
        at: usize,
        nodes: &mut Vec<Bvh2Node>,
    ) -> Aabb {
        if hi - lo <= leaf {
            let b = keys[lo as usize..hi as usize]
                .iter()
                .fold(Aabb::EMPTY, |b, k| b.union(boxes[k.id() as usize]));
            nodes[at] = Bvh2Node::leaf(b, lo, hi - lo);
            return b;
        }
        let s = lo + split(&keys[lo as usize..hi as usize]) as u32;
        let first = nodes.len();
        nodes.extend([Bvh2Node::leaf(Aabb::EMPTY, 0, 1); 2]);
        let b = node(keys, boxes, leaf, lo, s, first, nodes).union(node(
            keys,
            boxes,
            leaf,
            s,
            hi,
            first + 1,
            nodes,
        ));
        nodes[at] = Bvh2Node::internal(b, first as u32);
        b
    }
    out.nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
    node(keys, boxes, leaf, 0, n as u32, 0, &mut out.nodes);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::{BuildOptions, Builder};
    use crate::bvh::Layout;
    use crate::{TriangleBvh, procedural};

    fn wide_tree(mesh: &TriangleMesh<'_>, threads: usize) -> (WideBvh<8>, Vec<TrianglePack<4>>) {
        let boxes: Vec<Aabb> = (0..mesh.triangle_count())
            .map(|i| mesh.hittable_bounds(i))
            .collect();
        let ids: Vec<u32> = (0..boxes.len() as u32)
            .filter(|&i| boxes[i as usize].is_valid())
            .collect();
        let sums = crate::build::morton::centre_sum_bounds(&boxes, &ids);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut tree = WideBvh {
                nodes: Vec::new(),
                pack_width: PACK,
                pack_prims: Vec::new(),
                bounds: Aabb::EMPTY,
            };
            let mut packs = Vec::new();
            let mut scratch = MortonScratch::default();
            build::<8>(
                mesh,
                &boxes,
                Some(&ids),
                &sums,
                8,
                &mut scratch,
                &mut tree,
                &mut packs,
            )
            .unwrap();
            tree.validate(Some(&boxes)).unwrap();
            assert_eq!(tree.stats().primitives, ids.len());
            assert_eq!(packs.len(), tree.pack_count());
            for (k, pack) in packs.iter().enumerate() {
                for lane in 0..pack.len() {
                    let id = tree.pack_prims[k * PACK + lane];
                    assert_eq!(pack.prim[lane], id);
                    assert_eq!(pack.triangle(lane), mesh.triangle(id as usize));
                }
            }
            (tree, packs)
        })
    }

    /// With an optimiser, the tree is the binary one, reinserted, then collapsed.
    #[test]
    fn an_optimiser_works_on_the_binary_tree() {
        let mesh = procedural::sphere(30, 40);
        let boxes: Vec<Aabb> = (0..mesh.triangle_count())
            .map(|i| mesh.hittable_bounds(i))
            .collect();
        let plain = BuildOptions::with_builder(Builder::Morton);
        let binary = crate::build::build_bvh2(&boxes, &plain);
        let optimised = TriangleBvh::build(
            &mesh,
            &BuildOptions {
                optimize: Some(crate::optimize::Reinsertion::default()),
                ..plain
            },
        );
        assert_eq!(optimised.layout(), Layout::Bvh8);
        let (a, b) = (optimised.stats().sah_cost, binary.stats().sah_cost);
        assert!(a < b, "reinserted {a} vs {b}");
    }

    /// Larger than a task, so the top is planned and the subtrees built in parallel.
    #[test]
    fn one_and_two_threads_give_the_same_tree_and_packs() {
        let mesh = procedural::sphere(120, 200);
        assert!(mesh.triangle_count() > 2 * TASK_PRIMS);
        let (a, pa) = wide_tree(&mesh, 1);
        let (b, pb) = wide_tree(&mesh, 2);
        assert_eq!(a.nodes, b.nodes);
        assert_eq!(a.pack_prims, b.pack_prims);
        // Padding lanes hold NaN, so the packs are compared as printed.
        assert_eq!(format!("{pa:?}"), format!("{pb:?}"));
    }

    #[test]
    fn small_degenerate_and_stacked_inputs_make_valid_trees() {
        let tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        for n in [1usize, 2, 3, 4, 5, 8, 9, 17, 100, 3000] {
            // `n` identical triangles: every key's code is the same, the ids split them.
            let stacked = TriangleMesh::new(
                tri.repeat(n),
                (0..n as u32)
                    .map(|t| [3 * t, 3 * t + 1, 3 * t + 2])
                    .collect(),
            )
            .unwrap();
            let (tree, _) = wide_tree(&stacked, 2);
            // Leaves hold at most 8 triangles, so `n` of them need that many packs at least.
            assert!(tree.pack_count() >= n.div_ceil(PACK), "n = {n}");
        }
    }

    /// The wide tree's leaves split the binary tree's (only ever further, in free slots), in
    /// the same key order, and its binary form is what `TriangleBvh` reports.
    #[test]
    fn the_wide_trees_leaves_refine_the_binary_trees() {
        let mesh = procedural::sphere(40, 60);
        let (wide, _) = wide_tree(&mesh, 1);
        let boxes: Vec<Aabb> = (0..mesh.triangle_count())
            .map(|i| mesh.hittable_bounds(i))
            .collect();
        let options = BuildOptions {
            max_leaf_size: 8,
            ..BuildOptions::with_builder(Builder::Morton)
        };
        let binary = crate::build::build_bvh2(&boxes, &options);
        binary.validate(Some(&boxes)).unwrap();
        let expanded = wide.to_bvh2();
        expanded.validate(Some(&boxes)).unwrap();
        assert_eq!(binary.prim_indices, expanded.prim_indices);
        // Where leaves start, in the common primitive order.
        let starts = |t: &crate::bvh::Bvh2| {
            let mut l: Vec<u32> = t
                .nodes
                .iter()
                .filter(|n| n.is_leaf())
                .map(|n| n.first)
                .collect();
            l.sort_unstable();
            l
        };
        let (b, w) = (starts(&binary), starts(&expanded));
        assert!(w.len() > b.len(), "free slots split some leaves");
        assert!(b.iter().all(|s| w.binary_search(s).is_ok()));
        assert!(expanded.nodes.iter().all(|n| !n.is_leaf() || n.count <= 8));
        // Through `TriangleBvh`, the wide layouts are built straight and report the same
        // binary form.
        let bvh = TriangleBvh::build(
            &mesh,
            &BuildOptions {
                layout: Layout::Bvh8,
                ..options
            },
        );
        assert_eq!(bvh.bvh().prim_indices, expanded.prim_indices);
        assert_eq!(bvh.stats().leaves, w.len());
    }
}
