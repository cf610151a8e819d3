//! Ray–primitive intersection: the scalar triangle kernels and the brute-force oracle.
//!
//! The SIMD issue adds packs of triangles (1 ray × N) and packets of rays (N × 1) beside these;
//! the scalar kernels stay as the reference every wide path is tested against.

mod brute;
mod triangle;

pub use brute::BruteForce;
pub use triangle::{TriangleHit, intersect_moller_trumbore, intersect_pluecker};
