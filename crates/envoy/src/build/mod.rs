//! BVH builders. Each lives in its own module and turns primitive boxes into a [`Bvh2`]; the
//! Morton builder also makes [`crate::TriangleBvh`]'s wide layouts straight, with no binary
//! tree (see [`Builder::Morton`]).
//!
//! Builders see boxes, so the same code builds trees over triangles, clusters of triangles or
//! instances of other BVHs. Primitives whose box is empty or not finite (e.g. a triangle with a
//! NaN vertex) are left out of the tree. The one exception is `sbvh`, which splits primitives
//! ([`Builder::splits_primitives`]): given the triangles too (as [`crate::TriangleBvh`] does),
//! it clips them; given only boxes, it clips the boxes. Its leaves may then reference one
//! primitive several times, each time through a box that holds only part of it.
//!
//! | name  | module   | algorithm |
//! |-------|----------|-----------|
//! | `sah` | [`sah`]  | reference top-down full-sweep SAH, serial |
//! | `binned` | [`binned`] | parallel binned SAH (Wald 2007), 32 bins, parallel binning and subtrees |
//! | `lbvh` | [`lbvh`] | Karras 2012 parallel linear BVH (Morton codes, radix sort, radix tree), SAH leaf collapse |
//! | `ploc` | [`ploc`] | Meister & Bittner 2018 parallel locally-ordered clustering (radius 16), SAH leaf collapse |
//! | `trbvh` | [`trbvh`] | Karras & Aila 2013 treelet restructuring (7 leaves, 2 passes) of the LBVH |
//! | `sbvh` | [`sbvh`] | Stich et al. 2009 spatial splits: binned object + spatial splits, reference unsplitting, duplicate budget, parallel |
//! | `morton` | `morton_wide` | Morton-code splits straight into wide nodes and packs (Embree LOW's construction), parallel; no SAH |
//!
//! Any builder's binary tree can then be improved by reinsertion ([`crate::optimize`]),
//! through [`BuildOptions::optimize`] (with it, the Morton builder makes its binary tree and the
//! wide layouts are collapsed from it, as for the others).

pub mod binned;
pub mod lbvh;
pub(crate) mod leaf_collapse;
pub mod morton;
pub(crate) mod morton_wide;
pub mod ploc;
pub mod radix_sort;
pub mod sah;
pub mod sbvh;
pub(crate) mod simd_box;
pub mod trbvh;

pub use lbvh::{LbvhTimings, LbvhTree};
pub use morton::MortonBits;
pub use sbvh::SbvhOptions;

use crate::TriangleMesh;
use crate::bvh::collapse::{CollapseOptions, SolvedTable};
use crate::bvh::{Bvh2, Layout, SahCost};
use crate::cluster::{ClusterSize, Partition};
use crate::optimize::Reinsertion;
use envoy_math::Aabb;
use rayon::prelude::*;
use std::fmt;
use std::str::FromStr;

/// Which builder to run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Builder {
    /// Reference recursive top-down SAH with a full sweep over sorted centroids ([`sah`]).
    Sah,
    /// Parallel linear BVH after Karras 2012, with SAH leaf collapse ([`lbvh`]).
    Lbvh,
    /// Parallel binned SAH after Wald 2007 ([`binned`]); the default.
    #[default]
    Binned,
    /// Parallel locally-ordered clustering after Meister & Bittner 2018 ([`ploc`]).
    Ploc,
    /// The LBVH improved by treelet restructuring after Karras & Aila 2013 ([`trbvh`]).
    Trbvh,
    /// Spatial-split BVH after Stich et al. 2009 ([`sbvh`]): triangles that cross a split
    /// plane are clipped and referenced from both sides.
    Sbvh,
    /// Morton-code splits with no SAH (`morton_wide`). A [`crate::TriangleBvh`] in a wide
    /// layout gets its nodes and packs straight from the sorted keys, with no binary tree: the
    /// fastest build, for scenes rebuilt every frame. Through [`build_bvh2`] (and for the binary
    /// layouts, the tree over clusters, or with [`BuildOptions::optimize`]) it makes the binary
    /// tree of the same splits, serially.
    Morton,
}

