//! Spatial-split BVH builder (`--builder sbvh`), after Stich, Friedrich & Dietrich, "Spatial
//! Splits in Bounding Volume Hierarchies" (HPG 2009).
//!
//! An object-split BVH puts every primitive in exactly one leaf, so long or large triangles
//! (the walls and floors of architectural scenes) make sibling boxes overlap, and a ray must
//! visit both. A *spatial split* instead cuts the node's space with a plane and lets a
//! primitive that crosses the plane be *referenced* from both sides, each reference bounded by
//! the part of the triangle on its side (the triangle is clipped against the plane). The tree
//! then stores some triangles more than once (`Bvh2::prim_indices` holds duplicates), in
//! exchange for tighter, non-overlapping boxes.
//!
//! At every node, over the node's references (each a primitive id and a box that holds its
//! part of the primitive):
//! 1. **Object split**: binned SAH over the references' box centres, 32 bins per axis.
//! 2. If the two children of the best object split overlap by more than `α` times the root's
//!    surface area (`λ / SA(root) > α`, the paper's criterion; [`SbvhOptions::alpha`]), try a
//!    **spatial split**: 16 equal slabs per axis over the node's box; every reference is
//!    clipped into each slab it spans ("chopped binning"), each slab keeps the box of the parts
//!    in it and counts the references that enter and exit in it. A sweep over the 15 planes
//!    scores `SA(L)·⌈enter(L)/P⌉ + SA(R)·⌈exit(R)/P⌉` (`P` the [`SahCost`]'s pack width, 1 by
//!    default).
//! 3. The cheaper of the two (or a leaf, when that is cheaper still and small enough) wins.
//!    Applying a spatial split, each reference crossing the plane is either clipped into two or,
//!    where that is cheaper by the SAH, **unsplit**: moved whole to one side (the paper's
//!    reference unsplitting, `C_1 = SA(L ∪ B)·N_L + SA(R)·(N_R − 1)` and its mirror against
//!    `C_split = SA(L)·N_L + SA(R)·N_R`, each count `N` taken as `⌈N/P⌉`).
//!
//! **Memory budget.** Without a limit, spatial splits can multiply the references. The root
//! gets a budget of `(max_duplication − 1)·n` extra references ([`SbvhOptions`]); a spatial
//! split may only use as many as its node has left, and the rest is handed down to the two
//! children in proportion to their sizes. The budget is thereby split deterministically, never
//! shared through a global counter, so the tree is the same for any thread count.
//!
//! **Clipping.** A reference's new boxes are the boxes of the triangle's parts on either side of
//! the plane, intersected with the reference's own box and the plane's half-space: each holds
//! the part of the triangle it stands for and lies inside the triangle's box. The points where
//! edges cross the plane are computed in `f32` and padded outward by a few ulps (then clamped
//! into the reference's box), so rounding can never make a box miss a sliver of its part. When
//! the builder is given only boxes (no triangles, e.g. [`super::build_bvh2`]), it splits the
//! boxes themselves, which is conservative and still valid.
//!
//! **Parallelism.** Large nodes bin and partition their references in parallel chunks (bins
//! merge exactly: min/max and integer counts), and the two children of a large node are built
//! as separate rayon tasks. Each task returns its subtree as a `Part`; one final pass lays
//! them out in the flat [`Bvh2`] layout. Leaves reference the same triangle at most once each
//! (a node holds at most one reference per primitive), but a triangle can sit in several
//! leaves; hits still report the caller's triangle id.
//!
//! **Measured** (one thread, 2-core EPYC, `envoy-bench --rays none --peers envoy-sbvh`): most
//! of a build is clipping (`perf`: `clip_triangle` 70%, the spatial binning around it 13%, on
//! sponza). One copy of the clip per axis, so that its coordinate accesses are to known fields,
//! took sponza from 520 / 528 to 402 / 397 ms and the bunny from 714 / 705 to 534 / 539 ms
//! (two alternating runs), with the same trees' SAH costs. The chopped binning written out
//! per axis too, so that the clip inlines with its axis known (`chop`): sponza 410 / 411 →
//! 379 / 379 ms, the bunny 556 → 511–514 ms. Later, with the small nodes built by `binned`
//! (below), the clip and the slabs' boxes moved into SSE lanes (`SimdBox`: a union is two
//! `minps`) and each reference's slabs found by arithmetic instead of two binary searches
//! (`slab_span`): whole BVH8 builds, one thread, sponza 132 → 96–106 → 85–87 ms and the
//! bunny 126 → 131 → 89–90 ms (timing example, then `envoy-bench --rays none`: sponza 86.9
//! ms against Embree HIGH's 107.1, the bunny 90.0 against 130.5), the same trees.
//!
//! **Where spatial splits are tried** ([`SbvhOptions::min_refs`]). The paper tries them at
//! every node that passes the overlap test, and the chopped binning then dominated even on
//! the bunny, where they are almost never chosen. Trying them only at nodes of at least `m`
//! references (one thread, 5·10^5 rays, one run each; build ms, SAH cost, Mrays/s closest hit
//! on primary / incoherent rays):
//!
//! | `m` | sponza build | SAH | primary | incoherent | bunny build | SAH | primary |
//! |---:|---:|---:|---:|---:|---:|---:|---:|
//! | 0 | 368 | 56.38 | 20.21 | 4.37 | 496 | 31.22 | 16.48 |
//! | 16 | 306 | 56.42 | 20.02 | 4.29 | 287 | 31.22 | 16.61 |
//! | 64 | 231 | 56.51 | 20.29 | 4.30 | 201 | 31.22 | 16.57 |
//! | 256 | 175 | 56.82 | 20.24 | 4.33 | 161 | 31.22 | 16.58 |
//! | 1024 | 126 | 57.56 | 20.05 | 4.38 | 128 | 31.23 | 16.61 |
//!
//! The trace rates stay within the run-to-run noise throughout; the SAH cost rises slowly.
//! The default, 256, keeps it within 1% of trying everywhere at under half the build time.
//!
//! A second test comes from Embree's spatial-split builder ([`SbvhOptions::node_overlap`]):
//! the object split's children must also overlap by at least a tenth of the *node's* area.
//! Measured with the changes below in place (`envoy-bench --rays primary,incoherent --count
//! 500000 --threads 1`, two runs each): sponza 86.5 / 86.9 → 84.3 / 81.7 ms at SAH 56.68 →
//! 56.44, the bunny 90.0 / 88.7 → 75.4 / 74.0 ms at 31.25 → 31.27, trace rates within the
//! runs' noise (sponza primary 19.93 / 20.12 → 20.07 / 20.30 Mrays/s). A fifth instead of a
//! tenth was faster still (72 and 54–59 ms) at SAH 56.83 and 31.31.
//!
//! **`α`.** The paper recommends `α = 10⁻⁵`. On a finely tessellated mesh that lets spatial
//! splits be tried at nearly every node above `min_refs`: on the 3.5M-triangle dragon, 15039
//! nodes chopped 44.7M references (each triangle chopped at 13 levels), and only 1343 of them
//! chose a spatial split. Its nodes of a few hundred triangles have a few 10⁻⁵ of the root's
//! area, while those of sponza or the bunny, with 20–50× fewer triangles, have far more.
//! `α = 10⁻⁴` (whole build, one thread, three alternating builds each, medians): the 3.5M
//! dragon 15039 → 4051 nodes tried, 44.7M → 39.3M references chopped, 5155 → 4549 ms, SAH
//! 53.674 → 53.708; sponza (56.438), the bunny (31.273) and the sphere (47.274) the same SAH
//! cost to three decimals, the 871K dragon 47.923 → 47.927. (`3·10⁻⁴`: the 3.5M dragon 4669
//! ms at SAH 53.768.)
//!
//! **Which axes are chopped.** Only two: the node's longest axis and the axis of its best
//! object split (one when they agree). Measured against chopping all three (`envoy-bench
//! --rays primary,incoherent --count 500000 --threads 1`, two alternating runs each): sponza
//! 81 / 80 → 59 / 59 ms, the bunny 71 / 73 → 52 / 55 ms, the 1M-triangle sphere 889 / 972 →
//! 713 / 742 ms, with the *same* SAH costs to two decimals (56.44, 31.27, 47.27) and trace
//! rates within the noise. The longest axis alone was faster again (sponza 50–55 ms, sphere
//! 654–679 ms) but cost sponza 1% of SAH (56.98).
//!
//! Below `min_refs` (or once a node's duplicate budget is spent) no node can try a spatial
//! split any more, so the rest of the subtree is handed to the `binned` builder's serial
//! recursion (`Builder::object_splits_only`), whose object splits are several times cheaper
//! than this module's general ones: a whole `TriangleBvh` build into BVH8, one thread, sponza
//! 170 → 132 ms and the bunny 163 → 126 ms (one run each), SAH costs within ±0.5%.

