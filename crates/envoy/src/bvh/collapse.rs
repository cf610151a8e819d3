//! Collapsing a [`Bvh2`] into a [`WideBvh`] by SAH, with leaves of primitive packs.
//!
//! Not greedily by level: the wide tree is chosen by dynamic programming over the binary one,
//! after Ylitie, Karras & Laine, "Efficient Incoherent Ray Traversal on GPUs Through Compressed
//! Wide BVHs" (HPG 2017, §4.1). For every binary node `n` and every `i` in `1..=W`, `cost(n, i)`
//! is the least SAH cost of covering `n`'s subtree with at most `i` subtrees that hang from
//! slots of the parent wide node:
//!
//! ```text
//! cost(n, 1)  = min( leaf(n),  A(n)·C_node + dist(n, W) )
//! cost(n, i)  = min( cost(n, i−1), dist(n, i) )                       (i ≥ 2)
//! dist(n, j)  = min over k in 1..j of  cost(left, k) + cost(right, j−k)
//! leaf(n)     = A(n) · C_pack · ⌈prims(n) / P⌉     (∞ above the leaf-size limit)
//! ```
//!
//! where `A` is surface area, `C_node` the cost of one wide node's box test and `C_pack` the
//! cost of one `P`-wide triangle pack test. Leaves pack their primitives densely, `P` at a time,
//! even when they come from several binary leaves, which is why `leaf` counts packs and not
//! primitives. The binary tree's own leaves can only be kept whole; a leaf too large for one
//! wide leaf (more than [`ChildRef::MAX_LEAF_PACKS`] packs) becomes a small subtree of wide
//! nodes whose slots share the leaf's box.
//!
//! The table is filled by a post-order recursion whose top levels run the two children as
//! parallel tasks; only the split decisions (8 bytes per node) are stored, the costs travel up
//! the recursion. Its `k`-loop selects instead of branching. Measured on the 1M-triangle
//! sphere (LBVH tree, whole warm `TriangleBvh::rebuild` into BVH8, 2-core Xeon): serial DP
//! with a 48-byte table entry per node 237 / 255 ms on 1 / 2 threads, parallel with split
//! bytes only 197 / 130 ms, branch-free `k`-loop 176 / 116 ms (the binary tree alone: 80 / 44).
//! Bounding `k` by the children's leaf counts (most nodes are near the leaves) did not change
//! the time: the walk is bound by loading the binary nodes, so it prefetches the
//! grandchildren (DP 50 → 43 ms on one thread). The emission is serial (about 35 ms here).
//! On a 2-core Zen 1 EPYC the DP cost the same per node on a 50K-triangle tree (in cache) as
//! on the 1M one: it was bound by instructions, not memory. Its minimums are now integer
//! `min`s over cost bits that carry the winning `k` (see `Solver::node`), with no branch on
//! the costs: DP 57 → 39 ms on one thread, whole rebuild into BVH8 227 → 212 ms. A node with
//! a binary leaf as a child needs only 7 of the 28 terms (one branch on the children's leaf
//! counts picks the loop): the same table, 22% fewer DP instructions for 9% more mispredicted
//! branches (callgrind with branch simulation, LBVH of a 160K-triangle sphere).
//!
//! The emission walks the chosen tree once more. On the 2-core EPYC (LBVH of the 1M sphere,
//! warm) it took about as long as the DP (28–31 ms each on one thread; the DP halves on two
//! threads, a serial emission does not); most of its samples (`perf`) sit on loads of binary
//! nodes. Emitting in parallel in place, each wide subtree into a region the DP had sized (wide
//! nodes and packs per slot count carried up with the costs), gave the same trees bit for bit
//! and halved the emission on two threads (16 ms), but the larger per-node state slowed the DP
//! from about 30 to 42 ms, so the collapse was slower on one thread (54 → 73 ms) and no faster
//! on two. So on several threads the subtrees are emitted apart instead, into buffers of their
//! own, and copied into place afterwards (see `emit_in_parts`): the same layout, bit for bit,
//! at the cost of one more copy of the wide tree, which only pays on more than one thread.
//! Measured (1M sphere, LBVH tree, fresh `collapse` into BVH8, two threads, three runs of 21
//! alternating builds, medians): 50.0 / 59.9 / 61.0 → 43.8 / 50.4 / 50.2 ms.
//!
//! Later, on a 2-core Zen 5 EPYC, the DP took the same 22 ms (1M sphere, LBVH tree, one
//! thread) when its 28-term loop was replaced by the 7-term one: the time had become the walk
//! over the binary nodes, not the arithmetic. A builder that closes its nodes bottom-up can
//! take the DP's step itself (`CollapseDp`); the LBVH's top-down pass does, and hands the
//! table over (`SolvedTable`), so the collapse of an LBVH tree skips the walk. Warm
//! `TriangleBvh::rebuild` into BVH8, alternated binaries, medians of 11: one thread 100.8 /
//! 105.2 / 100.5 → 88.4 / 91.3 / 91.5 ms, two threads 68.1 / 79.1 → 63.7 / 70.7 ms.
//!
//! Fresh memory is a large part of a fresh build, and on this KVM guest a 4 KiB page fault
//! costs about 2 µs (the whole LBVH build of the 1M sphere without huge pages: 177–204 →
//! 255–311 ms on one thread). So the wide leaves' primitive ids go to huge pages too, and the
//! parts share a few large buffers instead of a vector each (vectors of a few hundred KiB
//! never reach a huge page). 4 KiB faults per whole build: with a vector per part, 7.5K on
//! two threads; now 4.6–5.4K, against 4.3K with the serial emission before these changes
//! (one thread: 3.2K before, 2.1–2.5K now).

use super::wide::{ChildRef, WideBvh, WideNode};
use super::{Bvh2, Bvh2Node};
use envoy_math::Aabb;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// The constants of the collapse's cost model and its leaf-size limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CollapseOptions {
    /// Primitives per pack (`P`): the triangle kernel's width.
    pub pack_width: usize,
    /// Largest leaf the collapse makes by merging binary subtrees, in packs
    /// (at most [`ChildRef::MAX_LEAF_PACKS`]).
    pub max_leaf_packs: u32,
    /// Cost of testing a ray against one wide node's boxes.
    pub node_cost: f32,
    /// Cost of testing a ray against one pack of triangles.
    pub pack_cost: f32,
    /// True when no primitive is referenced from two binary leaves (every builder but
    /// spatial splits): leaves merged from several binary leaves then skip the check for
    /// repeated primitives. False is always correct.
    pub unique_prims: bool,
}

