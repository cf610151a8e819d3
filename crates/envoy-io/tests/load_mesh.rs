//! `load_mesh`: extension dispatch, compression, file-level errors.

use std::io::Write;
use std::path::{Path, PathBuf};

use envoy_io::{IoError, PlyFormat, load_mesh, write_ply, write_ply_to};

fn tmp(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("envoy-io-load-mesh");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn tetra() -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    (
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ],
        vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
    )
}

fn ply_bytes() -> Vec<u8> {
    let (p, t) = tetra();
    let mut v = Vec::new();
    write_ply_to(&mut v, &p, &t, PlyFormat::BinaryLittleEndian).unwrap();
    v
}

const OBJ: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n";

fn gz(data: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(data).unwrap();
    e.finish().unwrap()
}

fn zst(data: &[u8]) -> Vec<u8> {
    zstd::encode_all(data, 3).unwrap()
}

fn check(path: &Path) {
    let m = load_mesh(path).unwrap_or_else(|e| panic!("{e}"));
    let (p, t) = tetra();
    assert_eq!(m.positions, p, "{}", path.display());
    assert_eq!(m.indices, t, "{}", path.display());
}

#[test]
fn plain_and_compressed_ply_and_obj() {
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("t.ply", ply_bytes()),
        ("T.PLY", ply_bytes()),
        ("t.ply.gz", gz(&ply_bytes())),
        ("t.Ply.Gz", gz(&ply_bytes())),
        ("t.ply.zst", zst(&ply_bytes())),
        ("t.PLY.ZST", zst(&ply_bytes())),
        ("t.obj", OBJ.as_bytes().to_vec()),
        ("t.OBJ", OBJ.as_bytes().to_vec()),
        ("t.obj.gz", gz(OBJ.as_bytes())),
        ("t.obj.zst", zst(OBJ.as_bytes())),
    ];
    for (name, bytes) in cases {
        let p = tmp(name);
        std::fs::write(&p, bytes).unwrap();
        check(&p);
    }
}

#[test]
fn concatenated_streams() {
    // Two gzip members / two zstd frames splitting the data are one stream.
    let b = ply_bytes();
    let (a, c) = b.split_at(b.len() / 2);
    let p = tmp("split.ply.gz");
    std::fs::write(&p, [gz(a), gz(c)].concat()).unwrap();
    check(&p);
    let p = tmp("split.ply.zst");
    std::fs::write(&p, [zst(a), zst(c)].concat()).unwrap();
    check(&p);
}

#[test]
fn write_ply_then_load_mesh_all_formats() {
    let (pos, tri) = tetra();
    for (i, f) in [
        PlyFormat::Ascii,
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
    ]
    .into_iter()
    .enumerate()
    {
        let p = tmp(&format!("w{i}.ply"));
        write_ply(&p, &pos, &tri, f).unwrap();
        check(&p);
    }
    let p = tmp("bad.ply");
    let e = write_ply(&p, &pos, &[[0, 1, 4]], PlyFormat::Ascii).unwrap_err();
    assert!(
        e.to_string()
            .contains("bad.ply: invalid mesh: triangle 0 vertex index 4 out of range"),
        "{e}"
    );
}

#[test]
fn corrupt_compressed_streams() {
    let mut g = gz(&ply_bytes());
    let mid = g.len() / 2;
    g[mid] ^= 0xff;
    g[mid + 1] ^= 0x55;
    // Without a content checksum zstd cannot notice a flipped literal byte, so checksum it
    // (as the zstd command-line tool does by default).
    let mut enc = zstd::stream::Encoder::new(Vec::new(), 3).unwrap();
    enc.include_checksum(true).unwrap();
    enc.write_all(&ply_bytes()).unwrap();
    let mut z = enc.finish().unwrap();
    let zl = z.len();
    z[zl / 2] ^= 0xff;
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("c1.ply.gz", g, "corrupt gzip stream"),
        (
            "c2.ply.gz",
            b"not gzip at all".to_vec(),
            "corrupt gzip stream",
        ),
        (
            "c3.ply.gz",
            gz(&ply_bytes())[..20].to_vec(),
            "corrupt gzip stream",
        ),
        ("c4.ply.zst", z, "corrupt zstd stream"),
        (
            "c5.ply.zst",
            b"not zstd at all".to_vec(),
            "corrupt zstd stream",
        ),
        (
            "c6.ply.zst",
            zst(&ply_bytes())[..20].to_vec(),
            "corrupt zstd stream",
        ),
        (
            "c7.ply.zst",
            [zst(&ply_bytes()), b"trailing junk".to_vec()].concat(),
            "corrupt zstd stream",
        ),
    ];
    for (name, bytes, frag) in cases {
        let p = tmp(name);
        std::fs::write(&p, bytes).unwrap();
        let e = load_mesh(&p).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(name) && msg.contains(frag), "{name}: {msg}");
    }
}

#[test]
fn errors_name_the_file() {
    let p = tmp("broken.ply");
    std::fs::write(&p, b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n").unwrap();
    let e = load_mesh(&p).unwrap_err();
    assert!(matches!(e, IoError::Ply { .. }));
    let msg = e.to_string();
    assert!(
        msg.ends_with(
            "broken.ply: truncated ASCII data: header declares 2 vertices but data ends after 1"
        ),
        "{msg}"
    );

    let p = tmp("broken.obj.gz");
    std::fs::write(&p, gz(b"v 0 0 0\nf 1 1 2\n")).unwrap();
    let msg = load_mesh(&p).unwrap_err().to_string();
    assert!(
        msg.contains("broken.obj.gz: line 2: face 0 vertex index 2 out of range"),
        "{msg}"
    );

    let msg = load_mesh(&tmp("missing.ply")).unwrap_err().to_string();
    assert!(msg.contains("missing.ply"), "{msg}");

    for name in ["mesh.stl", "mesh.zst", "mesh.gz", "mesh"] {
        let e = load_mesh(&tmp(name)).unwrap_err();
        assert!(matches!(e, IoError::UnknownExtension { .. }), "{name}");
        assert!(e.to_string().contains("unrecognised mesh file extension"));
    }
}
