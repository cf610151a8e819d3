//! `parry3d`'s BVH (the `partitioning::Bvh` that replaced its Qbvh in 0.2x): a binary tree,
//! traversed best-first with a SIMD box test for ray casts.
//!
//! Two ways in, both the crate's documented ones:
//!
//! - `parry-binned`: a `TriMesh` (`TriMesh::new`, which copies the vertex and index arrays and
//!   builds its BVH with the binned SAH strategy, the only one `TriMesh` uses), closest hit by
//!   `CompositeShapeRef(&trimesh).cast_local_ray` (the `RayCast` impl of `TriMesh`, but also
//!   returning the triangle's index);
//! - `parry-ploc`: a bare `Bvh::from_leaves(BvhBuildStrategy::Ploc, boxes)` over the
//!   triangles' boxes and `Bvh::cast_ray` with `Triangle::cast_local_ray` as the leaf test.
//!
//! parry has no any-hit ray query (`RayCast::intersects_ray` is a closest-hit cast), so
//! occlusion uses `Bvh::traverse` with an early exit at the first triangle hit. The build is
//! single-threaded (the crate says its PLOC is sequential; the binned builder has no rayon
//! path), so `--threads` only changes the tracing. parry rays have no `tmin`: a ray with
//! `tmin > 0` starts at `origin + tmin·dir` and `tmin` is added back to the hit's `t`.
//! parry's triangle test (`local_ray_intersection_with_triangle`) is two-sided with no
//! epsilon; edges count as inside.

use super::{Counted, RayPeer, hit_record};
use envoy::{Hit, Ray, TriangleMesh};
use parry3d::bounding_volume::Aabb;
use parry3d::math::Vector;
use parry3d::partitioning::{Bvh, BvhBuildStrategy, BvhNode, TraversalAction};
use parry3d::query::{Ray as PRay, RayCast};
use parry3d::shape::{CompositeShapeRef, TriMesh, Triangle};
use std::cell::Cell;

/// Which of parry's structures is built.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Strategy {
    /// A `TriMesh` (binned SAH BVH inside).
    Binned,
    /// A bare `Bvh` built with PLOC over the triangles.
    Ploc,
}

impl Strategy {
    /// Both strategies.
    pub const ALL: [Strategy; 2] = [Strategy::Binned, Strategy::Ploc];

    /// Name in peer names.
    pub const fn name(self) -> &'static str {
        match self {
            Strategy::Binned => "binned",
            Strategy::Ploc => "ploc",
        }
    }
}

/// The mesh in parry's types, made once per mesh outside the timings (`TriMesh::new` takes
/// its arrays by value, so the timed build copies these).
pub struct Input {
    vertices: Vec<Vector>,
    indices: Vec<[u32; 3]>,
}

impl Input {
    /// Converts `mesh`.
    pub fn new(mesh: &TriangleMesh<'_>) -> Self {
        Self {
            vertices: mesh
                .positions()
                .iter()
                .map(|&[x, y, z]| Vector::new(x, y, z))
                .collect(),
            indices: mesh.indices().to_vec(),
        }
    }
}

enum Structure {
    /// `None` for an empty mesh, which `TriMesh::new` rejects.
    TriMesh(Option<Box<TriMesh>>),
    Ploc {
        bvh: Bvh,
        tris: Vec<Triangle>,
    },
}

/// A built parry structure.
pub struct Scene<'m> {
    mesh: &'m TriangleMesh<'static>,
    structure: Structure,
}

impl<'m> Scene<'m> {
    /// Builds `strategy`'s structure over `input` (converted from `mesh`).
    pub fn build(
        mesh: &'m TriangleMesh<'static>,
        input: &Input,
        strategy: Strategy,
    ) -> anyhow::Result<Self> {
        let structure = match strategy {
            Strategy::Binned if input.indices.is_empty() => Structure::TriMesh(None),
            Strategy::Binned => Structure::TriMesh(Some(Box::new(
                TriMesh::new(input.vertices.clone(), input.indices.clone())
                    .map_err(|e| anyhow::anyhow!("parry3d TriMesh::new: {e:?}"))?,
            ))),
            Strategy::Ploc => {
                let tris: Vec<Triangle> = input
                    .indices
                    .iter()
                    .map(|&[a, b, c]| {
                        let v = |i: u32| input.vertices[i as usize];
                        Triangle::new(v(a), v(b), v(c))
                    })
                    .collect();
                let boxes: Vec<Aabb> = tris.iter().map(|t| t.local_aabb()).collect();
                let bvh = Bvh::from_leaves(BvhBuildStrategy::Ploc, &boxes);
                Structure::Ploc { bvh, tris }
            }
        };
        Ok(Self { mesh, structure })
    }

