//! OBJ reader tests.

use envoy_io::{MeshData, ObjError, load_obj_bytes};

fn load(text: &str) -> MeshData {
    match load_obj_bytes(text.as_bytes()) {
        Ok(m) => m,
        Err(e) => panic!("load failed: {e}"),
    }
}

fn err_msg(bytes: &[u8]) -> String {
    match load_obj_bytes(bytes) {
        Ok(m) => panic!("expected an error, loaded {m:?}"),
        Err(e) => e.to_string(),
    }
}

const SQUARE: &str = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n";

#[test]
fn face_forms() {
    for f in [
        "f 1 2 3",
        "f 1/1 2/2 3/3",
        "f 1/1/1 2/2/2 3/3/3",
        "f 1//1 2//2 3//3",
        "f 1/1/ 2// 3/",
        "f -4 -3 -2",
        "f -4/-1/-1 2//-2 -2/7",
    ] {
        let m = load(&format!("{SQUARE}vt 0 0\nvn 0 0 1\n{f}\n"));
        assert_eq!(m.indices, vec![[0, 1, 2]], "{f}");
        assert!(m.warnings.is_empty(), "{f}: {:?}", m.warnings);
    }
}

#[test]
fn positions_exactly_as_read() {
    let m =
        load("# comment\nv 1.5 -2 3e2 1.0\nv  0.1\t0.2   0.3 # trailing\r\nv 1 2 3 0.5 0.5 0.5\n");
    assert_eq!(
        m.positions,
        vec![[1.5, -2.0, 300.0], [0.1, 0.2, 0.3], [1.0, 2.0, 3.0]]
    );
    assert!(m.indices.is_empty());
}

#[test]
fn quads_and_polygons_fan_triangulated() {
    let m = load(&format!(
        "{SQUARE}v 2 2 0\nf 1 2 3 4\nf 1 2 3\nf 1 2 3 4 5\n"
    ));
    assert_eq!(
        m.indices,
        vec![
            [0, 1, 2],
            [0, 2, 3],
            [0, 1, 2],
            [0, 1, 2],
            [0, 2, 3],
            [0, 3, 4]
        ]
    );
    assert_eq!(m.warnings.len(), 1);
    assert!(m.warnings[0].contains("2 polygons") && m.warnings[0].contains("5 triangles"));
}

#[test]
fn negative_indices_are_relative_to_vertices_so_far() {
    let m = load("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nf -1 -2 -3\n");
    assert_eq!(m.indices, vec![[0, 1, 2], [3, 2, 1]]);
}

#[test]
fn multiple_objects_merge_with_global_numbering() {
    let text = "mtllib a.mtl\no first\ng g1\nusemtl red\ns 1\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n\
        o second\nv 0 0 1\nv 1 0 1\nv 0 1 1\nf 4 5 6\nl 1 4\np 2\nf -3 -2 -1\n";
    let m = load(text);
    assert_eq!(m.positions.len(), 6);
    assert_eq!(m.indices, vec![[0, 1, 2], [3, 4, 5], [3, 4, 5]]);
    assert!(m.warnings.is_empty(), "{:?}", m.warnings);
}

#[test]
fn forward_references_allowed_if_vertex_exists_eventually() {
    let m = load("f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\n");
    assert_eq!(m.indices, vec![[0, 1, 2]]);
}

#[test]
fn degenerate_faces_skipped_and_unknown_statements_warned() {
    let m = load(&format!("{SQUARE}f 1 2\nf\nf 1 2 3\nfoo bar\nbaz\n"));
    assert_eq!(m.indices, vec![[0, 1, 2]]);
    assert_eq!(m.warnings.len(), 2, "{:?}", m.warnings);
    assert!(m.warnings[0].contains("2 faces with fewer than 3"));
    assert!(m.warnings[1].contains("2 lines") && m.warnings[1].contains("'foo' at line 8"));
}

#[test]
fn non_finite_counted() {
    let m = load("v nan 0 0\nv inf 1 1\nv 0 0 0\n");
    assert_eq!(m.non_finite_vertices, 2);
}

#[test]
fn crlf_bom_and_empty() {
    let m = load("\u{feff}v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n");
    assert_eq!(m.indices, vec![[0, 1, 2]]);
    assert_eq!(load(""), MeshData::default());
}

#[test]
fn errors() {
    let cases: &[(&str, &[&str])] = &[
        (
            "v 1 2\n",
            &[
                "line 1",
                "invalid vertex",
                "expected 3 coordinates, found 2",
            ],
        ),
        ("v 1 x 2\n", &["line 1", "'x' is not a number"]),
        (
            &format!("{SQUARE}f 1 2 5\n"),
            &["line 5", "face 0 vertex index 5 out of range (4 vertices)"],
        ),
        (
            &format!("{SQUARE}f 1 2 0\n"),
            &["line 5", "face 0 vertex index 0 is invalid"],
        ),
        (
            &format!("{SQUARE}f 1 2 3\nf -5 1 2\n"),
            &["line 6", "face 1 vertex index -5 out of range (4 vertices)"],
        ),
        (&format!("{SQUARE}f 1 2 a\n"), &["invalid face vertex 'a'"]),
        (
            &format!("{SQUARE}f 1 2 3/4/5/6\n"),
            &["invalid face vertex '3/4/5/6'"],
        ),
        (
            &format!("{SQUARE}f 1 2 3/x\n"),
            &["invalid face vertex '3/x'"],
        ),
        (
            &format!("{SQUARE}f 1 2 /3\n"),
            &["invalid face vertex '/3'"],
        ),
        (
            &format!("{SQUARE}f 1 2 99999999999999999999\n"),
            &["invalid face vertex"],
        ),
        (
            &format!("{SQUARE}f 1 2 9999999999\n"),
            &["vertex index 9999999999 out of range"],
        ),
        (
            "v 0 0 0\n\x00\x01\x02 garbage\n",
            &["line 2", "not an OBJ statement"],
        ),
        ("\x7fELF\x02\x01\x01", &["line 1", "not an OBJ statement"]),
    ];
    for (text, frags) in cases {
        let msg = err_msg(text.as_bytes());
        for f in *frags {
            assert!(msg.contains(f), "{text:?}: message {msg:?} lacks {f:?}");
        }
    }
    assert!(matches!(
        load_obj_bytes(b"f 1 2 3\n"),
        Err(ObjError::IndexOutOfRange {
            index: 3,
            vertex_count: 0,
            ..
        })
    ));
}
