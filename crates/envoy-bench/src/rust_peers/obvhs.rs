//! The `obvhs` crate: PLOC builder (with reinsertion, and spatial pre-splits in its slow
//! presets), traversed as its BVH2 or as its compressed 8-wide CWBVH.
//!
//! Build = `build_bvh2_from_tris` / `build_cwbvh_from_tris` with one of the crate's
//! `BvhBuildParams` presets, then the triangles copied into leaf order (what the crate's docs
//! suggest instead of an indirection per test, and what Envoy's build does too). Queries are
//! the crate's closest-hit `ray_traverse` and its early-exit `ray_traverse_miss` (the CWBVH
//! versions intersect the child boxes with SIMD), with the crate's own two-sided Möller–Trumbore
//! `Triangle::intersect`. The crate parallelises its build with rayon on the calling pool (its
//! `parallel` feature), so `--threads` controls it like Envoy's.
//!
//! Known disagreement: on the bunny's incoherent rays (origins inside the bounds) the CWBVH
//! layout misses a few hits a few 1e-5 from the ray origin (about 1 ray in 10^4), which the
//! BVH2 layout, with the same triangle test, finds; so it is the CWBVH traversal (its
//! quantised child boxes or its box test near `t = 0`), not the triangle test. The smoke
//! run's 99.9% threshold holds. The CWBVH traversal stack holds 32 entries and saturates
//! (does not panic) on deeper trees.

use super::{Counted, RayPeer, hit_record};
use envoy::{Hit, Ray, TriangleMesh};
use obvhs::BvhBuildParams;
use obvhs::bvh2::Bvh2;
use obvhs::bvh2::builder::build_bvh2_from_tris;
use obvhs::cwbvh::CwBvh;
use obvhs::cwbvh::builder::build_cwbvh_from_tris;
use obvhs::ray::{Ray as ORay, RayHit};
use obvhs::triangle::Triangle;
use obvhs_glam::Vec3A;
use std::time::Duration;

/// The tree layout traversed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layout {
    /// The binary BVH (leaves collapsed to up to 8 triangles by the preset's cost).
    Bvh2,
    /// The compressed 8-wide BVH (up to 3 triangles a leaf, the crate's maximum).
    Cwbvh,
}

impl Layout {
    /// Both layouts.
    pub const ALL: [Layout; 2] = [Layout::Bvh2, Layout::Cwbvh];

    /// Name in peer names.
    pub const fn name(self) -> &'static str {
        match self {
            Layout::Bvh2 => "bvh2",
            Layout::Cwbvh => "cwbvh",
        }
    }
}

/// One of the crate's `BvhBuildParams` presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Preset {
    /// `fastest_build`: PLOC search distance 1, no reinsertion, one triangle a leaf.
    Fastest,
    /// `very_fast_build`.
    VeryFast,
    /// `fast_build`.
    Fast,
    /// `medium_build`: "around the same build time as Embree but with faster traversal".
    Medium,
    /// `slow_build`: spatial pre-splits, 128-bit Morton codes, more reinsertion.
    Slow,
    /// `very_slow_build`.
    VerySlow,
}

impl Preset {
    /// Every preset, fastest build first.
    pub const ALL: [Preset; 6] = [
        Preset::Fastest,
        Preset::VeryFast,
        Preset::Fast,
        Preset::Medium,
        Preset::Slow,
        Preset::VerySlow,
    ];

    /// Name in peer names.
    pub const fn name(self) -> &'static str {
        match self {
            Preset::Fastest => "fastest",
            Preset::VeryFast => "very-fast",
            Preset::Fast => "fast",
            Preset::Medium => "medium",
            Preset::Slow => "slow",
            Preset::VerySlow => "very-slow",
        }
    }

    fn params(self) -> BvhBuildParams {
        match self {
            Preset::Fastest => BvhBuildParams::fastest_build(),
            Preset::VeryFast => BvhBuildParams::very_fast_build(),
            Preset::Fast => BvhBuildParams::fast_build(),
            Preset::Medium => BvhBuildParams::medium_build(),
            Preset::Slow => BvhBuildParams::slow_build(),
            Preset::VerySlow => BvhBuildParams::very_slow_build(),
        }
    }
}

/// The mesh as the crate's triangles, made once per mesh outside the timings (like Embree's
/// shared buffers): the builders take `&[Triangle]`.
pub fn triangles(mesh: &TriangleMesh<'_>) -> Vec<Triangle> {
    (0..mesh.triangle_count())
        .map(|i| {
            let [a, b, c] = mesh.triangle(i);
            let v = |p: envoy::Vec3| Vec3A::new(p.x, p.y, p.z);
            Triangle {
                v0: v(a),
                v1: v(b),
                v2: v(c),
            }
        })
        .collect()
}