use super::BuildOptions;
use super::binned;
use super::simd_box::{F4, SimdBox};
use crate::TriangleMesh;
use crate::bvh::{Bvh2, Bvh2Node, SahCost};
use envoy_math::{Aabb, Float, Lane, Vec3};
use rayon::prelude::*;

/// Object-split bins per axis.
const OBJECT_BINS: usize = 32;
/// Spatial-split slabs per axis (each reference is clipped once per slab boundary it spans).
const SPATIAL_BINS: usize = 16;
/// Nodes with at least this many references bin and partition in parallel chunks.
const PARALLEL_NODE: usize = 1 << 14;
/// Chunk of references per task inside a parallel node.
const CHUNK: usize = 1 << 12;
/// Nodes with at least this many references build their two children as separate tasks.
const PARALLEL_SUBTREES: usize = 1 << 12;

/// The spatial-split builder's settings ([`super::BuildOptions::sbvh`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SbvhOptions {
    /// Spatial splits are tried at a node only where its best object split's children overlap
    /// by more than `alpha` times the root's surface area (Stich et al.'s `α`; 0 tries them
    /// everywhere, 1 practically never).
    pub alpha: f32,
    /// Most references the tree may hold, as a multiple of the primitives (≥ 1; 1 allows no
    /// spatial split).
    pub max_duplication: f32,
    /// Spatial splits are tried only at nodes of at least this many references (0 or 1: at
    /// every node that has two). Chopping every reference into slabs is most of a node's cost,
    /// and a small node's references are small: see the module documentation for the trade.
    pub min_refs: usize,
    /// Spatial splits are tried at a node only where its best object split's children overlap
    /// by at least this fraction of the node's own surface area (Embree's test, with its
    /// value 0.1 as the default; 0 drops the test). Where they overlap less, a spatial split
    /// could gain little, and trying one (chopping every reference) is most of a node's cost.
    pub node_overlap: f32,
}

impl Default for SbvhOptions {
    /// `α = 10⁻⁴` (the paper recommends 10⁻⁵; see the module documentation), at most 1.3
    /// references per triangle, and spatial splits tried at nodes of 256 references or more
    /// whose object split's children overlap by a tenth of the node's area.
    fn default() -> Self {
        Self {
            alpha: 1e-4,
            max_duplication: 1.3,
            min_refs: 256,
            node_overlap: 0.1,
        }
    }
}

/// What the builder clips: the primitives' own geometry, fetched once per reference and node.
pub(crate) trait Splitter: Sync {
    /// A primitive's geometry, as the splitter needs it.
    type Shape: Copy;
    /// Fetches primitive `id`'s geometry.
    fn shape(&self, id: u32) -> Self::Shape;
    /// The boxes of the parts of `shape` within `bounds` on the low and high side of the plane
    /// `x[A] = pos`, where `bounds.min[A] < pos < bounds.max[A]`. Each lies within `bounds`
    /// and may be empty. The axis is a constant so that each copy reads known lanes.
    fn clip<const A: usize>(shape: &Self::Shape, bounds: &SimdBox, pos: f32) -> (SimdBox, SimdBox);
}

/// Splits triangles of a mesh: the exact parts of the triangle on either side.
pub(crate) struct Triangles<'m, 'a>(pub(crate) &'m TriangleMesh<'a>);

impl Splitter for Triangles<'_, '_> {
    type Shape = [F4; 3];

    #[inline(always)]
    fn shape(&self, id: u32) -> [F4; 3] {
        self.0.triangle(id as usize).map(point)
    }

    #[inline(always)]
    fn clip<const A: usize>(tri: &[F4; 3], bounds: &SimdBox, pos: f32) -> (SimdBox, SimdBox) {
        clip_triangle_on::<A>(tri, bounds, pos)
    }
}

/// Splits boxes (when no triangles are known): each part is the box cut by the plane.
pub(crate) struct Boxes;

impl Splitter for Boxes {
    type Shape = ();

    #[inline(always)]
    fn shape(&self, _: u32) {}