impl Builder {
    /// Every builder, in the order the CLI lists them.
    pub const ALL: &'static [Builder] = &[
        Builder::Sah,
        Builder::Binned,
        Builder::Lbvh,
        Builder::Ploc,
        Builder::Trbvh,
        Builder::Sbvh,
        Builder::Morton,
    ];

    /// The builder used when none is named: the best one available — `binned`, whose trees
    /// are within a fraction of a percent of the full sweep's SAH cost at a fraction of its
    /// build time, on every thread.
    pub const fn best() -> Builder {
        Builder::Binned
    }

    /// The builder's name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Builder::Sah => "sah",
            Builder::Lbvh => "lbvh",
            Builder::Binned => "binned",
            Builder::Ploc => "ploc",
            Builder::Trbvh => "trbvh",
            Builder::Sbvh => "sbvh",
            Builder::Morton => "morton",
        }
    }

    /// True for the builders that may reference a primitive from several leaves, each time
    /// through a box holding only part of it (`sbvh`); the others reference every primitive
    /// once, through a box holding all of it.
    pub const fn splits_primitives(self) -> bool {
        matches!(self, Builder::Sbvh)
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
    /// SAH constants used to decide splits and leaves (by every builder but
    /// [`Builder::Morton`], which splits at Morton-code bits alone). [`BuildOptions::with_builder`] picks
    /// them per builder (the LBVH's are [`lbvh::LBVH_SAH`]); [`BuildOptions::default`] and a
    /// struct update from it have the textbook ones, [`SahCost::default`].
    pub sah: SahCost,
    /// Morton code length for the LBVH builder.
    pub morton_bits: MortonBits,
    /// How the LBVH builder makes its radix tree (the same tree either way).
    pub lbvh_tree: LbvhTree,
    /// Spatial-split settings for the SBVH builder.
    pub sbvh: SbvhOptions,
    /// The node layout a [`crate::TriangleBvh`] traces (the builders make a [`Bvh2`] and a wide
    /// layout is collapsed from it, except [`Builder::Morton`], which makes the wide layouts
    /// straight from its keys).
    pub layout: Layout,
    /// An optimizer run on the builder's tree before it is returned (none by default):
    /// reinsertion ([`crate::optimize::reinsertion`]) works after any builder (the Morton
    /// builder then makes a binary tree first, see [`Builder::Morton`]).
    pub optimize: Option<Reinsertion>,
    /// How a [`crate::TriangleBvh`] groups triangles into clusters before building; with
    /// anything but [`Partition::None`] the tree is built over clusters ([`crate::cluster`]).
    pub partition: Partition,
    /// The largest cluster, for a `partition` other than [`Partition::None`].
    pub cluster_size: ClusterSize,
}

/// The deepest `max_depth` a top-down builder accepts.
pub const MAX_DEPTH: u32 = 64;

/// The deepest tree any builder makes (in nodes, root = 1); traversal stacks are sized by it.
/// The LBVH's depth is bounded by its key length plus the 32-bit index tie-break (≤ 97).
pub const MAX_TREE_DEPTH: u32 = 128;

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            builder: Builder::best(),
            max_leaf_size: 8,
            max_depth: MAX_DEPTH,
            sah: SahCost::default(),
            morton_bits: MortonBits::default(),
            lbvh_tree: LbvhTree::default(),
            sbvh: SbvhOptions::default(),
            layout: Layout::default(),
            optimize: None,
            partition: Partition::None,
            cluster_size: ClusterSize::default(),
        }
    }
}

impl BuildOptions {
    /// The options with out-of-range limits brought into range.
    pub(crate) fn clamped(&self) -> Self {
        Self {
            max_leaf_size: self.max_leaf_size.max(1),
            max_depth: self.max_depth.clamp(1, MAX_DEPTH),
            ..*self
        }
    }

    /// Default options with the given builder, and the SAH constants tuned for it: the
    /// textbook ones ([`SahCost::default`]) except for the LBVH, which costs its leaves per
    /// pack of 4 ([`lbvh::LBVH_SAH`]).
    pub fn with_builder(builder: Builder) -> Self {
        let sah = match builder {
            Builder::Lbvh => lbvh::LBVH_SAH,
            _ => SahCost::default(),
        };
        Self {
            builder,
            sah,
            ..Self::default()
        }
    }
}

