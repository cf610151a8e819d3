//! Ray–primitive intersection: the scalar triangle kernels and the brute-force oracle.
//!
//! [`WatertightRay`] (Woop, Benthin & Wald 2013) is the kernel traversal and the oracle use: it
//! is watertight along edges *and* at vertices. [`intersect_pluecker`] (Embree's robust 3D
//! Plücker form, watertight along shared edges) and [`intersect_moller_trumbore`] are kept as
//! comparisons.
//!
//! Beside them: packs of triangles (1 ray × N, [`TrianglePack`], the BVH leaves) and packets of
//! rays (N rays × 1 triangle or box, [`RayPacket`]); the scalar kernels stay the reference every
//! wide path is tested against.

mod brute;
mod pack;
mod packet;
mod triangle;
mod watertight;

pub use brute::BruteForce;
pub use pack::{
    MollerTrumbore, PackDispatch, PackHit, PackKernel, PackRay, Pluecker, PreparedRay,
    TrianglePack, TrianglePack1, TrianglePack4, TrianglePack8, TrianglePack16, Watertight,
    build_packs, build_packs_with_ids, intersect_packs, intersect_packs_generic,
    intersect_packs_prepared, intersect_packs_prepared_generic, intersect_scalar_sequence,
};
pub use packet::{
    PacketHits, RayPacket, WatertightPacket, intersect_packet_box,
    intersect_packet_moller_trumbore, intersect_packet_pluecker, intersect_packet_watertight,
    watertight_packet_hits, watertight_packet_hits_in_pack,
};
pub use triangle::{TriangleHit, intersect_moller_trumbore, intersect_pluecker};
pub use watertight::{WatertightRay, intersect_watertight};
