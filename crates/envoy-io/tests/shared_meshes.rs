//! Loads the shared benchmark meshes (when present) and checks their counts.

use std::path::Path;

use envoy_io::load_mesh;

#[test]
fn shared_meshes_have_documented_counts() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/meshes");
    if !dir.is_dir() {
        eprintln!("skipping: {} does not exist", dir.display());
        return;
    }
    // (file, triangles, vertices), from the folder's README.
    let table = [
        ("suzanne.ply", 968, 507),
        ("teapot.ply", 6320, 3644),
        ("bunny.ply", 69451, 35947),
        ("sponza_dabrovic.ply", 66454, 60898),
        ("armadillo_86k.ply", 86482, 43243),
        ("dragon_res2_202k.ply", 202520, 100250),
        ("dragon.ply", 871414, 437645),
        ("dragon_loop1_3.5M.ply.zst", 3485656, 1746901),
    ];
    for (name, tris, verts) in table {
        let path = dir.join(name);
        if !path.exists() {
            eprintln!("skipping missing {}", path.display());
            continue;
        }
        let m = load_mesh(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.indices.len(), tris, "{name} triangles");
        assert_eq!(m.positions.len(), verts, "{name} vertices");
        assert!(m.warnings.is_empty(), "{name}: {:?}", m.warnings);
        assert_eq!(m.non_finite_vertices, 0, "{name}");
        let n = m.positions.len() as u32;
        assert!(m.indices.iter().flatten().all(|&i| i < n), "{name}");
    }
    // Any other *.ply there must load too.
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "ply") {
            load_mesh(&path).unwrap_or_else(|e| panic!("{e}"));
        }
    }
}
