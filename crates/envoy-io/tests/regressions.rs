//! Inputs that once crashed or misbehaved (found by fuzzing) must load or fail cleanly.
//!
//! Files in `tests/regressions/`: `*.ply` go to `load_ply_bytes`, `*.obj` to `load_obj_bytes`,
//! anything else to both.

use std::path::Path;

#[test]
fn regression_inputs_do_not_panic() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/regressions");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if !path.is_file() || path.file_name().is_some_and(|n| n == "README.md") {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap();
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        if ext != "obj" {
            let _ = envoy_io::load_ply_bytes(&bytes);
        }
        if ext != "ply" {
            let _ = envoy_io::load_obj_bytes(&bytes);
        }
        n += 1;
    }
    eprintln!("{n} regression inputs");
}

#[test]
fn fuzz_seeds_are_valid() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds");
    if !root.is_dir() {
        eprintln!("skipping: no {}", root.display());
        return;
    }
    for (sub, load) in [
        (
            "ply",
            (|b: &[u8]| envoy_io::load_ply_bytes(b).map_err(|e| e.to_string()))
                as fn(&[u8]) -> Result<envoy_io::MeshData, String>,
        ),
        ("obj", |b: &[u8]| {
            envoy_io::load_obj_bytes(b).map_err(|e| e.to_string())
        }),
    ] {
        for entry in std::fs::read_dir(root.join(sub)).unwrap() {
            let path = entry.unwrap().path();
            let m = load(&std::fs::read(&path).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert!(!m.indices.is_empty(), "{}", path.display());
        }
    }
}