/// Buffers that builders reuse from one build to the next.
///
/// A renderer that rebuilds every frame keeps one of these (or a [`crate::TriangleBvh`], which
/// holds one) and builds into it: on some machines touching freshly allocated pages costs more
/// than the build itself (about 1 ms per MiB was measured on the 2-core CI machine), and reuse
/// avoids it. Holds roughly 100 bytes per primitive between builds; drop it to free them.
#[derive(Default)]
pub struct BuildScratch {
    /// Primitive boxes (filled by callers that compute them, such as `TriangleBvh`).
    pub(crate) boxes: Vec<Aabb>,
    /// Ids of the primitives kept.
    ids: Vec<u32>,
    lbvh: lbvh::LbvhScratch,
    binned: binned::BinnedScratch,
    trbvh: trbvh::TrbvhScratch,
    morton: morton_wide::MortonScratch,
    /// The wide collapse (width and options) the builds are asked to solve as they go.
    collapse_request: Option<(usize, CollapseOptions)>,
}

impl BuildScratch {
    /// Asks the builds that follow to solve the DP of a collapse into `width`-wide nodes under
    /// `options` as they build, where the builder can (the LBVH's top-down pass), or not to
    /// (`None`). See [`BuildScratch::solved_collapse`].
    pub(crate) fn request_collapse(&mut self, request: Option<(usize, CollapseOptions)>) {
        self.collapse_request = request;
    }

    /// The collapse DP table of the tree last built, when its build solved the requested one.
    pub(crate) fn solved_collapse(&self) -> Option<SolvedTable<'_>> {
        self.lbvh.solved_collapse()
    }

    /// Bytes these buffers hold (their capacities).
    pub(crate) fn held_bytes(&self) -> usize {
        use crate::memory::capacity_bytes;
        capacity_bytes(&self.boxes)
            + capacity_bytes(&self.ids)
            + self.lbvh.held_bytes()
            + self.binned.held_bytes()
            + self.trbvh.held_bytes()
            + self.morton.held_bytes()
    }
}

impl std::fmt::Debug for BuildScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BuildScratch")
            .field("capacity", &self.ids.capacity())
            .finish_non_exhaustive()
    }
}

/// What one pass over the primitives' boxes found ([`collect_boxes`], or [`BoxCheck::of`]):
/// how many are valid (finite and non-empty), and the bounds of `min + max` of those. The
/// builders take it so that none of them checks the boxes again: with it, a mesh with a few
/// degenerate triangles costs one pass more than one without (the list of valid ids), not four.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct BoxCheck {
    /// Valid boxes.
    pub(crate) valid: usize,
    /// The bounds of `min + max` of the valid boxes.
    pub(crate) centre_sums: Aabb,
}

impl BoxCheck {
    /// No box at all: the start of a count.
    pub(crate) const NONE: Self = Self {
        valid: 0,
        centre_sums: Aabb::EMPTY,
    };

    /// Checks `boxes` in one parallel pass.
    pub(crate) fn of(boxes: &[Aabb]) -> Self {
        boxes
            .par_chunks(1 << 14)
            .map(|c| {
                let mut check = BoxCheck::NONE;
                for b in c.iter().filter(|b| b.is_valid() && b.is_finite()) {
                    check.valid += 1;
                    check.centre_sums = check.centre_sums.grow_point_finite(b.min + b.max);
                }
                check
            })
            .reduce(
                || BoxCheck::NONE,
                |a, b| BoxCheck {
                    valid: a.valid + b.valid,
                    centre_sums: a.centre_sums.union_finite(b.centre_sums),
                },
            )
    }

    /// True when every one of `n` boxes is valid.
    pub(crate) fn all(&self, n: usize) -> bool {
        self.valid == n
    }
}

/// Writes into `ids` the primitives with finite, non-empty boxes, ascending; `check`, when
/// known, saves the pass that finds whether they all are.
pub(crate) fn collect_valid_ids(boxes: &[Aabb], check: Option<BoxCheck>, ids: &mut Vec<u32>) {
    let valid = |b: &Aabb| b.is_valid() && b.is_finite();
    let all = match check {
        Some(c) => c.all(boxes.len()),
        None => boxes.par_iter().with_min_len(1 << 12).all(valid),
    };
    if all {
        // The common case, written straight into the reused buffer.
        (0..boxes.len() as u32)
            .into_par_iter()
            .collect_into_vec(ids);
    } else {
        // Each chunk lists its own valid ids, and the lists are joined in order: a filtered
        // `par_extend` (rayon's linked list of vectors for an unindexed iterator) cost about
        // 6 ns a box, 8% of the Morton build of sponza (one degenerate triangle of 66K).
        const CHUNK: usize = 1 << 15;
        let parts: Vec<Vec<u32>> = boxes
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                let base = (c * CHUNK) as u32;
                (0..chunk.len() as u32)
                    .filter(|&i| valid(&chunk[i as usize]))
                    .map(|i| base + i)
                    .collect()
            })
            .collect();
        ids.clear();
        ids.reserve(parts.iter().map(Vec::len).sum());
        for part in &parts {
            ids.extend_from_slice(part);
        }
    }
}

