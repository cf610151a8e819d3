//! Fuzzes `load_ply_bytes`: it must never panic, and what it loads must be consistent.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(mesh) = envoy_io::load_ply_bytes(data) {
        let n = mesh.positions.len() as u64;
        assert!(mesh.indices.iter().flatten().all(|&i| u64::from(i) < n));
        // A loaded mesh survives a write / read round trip.
        let mut out = Vec::new();
        envoy_io::write_ply_to(
            &mut out,
            &mesh.positions,
            &mesh.indices,
            envoy_io::PlyFormat::BinaryLittleEndian,
        )
        .expect("write_ply_to");
        let again = envoy_io::load_ply_bytes(&out).expect("reload");
        assert_eq!(again.indices, mesh.indices);
        assert_eq!(again.positions.len(), mesh.positions.len());
    }
});