    #[inline(always)]
    fn clip<const A: usize>(_: &(), bounds: &SimdBox, pos: f32) -> (SimdBox, SimdBox) {
        half_spaces::<A>(bounds, pos)
    }
}

/// A point in the builders' lane layout (the fourth lane 0, as in [`SimdBox::from_aabb`]).
#[inline(always)]
fn point(p: Vec3) -> F4 {
    F4::from_array([p.x, p.y, p.z, 0.0])
}

/// `bounds` cut by the plane `x[A] = pos`: the low and the high part.
#[inline(always)]
fn half_spaces<const A: usize>(bounds: &SimdBox, pos: f32) -> (SimdBox, SimdBox) {
    (bounds.with_max::<A>(pos), bounds.with_min::<A>(pos))
}

/// [`Splitter::clip`] for a run-time axis (0, 1 or 2).
#[inline(always)]
fn clip_on_axis<S: Splitter>(
    shape: &S::Shape,
    bounds: &SimdBox,
    axis: usize,
    pos: f32,
) -> (SimdBox, SimdBox) {
    match axis {
        0 => S::clip::<0>(shape, bounds, pos),
        1 => S::clip::<1>(shape, bounds, pos),
        _ => S::clip::<2>(shape, bounds, pos),
    }
}

/// The boxes of the parts of triangle `tri` within `bounds` on either side of the plane
/// `axis = pos` (see the module docs on rounding), as plain boxes.
#[cfg(test)]
fn clip_triangle(tri: &[Vec3; 3], bounds: &Aabb, axis: usize, pos: f32) -> (Aabb, Aabb) {
    let (tri, bounds) = (tri.map(point), SimdBox::from_aabb(bounds));
    let (lo, hi) = clip_on_axis::<Triangles>(&tri, &bounds, axis, pos);
    (lo.to_aabb_or_empty(), hi.to_aabb_or_empty())
}

/// The triangle clip on axis `A`, in SSE lanes: each vertex and crossing point is added to a
/// side with two lane-wise minima. (Written with `Aabb`s and a run-time axis, this was 70%
/// of a build, most of it in moving coordinates between registers and memory.)
#[inline(always)]
fn clip_triangle_on<const A: usize>(
    tri: &[F4; 3],
    bounds: &SimdBox,
    pos: f32,
) -> (SimdBox, SimdBox) {
    let (mut lo, mut hi) = (SimdBox::empty(), SimdBox::empty());
    let eps = F4::splat(8.0 * f32::EPSILON);
    for i in 0..3 {
        let (a, b) = (tri[i], tri[(i + 1) % 3]);
        let (pa, pb) = (a.extract(A), b.extract(A));
        if pa <= pos {
            lo.grow(a);
        }
        if pa >= pos {
            hi.grow(a);
        }
        if (pa < pos && pos < pb) || (pb < pos && pos < pa) {
            // Where edge a→b crosses the plane, padded by a few ulps of its coordinates'
            // magnitude (the lerp's rounding error is below that) and put on the plane.
            let t = (pos - pa) / (pb - pa);
            let p = a + (b - a) * F4::splat(t);
            let pad = a.abs().fast_max(b.abs()) * eps;
            let crossing = SimdBox {
                lo: p - pad,
                neg_hi: -(p + pad),
            }
            .with_min::<A>(pos)
            .with_max::<A>(pos);
            lo = lo.union(crossing);
            hi = hi.union(crossing);
        }
    }
    let (lo_space, hi_space) = half_spaces::<A>(bounds, pos);
    (
        lo.intersection(lo_space).or_empty(),
        hi.intersection(hi_space).or_empty(),
    )
}

/// One reference: a primitive and a box holding (its part of) it; 32 bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(align(32))]
pub(crate) struct Ref {
    pub(crate) bounds: Aabb,
    pub(crate) id: u32,
}

/// Builds into `out` over primitives `ids` (valid boxes only; options clamped), clipping with
/// `splitter`.
pub(crate) fn build_into<S: Splitter>(
    boxes: &[Aabb],
    ids: &[u32],
    splitter: &S,
    options: &BuildOptions,
    out: &mut Bvh2,
) {
    let refs: Vec<Ref> = ids
        .par_iter()
        .with_min_len(CHUNK)
        .map(|&id| Ref {
            bounds: boxes[id as usize],
            id,
        })
        .collect();
    let n = refs.len();
    let extra = ((options.sbvh.max_duplication.max(1.0) - 1.0) as f64 * n as f64)
        .min((u32::MAX as usize - n) as f64) as usize;
    let (bounds, _) = extents(&refs);
    let ctx = Builder {
        options,
        splitter,
        min_overlap: options.sbvh.alpha.max(0.0) * bounds.half_area(),
    };
    let root = ctx.subtree(refs, extra, 1);
    out.nodes.clear();
    out.prim_indices.clear();
    out.nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
    root.place(0, out);
}

/// A built part of the tree: a subtree built by one task (indices local to it: nodes from its
/// root at 0, leaves from its first reference at 0), or a split whose children were built by
/// separate tasks.
enum Part {
    Local(Bvh2),
    Split {
        bounds: Aabb,
        children: Box<[Part; 2]>,
    },
}

impl Part {
    /// Writes this part's root into `out.nodes[slot]` and appends the rest of it.
    fn place(self, slot: usize, out: &mut Bvh2) {
        match self {
            Part::Local(local) => {
                let node_base = out.nodes.len() as u32 - 1;
                let prim_base = out.prim_indices.len() as u32;
                let shift = |n: &Bvh2Node| match n.is_leaf() {
                    true => Bvh2Node::leaf(n.bounds, n.first + prim_base, n.count),
                    false => Bvh2Node::internal(n.bounds, n.first + node_base),
                };
                let (root, rest) = local.nodes.split_first().expect("a part has a root");
                out.nodes[slot] = shift(root);
                out.nodes.extend(rest.iter().map(shift));
                out.prim_indices.extend_from_slice(&local.prim_indices);
            }
            Part::Split { bounds, children } => {
                let first = out.nodes.len();
                out.nodes[slot] = Bvh2Node::internal(bounds, first as u32);
                out.nodes.extend([Bvh2Node::leaf(Aabb::EMPTY, 0, 1); 2]);
                let [l, r] = *children;
                l.place(first, out);
                r.place(first + 1, out);
            }
        }
    }
}

