//! # envoy-math
//!
//! The math layer of Envoy. One generic three-vector, [`Vec3<L>`], whose lane type `L` is a
//! [`Lane`]: today `f32` (the scalar path that always works); the SIMD issue adds 4-, 8- and
//! 16-wide lanes so that the same `dot`, `cross`, `min`, `max` code runs over packs of rays or
//! triangles, in the style of enoki / Mitsuba 2 and Embree's `Vec3<vfloat<N>>`.
//!
//! [`Aabb`] is the scalar axis-aligned bounding box every builder and node layout uses.

mod aabb;
mod lane;
mod vec3;

pub use aabb::Aabb;
pub use lane::Lane;
pub use vec3::{Axis, Vec3};

/// `γ(n) = n·ε / (1 − n·ε)`, the bound on relative rounding error after `n` floating-point
/// operations (Higham; pbrt-v4 §6.8.1). Box tests scale their far distance by `1 + 2·γ(3)` so that
/// rounding never culls a box the ray really touches (Ize, "Robust BVH Ray Traversal", JCGT 2013).
#[inline]
pub const fn gamma(n: u32) -> f32 {
    let ne = n as f32 * (f32::EPSILON * 0.5);
    ne / (1.0 - ne)
}