impl CollapseOptions {
    /// Defaults for packs of `pack_width` triangles: leaves of up to 4 packs, and a pack test
    /// costed at 1.2 node tests (the ratio measured for the watertight kernel on 4-wide packs
    /// against 8-wide box tests on AVX2).
    pub fn for_pack_width(pack_width: usize) -> Self {
        Self {
            pack_width: pack_width.max(1),
            max_leaf_packs: 4,
            node_cost: 1.0,
            pack_cost: 1.2,
            unique_prims: false,
        }
    }
}

/// Why a tree could not be collapsed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CollapseError {
    /// The wide tree would need more packs or nodes than its 32-bit child references address.
    #[error("the tree is too large for the wide layout ({0} packs; at most {max})", max = ChildRef::MAX_PACKS)]
    TooLarge(usize),
}

/// The DP's answer for one binary node: `split[i − 1]` for `i` slots, packed into one `u64`
/// (little-endian bytes; `W` ≤ 8). `split[0]`: 0 when the node is best a leaf, else `k`, the
/// slots its left child gets when it is a wide node. `split[i − 1]` for `i ≥ 2`: 0 when
/// `i − 1` slots do as well, else the `k` of the best `dist(n, i)`. Atomic (relaxed loads and
/// stores are plain moves) so that subtrees fill the table in parallel.
pub(crate) type Splits = AtomicU64;

/// The split bytes of a table entry.
#[inline(always)]
fn splits(s: &Splits) -> [u8; 8] {
    s.load(Ordering::Relaxed).to_le_bytes()
}

/// Collapses `bvh` into a `W`-wide tree whose leaves hold packs of `options.pack_width`
/// primitives. Primitive ids in the packs are `bvh.prim_indices` entries.
pub fn collapse<const W: usize>(
    bvh: &Bvh2,
    options: &CollapseOptions,
) -> Result<WideBvh<W>, CollapseError> {
    let mut out = WideBvh {
        nodes: Vec::new(),
        pack_width: options.pack_width.max(1),
        pack_prims: Vec::new(),
        bounds: bvh.bounds(),
    };
    collapse_into(bvh, options, &mut out)?;
    Ok(out)
}

/// [`collapse`] into `out`, reusing its buffers (a renderer that rebuilds every frame then
/// writes into memory it already has instead of fresh pages, which the kernel must clear
/// first). On error `out` is left empty.
pub fn collapse_into<const W: usize>(
    bvh: &Bvh2,
    options: &CollapseOptions,
    out: &mut WideBvh<W>,
) -> Result<(), CollapseError> {
    collapse_into_with(bvh, options, None, out, &mut CollapseScratch::default())
}

/// The buffers a parallel collapse emits its parts into (see `emit_in_parts`), kept for the
/// next collapse of a rebuilt tree: fresh ones are pages the kernel must clear first. Warm
/// BVH8 rebuilds of the 1M sphere's LBVH on two threads (Zen 5, alternated runs, medians of
/// 15): 48.8–51.0 ms with fresh buffers, 44.1–45.7 ms with these.
#[derive(Clone, Debug, Default)]
pub(crate) struct CollapseScratch<const W: usize> {
    parts: Vec<WideBvh<W>>,
}

impl<const W: usize> CollapseScratch<W> {
    /// Bytes of the buffers that the last collapse filled: their lengths, since their
    /// capacities are mostly untouched address space (each has room for the whole tree).
    pub(crate) fn held_bytes(&self) -> usize {
        self.parts
            .iter()
            .map(|b| {
                std::mem::size_of_val(b.nodes.as_slice())
                    + std::mem::size_of_val(b.pack_prims.as_slice())
            })
            .sum()
    }
}

/// A DP table that a builder solved while it built the binary tree ([`CollapseDp`]), for the
/// width and options it was solved with.
#[derive(Clone, Copy)]
pub(crate) struct SolvedTable<'a> {
    /// `W`, the wide node's slots.
    pub(crate) width: usize,
    /// The options it was solved with.
    pub(crate) options: CollapseOptions,
    /// One entry per binary node, by node index.
    pub(crate) table: &'a [Splits],
}

impl SolvedTable<'_> {
    /// Whether this table is the one [`solve`] would fill for `bvh`, `W` and `options`: the
    /// same width and cost model, and an entry per node (`unique_prims` is not part of the
    /// DP).
    fn fits<const W: usize>(&self, bvh: &Bvh2, options: &CollapseOptions) -> bool {
        let model = |o: &CollapseOptions| CollapseOptions {
            unique_prims: false,
            pack_width: o.pack_width.max(1),
            ..*o
        };
        self.width == W
            && model(&self.options) == model(options)
            && self.table.len() == bvh.nodes.len()
    }
}

