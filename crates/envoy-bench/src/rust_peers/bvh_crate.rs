//! The `bvh` crate (svenstaro): a binary SAH BVH over any bounded shapes, one shape a leaf.
//!
//! Build = the shape array (each triangle with its box) and `Bvh::build_par`, whose rayon
//! executor runs on the calling pool, so `--threads` controls it. The crate traverses boxes
//! only and leaves the triangle test to the caller:
//!
//! - closest hit: `nearest_traverse_iterator`, which yields leaves in order of their box's
//!   entry distance, so the loop stops at the first leaf whose box starts beyond the closest
//!   hit so far (the crate's ordered traversal; it keeps a heap per ray). The allocation-free
//!   but unordered `traverse_iterator`, testing every leaf whose box the ray meets, was no
//!   faster on the bunny (1.5 vs 1.6 primary Mrays/s, 1 thread, noisy machine);
//! - any hit: `traverse_iterator` (allocation-free, depth-first), stopping at the first hit.
//!
//! The crate's own `Ray::intersects_triangle` culls back faces (and rejects determinants
//! below `f32::EPSILON`), which would disagree with Envoy and Embree on every back-face hit,
//! so the triangle test is Envoy's two-sided Möller–Trumbore (`intersect_moller_trumbore`).
//! The crate's rays are unbounded and normalise their direction: `tmax` is applied to the
//! triangle hits and ends the ordered closest-hit loop (the any-hit traversal still visits
//! boxes beyond `tmax`, which only costs time), and box
//! distances are converted back to units of the ray's direction.

use super::{Counted, RayPeer, hit_record};
use bvh::aabb::{Aabb, Bounded};
use bvh::bounding_hierarchy::{BHShape, BoundingHierarchy};
use bvh::bvh::{Bvh, BvhNode};
use envoy::intersect::intersect_moller_trumbore;
use envoy::{Hit, Ray, TriangleMesh, Vec3};
use nalgebra::{Point3, Vector3};

/// The allocation-free iterator's fixed stack (`[usize; 32]` in `bvh::bvh::iter`): a tree
/// deeper than this could overflow it, which panics, so such trees use the recursive
/// `Bvh::traverse` for any-hit queries instead.
const ITERATOR_STACK: usize = 32;

/// One triangle as the crate's shape.
#[derive(Clone, Copy, Debug)]
struct Shape {
    tri: [Vec3; 3],
    prim: u32,
    aabb: Aabb<f32, 3>,
    node: usize,
}

impl Bounded<f32, 3> for Shape {
    #[inline]
    fn aabb(&self) -> Aabb<f32, 3> {
        self.aabb
    }
}

impl BHShape<f32, 3> for Shape {
    fn set_bh_node_index(&mut self, index: usize) {
        self.node = index;
    }
    fn bh_node_index(&self) -> usize {
        self.node
    }
}

/// A built `bvh::bvh::Bvh` with its shapes.
pub struct Scene<'m> {
    mesh: &'m TriangleMesh<'static>,
    bvh: Bvh<f32, 3>,
    shapes: Vec<Shape>,
    /// Whether the tree fits the allocation-free iterator's stack.
    shallow: bool,
}

impl<'m> Scene<'m> {
    /// Builds the BVH over `mesh` on the calling rayon pool.
    pub fn build(mesh: &'m TriangleMesh<'static>) -> Self {
        let mut shapes: Vec<Shape> = (0..mesh.triangle_count())
            .map(|i| {
                let tri = mesh.triangle(i);
                let p = |v: Vec3| Point3::new(v.x, v.y, v.z);
                let aabb = Aabb::empty()
                    .grow(&p(tri[0]))
                    .grow(&p(tri[1]))
                    .grow(&p(tri[2]));
                Shape {
                    tri,
                    prim: i as u32,
                    aabb,
                    node: 0,
                }
            })
            .collect();
        let bvh = Bvh::build_par(&mut shapes);
        let shallow = depth(&bvh) < ITERATOR_STACK;
        Self {
            mesh,
            bvh,
            shapes,
            shallow,
        }
    }