    fn bvh(&self) -> Option<&Bvh> {
        match &self.structure {
            Structure::TriMesh(m) => m.as_ref().map(|m| m.bvh()),
            Structure::Ploc { bvh, .. } => Some(bvh),
        }
    }

    #[inline]
    fn triangle(&self, i: u32) -> Triangle {
        match &self.structure {
            Structure::TriMesh(m) => m.as_ref().map_or_else(Triangle::default, |m| m.triangle(i)),
            Structure::Ploc { tris, .. } => tris[i as usize],
        }
    }

    /// Closest hit as (triangle, `t` in units of the ray direction); `tests` counts nodes and
    /// triangles when given (then the scalar box test is used: parry's SIMD one is private,
    /// and both accept the same boxes).
    #[inline]
    fn closest(&self, ray: &Ray, tests: Option<(&Cell<u64>, &Cell<u64>)>) -> Option<(u32, f32)> {
        let (r, shift, max) = convert(ray)?;
        let hit = match (&self.structure, tests) {
            (Structure::TriMesh(None), _) => None,
            (Structure::TriMesh(Some(m)), None) => {
                CompositeShapeRef(&**m).cast_local_ray(&r, max, true)
            }
            (Structure::Ploc { bvh, tris }, None) => bvh.cast_ray(&r, max, |i, best| {
                tris[i as usize].cast_local_ray(&r, best, true)
            }),
            (_, Some((nodes, tris))) => self.bvh()?.find_best(
                max,
                |node: &BvhNode, best| {
                    nodes.set(nodes.get() + 1);
                    node.cast_ray(&r, best)
                },
                |i, best| {
                    tris.set(tris.get() + 1);
                    self.triangle(i).cast_local_ray(&r, best, true)
                },
            ),
        };
        // parry accepts hits strictly before `max` (Envoy: up to and including `tmax`).
        hit.map(|(i, t)| (i, t + shift))
    }

    #[inline]
    fn any(&self, ray: &Ray, nodes: &mut u64, tests: &mut u64) -> bool {
        let Some((r, _, max)) = convert(ray) else {
            return false;
        };
        let Some(bvh) = self.bvh() else {
            return false;
        };
        let mut hit = false;
        bvh.traverse(|node: &BvhNode| {
            *nodes += 1;
            if node.aabb().cast_local_ray(&r, max, true).is_none() {
                return TraversalAction::Prune;
            }
            if let Some(i) = node.leaf_data() {
                *tests += 1;
                if self.triangle(i).cast_local_ray(&r, max, true).is_some() {
                    hit = true;
                    return TraversalAction::EarlyExit;
                }
            }
            TraversalAction::Continue
        });
        hit
    }
}

/// parry's ray for `ray`, the `t` to add back to its hits, and its `max_time_of_impact`
/// (`f32::MAX` for an unbounded ray); `None` for a ray Envoy treats as missing everything.
#[inline]
fn convert(ray: &Ray) -> Option<(PRay, f32, f32)> {
    if !ray.is_valid() || ray.tmax < 0.0 {
        return None;
    }
    let shift = ray.tmin.max(0.0);
    let o = ray.at(shift);
    let max = if ray.tmax.is_finite() {
        ray.tmax - shift
    } else {
        f32::MAX
    };
    let r = PRay::new(
        Vector::new(o.x, o.y, o.z),
        Vector::new(ray.dir.x, ray.dir.y, ray.dir.z),
    );
    Some((r, shift, max))
}

impl RayPeer for Scene<'_> {
    #[inline]
    fn intersect(&self, ray: &Ray) -> Hit {
        match self.closest(ray, None) {
            Some((prim, t)) => hit_record(self.mesh, ray, prim, t),
            None => Hit::MISS,
        }
    }

    #[inline]
    fn occluded(&self, ray: &Ray) -> bool {
        self.any(ray, &mut 0, &mut 0)
    }

    fn memory_bytes(&self) -> Option<usize> {
        Some(match &self.structure {
            Structure::TriMesh(None) => 0,
            Structure::TriMesh(Some(m)) => {
                m.bvh().total_memory_size()
                    + std::mem::size_of_val(m.vertices())
                    + std::mem::size_of_val(m.indices())
            }
            Structure::Ploc { bvh, tris } => {
                bvh.total_memory_size() + std::mem::size_of_val(tris.as_slice())
            }
        })
    }

    fn count(&self, ray: &Ray, any: bool) -> Option<Counted> {
        let (mut nodes, mut tris) = (0, 0);
        if any {
            self.any(ray, &mut nodes, &mut tris);
        } else {
            let (n, t) = (Cell::new(0), Cell::new(0));
            self.closest(ray, Some((&n, &t)));
            (nodes, tris) = (n.get(), t.get());
        }
        Some(Counted {
            nodes: Some(nodes),
            tris,
        })
    }
}