/// Box and centre bounds of `refs` (in parallel chunks when there are many).
fn extents(refs: &[Ref]) -> (Aabb, Aabb) {
    let one = |c: &[Ref]| {
        c.iter().fold((Aabb::EMPTY, Aabb::EMPTY), |(b, m), r| {
            (
                b.union_finite(r.bounds),
                m.grow_point_finite(r.bounds.center()),
            )
        })
    };
    if refs.len() < PARALLEL_NODE {
        return one(refs);
    }
    refs.par_chunks(CHUNK).map(one).reduce(
        || (Aabb::EMPTY, Aabb::EMPTY),
        |a, b| (a.0.union_finite(b.0), a.1.union_finite(b.1)),
    )
}

/// Per-plane candidate boxes: `bins[k]` holds what lies in slab `k`; `enter[k]` / `exit[k]`
/// count the references whose first / last slab is `k` (equal for object bins).
#[derive(Clone)]
struct Slabs<const B: usize> {
    bounds: [[SimdBox; B]; 3],
    enter: [[u32; B]; 3],
    exit: [[u32; B]; 3],
}

impl<const B: usize> Slabs<B> {
    fn new() -> Self {
        Self {
            bounds: [[SimdBox::empty(); B]; 3],
            enter: [[0; B]; 3],
            exit: [[0; B]; 3],
        }
    }

    fn merge(mut self, o: Self) -> Self {
        for axis in 0..3 {
            for k in 0..B {
                self.bounds[axis][k] = self.bounds[axis][k].union(o.bounds[axis][k]);
                self.enter[axis][k] += o.enter[axis][k];
                self.exit[axis][k] += o.exit[axis][k];
            }
        }
        self
    }

    /// The plane (axis, k: slabs `< k` left) with the least `SA(L)·⌈N_L/P⌉ + SA(R)·⌈N_R/P⌉`
    /// among the first `used` slabs of each axis, where `N_L + N_R − n ≤ extra` (duplicates
    /// allowed). Ties go to the earlier axis and plane.
    fn best(&self, used: usize, n: u32, extra: u32, sah: SahCost) -> Option<Plane> {
        let mut best: Option<Plane> = None;
        for axis in 0..3 {
            let mut right = [(SimdBox::empty(), 0u32); B];
            let mut acc = (SimdBox::empty(), 0u32);
            for k in (1..used).rev() {
                acc = (
                    acc.0.union(self.bounds[axis][k]),
                    acc.1 + self.exit[axis][k],
                );
                right[k] = acc;
            }
            let mut left = (SimdBox::empty(), 0u32);
            for (k, &(rbox, nr)) in right.iter().enumerate().take(used).skip(1) {
                left = (
                    left.0.union(self.bounds[axis][k - 1]),
                    left.1 + self.enter[axis][k - 1],
                );
                let nl = left.1;
                if nl == 0 || nr == 0 || nl + nr > n + extra {
                    continue;
                }
                let (pl, pr) = (sah.packs(nl) as f32, sah.packs(nr) as f32);
                let cost = left.0.half_area() * pl + rbox.half_area() * pr;
                if best.as_ref().is_none_or(|b| cost < b.cost) {
                    best = Some(Plane {
                        axis,
                        k,
                        cost,
                        left: left.0,
                        right: rbox,
                        counts: [nl, nr],
                    });
                }
            }
        }
        best
    }
}

/// A candidate split plane and what it gives.
#[derive(Clone, Copy, Debug)]
struct Plane {
    axis: usize,
    /// Bins (object) or slabs (spatial) `< k` go left.
    k: usize,
    /// `SA(L)·⌈N_L/P⌉ + SA(R)·⌈N_R/P⌉` in half-areas.
    cost: f32,
    left: SimdBox,
    right: SimdBox,
    counts: [u32; 2],
}

/// Equal divisions of a range per axis: where a point falls among `count` bins.
#[derive(Clone, Copy)]
struct Grid {
    min: Vec3,
    /// Bins per unit length (0 on a flat axis).
    scale: Vec3,
    count: usize,
}

impl Grid {
    fn new(range: &Aabb, count: usize) -> Self {
        let e = range.extent();
        // Just under `count`, so the range's maximum lands in the last bin.
        let k = count as f32 * (1.0 - 1e-6);
        let s = |x: f32| if x > 0.0 { k / x } else { 0.0 };
        Self {
            min: range.min,
            scale: Vec3::new(s(e.x), s(e.y), s(e.z)),
            count,
        }
    }

    #[inline(always)]
    fn bin(&self, x: f32, axis: usize) -> usize {
        (((x - self.min[axis]) * self.scale[axis]) as usize).min(self.count - 1)
    }
}

/// The slabs of a spatial grid a reference spans, from comparisons with the planes themselves
/// (so that binning and partitioning agree to the bit): `first` is the number of inner planes
/// at or below `lo`, `last` the number strictly below `hi` (at least `first`). `scale` is
/// slabs per unit length: the slab is guessed by arithmetic and then corrected by comparing
/// with the planes, almost always none or one step (two binary searches over the 15 planes
/// had been a fifth of the chopped binning).
#[inline(always)]
fn slab_span(planes: &[f32; SPATIAL_BINS + 1], scale: f32, lo: f32, hi: f32) -> (usize, usize) {
    let count = |x: f32, below: fn(f32, f32) -> bool| {
        // `f32::max` turns a NaN guess (a flat axis) into 0; the cast saturates.
        let mut k = (((x - planes[0]) * scale).max(0.0) as usize).min(SPATIAL_BINS - 1);
        while k < SPATIAL_BINS - 1 && below(planes[k + 1], x) {
            k += 1;
        }
        while k > 0 && !below(planes[k], x) {
            k -= 1;
        }
        k
    };
    let first = count(lo, |p, x| p <= x);
    let last = count(hi, |p, x| p < x);
    (first, last.max(first))
}

/// Clips reference `r` (of primitive `r.id`) into each slab between `planes` on axis `A`
/// that it spans, adding the parts to `s` (the chopped binning of [`Builder::spatial_bins`]).
/// The primitive's shape is fetched into `shape` the first time a clip needs it: a reference
/// within one slab needs none, and at the top of a large mesh's tree that is most of them,
/// whose vertices would each have been a cache miss (the references are in no order of the
/// mesh's memory).
#[inline(always)]
fn chop<S: Splitter, const A: usize>(
    s: &mut Slabs<SPATIAL_BINS>,
    splitter: &S,
    shape: &mut Option<S::Shape>,
    (r, id): (&SimdBox, u32),
    planes: &[f32; SPATIAL_BINS + 1],
    scale: f32,
) {
    let (first, last) = slab_span(planes, scale, r.min_at(A), r.max_at(A));
    let mut rest = *r;
    for k in first..last {
        let shape = shape.get_or_insert_with(|| splitter.shape(id));
        let (lo, hi) = S::clip::<A>(shape, &rest, planes[k + 1]);
        s.bounds[A][k] = s.bounds[A][k].union(lo);
        rest = hi;
    }
    s.bounds[A][last] = s.bounds[A][last].union(rest);
    s.enter[A][first] += 1;
    s.exit[A][last] += 1;
}