/// Builds an LBVH like [`build_bvh2`] with [`Builder::Lbvh`], also returning the time spent in
/// each phase (for the build benchmark's breakdown).
pub fn build_lbvh_timed(
    boxes: &[Aabb],
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) -> LbvhTimings {
    let options = BuildOptions {
        builder: Builder::Lbvh,
        ..options.clamped()
    };
    build_lbvh(boxes, None, &options, scratch, out)
}

/// The primitives to build over and the bounds of `min + max` of their boxes: `None` for all
/// of `boxes` when every box is valid, else the list of valid ones, made in `ids`. `check`
/// ([`collect_boxes`]'s answer) saves the pass that finds both.
fn valid_prims<'s>(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    ids: &'s mut Vec<u32>,
) -> (Option<&'s [u32]>, Aabb) {
    let check = check.unwrap_or_else(|| BoxCheck::of(boxes));
    if check.all(boxes.len()) {
        (None, check.centre_sums)
    } else {
        collect_valid_ids(boxes, Some(check), ids);
        (Some(&ids[..]), check.centre_sums)
    }
}

/// Builds with the binned builder over every valid primitive (`check` as for
/// [`collect_valid_ids`]): the fallback of the builders whose limits an input exceeds.
fn build_binned_fallback(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) {
    collect_valid_ids(boxes, check, &mut scratch.ids);
    binned::build_into(boxes, options, &mut scratch.ids, &mut scratch.binned, out);
}

/// The LBVH entry point: checks the boxes (and finds the centre bounds) in one pass, unless
/// `check` already gives them, and only when some box is invalid makes the list of valid
/// ones.
fn build_lbvh(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) -> LbvhTimings {
    let t = std::time::Instant::now();
    let (ids, sums) = valid_prims(boxes, check, &mut scratch.ids);
    let n = ids.map_or(boxes.len(), <[u32]>::len);
    if n == 0 {
        out.nodes.clear();
        out.prim_indices.clear();
        return LbvhTimings::default();
    }
    if n > lbvh::MAX_PRIMS {
        // Beyond what the LBVH's node tags can count (2^31 primitives): the binned builder.
        build_binned_fallback(boxes, check, options, scratch, out);
        return LbvhTimings::default();
    }
    let bounds_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut timings = lbvh::build_into(boxes, ids, &sums, options, &mut scratch.lbvh, out);
    timings.morton_ms += bounds_ms;
    timings
}

/// The Morton builder ([`Builder::Morton`]) over `mesh`'s triangles (`boxes[i]` is triangle
/// `i`'s box, `check` as for [`build_bvh2_into_checked`]): a `W`-wide tree and its packs
/// of four, straight from the keys, into `tree` and `packs`. Returns how many triangles it
/// holds.
#[allow(clippy::too_many_arguments)]
pub(crate) fn build_morton_wide<const W: usize>(
    mesh: &TriangleMesh<'_>,
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    tree: &mut crate::bvh::WideBvh<W>,
    packs: &mut Vec<crate::intersect::TrianglePack<4>>,
) -> Result<usize, crate::bvh::CollapseError> {
    let options = options.clamped();
    let (ids, sums) = valid_prims(boxes, check, &mut scratch.ids);
    let n = ids.map_or(boxes.len(), <[u32]>::len);
    let leaf = options.max_leaf_size;
    morton_wide::build::<W>(
        mesh,
        boxes,
        ids,
        &sums,
        leaf,
        &mut scratch.morton,
        tree,
        packs,
    )?;
    Ok(n)
}

/// The PLOC entry point (valid primitives as for the LBVH); falls back to the binned builder
/// for inputs beyond its key format or depth limit.
fn build_ploc(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) {
    let (ids, sums) = valid_prims(boxes, check, &mut scratch.ids);
    let n = ids.map_or(boxes.len(), <[u32]>::len);
    if n == 0 {
        out.nodes.clear();
        out.prim_indices.clear();
    } else if n > lbvh::MAX_PRIMS || !ploc::build_into(boxes, ids, &sums, options, out) {
        build_binned_fallback(boxes, check, options, scratch, out);
    }
}