/// [`collapse_into`], with the DP table `solved` when a builder made it for this tree (it is
/// used only when it [fits](SolvedTable::fits); otherwise the table is solved here).
pub(crate) fn collapse_into_with<const W: usize>(
    bvh: &Bvh2,
    options: &CollapseOptions,
    solved: Option<SolvedTable<'_>>,
    out: &mut WideBvh<W>,
    scratch: &mut CollapseScratch<W>,
) -> Result<(), CollapseError> {
    assert!((2..=8).contains(&W), "wide nodes have 2 to 8 slots");
    let p = options.pack_width.max(1);
    out.nodes.clear();
    out.pack_prims.clear();
    out.pack_width = p;
    out.bounds = bvh.bounds();
    if bvh.is_empty() {
        return Ok(());
    }
    let leaf_prims = bvh
        .nodes
        .par_iter()
        .with_min_len(1 << 14)
        .filter(|n| n.is_leaf())
        .map(|n| n.count as usize)
        .sum::<usize>();
    let packs_upper_bound = leaf_prims.div_ceil(p) + bvh.nodes.len();
    if packs_upper_bound >= ChildRef::MAX_PACKS as usize {
        return Err(CollapseError::TooLarge(packs_upper_bound));
    }
    // Each wide node stands for a distinct binary internal node (plus a few for oversized
    // leaves), so this capacity is rarely exceeded; unused capacity is only address space.
    crate::memory::reserve_huge(&mut out.nodes, bvh.nodes.len() / 2 + 16);
    // Leaves pack whole binary leaves, so at most one partial pack per binary leaf.
    crate::memory::reserve_huge(
        &mut out.pack_prims,
        leaf_prims + (p - 1) * bvh.nodes.len().div_ceil(2),
    );
    let own;
    let table: &[Splits] = match solved {
        Some(t) if t.fits::<W>(bvh, options) => t.table,
        _ => {
            own = solve::<W>(bvh, options);
            &own
        }
    };
    let root = &bvh.nodes[0];
    if splits(&table[0])[0] == 0 {
        // The whole tree is one leaf: a root node with one slot.
        let mut emit = Emitter::new(bvh, table, options, out, u32::MAX);
        emit.out.nodes.push(WideNode::EMPTY);
        let leaf = emit.leaf(0);
        emit.out.nodes[0].set_child(0, &root.bounds, leaf);
    } else if bvh.nodes.len() < SERIAL_BELOW || rayon::current_num_threads() == 1 {
        Emitter::new(bvh, table, options, out, u32::MAX).internal(0, 0);
    } else {
        emit_in_parts(bvh, table, options, out, scratch);
    }
    Ok(())
}

/// Wide nodes this many levels below the root start subtrees that are emitted as parallel
/// tasks: up to `W²` of them (64 for BVH8), enough to keep a few cores busy.
const PART_DEPTH: u32 = 2;

/// Emits a large tree in parts, in parallel, into the same layout as the serial emission:
/// the top [`PART_DEPTH`] levels of wide nodes first, into a small tree of their own; then
/// every subtree below them as a task of its own, into a few shared buffers; last, the pieces
/// are copied into `out` in parallel, each where the serial depth-first pre-order puts it,
/// their child references moved to match.
///
/// The emission walks the binary tree once more, a chain of dependent loads per wide node;
/// serially it took about as long as the parallel DP on two threads. The copy costs more
/// than it saves on one thread, which therefore emits serially; the layout is the same
/// either way.
fn emit_in_parts<const W: usize>(
    bvh: &Bvh2,
    table: &[Splits],
    options: &CollapseOptions,
    out: &mut WideBvh<W>,
    scratch: &mut CollapseScratch<W>,
) {
    let p = out.pack_width;
    let fresh = || WideBvh::<W> {
        nodes: Vec::new(),
        pack_width: p,
        pack_prims: Vec::new(),
        bounds: Aabb::EMPTY,
    };
    let mut top = fresh();
    let holes = {
        let mut emit = Emitter::new(bvh, table, options, &mut top, PART_DEPTH);
        emit.internal(0, 0);
        emit.holes
    };
    // The parts go into a few large buffers, one per rayon fold (two per thread), on huge
    // pages: a vector per part would be too small for a huge page and fault in 4 KiB pages (on
    // the 2-core EPYC, about 2 µs each). Each has room for about the whole wide tree (a wide
    // node stands for up to W − 1 binary internal nodes; a buffer that needs more grows).
    // Unused room is address space, not memory. They are the previous collapse's where there
    // are (`scratch`).
    let room_nodes = bvh.nodes.len() / (W - 1) + 64;
    let room_prims = bvh.prim_indices.len() + (p - 1) * bvh.nodes.len().div_ceil(2) + 64;
    let per_fold = holes.len().div_ceil(2 * rayon::current_num_threads());
    // Per fold: its buffer, and for each part in it the part's index and ranges there.
    type Ranges = (usize, std::ops::Range<usize>, std::ops::Range<usize>);
    let pool = std::sync::Mutex::new(std::mem::take(&mut scratch.parts));
    let folded: Vec<(WideBvh<W>, Vec<Ranges>)> = holes
        .par_iter()
        .enumerate()
        .with_min_len(per_fold)
        .fold(
            || {
                // A poisoned lock (a panic elsewhere) only loses the reuse.
                let old = pool.lock().ok().and_then(|mut p| p.pop());
                let mut buf = old.unwrap_or_else(fresh);
                buf.pack_width = p;
                crate::memory::reserve_huge(&mut buf.nodes, room_nodes);
                crate::memory::reserve_huge(&mut buf.pack_prims, room_prims);
                (buf, Vec::new())
            },
            |(mut buf, mut parts), (k, h)| {
                let (nodes, packs) = (buf.nodes.len(), buf.pack_count());
                Emitter::new(bvh, table, options, &mut buf, u32::MAX).internal(h.binary, 0);
                parts.push((k, nodes..buf.nodes.len(), packs..buf.pack_count()));
                (buf, parts)
            },
        )
        .collect();
    let mut spans = vec![Span::default(); holes.len()];
    let mut bufs = Vec::with_capacity(folded.len());
    for (buffer, (buf, parts)) in folded.into_iter().enumerate() {
        for (k, nodes, packs) in parts {
            spans[k] = Span {
                buffer,
                nodes,
                packs,
            };
        }
        bufs.push(buf);
    }
    // A hole's slot names its part as a node index past the top's own nodes.
    let top_nodes = top.nodes.len();
    for (k, h) in holes.iter().enumerate() {
        top.nodes[h.parent as usize].children[h.slot as usize] =
            ChildRef::node((top_nodes + k) as u32);
    }
    let layout = PartsLayout::new(&top, &spans);
    let chunk = 1 << 10;
    crate::memory::par_fill(
        &mut out.nodes,
        layout.nodes,
        chunk,
        || 0,
        |i, seg| {
            let (piece, j) = locate(&layout.node_pieces, i, seg);
            let mut node = match piece {
                Piece::Top(t) => top.nodes[t as usize],
                Piece::Part(k) => {
                    let span = &spans[k as usize];
                    bufs[span.buffer].nodes[span.nodes.start + j]
                }
            };
            for c in &mut node.children {
                if *c == ChildRef::EMPTY {
                    continue;
                }
                *c = match piece {
                    Piece::Top(_) if c.is_leaf() => {
                        let (first, count) = c.packs();
                        ChildRef::leaf(layout.top_pack_at[first], count as u32)
                    }
                    Piece::Top(_) if c.index() < top_nodes => {
                        ChildRef::node(layout.top_node_at[c.index()])
                    }
                    Piece::Top(_) => ChildRef::node(layout.part_node_at[c.index() - top_nodes]),
                    Piece::Part(k) if c.is_leaf() => {
                        let (first, count) = c.packs();
                        let first = first - spans[k as usize].packs.start;
                        ChildRef::leaf(first as u32 + layout.part_pack_at[k as usize], count as u32)
                    }
                    Piece::Part(k) => {
                        let index = c.index() - spans[k as usize].nodes.start;
                        ChildRef::node(index as u32 + layout.part_node_at[k as usize])
                    }
                };
            }
            node
        },
        |a, _| a,
    );
    crate::memory::par_fill(
        &mut out.pack_prims,
        layout.packs * p,
        chunk * 16,
        || 0,
        |i, seg| {
            let (piece, j) = locate(&layout.pack_pieces, i / p, seg);
            match piece {
                Piece::Top(t) => top.pack_prims[t as usize * p + i % p],
                Piece::Part(k) => {
                    let span = &spans[k as usize];
                    bufs[span.buffer].pack_prims[(span.packs.start + j) * p + i % p]
                }
            }
        },
        |a, _| a,
    );
    // Kept, filled, for the next collapse (see `CollapseScratch::held_bytes`).
    scratch.parts = bufs;
}

