//! Stack-based traversal of the flat BVH2 layout, ordered near-to-far.
//!
//! At an internal node both children's boxes are tested (they sit side by side in memory); the
//! ray descends into the nearer hit child and pushes the farther one with its entry distance.
//! A popped node whose entry distance is beyond the closest hit so far is skipped. The stack is
//! a fixed array sized by the builders' depth limit, so a query never allocates.

use super::{Counters, LeafQuery};
use crate::Ray;
use crate::build::MAX_TREE_DEPTH;
use crate::bvh::Bvh2Node;
use envoy_math::{Aabb, Vec3, gamma};

/// Relative widening of a box's slab interval that makes the test conservative under rounding
/// (Ize, "Robust BVH Ray Traversal", JCGT 2013; pbrt-v4 `Bounds3::IntersectP` scales the exit
/// distance by `1 + 2γ(3)`). Applied to magnitudes, so it widens negative distances too (rays
/// with a negative `tmin`).
const SLACK: f32 = 2.0 * gamma(3);

/// A ray prepared for box tests: reciprocal direction and, per axis, which slab plane it
/// meets first.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BoxRay {
    origin: Vec3,
    inv_dir: Vec3,
    /// Per axis, the index into [`Aabb::as_array`] of the plane the ray meets first (`min` for
    /// a positive direction, `max` for a negative one; `-0.0` counts as negative, `1/-0 = -inf`)
    /// and of the plane it leaves by. Indexing instead of branching on the sign: for incoherent
    /// rays those branches mispredict half the time.
    near: [usize; 3],
    far: [usize; 3],
}

impl BoxRay {
    #[inline(always)]
    pub(crate) fn new(ray: &Ray) -> Self {
        let inv_dir = ray.dir.recip();
        let neg = [
            inv_dir.x.is_sign_negative(),
            inv_dir.y.is_sign_negative(),
            inv_dir.z.is_sign_negative(),
        ];
        Self {
            origin: ray.origin,
            inv_dir,
            near: std::array::from_fn(|a| if neg[a] { a + 3 } else { a }),
            far: std::array::from_fn(|a| if neg[a] { a } else { a + 3 }),
        }
    }

    /// Entry distance into `b` if the ray meets it within `[tmin, tmax]`, else +inf.
    ///
    /// Per axis the near plane is chosen by the direction's sign, so the only NaN possible is
    /// `0 · inf`: a ray parallel to the slab starting exactly on one of its planes. `f32::max`
    /// and `f32::min` drop NaN operands, so that plane constrains nothing — the ray counts as
    /// inside, which is right for a point on the boundary.
    #[inline(always)]
    pub(crate) fn entry(&self, b: &Aabb, tmin: f32, tmax: f32) -> f32 {
        let c = b.as_array();
        let o = self.origin;
        let i = self.inv_dir;
        let near = ((c[self.near[0]] - o.x) * i.x)
            .max((c[self.near[1]] - o.y) * i.y)
            .max((c[self.near[2]] - o.z) * i.z);
        let far = ((c[self.far[0]] - o.x) * i.x)
            .min((c[self.far[1]] - o.y) * i.y)
            .min((c[self.far[2]] - o.z) * i.z);
        // Scaling (not adding) keeps ±inf distances of parallel rays infinite.
        let near = (near * (1.0 - SLACK.copysign(near))).max(tmin);
        let far = (far * (1.0 + SLACK.copysign(far))).min(tmax);
        if near <= far { near } else { f32::INFINITY }
    }
}

