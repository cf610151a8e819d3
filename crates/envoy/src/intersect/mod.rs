//! Ray–primitive intersection: the scalar triangle kernels and the brute-force oracle.
//!
//! [`WatertightRay`] (Woop, Benthin & Wald 2013) is the kernel traversal and the oracle use: it
//! is watertight along edges *and* at vertices. [`intersect_pluecker`] (Embree's robust 3D
//! Plücker form, watertight along shared edges) and [`intersect_moller_trumbore`] are kept as
//! comparisons.
//!
//! The SIMD issue adds packs of triangles (1 ray × N) and packets of rays (N × 1) beside these;
//! the scalar kernels stay as the reference every wide path is tested against.

mod brute;
mod pack;
mod triangle;
mod watertight;

pub use brute::BruteForce;
pub use pack::{
    MollerTrumbore, PackDispatch, PackHit, PackKernel, PackRay, Pluecker, PreparedRay,
    TrianglePack, TrianglePack1, TrianglePack4, TrianglePack8, TrianglePack16, Watertight,
    build_packs, build_packs_with_ids, intersect_packs, intersect_packs_generic,
    intersect_packs_prepared, intersect_packs_prepared_generic, intersect_scalar_sequence,
};
pub use triangle::{TriangleHit, intersect_moller_trumbore, intersect_pluecker};
pub use watertight::{WatertightRay, intersect_watertight};