/// Where a stretch of the emitted layout comes from: one node or pack of the top tree, or a
/// whole part.
#[derive(Clone, Copy)]
enum Piece {
    Top(u32),
    Part(u32),
}

/// Where one part was emitted: its buffer, and its nodes and packs there.
#[derive(Clone, Debug, Default)]
struct Span {
    buffer: usize,
    nodes: std::ops::Range<usize>,
    packs: std::ops::Range<usize>,
}

/// The serial emission's order of the top tree's nodes and packs and of the parts: each
/// piece's first node and first pack.
struct PartsLayout {
    /// `(first node, piece)` in layout order.
    node_pieces: Vec<(usize, Piece)>,
    /// `(first pack, piece)` in layout order.
    pack_pieces: Vec<(usize, Piece)>,
    /// Where each of the top's nodes and packs goes.
    top_node_at: Vec<u32>,
    top_pack_at: Vec<u32>,
    /// Where each part's nodes and packs start.
    part_node_at: Vec<u32>,
    part_pack_at: Vec<u32>,
    /// Totals.
    nodes: usize,
    packs: usize,
}

impl PartsLayout {
    /// Replays the serial emission over the top tree: a wide node is placed, then its slots
    /// in order, each a leaf's packs, a part, or a node of the top placed the same way.
    fn new<const W: usize>(top: &WideBvh<W>, parts: &[Span]) -> Self {
        let mut layout = Self {
            node_pieces: Vec::new(),
            pack_pieces: Vec::new(),
            top_node_at: vec![0; top.nodes.len()],
            top_pack_at: vec![0; top.pack_count()],
            part_node_at: vec![0; parts.len()],
            part_pack_at: vec![0; parts.len()],
            nodes: 0,
            packs: 0,
        };
        layout.place(top, parts, 0);
        layout
            .node_pieces
            .push((layout.nodes, Piece::Top(u32::MAX)));
        layout
            .pack_pieces
            .push((layout.packs, Piece::Top(u32::MAX)));
        layout
    }

    fn place<const W: usize>(&mut self, top: &WideBvh<W>, parts: &[Span], t: usize) {
        self.top_node_at[t] = self.nodes as u32;
        self.node_pieces.push((self.nodes, Piece::Top(t as u32)));
        self.nodes += 1;
        for &c in &top.nodes[t].children {
            if c == ChildRef::EMPTY {
                continue;
            }
            if c.is_leaf() {
                let (first, count) = c.packs();
                for f in first..first + count {
                    self.top_pack_at[f] = self.packs as u32;
                    self.pack_pieces.push((self.packs, Piece::Top(f as u32)));
                    self.packs += 1;
                }
            } else if c.index() < top.nodes.len() {
                self.place(top, parts, c.index());
            } else {
                let k = c.index() - top.nodes.len();
                self.part_node_at[k] = self.nodes as u32;
                self.part_pack_at[k] = self.packs as u32;
                self.node_pieces.push((self.nodes, Piece::Part(k as u32)));
                self.pack_pieces.push((self.packs, Piece::Part(k as u32)));
                self.nodes += parts[k].nodes.len();
                self.packs += parts[k].packs.len();
            }
        }
    }
}

/// The piece that holds entry `i` of the layout (`pieces` sorted by first entry, ending with
/// the total) and `i`'s place in it. `seg` caches the last piece found: a chunk's entries
/// run through the pieces in order.
#[inline]
fn locate(pieces: &[(usize, Piece)], i: usize, seg: &mut usize) -> (Piece, usize) {
    if !(pieces[*seg].0 <= i && i < pieces[*seg + 1].0) {
        *seg = pieces.partition_point(|&(s, _)| s <= i) - 1;
    }
    (pieces[*seg].1, i - pieces[*seg].0)
}

/// Fills the DP table bottom-up, subtrees in parallel near the root (the binary layout does
/// not promise where a subtree's nodes are, so each node's entry is stored by its own task).
pub(crate) fn solve<const W: usize>(bvh: &Bvh2, o: &CollapseOptions) -> Vec<Splits> {
    // Zeroed in parallel: the table is fresh memory, which the kernel clears page by page
    // in whichever thread first writes it.
    let mut table: Vec<Splits> = Vec::new();
    crate::memory::par_fill(
        &mut table,
        bvh.nodes.len(),
        1 << 14,
        || (),
        |_, _| AtomicU64::new(0),
        |_, _| (),
    );
    let solver = Solver::<W> {
        nodes: &bvh.nodes,
        dp: Dp::new(o),
        table: &table,
    };
    solver.node(0, 0);
    table
}

/// Subtrees this many levels below the root (and above) solve their two children as parallel
/// tasks: up to 2^12 tasks, plenty for any core count, each cheap to spawn.
const PARALLEL_DEPTH: u32 = 12;