/// What a node becomes.
enum Decision {
    Leaf,
    /// Object split: references whose centre bin on `axis` is `< k` go left.
    Object(Plane),
    /// Spatial split at the plane between slabs `k − 1` and `k`, at `pos`.
    Spatial(Plane, f32),
    /// No plane separates the references (identical boxes): the first half goes left.
    Halves,
}

struct Builder<'a, S> {
    options: &'a BuildOptions,
    splitter: &'a S,
    /// Overlap area (`α·SA(root)`, half-areas) above which spatial splits are tried.
    min_overlap: f32,
}

impl<S: Splitter> Builder<'_, S> {
    /// Builds the subtree over `refs`, with `extra` duplicates allowed below it.
    fn subtree(&self, refs: Vec<Ref>, extra: usize, depth: u32) -> Part {
        if refs.len() >= PARALLEL_SUBTREES {
            let (bounds, centres) = extents(&refs);
            let decision = self.decide(&refs, &bounds, &centres, extra, depth);
            if !matches!(decision, Decision::Leaf) {
                let ([l, r], [el, er]) = self.split(refs, &centres, &decision, extra);
                let (l, r) = rayon::join(
                    || self.subtree(l, el, depth + 1),
                    || self.subtree(r, er, depth + 1),
                );
                return Part::Split {
                    bounds,
                    children: Box::new([l, r]),
                };
            }
        }
        let mut local = Bvh2 {
            nodes: Vec::with_capacity(refs.len()),
            prim_indices: Vec::with_capacity(refs.len()),
        };
        local.nodes.push(Bvh2Node::leaf(Aabb::EMPTY, 0, 1));
        self.serial(refs, extra, depth, 0, &mut local);
        Part::Local(local)
    }

    /// The recursion below the task level: writes node `slot` of `out` and its subtree.
    fn serial(&self, refs: Vec<Ref>, extra: usize, depth: u32, slot: usize, out: &mut Bvh2) {
        if refs.len() < self.options.sbvh.min_refs || extra == 0 {
            return self.object_splits_only(&refs, depth, slot, out);
        }
        let (bounds, centres) = extents(&refs);
        let decision = self.decide(&refs, &bounds, &centres, extra, depth);
        if let Decision::Leaf = decision {
            out.nodes[slot] =
                Bvh2Node::leaf(bounds, out.prim_indices.len() as u32, refs.len() as u32);
            out.prim_indices.extend(refs.iter().map(|r| r.id));
            return;
        }
        let ([l, r], [el, er]) = self.split(refs, &centres, &decision, extra);
        let first = out.nodes.len();
        out.nodes[slot] = Bvh2Node::internal(bounds, first as u32);
        out.nodes.extend([Bvh2Node::leaf(Aabb::EMPTY, 0, 1); 2]);
        self.serial(l, el, depth + 1, first, out);
        self.serial(r, er, depth + 1, first + 1, out);
    }

    /// Builds the subtree over `refs` with object splits only, as the `binned` builder does:
    /// no node below this one may try a spatial split (too few references, or no duplicates
    /// left), and `binned`'s object splits are several times faster than [`Builder::decide`]'s.
    fn object_splits_only(&self, refs: &[Ref], depth: u32, slot: usize, out: &mut Bvh2) {
        let mut boxes: Vec<SimdBox> = refs.iter().map(|r| SimdBox::from_aabb(&r.bounds)).collect();
        let offset = out.prim_indices.len();
        out.prim_indices.extend(refs.iter().map(|r| r.id));
        let ids = &mut out.prim_indices[offset..];
        binned::build_serial(
            &mut boxes,
            ids,
            self.options,
            depth,
            offset as u32,
            slot,
            &mut out.nodes,
        );
    }

    /// Chooses between a leaf, the best object split and the best spatial split.
    fn decide(
        &self,
        refs: &[Ref],
        bounds: &Aabb,
        centres: &Aabb,
        extra: usize,
        depth: u32,
    ) -> Decision {
        let n = refs.len();
        if n <= 1 || depth >= self.options.max_depth {
            return Decision::Leaf;
        }
        let grid = Grid::new(centres, n.clamp(2, OBJECT_BINS));
        let object = self
            .object_bins(refs, &grid)
            .best(grid.count, n as u32, 0, self.options.sah);
        let area = bounds.half_area();
        let mut best = object.map(Decision::Object);
        let mut best_cost = object.map_or(f32::INFINITY, |p| p.cost);
        let overlap = object.map_or(f32::INFINITY, |p| {
            p.left.intersection(p.right).or_empty().half_area()
        });
        let extra = extra.min(u32::MAX as usize) as u32;
        let tried = n >= self.options.sbvh.min_refs
            && overlap >= self.options.sbvh.node_overlap * area
            && overlap > self.min_overlap;
        if tried && extra > 0 && area > 0.0 {
            let planes = slab_planes(bounds);
            // Only on the node's longest axis and the best object split's: see the module
            // documentation (the other axis practically never had the best spatial split).
            let longest = bounds.largest_axis().index();
            let axes = (1 << longest) | object.map_or(0, |p| 1 << p.axis);
            if let Some(p) = self.spatial_bins(refs, &planes, axes).best(
                SPATIAL_BINS,
                n as u32,
                extra,
                self.options.sah,
            ) && p.cost < best_cost
            {
                best_cost = p.cost;
                best = Some(Decision::Spatial(p, planes[p.axis][p.k]));
            }
        }
        let sah = self.options.sah;
        let max_leaf = self.options.max_leaf_size as usize;
        match best {
            Some(d) if area > 0.0 => {
                let split_cost = sah.traversal + sah.intersection * best_cost / area;
                if n <= max_leaf && sah.leaf_cost(n as u32) <= split_cost {
                    Decision::Leaf
                } else {
                    d
                }
            }
            // A flat node box (SAH says nothing) or no separating plane: size decides.
            Some(d) if n > max_leaf => d,
            None if n > max_leaf => Decision::Halves,
            _ => Decision::Leaf,
        }
    }

    /// Object bins: each reference counted in the bin of its centre, per axis.
    fn object_bins(&self, refs: &[Ref], grid: &Grid) -> Slabs<OBJECT_BINS> {
        let fill = |chunk: &[Ref]| {
            let mut s = Slabs::<OBJECT_BINS>::new();
            for r in chunk {
                let c = r.bounds.center();
                let b = SimdBox::from_aabb(&r.bounds);
                for axis in 0..3 {
                    let k = grid.bin(c[axis], axis);
                    s.bounds[axis][k] = s.bounds[axis][k].union(b);
                    s.enter[axis][k] += 1;
                    s.exit[axis][k] += 1;
                }
            }
            s
        };
        self.fill(refs, fill)
    }

    /// Spatial slabs on the axes in the bit mask `axes`: each reference clipped into every slab
    /// it spans (chopped binning).
    fn spatial_bins(
        &self,
        refs: &[Ref],
        planes: &[[f32; SPATIAL_BINS + 1]; 3],
        axes: u32,
    ) -> Slabs<SPATIAL_BINS> {
        let scales = planes.map(|p| SPATIAL_BINS as f32 / (p[SPATIAL_BINS] - p[0]));
        let fill = |chunk: &[Ref]| {
            let mut s = Slabs::<SPATIAL_BINS>::new();
            for r in chunk {
                let (b, sp) = (SimdBox::from_aabb(&r.bounds), self.splitter);
                let mut shape = None;
                if axes & 1 != 0 {
                    chop::<S, 0>(&mut s, sp, &mut shape, (&b, r.id), &planes[0], scales[0]);
                }
                if axes & 2 != 0 {
                    chop::<S, 1>(&mut s, sp, &mut shape, (&b, r.id), &planes[1], scales[1]);
                }
                if axes & 4 != 0 {
                    chop::<S, 2>(&mut s, sp, &mut shape, (&b, r.id), &planes[2], scales[2]);
                }
            }
            s
        };
        self.fill(refs, fill)
    }

    /// Runs `fill` over `refs`, in parallel chunks for a large node, merging the results.
    fn fill<const B: usize>(
        &self,
        refs: &[Ref],
        fill: impl Fn(&[Ref]) -> Slabs<B> + Sync + Send,
    ) -> Slabs<B> {
        if refs.len() < PARALLEL_NODE {
            return fill(refs);
        }
        refs.par_chunks(CHUNK)
            .map(fill)
            .reduce(Slabs::new, Slabs::merge)
    }

    /// Applies `decision` (not a leaf): the two children's references and duplicate budgets.
    fn split(
        &self,
        refs: Vec<Ref>,
        centres: &Aabb,
        decision: &Decision,
        extra: usize,
    ) -> ([Vec<Ref>; 2], [usize; 2]) {
        let n = refs.len();
        let (l, r) = match *decision {
            Decision::Leaf => unreachable!("a leaf is not split"),
            Decision::Halves => {
                let mut l = refs;
                let r = l.split_off(n / 2);
                (l, r)
            }
            Decision::Object(p) => {
                let grid = Grid::new(centres, n.clamp(2, OBJECT_BINS));
                // One stable pass: the left side is compacted in place, so that only the right
                // side needs fresh memory (whose pages the kernel must clear), sized from the
                // bins' count. (Rayon's parallel `partition`, collecting through lists of
                // vectors, was 13% of a build of the 1M-triangle sphere on one thread.)
                let mut l = refs;
                let mut r = Vec::with_capacity(p.counts[1] as usize);
                let mut kept = 0;
                for i in 0..l.len() {
                    let x = l[i];
                    if grid.bin(x.bounds.center()[p.axis], p.axis) < p.k {
                        l[kept] = x;
                        kept += 1;
                    } else {
                        r.push(x);
                    }
                }
                l.truncate(kept);
                (l, r)
            }
            Decision::Spatial(p, pos) => self.spatial_partition(refs, &p, pos),
        };
        if l.is_empty() || r.is_empty() {
            // Unsplitting moved everything to one side; cannot happen for a plane with
            // references on both sides unless clipping found a side empty. Fall back.
            let mut all = l;
            all.extend(r);
            let m = all.len();
            let r = all.split_off(m / 2);
            let left_extra = extra / 2;
            return ([all, r], [left_extra, extra - left_extra]);
        }
        let used = (l.len() + r.len()).saturating_sub(n);
        let rest = extra.saturating_sub(used) as u128;
        let left_extra = (rest * l.len() as u128 / (l.len() + r.len()) as u128) as usize;
        let rest = rest as usize;
        ([l, r], [left_extra, rest - left_extra])
    }

    /// The spatial split of `refs` at `pos` on `p.axis`, unsplitting references where that is
    /// cheaper (Stich et al. §4.3).
    fn spatial_partition(&self, refs: Vec<Ref>, p: &Plane, pos: f32) -> (Vec<Ref>, Vec<Ref>) {
        let axis = p.axis;
        let (al, ar) = (p.left.half_area(), p.right.half_area());
        // Costs in packs, as the plane was chosen; one reference fewer on a side may drop a pack.
        let sah = self.options.sah;
        let [nl, nr] = p.counts.map(|c| sah.packs(c) as f32);
        let [nl1, nr1] = p.counts.map(|c| sah.packs(c.saturating_sub(1)) as f32);
        let split_cost = al * nl + ar * nr;
        // Per reference: (left part, right part), either possibly empty.
        let place = |r: &Ref| -> (Aabb, Aabb) {
            if r.bounds.max[axis] <= pos {
                return (r.bounds, Aabb::EMPTY);
            }
            if r.bounds.min[axis] >= pos {
                return (Aabb::EMPTY, r.bounds);
            }
            let b = SimdBox::from_aabb(&r.bounds);
            let only_left = p.left.union(b).half_area() * nl + ar * nr1;
            let only_right = al * nl1 + p.right.union(b).half_area() * nr;
            if only_left < split_cost && only_left <= only_right {
                return (r.bounds, Aabb::EMPTY);
            }
            if only_right < split_cost {
                return (Aabb::EMPTY, r.bounds);
            }
            let (lo, hi) = clip_on_axis::<S>(&self.splitter.shape(r.id), &b, axis, pos);
            match (lo.is_valid(), hi.is_valid()) {
                (true, true) => (lo.to_aabb(), hi.to_aabb()),
                // Clipping found nothing of the triangle on one side: keep it whole on the other.
                (true, false) => (r.bounds, Aabb::EMPTY),
                _ => (Aabb::EMPTY, r.bounds),
            }
        };
        // Each side at most as large as the bins counted (unsplitting only removes).
        let mut l = Vec::with_capacity(p.counts[0] as usize);
        let mut r = Vec::with_capacity(p.counts[1] as usize);
        let mut push = |(lo, hi): (Aabb, Aabb), id: u32| {
            if lo.is_valid() {
                l.push(Ref { bounds: lo, id });
            }
            if hi.is_valid() {
                r.push(Ref { bounds: hi, id });
            }
        };
        if refs.len() >= PARALLEL_NODE {
            // The clipping in parallel; the parts then go to their sides in order.
            let parts: Vec<(Aabb, Aabb)> = refs.par_iter().with_min_len(CHUNK).map(place).collect();
            for (part, x) in parts.into_iter().zip(&refs) {
                push(part, x.id);
            }
        } else {
            for x in &refs {
                push(place(x), x.id);
            }
        }
        (l, r)
    }
}