/// The TRBVH entry point: an LBVH with one primitive per leaf, restructured.
fn build_trbvh(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) {
    let fine = BuildOptions {
        max_leaf_size: 1,
        ..*options
    };
    let mut lbvh = std::mem::take(&mut scratch.trbvh.input);
    build_lbvh(boxes, check, &fine, scratch, &mut lbvh);
    if lbvh.is_empty() {
        out.nodes.clear();
        out.prim_indices.clear();
    } else {
        trbvh::optimize_into(&lbvh, options, &mut scratch.trbvh, out);
    }
    scratch.trbvh.input = lbvh;
}

/// Builds a BVH2 over primitives given by their boxes (`boxes[i]` is primitive `i`).
pub fn build_bvh2(boxes: &[Aabb], options: &BuildOptions) -> Bvh2 {
    let mut out = Bvh2::empty();
    build_bvh2_into(boxes, options, &mut BuildScratch::default(), &mut out);
    out
}

/// As [`build_bvh2`], reusing the memory of `scratch` and of the previous tree in `out`.
pub fn build_bvh2_into(
    boxes: &[Aabb],
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) {
    build_bvh2_into_checked(boxes, None, None, options, scratch, out);
}

/// Fills `boxes` with the box of every triangle of `mesh` that can be hit, the empty box for
/// the others (as [`TriangleMesh::hittable_bounds`]), in parallel, and returns what
/// [`build_bvh2_into_checked`] can use: how many can be hit, and the bounds of `min + max` of
/// their boxes ([`BoxCheck`]). Finding them while the boxes are made saves the builders a pass
/// over them (and, when some triangle cannot be hit, three).
///
/// Four triangles at a time, their corners transposed into SSE lanes (`simd_box::F4`): the
/// checks (finite corners, non-zero normal) and the min/max are then one instruction per axis
/// for all four. The same operations in the same order as `hittable_bounds`, so the same boxes
/// bit for bit (tested); the bounds of `min + max` are gathered per lane first, so where a
/// `−0` and a `+0` tie they may keep the other one than the one-at-a-time fold did.
///
/// Measured (1M-triangle sphere, warm `TriangleBvh::rebuild`, 2-core Zen 5 EPYC): one triangle
/// at a time 6.7–6.8 ms on one thread and 3.5 on two, four at a time 3.9–4.0 and 2.2; the whole
/// BVH8 rebuild 58.2–58.5 → 54.7–55.2 ms and 33.8–33.9 → 31.9–32.3 (finiteness then tested as
/// `x − x == 0`; the `|x| < ∞` form here, measured later on a host running at half that speed:
/// 113.7 / 115.0 → 110.2 / 109.6 ms and 65.5 → 63.4).
pub(crate) fn collect_boxes(mesh: &TriangleMesh<'_>, boxes: &mut Vec<Aabb>) -> BoxCheck {
    use envoy_math::{Float, Lane, Mask, Vec3};
    use simd_box::F4;
    type V = Vec3<F4>;
    const CHUNK: usize = 1 << 14;
    // Lane-wise `if a < b { a } else { b }` (and `>`): `Aabb::union_finite`'s rule, so that
    // the boxes are `hittable_bounds`' bit for bit.
    let lo = |a: V, b: V| V::new(a.x.fast_min(b.x), a.y.fast_min(b.y), a.z.fast_min(b.z));
    let hi = |a: V, b: V| V::new(a.x.fast_max(b.x), a.y.fast_max(b.y), a.z.fast_max(b.z));
    // The four lanes' boxes.
    let lane_boxes = |min: V, max: V| -> [Aabb; 4] {
        let (lx, ly, lz) = (min.x.to_array(), min.y.to_array(), min.z.to_array());
        let (hx, hy, hz) = (max.x.to_array(), max.y.to_array(), max.z.to_array());
        std::array::from_fn(|j| {
            Aabb::new(
                Vec3::new(lx[j], ly[j], lz[j]),
                Vec3::new(hx[j], hy[j], hz[j]),
            )
        })
    };
    /// Per chunk: the lane-wise bounds of `min + max` of the hittable triangles' boxes, and
    /// how many there are.
    type Sums = (V, V, usize);
    let init = || -> Sums {
        (
            Vec3::splat(F4::splat(f32::INFINITY)),
            Vec3::splat(F4::splat(f32::NEG_INFINITY)),
            0,
        )
    };
    let n = mesh.triangle_count();
    let (sum_lo, sum_hi, valid) = crate::memory::par_fill_groups::<Aabb, Sums, 4>(
        boxes,
        n,
        CHUNK,
        init,
        |i, k, (sum_lo, sum_hi, count): &mut Sums| {
            // The last group repeats its last triangle in the unused lanes.
            let t: [[Vec3; 3]; 4] = std::array::from_fn(|j| mesh.triangle(i + j.min(k - 1)));
            let corner = |c: usize| {
                let lanes =
                    |f: fn(Vec3) -> f32| F4::from_array(std::array::from_fn(|j| f(t[j][c])));
                V::new(lanes(|p| p.x), lanes(|p| p.y), lanes(|p| p.z))
            };
            let (a, b, c) = (corner(0), corner(1), corner(2));
            let zero = F4::splat(0.0);
            // `|x| < ∞` fails for an infinite or NaN `x`.
            let inf = F4::splat(f32::INFINITY);
            let finite =
                |p: V| p.x.abs().simd_lt(inf) & p.y.abs().simd_lt(inf) & p.z.abs().simd_lt(inf);
            let normal = (b - a).cross(c - a);
            let hittable = finite(a)
                & finite(b)
                & finite(c)
                & (normal.x.simd_ne(zero) | normal.y.simd_ne(zero) | normal.z.simd_ne(zero));
            let (min, max) = (lo(lo(a, b), c), hi(hi(a, b), c));
            let s = min + max;
            // Only the hittable lanes' sums count (a lane of ±∞ leaves the bounds alone).
            let none = |x: f32| V::splat(F4::splat(x));
            let s_lo = V::select(hittable, s, none(f32::INFINITY));
            let s_hi = V::select(hittable, s, none(f32::NEG_INFINITY));
            (*sum_lo, *sum_hi) = (lo(*sum_lo, s_lo), hi(*sum_hi, s_hi));
            let mask = hittable.bitmask();
            // The repeated lanes of the last group are not counted.
            *count += (mask & ((1 << k) - 1)).count_ones() as usize;
            let made = lane_boxes(min, max);
            std::array::from_fn(|j| {
                if mask & (1 << j) != 0 {
                    made[j]
                } else {
                    Aabb::EMPTY
                }
            })
        },
        |a, b| (lo(a.0, b.0), hi(a.1, b.1), a.2 + b.2),
    );
    BoxCheck {
        valid,
        centre_sums: lane_boxes(sum_lo, sum_hi)
            .into_iter()
            .fold(Aabb::EMPTY, Aabb::union_finite),
    }
}