/// Trees of fewer binary nodes are solved by one task: for the small trees inside clusters
/// (tens of nodes, thousands of trees collapsed in parallel) a task per node costs more than
/// the node.
const SERIAL_BELOW: usize = 1 << 12;

/// The DP over one tree.
struct Solver<'a, const W: usize> {
    nodes: &'a [Bvh2Node],
    dp: Dp<W>,
    table: &'a [Splits],
}

impl<const W: usize> Solver<'_, W> {
    /// Solves the subtree of binary node `i` (at `depth`), storing its entries.
    fn node(&self, i: u32, depth: u32) -> Solved<W> {
        let n = &self.nodes[i as usize];
        let area = n.bounds.half_area();
        if n.is_leaf() {
            // Its entry stays 0: a leaf.
            return self.dp.leaf(area, n.count);
        }
        // The children (one line) are wanted now; ask for the grandchildren's lines too, which
        // arrive while the left subtree is solved (the walk is latency-bound otherwise).
        for c in &self.nodes[n.first as usize..n.first as usize + 2] {
            if !c.is_leaf()
                && let Some(g) = self.nodes.get(c.first as usize)
            {
                envoy_math::prefetch(g);
            }
        }
        let (ls, rs) = if depth < PARALLEL_DEPTH && self.nodes.len() >= SERIAL_BELOW {
            rayon::join(
                || self.node(n.first, depth + 1),
                || self.node(n.first + 1, depth + 1),
            )
        } else {
            (
                self.node(n.first, depth + 1),
                self.node(n.first + 1, depth + 1),
            )
        };
        let (solved, split) = self.dp.internal(area, &ls, &rs);
        self.table[i as usize].store(split, Ordering::Relaxed);
        solved
    }
}

/// The DP's step at one binary node, from its children's answers. [`solve`] takes it at every
/// node of a finished tree; a builder that closes its nodes bottom-up can take it as it goes
/// (the LBVH's top-down scan, [`crate::build::LbvhTree::TopDown`]), so that the collapse
/// needs no walk of its own over the binary tree ([`SolvedTable`]). That walk, not the DP's
/// arithmetic, was the cost: with the 28-term loop replaced by the 7-term one, `solve` on the
/// 1M sphere's LBVH took the same 22 ms (one thread, Zen 5).
pub(crate) trait CollapseDp: Sync {
    /// A solved subtree, as its parent needs it.
    type Solved: Copy + Send + Sync;
    /// False for [`NoDp`]: nothing to compute or store.
    const ACTIVE: bool;
    /// A binary leaf of `count` primitives whose box has half-area `area` (its table entry
    /// is 0).
    fn leaf(&self, area: f32, count: u32) -> Self::Solved;
    /// An internal node whose box has half-area `area`, over `left` and `right`: the node's
    /// answer and its table entry.
    fn internal(&self, area: f32, left: &Self::Solved, right: &Self::Solved)
    -> (Self::Solved, u64);
}

/// No collapse DP, for binary trees that are not collapsed as they are built.
pub(crate) struct NoDp;

impl CollapseDp for NoDp {
    type Solved = ();
    const ACTIVE: bool = false;
    #[inline(always)]
    fn leaf(&self, _: f32, _: u32) {}
    #[inline(always)]
    fn internal(&self, _: f32, _: &(), _: &()) -> ((), u64) {
        ((), 0)
    }
}

/// The collapse DP into `W`-wide nodes under one cost model.
#[derive(Clone, Copy)]
pub(crate) struct Dp<const W: usize> {
    o: CollapseOptions,
    /// Primitives per pack.
    p: u32,
    /// The largest leaf, in primitives.
    max_leaf_prims: u32,
}

impl<const W: usize> Dp<W> {
    /// The DP for `o`.
    pub(crate) fn new(o: &CollapseOptions) -> Self {
        let p = o.pack_width.max(1) as u32;
        Self {
            o: *o,
            p,
            max_leaf_prims: o.max_leaf_packs.clamp(1, ChildRef::MAX_LEAF_PACKS) * p,
        }
    }
}

impl<const W: usize> CollapseDp for Dp<W> {
    type Solved = Solved<W>;
    const ACTIVE: bool = true;

    #[inline(always)]
    fn leaf(&self, area: f32, count: u32) -> Solved<W> {
        let packs = count.div_ceil(self.p);
        Solved {
            cost: [area * self.o.pack_cost * packs as f32; W],
            prims: count,
            leaves: 1,
        }
    }

    #[inline(always)]
    fn internal(&self, area: f32, ls: &Solved<W>, rs: &Solved<W>) -> (Solved<W>, u64) {
        let o = &self.o;
        let (l, r) = (&ls.cost, &rs.cost);
        let prims = ls.prims + rs.prims;
        // dist(n, j) for j = 2..=W, all 28 terms (for W = 8) in fixed loops with no branch
        // on the data. Costs are positive, so their bit patterns order as integers; each
        // term carries its `k` in the 3 low mantissa bits (a relative change below 2^-20) and
        // one integer `min` keeps both the best cost and its `k` (the smaller `k` on a tie).
        // A child's costs stay flat beyond its leaf count, so terms past it only tie.
        let (ll, lr) = (ls.leaves as usize, rs.leaves as usize);
        let mut best = [u32::MAX; W];
        if ll == 1 {
            // A binary leaf on the left: its costs are all equal and the right's do not grow
            // with more slots, so `k = 1` gives the least term for every `j` (and wins ties):
            // the same answer as the full loop with 7 of its 28 terms.
            for j in 1..W {
                best[j] = ((l[0] + r[j - 1]).to_bits() & !7) | 1;
            }
        } else if lr == 1 {
            // A binary leaf on the right: a term depends on `k` alone (the right's costs are
            // all equal), so each `j` adds one term, `k = j`, to the best of `j − 1`.
            let r0 = r[0];
            let mut b = u32::MAX;
            for j in 1..W {
                b = b.min(((l[j - 1] + r0).to_bits() & !7) | j as u32);
                best[j] = b;
            }
        } else {
            for k in 1..W {
                let lk = l[k - 1];
                for j in k..W {
                    // `j + 1` slots: `k` for the left child, `j + 1 − k` for the right.
                    let c = ((lk + r[j - k]).to_bits() & !7) | k as u32;
                    best[j] = best[j].min(c);
                }
            }
        }
        let leaf = if prims <= self.max_leaf_prims {
            area * o.pack_cost * prims.div_ceil(self.p) as f32
        } else {
            f32::INFINITY
        };
        // cost(n, 1): a leaf (its `k` is 0, so it wins a tie) or a wide node over the best
        // cover with W slots; cost(n, i ≥ 2): the best with fewer slots (its `k` cleared to 0:
        // "fewer slots do as well", which also wins a tie) or dist(n, i). The same integer
        // `min`s, so the whole step has no branch on the data.
        let internal = area * o.node_cost + f32::from_bits(best[W - 1] & !7);
        let mut enc = [0u32; W];
        enc[0] = (leaf.to_bits() & !7).min((internal.to_bits() & !7) | (best[W - 1] & 7));
        for i in 1..W {
            enc[i] = (enc[i - 1] & !7).min(best[i]);
        }
        let cost: [f32; W] = std::array::from_fn(|i| f32::from_bits(enc[i] & !7));
        let mut split = [0u8; 8];
        for (s, e) in split.iter_mut().zip(enc) {
            *s = (e & 7) as u8;
        }
        let solved = Solved {
            cost,
            prims,
            leaves: (ll + lr).min(W) as u32,
        };
        (solved, u64::from_le_bytes(split))
    }
}