/// The spatial grid over `bounds`: per axis, the slab boundaries `min, …, max` (17 values).
fn slab_planes(bounds: &Aabb) -> [[f32; SPATIAL_BINS + 1]; 3] {
    std::array::from_fn(|axis| {
        let (lo, hi) = (bounds.min[axis], bounds.max[axis]);
        std::array::from_fn(|j| match j {
            0 => lo,
            SPATIAL_BINS => hi,
            _ => lo + (hi - lo) * (j as f32 / SPATIAL_BINS as f32),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{Builder, build_bvh2};
    use crate::rays::Pcg32;
    use crate::{Ray, TriangleBvh};

    /// A room: long thin wall, floor and ceiling strips (the shapes that spatial splits are
    /// for) around a cloud of small random triangles, `n` triangles in all.
    fn room(n: usize, seed: u64) -> TriangleMesh<'static> {
        let mut rng = Pcg32::new(seed);
        let mut positions: Vec<[f32; 3]> = Vec::new();
        let tri = |positions: &mut Vec<[f32; 3]>, t: [Vec3; 3]| {
            positions.extend(t.map(Vec3::to_array));
        };
        for i in 0..n / 4 {
            // Slanted strips spanning the whole room along x.
            let (y, z) = (rng.next_f32() * 10.0, rng.next_f32() * 10.0);
            let w = 0.05 + 0.2 * rng.next_f32();
            let t = [
                Vec3::new(0.0, y, z),
                Vec3::new(10.0, y + w, z + (i % 3) as f32 * 0.1),
                Vec3::new(0.0, y + w, z + w),
            ];
            tri(&mut positions, t);
        }
        while positions.len() < 3 * n {
            let c = Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 10.0;
            let t = [0, 1, 2].map(|_| c + rng.unit_vector() * 0.1);
            tri(&mut positions, t);
        }
        let indices = (0..n as u32)
            .map(|i| [3 * i, 3 * i + 1, 3 * i + 2])
            .collect();
        TriangleMesh::new(positions, indices).unwrap()
    }

    /// Clips `poly` (f64) to the half-space `x[axis] ≤ pos` (`keep_low`) or `≥ pos`.
    fn clip_polygon(poly: &[[f64; 3]], axis: usize, pos: f64, keep_low: bool) -> Vec<[f64; 3]> {
        let inside = |p: &[f64; 3]| {
            if keep_low {
                p[axis] <= pos
            } else {
                p[axis] >= pos
            }
        };
        let mut out = Vec::new();
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            if inside(&a) {
                out.push(a);
            }
            if (a[axis] - pos) * (b[axis] - pos) < 0.0 {
                let t = (pos - a[axis]) / (b[axis] - a[axis]);
                let mut p = [0, 1, 2].map(|k| a[k] + (b[k] - a[k]) * t);
                p[axis] = pos;
                out.push(p);
            }
        }
        out
    }

    fn holds(b: &Aabb, p: &[f64; 3]) -> bool {
        (0..3).all(|k| b.min[k] as f64 <= p[k] && p[k] <= b.max[k] as f64)
    }

    /// Chopped clipping as the spatial binning does it (clip at one plane, clip the high part
    /// at the next): every piece's box holds the exact part of the triangle in its slab
    /// (computed in f64) and lies within the triangle's box.
    #[test]
    fn slab_spans_match_a_search_over_the_planes() {
        // The arithmetic guess plus correction must give exactly the counts of planes at or
        // below `lo` and strictly below `hi`, for points on planes, outside the range, and on
        // flat and tiny axes.
        let mut rng = Pcg32::new(11);
        for case in 0..4000 {
            let lo_end = rng.next_f32() * 100.0 - 50.0;
            let width = match case % 4 {
                0 => 0.0,
                1 => f32::EPSILON * lo_end.abs().max(1.0),
                _ => rng.next_f32() * 20.0,
            };
            let b = Aabb::new(Vec3::splat(lo_end), Vec3::splat(lo_end + width));
            let planes = slab_planes(&b)[0];
            let scale = SPATIAL_BINS as f32 / (planes[SPATIAL_BINS] - planes[0]);
            let pick = |rng: &mut Pcg32| match rng.next_u32() % 3 {
                0 => planes[(rng.next_u32() as usize) % (SPATIAL_BINS + 1)],
                1 => lo_end + (rng.next_f32() * 1.4 - 0.2) * width,
                _ => lo_end + (rng.next_f32() * 2.0 - 1.0) * 100.0,
            };
            let (x, y) = (pick(&mut rng), pick(&mut rng));
            let (lo, hi) = (x.min(y), x.max(y));
            let first = planes[1..SPATIAL_BINS].partition_point(|&p| p <= lo);
            let last = planes[1..SPATIAL_BINS].partition_point(|&p| p < hi);
            assert_eq!(
                slab_span(&planes, scale, lo, hi),
                (first, last.max(first)),
                "{planes:?} {lo} {hi}"
            );
        }
    }

    #[test]
    fn clipped_boxes_hold_their_part_and_lie_within_the_triangle() {
        let mut rng = Pcg32::new(5);
        for case in 0..20_000 {
            let scale = [1e-3, 1.0, 1e3][case % 3];
            let offset = Vec3::splat([0.0, 100.0, -7.5][case % 3]);
            let tri = [0, 1, 2].map(|_| {
                offset + Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * scale
            });
            let tbox = Aabb::from_points(tri);
            let axis = case % 3;
            let (lo, hi) = (tbox.min[axis], tbox.max[axis]);
            let mut planes = [0, 1].map(|_| lo + (hi - lo) * rng.next_f32());
            planes.sort_by(f32::total_cmp);
            let exact: Vec<[f64; 3]> = tri.iter().map(|p| [0, 1, 2].map(|k| p[k] as f64)).collect();
            let mut rest = tbox;
            let mut rest_poly = exact;
            for &pos in &planes {
                if !(rest.min[axis] < pos && pos < rest.max[axis]) {
                    continue;
                }
                let (l, h) = clip_triangle(&tri, &rest, axis, pos);
                let low_part = clip_polygon(&rest_poly, axis, pos as f64, true);
                rest_poly = clip_polygon(&rest_poly, axis, pos as f64, false);
                for (b, part) in [(&l, &low_part), (&h, &rest_poly)] {
                    assert!(tbox.contains(b) && rest.contains(b), "case {case}");
                    for p in part {
                        assert!(holds(b, p), "case {case}: {p:?} outside {b:?} of {tri:?}");
                    }
                }
                assert_eq!(l.max[axis], pos);
                assert_eq!(h.min[axis], pos);
                rest = h;
            }
        }
    }

    #[test]
    fn a_triangle_in_the_plane_or_on_one_side_is_not_lost() {
        let tri = [
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(1.0, 0.0, 1.0),
        ];
        let b = Aabb::from_points(tri);
        let (l, h) = clip_triangle(&tri, &b, 0, 1.0);
        assert_eq!((l, h), (b, b));
        let (l, h) = clip_triangle(&tri, &b, 1, 0.0);
        assert!(l.is_valid() && h == b);
    }

    fn sbvh(mesh: &TriangleMesh<'_>, sbvh: SbvhOptions) -> TriangleBvh {
        let opts = BuildOptions {
            sbvh,
            ..BuildOptions::with_builder(Builder::Sbvh)
        };
        TriangleBvh::build(mesh, &opts)
    }

    #[test]
    fn spatial_splits_lower_the_cost_within_the_budget() {
        let mesh = room(20_000, 1);
        let n = mesh.triangle_count();
        let binned = TriangleBvh::build(&mesh, &BuildOptions::with_builder(Builder::Binned));
        for max_duplication in [1.0, 1.3, 2.0] {
            let bvh = sbvh(
                &mesh,
                SbvhOptions {
                    max_duplication,
                    min_refs: 0,
                    node_overlap: 0.0,
                    ..SbvhOptions::default()
                },
            );
            let tree = bvh.bvh();
            let boxes: Vec<Aabb> = (0..n).map(|i| mesh.triangle_bounds(i)).collect();
            tree.validate_clipped(Some(&boxes)).unwrap();
            let refs = tree.prim_indices.len();
            assert!(refs as f64 <= max_duplication as f64 * n as f64, "{refs}");
            let mut ids = tree.prim_indices.clone();
            ids.sort_unstable();
            ids.dedup();
            assert_eq!((ids.len(), bvh.triangle_count()), (n, n));
            let (cost, base) = (bvh.stats().sah_cost, binned.stats().sah_cost);
            if max_duplication == 1.0 {
                assert_eq!(refs, n);
                assert!(cost < base * 1.05, "{cost} vs binned {base}");
            } else {
                assert!(refs > n, "no spatial split with budget {max_duplication}");
                assert!(cost < base * 0.9, "{cost} vs binned {base}");
            }
        }
    }

    #[test]
    fn duplicated_triangles_report_their_own_id() {
        let mesh = room(3000, 2);
        let bvh = sbvh(
            &mesh,
            SbvhOptions {
                alpha: 0.0,
                max_duplication: 2.0,
                min_refs: 0,
                node_overlap: 0.0,
            },
        );
        assert!(bvh.bvh().prim_indices.len() > mesh.triangle_count());
        // Rays straight down the strips' normals hit them at their own id, in every layout.
        let brute = crate::intersect::BruteForce::new(&mesh);
        let mut rng = Pcg32::new(3);
        for &layout in crate::Layout::ALL {
            let opts = BuildOptions {
                layout,
                sbvh: SbvhOptions {
                    alpha: 0.0,
                    max_duplication: 2.0,
                    min_refs: 0,
                    node_overlap: 0.0,
                },
                ..BuildOptions::with_builder(Builder::Sbvh)
            };
            let bvh = TriangleBvh::build(&mesh, &opts);
            for _ in 0..2000 {
                let o = rng.point_in(&bvh.bounds());
                let ray = Ray::new(o, rng.unit_vector());
                let (got, want) = (bvh.intersect(&ray), brute.intersect(&ray));
                assert_eq!(
                    got.map(|h| (h.prim, h.t)),
                    want.map(|h| (h.prim, h.t)),
                    "{ray:?}"
                );
                assert_eq!(bvh.occluded(&ray), want.is_some());
            }
        }
    }

    #[test]
    fn box_only_builds_are_valid() {
        for n in [1, 2, 3, 17, 1000, 30_000] {
            let boxes = random_boxes(n, n as u64);
            for alpha in [0.0, 1e-5] {
                let opts = BuildOptions {
                    sbvh: SbvhOptions {
                        alpha,
                        max_duplication: 1.5,
                        min_refs: 0,
                        node_overlap: 0.0,
                    },
                    ..BuildOptions::with_builder(Builder::Sbvh)
                };
                let bvh = build_bvh2(&boxes, &opts);
                bvh.validate_clipped(Some(&boxes)).unwrap();
                let mut ids = bvh.prim_indices.clone();
                ids.sort_unstable();
                ids.dedup();
                assert_eq!(ids.len(), n);
                assert!(bvh.prim_indices.len() as f64 <= 1.5 * n as f64);
            }
        }
        let same = vec![Aabb::from_point(Vec3::ONE); 5000];
        let bvh = build_bvh2(&same, &BuildOptions::with_builder(Builder::Sbvh));
        bvh.validate_clipped(Some(&same)).unwrap();
        assert!(bvh.nodes.iter().all(|n| n.count <= 8));
    }

    #[test]
    fn one_and_two_threads_give_the_same_tree() {
        assert_same_tree_on_one_and_two_threads(&random_boxes(100_000, 3), Builder::Sbvh);
        let mesh = room(80_000, 4);
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| sbvh(&mesh, SbvhOptions::default()))
        };
        let (a, b) = (run(1), run(2));
        assert!(a.bvh().prim_indices.len() > mesh.triangle_count());
        assert_eq!(a.bvh().nodes, b.bvh().nodes);
        assert_eq!(a.bvh().prim_indices, b.bvh().prim_indices);
    }
}