    /// The crate's ray (unit direction) and the direction's length, or `None` for a ray Envoy
    /// treats as missing everything.
    #[inline]
    fn ray(ray: &Ray) -> Option<(bvh::ray::Ray<f32, 3>, f32)> {
        if !ray.is_valid() {
            return None;
        }
        let len = ray.dir.length();
        let r = bvh::ray::Ray::new(
            Point3::new(ray.origin.x, ray.origin.y, ray.origin.z),
            Vector3::new(ray.dir.x, ray.dir.y, ray.dir.z),
        );
        Some((r, len))
    }

    #[inline]
    fn closest(&self, ray: &Ray, tests: &mut u64) -> Option<(u32, f32)> {
        let (r, len) = Self::ray(ray)?;
        let mut best: Option<(u32, f32)> = None;
        let mut tmax = ray.tmax;
        for s in self.bvh.nearest_traverse_iterator(&r, &self.shapes) {
            // Leaves come in order of their box's entry distance (in units of the unit
            // direction): once one starts beyond the closest hit so far (or beyond `tmax`),
            // none after it can hold a closer hit.
            let entry = r
                .intersection_slice_for_aabb(&s.aabb)
                .map_or(f32::INFINITY, |(t0, _)| t0 / len);
            if entry > tmax {
                break;
            }
            *tests += 1;
            if let Some(h) = intersect_moller_trumbore(ray.origin, ray.dir, ray.tmin, tmax, &s.tri)
            {
                tmax = h.t;
                best = Some((s.prim, h.t));
            }
        }
        best
    }

    #[inline]
    fn any(&self, ray: &Ray, tests: &mut u64) -> bool {
        let Some((r, _)) = Self::ray(ray) else {
            return false;
        };
        let test = |s: &Shape| {
            *tests += 1;
            intersect_moller_trumbore(ray.origin, ray.dir, ray.tmin, ray.tmax, &s.tri).is_some()
        };
        if self.shallow {
            self.bvh.traverse_iterator(&r, &self.shapes).any(test)
        } else {
            self.bvh.traverse(&r, &self.shapes).into_iter().any(test)
        }
    }
}

/// The tree's depth in edges from the root to the deepest leaf (0 for an empty tree).
fn depth(bvh: &Bvh<f32, 3>) -> usize {
    let mut deepest = 0;
    let mut stack = vec![(0usize, 0usize)];
    while let Some((i, d)) = stack.pop() {
        match bvh.nodes.get(i) {
            Some(BvhNode::Node {
                child_l_index,
                child_r_index,
                ..
            }) => {
                stack.push((*child_l_index, d + 1));
                stack.push((*child_r_index, d + 1));
            }
            Some(BvhNode::Leaf { .. }) => deepest = deepest.max(d),
            None => {}
        }
    }
    deepest
}

impl RayPeer for Scene<'_> {
    #[inline]
    fn intersect(&self, ray: &Ray) -> Hit {
        match self.closest(ray, &mut 0) {
            Some((prim, t)) => hit_record(self.mesh, ray, prim, t),
            None => Hit::MISS,
        }
    }

    #[inline]
    fn occluded(&self, ray: &Ray) -> bool {
        self.any(ray, &mut 0)
    }

    fn memory_bytes(&self) -> Option<usize> {
        Some(
            std::mem::size_of_val(self.bvh.nodes.as_slice())
                + std::mem::size_of_val(self.shapes.as_slice()),
        )
    }

    fn count(&self, ray: &Ray, any: bool) -> Option<Counted> {
        // The crate's iterators hide node visits; the triangle tests are ours to count.
        let mut tris = 0;
        if any {
            self.any(ray, &mut tris);
        } else {
            self.closest(ray, &mut tris);
        }
        Some(Counted { nodes: None, tris })
    }
}