/// Walks `nodes` with `ray`, calling `query.leaf` for each leaf the ray reaches. The ray must
/// be valid ([`Ray::is_valid`]) and the tree no deeper than [`MAX_TREE_DEPTH`].
#[inline(always)]
pub(crate) fn traverse_bvh2<Q: LeafQuery, C: Counters>(
    nodes: &[Bvh2Node],
    ray: &Ray,
    query: &mut Q,
    counters: &mut C,
) {
    let Some(root) = nodes.first() else {
        return;
    };
    let box_ray = BoxRay::new(ray);
    let tmin = ray.tmin;
    if box_ray.entry(&root.bounds, tmin, query.tmax()) == f32::INFINITY {
        return;
    }

    let mut stack = [(0u32, 0f32); MAX_TREE_DEPTH as usize];
    let mut sp = 0usize;
    let mut node = root;
    loop {
        counters.node_visited();
        if node.is_leaf() {
            counters.primitives_tested(node.count);
            if query.leaf(node.first, node.count) && Q::ANY_HIT {
                return;
            }
        } else {
            let (mut near, mut far) = (node.first, node.first + 1);
            let tmax = query.tmax();
            let mut t_near = box_ray.entry(&nodes[near as usize].bounds, tmin, tmax);
            let mut t_far = box_ray.entry(&nodes[far as usize].bounds, tmin, tmax);
            if t_far < t_near {
                core::mem::swap(&mut near, &mut far);
                core::mem::swap(&mut t_near, &mut t_far);
            }
            if t_near != f32::INFINITY {
                if t_far != f32::INFINITY {
                    // Depth ≤ MAX_TREE_DEPTH means at most MAX_TREE_DEPTH − 1 entries are pending.
                    stack[sp] = (far, t_far);
                    sp += 1;
                }
                node = &nodes[near as usize];
                continue;
            }
        }
        // Pop the next pending node that can still hold a closer hit.
        loop {
            if sp == 0 {
                return;
            }
            sp -= 1;
            let (index, t_entry) = stack[sp];
            if t_entry <= query.tmax() {
                node = &nodes[index as usize];
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(b: &Aabb, o: Vec3, d: Vec3, tmin: f32, tmax: f32) -> f32 {
        BoxRay::new(&Ray::segment(o, d, tmin, tmax)).entry(b, tmin, tmax)
    }

    #[test]
    fn slab_hits_and_misses() {
        let b = Aabb::new(Vec3::ZERO, Vec3::ONE);
        let o = Vec3::new(0.5, 0.5, -1.0);
        let d = Vec3::new(0.0, 0.0, 1.0);
        assert!((entry(&b, o, d, 0.0, f32::INFINITY) - 1.0).abs() < 1e-5);
        assert_eq!(entry(&b, o, -d, 0.0, f32::INFINITY), f32::INFINITY);
        assert_eq!(entry(&b, o, d, 0.0, 0.5), f32::INFINITY);
    }

    #[test]
    fn slab_accepts_rays_on_a_face_plane() {
        // Origin on a face plane, moving parallel to it: the 0·inf NaN must not cull.
        let b = Aabb::new(Vec3::ZERO, Vec3::ONE);
        let d = Vec3::new(0.0, 0.0, 1.0);
        for x in [0.0, 1.0] {
            for dx in [0.0, -0.0] {
                let o = Vec3::new(x, 0.5, -1.0);
                let dd = Vec3::new(dx, 0.0, 1.0);
                let t = entry(&b, o, dd, 0.0, f32::INFINITY);
                assert!((t - 1.0).abs() < 1e-5, "x={x} dx={dx}: {t}");
            }
        }
        // Parallel and outside the slab: a miss.
        assert_eq!(
            entry(&b, Vec3::new(1.5, 0.5, -1.0), d, 0.0, f32::INFINITY),
            f32::INFINITY
        );
        assert_eq!(
            entry(&b, Vec3::new(-0.5, 0.5, -1.0), d, 0.0, f32::INFINITY),
            f32::INFINITY
        );
    }

    #[test]
    fn negative_ranges_are_widened_too() {
        // The box lies behind the origin; with tmin = -inf it must still be entered.
        let b = Aabb::new(Vec3::new(0.0, 0.0, -3.0), Vec3::new(1.0, 1.0, -1.0));
        let o = Vec3::new(0.5, 0.5, 0.0);
        let d = Vec3::new(0.0, 0.0, 1.0);
        assert!(entry(&b, o, d, f32::NEG_INFINITY, f32::INFINITY) <= -3.0);
        assert_eq!(entry(&b, o, d, 0.0, f32::INFINITY), f32::INFINITY);
    }

    #[test]
    fn flat_box_is_hit() {
        let b = Aabb::new(Vec3::new(0.0, 0.0, 0.3), Vec3::new(1.0, 1.0, 0.3));
        let o = Vec3::new(0.25, 0.75, 1.0);
        let d = Vec3::new(0.1, -0.2, -1.0);
        assert!(entry(&b, o, d, 0.0, f32::INFINITY).is_finite());
    }
}
