//! # envoy-math
//!
//! The math layer of Envoy. One generic three-vector, [`Vec3<L>`], whose lane type `L` is a
//! [`Lane`]: `f32` (the scalar path that always works) or a 4-, 8- or 16-wide [`F32x4`],
//! [`F32x8`], [`F32x16`], so that the same `dot`, `cross`, `min`, `max` code runs over packs of
//! rays or triangles, in the style of enoki / Mitsuba 2 and Embree's `Vec3<vfloat<N>>`.
//!
//! [`Float`] adds what SIMD kernels need beyond arithmetic (compares to a [`Mask`], `select`,
//! reductions, load/store); [`Isa`] picks, at run time, which instruction set generic kernels
//! are compiled for (see the [`simd`] module for the design).
//!
//! [`Aabb`] is the scalar axis-aligned bounding box every builder and node layout uses.

mod aabb;
mod isa;
mod lane;
mod prefetch;
pub mod simd;
mod vec3;
#[cfg(all(
    any(target_arch = "x86", target_arch = "x86_64"),
    target_feature = "sse2"
))]
pub mod x86;

pub use aabb::Aabb;
pub use isa::{AvailableIsa, ISA_ENV_VAR, Isa, ParseIsaError};
pub use lane::Lane;
pub use prefetch::prefetch;
pub use simd::{F32x4, F32x8, F32x16, Float, M32x4, M32x8, M32x16, Mask};
pub use vec3::{Axis, Vec3};

/// `γ(n) = n·ε / (1 − n·ε)`, the bound on relative rounding error after `n` floating-point
/// operations (Higham; pbrt-v4 §6.8.1). Box tests scale their far distance by `1 + 2·γ(3)` so that
/// rounding never culls a box the ray really touches (Ize, "Robust BVH Ray Traversal", JCGT 2013).
#[inline]
pub const fn gamma(n: u32) -> f32 {
    let ne = n as f32 * (f32::EPSILON * 0.5);
    ne / (1.0 - ne)
}