/// A solved subtree, as its parent needs it.
#[derive(Clone, Copy)]
pub(crate) struct Solved<const W: usize> {
    /// `cost(n, 1..=W)`.
    cost: [f32; W],
    /// Primitives below it.
    prims: u32,
    /// Its binary leaves, counted up to `W` (more slots than leaves never help).
    leaves: u32,
}

/// Writes the wide tree chosen by the table, nodes in depth-first pre-order so a subtree's
/// nodes and packs are contiguous.
struct Emitter<'a, const W: usize> {
    bvh: &'a Bvh2,
    table: &'a [Splits],
    p: usize,
    /// [`CollapseOptions::unique_prims`].
    unique: bool,
    out: &'a mut WideBvh<W>,
    /// Scratch: the primitives of the leaf being emitted.
    prims: Vec<u32>,
    /// Scratch: the binary nodes still to visit below that leaf.
    walk: Vec<u32>,
    /// Depth of the wide nodes that are left out, as [`Hole`]s (`u32::MAX`: none).
    hole_depth: u32,
    /// The wide subtrees left out, in the order met.
    holes: Vec<Hole>,
}

/// A wide subtree left to be emitted apart: slot `slot` of wide node `parent` will refer to
/// the wide node made for binary node `binary` (its box is already in place).
struct Hole {
    parent: u32,
    slot: u32,
    binary: u32,
}

impl<'a, const W: usize> Emitter<'a, W> {
    /// An emitter into `out` that leaves the wide nodes at `hole_depth` below its first node
    /// out, as holes.
    fn new(
        bvh: &'a Bvh2,
        table: &'a [Splits],
        options: &CollapseOptions,
        out: &'a mut WideBvh<W>,
        hole_depth: u32,
    ) -> Self {
        Self {
            bvh,
            table,
            p: options.pack_width.max(1),
            unique: options.unique_prims,
            out,
            prims: Vec::new(),
            walk: Vec::new(),
            hole_depth,
            holes: Vec::new(),
        }
    }

    /// Emits binary node `n` as a wide node `depth` levels below the first one emitted (its
    /// table says internal); returns its index.
    fn internal(&mut self, n: u32, depth: u32) -> u32 {
        let node = &self.bvh.nodes[n as usize];
        let k = splits(&self.table[n as usize])[0] as usize;
        // At most W slots; an array, since this runs once per wide node.
        let (mut slots, mut used) = ([0u32; W], 0);
        self.gather(node.first, k, &mut slots, &mut used);
        self.gather(node.first + 1, W - k, &mut slots, &mut used);
        let index = self.out.nodes.len() as u32;
        self.out.nodes.push(WideNode::EMPTY);
        for (s, &c) in slots[..used].iter().enumerate() {
            let child = &self.bvh.nodes[c as usize];
            let r = if splits(&self.table[c as usize])[0] == 0 {
                self.leaf(c)
            } else if depth + 1 >= self.hole_depth {
                self.holes.push(Hole {
                    parent: index,
                    slot: s as u32,
                    binary: c,
                });
                ChildRef::EMPTY
            } else {
                ChildRef::node(self.internal(c, depth + 1))
            };
            self.out.nodes[index as usize].set_child(s, &child.bounds, r);
        }
        index
    }

    /// The binary nodes that fill `m` slots for subtree `n`, per the table.
    /// Appended to `slots[..*used]`.
    fn gather(&self, n: u32, mut m: usize, slots: &mut [u32; W], used: &mut usize) {
        let split = splits(&self.table[n as usize]);
        while m > 1 && split[m - 1] == 0 {
            m -= 1;
        }
        if m == 1 {
            slots[*used] = n;
            *used += 1;
        } else {
            let k = split[m - 1] as usize;
            let first = self.bvh.nodes[n as usize].first;
            self.gather(first, k, slots, used);
            self.gather(first + 1, m - k, slots, used);
        }
    }

    /// Emits every primitive below binary node `n` as one leaf (or, past the leaf-size limit,
    /// as a subtree of wide nodes over chunks of the leaf).
    ///
    /// A primitive that a spatial-split builder referenced from several of the binary leaves
    /// merged here is packed once (its first reference kept): the wide leaf's box holds all
    /// those parts, so one test covers them. A single binary leaf never repeats a primitive.
    fn leaf(&mut self, n: u32) -> ChildRef {
        let top = &self.bvh.nodes[n as usize];
        if top.is_leaf() {
            // The common case, one binary leaf: its primitives are packed straight from the
            // binary tree's list, with no walk and no copy.
            let range = top.first as usize..(top.first + top.count) as usize;
            let bounds = top.bounds;
            let (first, packs) = push_packs(
                &mut self.out.pack_prims,
                &self.bvh.prim_indices[range],
                self.p,
            );
            return self.pack_run(first, packs, &bounds);
        }
        self.prims.clear();
        self.walk.clear();
        self.walk.push(n);
        while let Some(i) = self.walk.pop() {
            let node = &self.bvh.nodes[i as usize];
            if node.is_leaf() {
                let range = node.first as usize..(node.first + node.count) as usize;
                self.prims.extend_from_slice(&self.bvh.prim_indices[range]);
            } else {
                self.walk.push(node.first + 1);
                self.walk.push(node.first);
            }
        }
        if !self.unique {
            // Merged leaves are at most `max_leaf_packs · P` primitives: quadratic is cheap.
            let mut kept = 0;
            for i in 0..self.prims.len() {
                let id = self.prims[i];
                if !self.prims[..kept].contains(&id) {
                    self.prims[kept] = id;
                    kept += 1;
                }
            }
            self.prims.truncate(kept);
        }
        let (first, packs) = push_packs(&mut self.out.pack_prims, &self.prims, self.p);
        let bounds = top.bounds;
        self.pack_run(first, packs, &bounds)
    }