/// As [`build_bvh2_into`]; `check` is [`collect_boxes`]'s answer for `boxes` (or `None`
/// when not known), and `triangles` (when given) the mesh whose triangle `i` has box
/// `boxes[i]`, for the builders that clip primitives. Returns how many distinct primitives the
/// tree holds (`out.prim_indices.len()` unless the builder splits primitives).
pub(crate) fn build_bvh2_into_checked(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    triangles: Option<&TriangleMesh<'_>>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) -> usize {
    let options = options.clamped();
    // The table solved with the previous tree is not this one's.
    scratch.lbvh.collapse_solved = None;
    let distinct = build_tree(boxes, check, triangles, &options, scratch, out);
    if let Some(settings) = &options.optimize {
        crate::optimize::reinsertion::optimize(out, &options, settings);
    }
    distinct
}

/// The builder's part of [`build_bvh2_into_checked`] (`options` clamped); returns how many
/// distinct primitives the tree holds.
fn build_tree(
    boxes: &[Aabb],
    check: Option<BoxCheck>,
    triangles: Option<&TriangleMesh<'_>>,
    options: &BuildOptions,
    scratch: &mut BuildScratch,
    out: &mut Bvh2,
) -> usize {
    let options = *options;
    match options.builder {
        // These check the boxes themselves, in the same pass as their centre bounds.
        Builder::Lbvh => {
            // The pass solves the requested collapse's DP only for a tree that stays as it
            // builds it (the reinsertion optimiser changes it), and only here: the builders
            // that start from an LBVH tree (TRBVH) change it too.
            scratch.lbvh.collapse = scratch
                .collapse_request
                .filter(|_| options.optimize.is_none());
            build_lbvh(boxes, check, &options, scratch, out);
            scratch.lbvh.collapse = None;
            return out.prim_indices.len();
        }
        Builder::Ploc => {
            build_ploc(boxes, check, &options, scratch, out);
            return out.prim_indices.len();
        }
        Builder::Trbvh => {
            build_trbvh(boxes, check, &options, scratch, out);
            return out.prim_indices.len();
        }
        Builder::Morton => {
            let (ids, sums) = valid_prims(boxes, check, &mut scratch.ids);
            if ids.map_or(boxes.len(), <[u32]>::len) > lbvh::MAX_PRIMS {
                // Beyond 32-bit key ranges: the binned builder, as for the LBVH.
                build_binned_fallback(boxes, check, &options, scratch, out);
                return out.prim_indices.len();
            }
            let leaf = options.max_leaf_size;
            morton_wide::build_bvh2(boxes, ids, &sums, leaf, &mut scratch.morton, out);
            return out.prim_indices.len();
        }
        Builder::Sah | Builder::Binned | Builder::Sbvh => {}
    }
    collect_valid_ids(boxes, check, &mut scratch.ids);
    if scratch.ids.is_empty() {
        out.nodes.clear();
        out.prim_indices.clear();
        return 0;
    }
    if options.builder == Builder::Binned && binned::curve_order_pays(boxes, &scratch.ids) {
        lbvh::sort_along_curve(boxes, &mut scratch.ids, check, &mut scratch.lbvh);
    }
    match options.builder {
        Builder::Sah => *out = sah::build(&scratch.ids, boxes, &options),
        Builder::Sbvh => {
            match triangles {
                Some(mesh) => {
                    sbvh::build_into(boxes, &scratch.ids, &sbvh::Triangles(mesh), &options, out)
                }
                None => sbvh::build_into(boxes, &scratch.ids, &sbvh::Boxes, &options, out),
            }
            return scratch.ids.len();
        }
        _ => binned::build_into(boxes, &options, &mut scratch.ids, &mut scratch.binned, out),
    }
    out.prim_indices.len()
}

