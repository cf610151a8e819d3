//! Fuzzes `load_obj_bytes`: it must never panic, and what it loads must be consistent.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(mesh) = envoy_io::load_obj_bytes(data) {
        let n = mesh.positions.len() as u64;
        assert!(mesh.indices.iter().flatten().all(|&i| u64::from(i) < n));
    }
});