    /// A reference to packs `first..first + count`: a leaf when they fit in one, else a wide
    /// node (or a tree of them) over leaves of at most [`ChildRef::MAX_LEAF_PACKS`] packs, all
    /// with box `bounds`.
    fn pack_run(&mut self, first: u32, count: u32, bounds: &Aabb) -> ChildRef {
        if count <= ChildRef::MAX_LEAF_PACKS {
            return ChildRef::leaf(first, count);
        }
        let index = self.out.nodes.len();
        self.out.nodes.push(WideNode::EMPTY);
        let per_slot = count.div_ceil(W as u32);
        let mut start = first;
        let mut s = 0;
        while start < first + count {
            let n = per_slot.min(first + count - start);
            let r = self.pack_run(start, n, bounds);
            self.out.nodes[index].set_child(s, bounds, r);
            start += n;
            s += 1;
        }
        ChildRef::node(index as u32)
    }
}

/// Appends `prims` to `pack_prims` as packs of `p` ids, the last padded with `u32::MAX`;
/// returns the first new pack and the number of packs.
#[inline]
fn push_packs(pack_prims: &mut Vec<u32>, prims: &[u32], p: usize) -> (u32, u32) {
    let first = (pack_prims.len() / p) as u32;
    for chunk in prims.chunks(p) {
        pack_prims.extend_from_slice(chunk);
        pack_prims.extend(std::iter::repeat_n(u32::MAX, p - chunk.len()));
    }
    (first, prims.len().div_ceil(p) as u32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::test_support::random_boxes;
    use crate::build::{BuildOptions, Builder, build_bvh2};

    fn check<const W: usize>(boxes: &[Aabb], opts: &BuildOptions, co: &CollapseOptions) {
        let bvh = build_bvh2(boxes, opts);
        let wide = collapse::<W>(&bvh, co).unwrap();
        let hittable = boxes.iter().filter(|b| b.is_valid()).count();
        let mut ids: Vec<u32> = wide
            .pack_prims
            .iter()
            .copied()
            .filter(|&p| p != u32::MAX)
            .collect();
        if opts.builder.splits_primitives() {
            wide.validate_clipped(Some(boxes)).unwrap();
            // Every primitive packed at least once, and no more often than the binary tree
            // references it.
            assert!(ids.len() <= bvh.prim_indices.len());
            ids.sort_unstable();
            ids.dedup();
        } else {
            wide.validate(Some(boxes)).unwrap();
        }
        assert_eq!(ids.len(), hittable);
    }

    #[test]
    fn one_and_two_threads_collapse_alike() {
        // The DP runs subtrees as parallel tasks near the root; the tree must not depend on it.
        let boxes = random_boxes(60_000, 5);
        let bvh = build_bvh2(&boxes, &BuildOptions::with_builder(Builder::Binned));
        let co = CollapseOptions::for_pack_width(4);
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| collapse::<8>(&bvh, &co).unwrap())
        };
        let (a, b) = (run(1), run(2));
        assert_eq!(a.nodes, b.nodes);
        assert_eq!(a.pack_prims, b.pack_prims);
        a.validate(Some(&boxes)).unwrap();
    }

    #[test]
    fn collapsed_trees_are_valid_for_every_builder_and_width() {
        for n in [0, 1, 2, 3, 7, 9, 100, 2000] {
            let boxes = random_boxes(n, 7);
            for &b in Builder::ALL {
                for leaf in [1, 4, 8] {
                    let opts = BuildOptions {
                        max_leaf_size: leaf,
                        ..BuildOptions::with_builder(b)
                    };
                    for pw in [1, 4, 8] {
                        let co = CollapseOptions::for_pack_width(pw);
                        check::<8>(&boxes, &opts, &co);
                        check::<4>(&boxes, &opts, &co);
                        check::<2>(&boxes, &opts, &co);
                    }
                }
            }
        }
    }

    #[test]
    fn unique_prims_skips_only_a_check_that_finds_nothing() {
        // Without spatial splits no primitive repeats, so skipping the duplicate check must
        // give the very same wide tree.
        let boxes = random_boxes(20_000, 11);
        for &b in Builder::ALL.iter().filter(|b| !b.splits_primitives()) {
            let bvh = build_bvh2(&boxes, &BuildOptions::with_builder(b));
            let checked = CollapseOptions::for_pack_width(4);
            let trusted = CollapseOptions {
                unique_prims: true,
                ..checked
            };
            let (a, t) = (
                collapse::<8>(&bvh, &checked).unwrap(),
                collapse::<8>(&bvh, &trusted).unwrap(),
            );
            assert_eq!(a.nodes, t.nodes, "{b:?}");
            assert_eq!(a.pack_prims, t.pack_prims, "{b:?}");
        }
    }

    #[test]
    fn oversized_binary_leaves_become_subtrees() {
        // max_depth 1: the whole tree is one leaf of 5000 primitives (1250 packs of 4).
        let boxes = random_boxes(5000, 3);
        let opts = BuildOptions {
            max_depth: 1,
            max_leaf_size: 10_000,
            ..BuildOptions::default()
        };
        let co = CollapseOptions::for_pack_width(4);
        check::<8>(&boxes, &opts, &co);
        check::<4>(&boxes, &opts, &co);
    }

    #[test]
    fn emission_in_parts_lays_out_the_serial_tree() {
        let pool = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
        };
        let (serial, parallel) = (pool(1), pool(3));
        let mut cases: Vec<(Vec<Aabb>, BuildOptions)> =
            [Builder::Lbvh, Builder::Binned, Builder::Sbvh]
                .into_iter()
                .map(|b| (random_boxes(40_000, 5), BuildOptions::with_builder(b)))
                .collect();
        // Leaves of about 50 primitives, some too large for one wide leaf of 4-wide packs, so
        // they become small subtrees of wide nodes.
        let big_leaves = BuildOptions {
            max_depth: 13,
            max_leaf_size: 10_000,
            ..BuildOptions::default()
        };
        cases.push((random_boxes(400_000, 6), big_leaves));
        for (boxes, opts) in &cases {
            let bvh = build_bvh2(boxes, opts);
            assert!(bvh.nodes.len() >= SERIAL_BELOW, "{:?}", opts.builder);
            if opts.max_depth == 13 {
                let wide_leaf = ChildRef::MAX_LEAF_PACKS * 4;
                assert!(bvh.nodes.iter().any(|n| n.is_leaf() && n.count > wide_leaf));
            }
            for co in [
                CollapseOptions::for_pack_width(4),
                CollapseOptions {
                    max_leaf_packs: 1,
                    unique_prims: !opts.builder.splits_primitives(),
                    ..CollapseOptions::for_pack_width(8)
                },
            ] {
                fn same_on_both<const W: usize>(
                    pools: [&rayon::ThreadPool; 2],
                    bvh: &Bvh2,
                    co: &CollapseOptions,
                ) -> WideBvh<W> {
                    let [a, b] = pools.map(|p| p.install(|| collapse::<W>(bvh, co)).unwrap());
                    assert!(a.nodes == b.nodes && a.pack_prims == b.pack_prims);
                    b
                }
                same_on_both::<8>([&serial, &parallel], &bvh, &co);
                let b = same_on_both::<4>([&serial, &parallel], &bvh, &co);
                if opts.builder.splits_primitives() {
                    b.validate_clipped(Some(boxes)).unwrap();
                } else {
                    b.validate(Some(boxes)).unwrap();
                }
            }
        }
    }

    /// The textbook recurrence of the module docs, in f64 with branches: `cost(n, 1..=W)`.
    fn reference_costs<const W: usize>(bvh: &Bvh2, n: usize, o: &CollapseOptions) -> Vec<f64> {
        let node = &bvh.nodes[n];
        let area = node.bounds.half_area() as f64;
        let p = o.pack_width as u32;
        let packs = |prims: u32| prims.div_ceil(p) as f64;
        fn prims(bvh: &Bvh2, n: usize) -> u32 {
            let node = &bvh.nodes[n];
            if node.is_leaf() {
                node.count
            } else {
                prims(bvh, node.first as usize) + prims(bvh, node.first as usize + 1)
            }
        }
        if node.is_leaf() {
            return vec![area * o.pack_cost as f64 * packs(node.count); W];
        }
        let l = reference_costs::<W>(bvh, node.first as usize, o);
        let r = reference_costs::<W>(bvh, node.first as usize + 1, o);
        let dist = |j: usize| {
            (1..j)
                .map(|k| l[k - 1] + r[j - k - 1])
                .fold(f64::INFINITY, f64::min)
        };
        let count = prims(bvh, n);
        let leaf = if count <= o.max_leaf_packs * p {
            area * o.pack_cost as f64 * packs(count)
        } else {
            f64::INFINITY
        };
        let mut cost = vec![leaf.min(area * o.node_cost as f64 + dist(W))];
        for i in 2..=W {
            cost.push(cost[i - 2].min(dist(i)));
        }
        cost
    }

    /// The collapse's cost model evaluated on the wide tree it emitted.
    fn model_cost<const W: usize>(wide: &WideBvh<W>, o: &CollapseOptions) -> f64 {
        fn node<const W: usize>(
            wide: &WideBvh<W>,
            i: usize,
            area: f64,
            o: &CollapseOptions,
        ) -> f64 {
            let n = &wide.nodes[i];
            let mut sum = area * o.node_cost as f64;
            for s in 0..W {
                let c = n.children[s];
                if c == ChildRef::EMPTY {
                    continue;
                }
                let a = n.child_bounds(s).half_area() as f64;
                sum += if c.is_leaf() {
                    a * o.pack_cost as f64 * c.packs().1 as f64
                } else {
                    node(wide, c.index(), a, o)
                };
            }
            sum
        }
        node(wide, 0, wide.bounds.half_area() as f64, o)
    }

    #[test]
    fn the_branch_free_dp_reaches_the_recurrences_optimum() {
        // Leaves of at most 4 packs (so no oversized-leaf subtrees, which the model does not
        // price), random boxes, every builder's tree shape.
        for (seed, n) in [(3, 40), (4, 700), (5, 3000)] {
            let boxes = random_boxes(n, seed);
            for builder in [Builder::Binned, Builder::Lbvh, Builder::Ploc] {
                let opts = BuildOptions {
                    max_leaf_size: 8,
                    ..BuildOptions::with_builder(builder)
                };
                let bvh = build_bvh2(&boxes, &opts);
                let co = CollapseOptions::for_pack_width(4);
                let want = reference_costs::<8>(&bvh, 0, &co)[0];
                let got = model_cost(&collapse::<8>(&bvh, &co).unwrap(), &co);
                assert!(
                    (got - want).abs() <= 1e-4 * want,
                    "{builder} n={n}: {got} vs {want}"
                );
                let want = reference_costs::<4>(&bvh, 0, &co)[0];
                let got = model_cost(&collapse::<4>(&bvh, &co).unwrap(), &co);
                assert!(
                    (got - want).abs() <= 1e-4 * want,
                    "{builder} n={n} W=4: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn wide_trees_cost_no_more_nodes_than_needed() {
        let boxes = random_boxes(10_000, 11);
        let bvh = build_bvh2(&boxes, &BuildOptions::default());
        let wide = collapse::<8>(&bvh, &CollapseOptions::for_pack_width(4)).unwrap();
        let s = wide.stats();
        // A full 8-ary tree has about n/(8·leaf) nodes; the collapse must be far below the
        // binary node count and use most slots.
        assert!(s.nodes * 4 < bvh.nodes.len(), "{s:?}");
        assert!(s.mean_children > 4.0, "{s:?}");
    }
}