enum Tree {
    Bvh2(Bvh2),
    Cwbvh(CwBvh),
}

/// A built obvhs tree with its leaf-ordered triangles.
pub struct Scene<'m> {
    mesh: &'m TriangleMesh<'static>,
    tree: Tree,
    /// Triangles in the tree's primitive order (a pre-split triangle appears more than once).
    tris: Vec<Triangle>,
    /// The mesh index of each entry of `tris` (a copy of the tree's `primitive_indices`, kept
    /// here so both layouts map back the same way; counted once in the memory figure).
    ids: Vec<u32>,
}

impl<'m> Scene<'m> {
    /// Builds `layout` with `preset` over `tris` (from [`triangles`] of `mesh`), on the
    /// calling rayon pool.
    pub fn build(
        mesh: &'m TriangleMesh<'static>,
        tris: &[Triangle],
        layout: Layout,
        preset: Preset,
    ) -> Self {
        let mut core = Duration::ZERO;
        let (tree, ids) = if tris.is_empty() {
            // The builders index the first primitive; an empty mesh is an empty tree.
            (Tree::Cwbvh(CwBvh::default()), Vec::new())
        } else {
            match layout {
                Layout::Bvh2 => {
                    let t = build_bvh2_from_tris(tris, preset.params(), &mut core);
                    let ids = t.primitive_indices.clone();
                    (Tree::Bvh2(t), ids)
                }
                Layout::Cwbvh => {
                    let t = build_cwbvh_from_tris(tris, preset.params(), &mut core);
                    let ids = t.primitive_indices.clone();
                    (Tree::Cwbvh(t), ids)
                }
            }
        };
        let tris = ids.iter().map(|&i| tris[i as usize]).collect();
        Self {
            mesh,
            tree,
            tris,
            ids,
        }
    }

    /// The crate's ray, or `None` for a ray Envoy treats as missing everything.
    #[inline]
    fn ray(ray: &Ray) -> Option<ORay> {
        ray.is_valid().then(|| {
            ORay::new(
                Vec3A::new(ray.origin.x, ray.origin.y, ray.origin.z),
                Vec3A::new(ray.dir.x, ray.dir.y, ray.dir.z),
                ray.tmin,
                ray.tmax,
            )
        })
    }

    #[inline]
    fn closest(&self, r: ORay, tests: &mut u64) -> RayHit {
        let mut hit = RayHit::none();
        let test = |ray: &ORay, slot: usize| {
            *tests += 1;
            self.tris[slot].intersect(ray)
        };
        match &self.tree {
            Tree::Bvh2(t) => t.ray_traverse(r, &mut hit, test),
            Tree::Cwbvh(t) => t.ray_traverse(r, &mut hit, test),
        };
        hit
    }

    #[inline]
    fn any(&self, r: ORay, tests: &mut u64) -> bool {
        let test = |ray: &ORay, slot: usize| {
            *tests += 1;
            self.tris[slot].intersect(ray)
        };
        !match &self.tree {
            Tree::Bvh2(t) => t.ray_traverse_miss(r, test),
            Tree::Cwbvh(t) => t.ray_traverse_miss(r, test),
        }
    }
}

impl RayPeer for Scene<'_> {
    #[inline]
    fn intersect(&self, ray: &Ray) -> Hit {
        let Some(r) = Self::ray(ray) else {
            return Hit::MISS;
        };
        let h = self.closest(r, &mut 0);
        // `ray_traverse` only records hits before the ray's `tmax`.
        if h.primitive_id == obvhs::ray::INVALID_ID {
            return Hit::MISS;
        }
        hit_record(self.mesh, ray, self.ids[h.primitive_id as usize], h.t)
    }

    #[inline]
    fn occluded(&self, ray: &Ray) -> bool {
        Self::ray(ray).is_some_and(|r| self.any(r, &mut 0))
    }

    fn memory_bytes(&self) -> Option<usize> {
        let nodes = match &self.tree {
            Tree::Bvh2(t) => std::mem::size_of_val(t.nodes.as_slice()),
            Tree::Cwbvh(t) => std::mem::size_of_val(t.nodes.as_slice()),
        };
        Some(
            nodes
                + std::mem::size_of_val(self.ids.as_slice())
                + std::mem::size_of_val(self.tris.as_slice()),
        )
    }

    fn count(&self, ray: &Ray, any: bool) -> Option<Counted> {
        // The traversal calls back per triangle only, so node visits are not visible.
        let mut tris = 0;
        if let Some(r) = Self::ray(ray) {
            if any {
                self.any(r, &mut tris);
            } else {
                self.closest(r, &mut tris);
            }
        }
        Some(Counted { nodes: None, tris })
    }
}