/// Helpers shared by the builders' unit tests.
#[cfg(test)]
pub(crate) mod test_support {
    use super::{BuildOptions, Builder, build_bvh2};
    use crate::rays::Pcg32;
    use envoy_math::{Aabb, Vec3};

    /// `n` small random boxes in a 10³ cube.
    pub fn random_boxes(n: usize, seed: u64) -> Vec<Aabb> {
        let mut rng = Pcg32::new(seed);
        (0..n)
            .map(|_| {
                let p = Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 10.0;
                Aabb::new(p, p + Vec3::splat(rng.next_f32() * 0.3))
            })
            .collect()
    }

    /// Asserts that `builder` makes the same tree on one thread and on two.
    pub fn assert_same_tree_on_one_and_two_threads(boxes: &[Aabb], builder: Builder) {
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| build_bvh2(boxes, &BuildOptions::with_builder(builder)))
        };
        let (a, b) = (run(1), run(2));
        assert_eq!(a.nodes, b.nodes);
        assert_eq!(a.prim_indices, b.prim_indices);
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
        assert!(
            err.to_string()
                .contains("available: sah, binned, lbvh, ploc, trbvh, sbvh, morton")
        );
    }

    #[test]
    fn every_builder_honours_the_pack_width() {
        // Costing leaves per pack of 4 makes leaves of up to 4 primitives as cheap as leaves of
        // one: fewer, fuller leaves. The LBVH's collapse is the optimal one for its radix tree,
        // so under the pack cost its tree is never dearer than the tree costed per primitive.
        let boxes = test_support::random_boxes(20_000, 17);
        let packed = SahCost {
            pack_width: 4,
            ..SahCost::default()
        };
        // The Morton builder makes no surface-area choice.
        for &builder in Builder::ALL.iter().filter(|&&b| b != Builder::Morton) {
            let build = |sah| {
                build_bvh2(
                    &boxes,
                    &BuildOptions {
                        sah,
                        ..BuildOptions::with_builder(builder)
                    },
                )
            };
            let (plain, wide) = (build(SahCost::default()), build(packed));
            // Spatial splits clip primitives' boxes to the nodes they end up in.
            let valid = if builder.splits_primitives() {
                wide.validate_clipped(Some(&boxes))
            } else {
                wide.validate(Some(&boxes))
            };
            valid.unwrap_or_else(|e| panic!("{builder:?}: {e}"));
            let (a, b) = (plain.stats(), wide.stats());
            assert!(
                b.leaves < a.leaves && b.mean_leaf_size() > a.mean_leaf_size(),
                "{builder:?}: {} leaves (mean {:.2}) with packs, {} (mean {:.2}) without",
                b.leaves,
                b.mean_leaf_size(),
                a.leaves,
                a.mean_leaf_size()
            );
            if builder == Builder::Lbvh {
                let (cp, cw) = (plain.sah_cost(packed), wide.sah_cost(packed));
                assert!(cw <= cp * (1.0 + 1e-6), "lbvh: {cw} > {cp}");
            }
        }
    }

    #[test]
    fn triangle_boxes_are_the_hittable_bounds_four_at_a_time() {
        // Against the one-triangle-at-a-time definition, bit for bit: every length around the
        // groups of four and the chunks, with and without unhittable triangles (NaN and
        // infinite corners, zero area, a needle) in every lane position.
        let sphere = crate::procedural::sphere(120, 200);
        let (mut p, idx) = (sphere.positions().to_vec(), sphere.indices().to_vec());
        let v = p.len() as u32;
        p.extend([
            [f32::NAN, 0.0, 0.0],
            [0.0, f32::INFINITY, 0.0],
            [1.0, 1.0, 1.0],
            [2.0, 2.0, 2.0],
            [3.0, 3.0, 3.0],
            [f32::MAX, -f32::MAX, f32::MAX],
            [-0.0, -0.0, -0.0],
        ]);
        let bad = [
            [v, 1, 2],
            [0, v + 1, 2],
            [v + 2, v + 3, v + 4],
            [v + 2, v + 2, v + 3],
        ];
        let huge = [v + 5, 0, 1];
        // Corners at −0 and +0 (vertex 0 of the sphere is on an axis): boxes keep their signs.
        let signed_zero = [v + 6, v + 2, 0];
        for n in [0, 1, 3, 4, 5, 17, 16_384, 16_389, idx.len()] {
            for with_bad in [false, true] {
                let mut tris = idx[..n.min(idx.len())].to_vec();
                if with_bad {
                    for (k, t) in bad.iter().enumerate() {
                        let at = (k * 7 + 2).min(tris.len());
                        tris.insert(at, *t);
                    }
                }
                tris.push(huge);
                tris.push(signed_zero);
                let mesh = TriangleMesh::from_slices(&p, &tris).unwrap();
                let mut boxes = Vec::new();
                let sums = collect_boxes(&mesh, &mut boxes);
                assert_eq!(boxes.len(), mesh.triangle_count());
                let mut expected = BoxCheck::NONE;
                for (t, b) in boxes.iter().enumerate() {
                    let e = mesh.hittable_bounds(t);
                    // Bits, so that a −0 / +0 difference shows.
                    let bits = |b: &Aabb| {
                        [b.min.to_array(), b.max.to_array()].map(|v| v.map(f32::to_bits))
                    };
                    assert_eq!(bits(b), bits(&e), "n {n}, triangle {t}");
                    if e.is_valid() && e.is_finite() {
                        expected.valid += 1;
                        expected.centre_sums =
                            expected.centre_sums.grow_point_finite(e.min + e.max);
                    }
                }
                assert_eq!(sums, expected, "n {n}, bad {with_bad}");
                assert_eq!(BoxCheck::of(&boxes), expected, "n {n}, bad {with_bad}");
            }
        }
    }

    #[test]
    fn pack_costs_round_up_to_whole_packs() {
        let c = SahCost {
            intersection: 2.0,
            pack_width: 4,
            ..SahCost::default()
        };
        let packs: Vec<u32> = (0..10).map(|n| c.packs(n)).collect();
        assert_eq!(packs, [0, 1, 1, 1, 1, 2, 2, 2, 2, 3]);
        assert_eq!(c.leaf_cost(5), 4.0);
        for pack_width in [0, 1] {
            let c = SahCost {
                pack_width,
                ..SahCost::default()
            };
            assert_eq!(c.packs(7), 7);
        }
    }
}
