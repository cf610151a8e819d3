//! PLY reader/writer tests: round trips, hand-written layouts, and every kind of bad input.

use envoy_io::{MeshData, PlyError, PlyFormat, load_ply_bytes, write_ply_to};
use proptest::prelude::*;

const ALL_FORMATS: [PlyFormat; 3] = [
    PlyFormat::Ascii,
    PlyFormat::BinaryLittleEndian,
    PlyFormat::BinaryBigEndian,
];

fn write(positions: &[[f32; 3]], indices: &[[u32; 3]], format: PlyFormat) -> Vec<u8> {
    let mut out = Vec::new();
    write_ply_to(&mut out, positions, indices, format).unwrap();
    out
}

fn load(bytes: &[u8]) -> MeshData {
    match load_ply_bytes(bytes) {
        Ok(m) => m,
        Err(e) => panic!("load failed: {e}"),
    }
}

fn err(bytes: &[u8]) -> PlyError {
    match load_ply_bytes(bytes) {
        Ok(m) => panic!("expected an error, loaded {m:?}"),
        Err(e) => e,
    }
}

/// Asserts the error message contains every fragment.
fn assert_msg(e: &PlyError, fragments: &[&str]) {
    let msg = e.to_string();
    for f in fragments {
        assert!(msg.contains(f), "message {msg:?} lacks {f:?}");
    }
}

/// A header followed by raw data bytes.
fn ply(header: &str, data: &[u8]) -> Vec<u8> {
    let mut v = header.as_bytes().to_vec();
    v.extend_from_slice(data);
    v
}

fn le_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn unit_quad() -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    (
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ],
        vec![[0, 1, 2], [0, 2, 3]],
    )
}

const STD_LE_HEADER: &str = "ply\nformat binary_little_endian 1.0\nelement vertex 4\n\
    property float x\nproperty float y\nproperty float z\n\
    element face 2\nproperty list uchar int vertex_indices\nend_header\n";

fn std_le_data() -> Vec<u8> {
    let (p, t) = unit_quad();
    let mut d = le_f32(&p.concat());
    for tri in t {
        d.push(3);
        for i in tri {
            d.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    d
}

// --- round trips ------------------------------------------------------------------------------

#[test]
fn round_trip_all_formats() {
    let (p, t) = unit_quad();
    for f in ALL_FORMATS {
        let m = load(&write(&p, &t, f));
        assert_eq!(m.positions, p, "{f:?}");
        assert_eq!(m.indices, t, "{f:?}");
        assert!(m.warnings.is_empty(), "{f:?}: {:?}", m.warnings);
        assert_eq!(m.non_finite_vertices, 0);
    }
}

#[test]
fn round_trip_empty_mesh() {
    for f in ALL_FORMATS {
        let m = load(&write(&[], &[], f));
        assert!(m.positions.is_empty() && m.indices.is_empty());
    }
}

#[test]
fn round_trip_non_finite_and_extreme_values() {
    let p = vec![
        [f32::NAN, 0.0, 1.0],
        [f32::INFINITY, f32::NEG_INFINITY, -0.0],
        [f32::MIN_POSITIVE, f32::MAX, f32::MIN],
        [1e-45, 3.4028235e38, 0.1],
    ];
    let t = vec![[0, 1, 2], [3, 3, 3]];
    for f in ALL_FORMATS {
        let m = load(&write(&p, &t, f));
        assert_eq!(m.non_finite_vertices, 2, "{f:?}");
        for (a, b) in m.positions.iter().zip(&p) {
            for k in 0..3 {
                assert!(
                    a[k].to_bits() == b[k].to_bits() || (a[k].is_nan() && b[k].is_nan()),
                    "{f:?}: {a:?} vs {b:?}"
                );
            }
        }
        assert_eq!(m.indices, t);
    }
}

#[test]
fn writer_rejects_out_of_range_index() {
    let mut out = Vec::new();
    let e = write_ply_to(&mut out, &[[0.0; 3]], &[[0, 0, 1]], PlyFormat::Ascii).unwrap_err();
    assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput);
    assert!(e.to_string().contains("out of range"), "{e}");
    assert!(out.is_empty());
}

fn mesh_strategy() -> impl Strategy<Value = (Vec<[f32; 3]>, Vec<[u32; 3]>)> {
    prop::collection::vec(prop::array::uniform3(any::<f32>()), 1..60).prop_flat_map(|p| {
        let n = p.len() as u32;
        let tris = prop::collection::vec(prop::array::uniform3(0..n), 0..80);
        (Just(p), tris)
    })
}

proptest! {
    #[test]
    fn prop_round_trip((p, t) in mesh_strategy(), fi in 0usize..3) {
        let f = ALL_FORMATS[fi];
        let m = load_ply_bytes(&write(&p, &t, f)).unwrap();
        prop_assert_eq!(m.positions.len(), p.len());
        for (a, b) in m.positions.iter().zip(&p) {
            for k in 0..3 {
                // Bit-identical, except that NaN payloads need not survive ASCII.
                prop_assert!(a[k].to_bits() == b[k].to_bits() || (a[k].is_nan() && b[k].is_nan()));
            }
        }
        prop_assert_eq!(&m.indices, &t);
        let nf = p.iter().filter(|v| v.iter().any(|c| !c.is_finite())).count();
        prop_assert_eq!(m.non_finite_vertices, nf);
    }

    #[test]
    fn prop_truncation_never_panics((p, t) in mesh_strategy(), fi in 0usize..3, cut in any::<prop::sample::Index>()) {
        let bytes = write(&p, &t, ALL_FORMATS[fi]);
        let cut = cut.index(bytes.len());
        let _ = load_ply_bytes(&bytes[..cut]);
    }
}

// --- hand-written layouts ---------------------------------------------------------------------

#[test]
fn standard_binary_layout() {
    let m = load(&ply(STD_LE_HEADER, &std_le_data()));
    assert_eq!(m.positions, unit_quad().0);
    assert_eq!(m.indices, unit_quad().1);
}

#[test]
fn ascii_with_comments_obj_info_and_crlf() {
    let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nobj_info some info\r\n\
        element vertex 3\r\ncomment between\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n\
        element face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n\
        0 0 0\r\n1 0 0\r\n0 1 0\r\n3 0 1 2\r\n";
    let m = load(text.as_bytes());
    assert_eq!(
        m.positions,
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    );
    assert_eq!(m.indices, vec![[0, 1, 2]]);
}

#[test]
fn binary_with_crlf_header() {
    let header = STD_LE_HEADER.replace('\n', "\r\n");
    let m = load(&ply(&header, &std_le_data()));
    assert_eq!(m.indices, unit_quad().1);
}

#[test]
fn ascii_shuffled_property_order_and_extras() {
    // z, x, extra, y; normals and colours; a list property on the vertex element.
    let text = "ply\nformat ascii 1.0\nelement vertex 3\n\
        property uchar red\nproperty float z\nproperty list uchar float junk\nproperty float x\n\
        property float nx\nproperty float y\nproperty uchar green\n\
        element face 1\nproperty uchar flags\nproperty list uchar uint vertex_index\nproperty list uchar float texcoord\n\
        end_header\n\
        255 3 2 9 9 1 0.5 2 7\n\
        0 6 0 4 0.5 5 7\n\
        1 9 3 1 2 3 7 0.5 8 7\n\
        5 3 2 1 0 2 0.25 0.75\n";
    let m = load(text.as_bytes());
    assert_eq!(
        m.positions,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
    );
    assert_eq!(m.indices, vec![[2, 1, 0]]);
}

#[test]
fn binary_shuffled_properties_extra_elements_and_lists() {
    // Element order: material (with a list), vertex (double z, uchar colour, list), edge, face.
    let header = "ply\nformat binary_little_endian 1.0\n\
        element material 2\nproperty list uchar uchar name\nproperty float shininess\n\
        element vertex 3\nproperty double z\nproperty uchar red\nproperty float y\n\
        property list ushort short weights\nproperty short x\n\
        element edge 1\nproperty int vertex1\nproperty int vertex2\n\
        element face 2\nproperty list uchar ushort vertex_indices\nproperty uint tag\n\
        end_header\n";
    let mut d = Vec::new();
    // materials
    d.extend_from_slice(&[3, b'a', b'b', b'c']);
    d.extend_from_slice(&1.5f32.to_le_bytes());
    d.extend_from_slice(&[0]);
    d.extend_from_slice(&2.5f32.to_le_bytes());
    // vertices: z (f64), red, y (f32), weights list (ushort count, shorts), x (short)
    for (i, (x, y, z)) in [(1i16, 2.0f32, 3.0f64), (4, 5.0, 6.0), (-7, 8.0, 9.0)]
        .into_iter()
        .enumerate()
    {
        d.extend_from_slice(&z.to_le_bytes());
        d.push(200);
        d.extend_from_slice(&y.to_le_bytes());
        d.extend_from_slice(&(i as u16).to_le_bytes());
        for k in 0..i {
            d.extend_from_slice(&(k as i16).to_le_bytes());
        }
        d.extend_from_slice(&x.to_le_bytes());
    }
    // edge
    d.extend_from_slice(&0i32.to_le_bytes());
    d.extend_from_slice(&1i32.to_le_bytes());
    // faces: a triangle and a quad, each with a tag
    d.push(3);
    for i in [0u16, 1, 2] {
        d.extend_from_slice(&i.to_le_bytes());
    }
    d.extend_from_slice(&7u32.to_le_bytes());
    d.push(4);
    for i in [2u16, 1, 0, 1] {
        d.extend_from_slice(&i.to_le_bytes());
    }
    d.extend_from_slice(&8u32.to_le_bytes());
    let m = load(&ply(header, &d));
    assert_eq!(
        m.positions,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [-7.0, 8.0, 9.0]]
    );
    assert_eq!(m.indices, vec![[0, 1, 2], [2, 1, 0], [2, 0, 1]]);
    assert_eq!(m.warnings.len(), 1);
    assert!(m.warnings[0].contains("1 polygons"), "{:?}", m.warnings);
}

#[test]
fn quads_and_polygons_are_fan_triangulated_with_one_warning() {
    let text = "ply\nformat ascii 1.0\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\n\
        element face 3\nproperty list uchar int vertex_indices\nend_header\n\
        0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n3 3 0\n\
        4 0 1 2 3\n3 0 1 2\n6 0 1 2 3 4 5\n";
    let m = load(text.as_bytes());
    assert_eq!(
        m.indices,
        vec![
            [0, 1, 2],
            [0, 2, 3],
            [0, 1, 2],
            [0, 1, 2],
            [0, 2, 3],
            [0, 3, 4],
            [0, 4, 5]
        ]
    );
    assert_eq!(m.warnings.len(), 1, "{:?}", m.warnings);
    assert!(m.warnings[0].contains("2 polygons") && m.warnings[0].contains("6 triangles"));
}

#[test]
fn degenerate_faces_are_skipped_with_a_warning() {
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        element face 4\nproperty list uchar int vertex_indices\nend_header\n\
        0 0 0\n1 0 0\n1 1 0\n0\n1 0\n2 0 1\n3 0 1 2\n";
    let m = load(text.as_bytes());
    assert_eq!(m.indices, vec![[0, 1, 2]]);
    assert_eq!(m.warnings.len(), 1);
    assert!(
        m.warnings[0].contains("3 faces with fewer than 3"),
        "{:?}",
        m.warnings
    );
}

#[test]
fn index_and_count_types() {
    // Every count type x every index type, binary little- and big-endian and ASCII.
    let counts = ["uchar", "ushort", "uint", "int", "char", "uint8", "int32"];
    let items = [
        "int", "uint", "short", "ushort", "uchar", "char", "int16", "uint32",
    ];
    let size = |t: &str| match t {
        "uchar" | "char" | "uint8" | "int8" => 1,
        "ushort" | "short" | "uint16" | "int16" => 2,
        _ => 4,
    };
    let put = |d: &mut Vec<u8>, v: u32, bytes: usize, be: bool| {
        let all = if be { v.to_be_bytes() } else { v.to_le_bytes() };
        if be {
            d.extend_from_slice(&all[4 - bytes..]);
        } else {
            d.extend_from_slice(&all[..bytes]);
        }
    };
    for ct in counts {
        for it in items {
            for (fmt, be) in [("binary_little_endian", false), ("binary_big_endian", true)] {
                let header = format!(
                    "ply\nformat {fmt} 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
                     element face 2\nproperty list {ct} {it} vertex_indices\nend_header\n"
                );
                let mut d = Vec::new();
                for v in unit_quad().0.concat() {
                    put(&mut d, v.to_bits(), 4, be);
                }
                for face in [&[0u32, 1, 2][..], &[3, 2, 1, 0]] {
                    put(&mut d, face.len() as u32, size(ct), be);
                    for &i in face {
                        put(&mut d, i, size(it), be);
                    }
                }
                let m = load(&ply(&header, &d));
                assert_eq!(m.positions, unit_quad().0, "{ct} {it} {fmt}");
                assert_eq!(
                    m.indices,
                    vec![[0, 1, 2], [3, 2, 1], [3, 1, 0]],
                    "{ct} {it} {fmt}"
                );
            }
            let text = format!(
                "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
                 element face 1\nproperty list {ct} {it} vertex_indices\nend_header\n\
                 0 0 0 1 0 0 1 1 0 0 1 0\n3 3 2 1\n"
            );
            assert_eq!(load(text.as_bytes()).indices, vec![[3, 2, 1]], "{ct} {it}");
        }
    }
}

#[test]
fn vertex_coordinate_types_binary_and_ascii() {
    type Enc = fn(f64, bool) -> Vec<u8>;
    fn e<const N: usize>(b: [u8; N], rev: bool) -> Vec<u8> {
        let mut v = b.to_vec();
        if rev {
            v.reverse();
        }
        v
    }
    let types: [(&str, Enc); 8] = [
        ("char", |x, be| e((x as i8).to_le_bytes(), be)),
        ("uchar", |x, be| e((x as u8).to_le_bytes(), be)),
        ("short", |x, be| e((x as i16).to_le_bytes(), be)),
        ("ushort", |x, be| e((x as u16).to_le_bytes(), be)),
        ("int", |x, be| e((x as i32).to_le_bytes(), be)),
        ("uint", |x, be| e((x as u32).to_le_bytes(), be)),
        ("float", |x, be| e((x as f32).to_le_bytes(), be)),
        ("double", |x, be| e(x.to_le_bytes(), be)),
    ];
    let aliases = [
        ("char", "int8"),
        ("uchar", "uint8"),
        ("short", "int16"),
        ("ushort", "uint16"),
        ("int", "int32"),
        ("uint", "uint32"),
        ("float", "float32"),
        ("double", "float64"),
    ];
    let coords = [[1.0, 2.0, 3.0], [100.0, 0.0, 7.0], [5.0, 6.0, 127.0]];
    for (name, enc) in types {
        let alias = aliases.iter().find(|a| a.0 == name).unwrap().1;
        for ty in [name, alias] {
            for (fmt, be) in [("binary_little_endian", false), ("binary_big_endian", true)] {
                let header = format!(
                    "ply\nformat {fmt} 1.0\nelement vertex 3\nproperty {ty} x\nproperty {ty} y\nproperty {ty} z\n\
                     element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                );
                let mut d = Vec::new();
                for c in coords.concat() {
                    d.extend(enc(c, be));
                }
                d.push(3);
                for i in [0i32, 1, 2] {
                    d.extend(if be { i.to_be_bytes() } else { i.to_le_bytes() });
                }
                let m = load(&ply(&header, &d));
                let want: Vec<[f32; 3]> = coords.iter().map(|c| c.map(|x| x as f32)).collect();
                assert_eq!(m.positions, want, "{ty} {fmt}");
                assert_eq!(m.indices, vec![[0, 1, 2]]);
            }
            let text = format!(
                "ply\nformat ascii 1.0\nelement vertex 3\nproperty {ty} x\nproperty {ty} y\nproperty {ty} z\n\
                 end_header\n1 2 3\n100 0 7\n5 6 127\n"
            );
            let m = load(text.as_bytes());
            assert_eq!(m.positions[2], [5.0, 6.0, 127.0], "{ty}");
            assert!(m.warnings.iter().any(|w| w.contains("no face element")));
        }
    }
}

#[test]
fn big_endian_mixed_layout() {
    let header = "ply\nformat binary_big_endian 1.0\nelement vertex 3\n\
        property float nx\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let mut d = Vec::new();
    for v in [
        [9.0f32, 1.0, 2.0, 3.0],
        [9.0, 4.0, 5.0, 6.0],
        [9.0, 7.0, 8.0, 9.0],
    ] {
        for c in v {
            d.extend_from_slice(&c.to_be_bytes());
        }
    }
    d.push(3);
    for i in [2i32, 0, 1] {
        d.extend_from_slice(&i.to_be_bytes());
    }
    let m = load(&ply(header, &d));
    assert_eq!(
        m.positions,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
    );
    assert_eq!(m.indices, vec![[2, 0, 1]]);
}

#[test]
fn faces_before_vertices_and_double_precision() {
    let text = "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n\
        element vertex 3\nproperty double x\nproperty double y\nproperty double z\nend_header\n\
        3 0 1 2\n0.1 0.2 0.3\n1e300 -1e300 nan\n1 2 3\n";
    let m = load(text.as_bytes());
    assert_eq!(m.indices, vec![[0, 1, 2]]);
    assert_eq!(
        m.positions[0],
        [0.1f64 as f32, 0.2f64 as f32, 0.3f64 as f32]
    );
    assert_eq!(m.positions[1][0], f32::INFINITY);
    assert_eq!(m.non_finite_vertices, 1);
}

#[test]
fn ascii_records_may_span_lines() {
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list uchar int vertex_indices\nend_header\n\
        0 0\n0 1 0 0 0 1\n0 3\n 0\t1\n2\n";
    let m = load(text.as_bytes());
    assert_eq!(m.indices, vec![[0, 1, 2]]);
}

#[test]
fn trailing_data_is_a_warning() {
    let mut bytes = ply(STD_LE_HEADER, &std_le_data());
    bytes.extend_from_slice(b"xyz");
    let m = load(&bytes);
    assert_eq!(m.indices.len(), 2);
    assert!(
        m.warnings
            .iter()
            .any(|w| w.contains("3 bytes of trailing data"))
    );
}

#[test]
fn zero_property_element_with_huge_count_is_skipped_fast() {
    let text = format!(
        "ply\nformat ascii 1.0\nelement nothing {}\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
         end_header\n1 2 3\n",
        u64::MAX
    );
    assert_eq!(load(text.as_bytes()).positions, vec![[1.0, 2.0, 3.0]]);
}

// --- bad input --------------------------------------------------------------------------------

#[test]
fn empty_and_not_ply() {
    assert_eq!(err(b""), PlyError::NotPly);
    assert_eq!(err(b"plyx\n"), PlyError::NotPly);
    assert_eq!(err(b"\x00\xff\xfe"), PlyError::NotPly);
    assert_msg(&err(b"solid cube\n"), &["not a PLY file"]);
}

#[test]
fn missing_end_header() {
    let e = err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n");
    assert_eq!(e, PlyError::MissingEndHeader);
    assert_msg(&e, &["end_header"]);
    assert_msg(&err(b"ply\n"), &["end_header"]);
    // Binary bytes where the header should continue.
    assert_msg(
        &err(b"ply\nformat binary_little_endian 1.0\n\xff\xfe\x00\n"),
        &["header line 3", "not valid text"],
    );
}

#[test]
fn garbage_header_lines() {
    let cases: &[(&str, &[&str])] = &[
        (
            "ply\nformat ascii 1.0\nblah blah\nend_header\n",
            &["header line 3", "unknown keyword 'blah'"],
        ),
        (
            "ply\nformat yaml 1.0\nend_header\n",
            &["header line 2", "unknown format 'yaml'"],
        ),
        ("ply\nformat\nend_header\n", &["names no format"]),
        (
            "ply\nformat ascii 1.0\nelement vertex\nend_header\n",
            &["element NAME COUNT"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex -3\nend_header\n",
            &["invalid element count '-3'"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\nend_header\n",
            &["invalid element count"],
        ),
        (
            "ply\nformat ascii 1.0\nproperty float x\nend_header\n",
            &["property before any element"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
            &["unknown property type 'quad'"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n",
            &["property has no name"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar\nend_header\n",
            &["incomplete property line"],
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\nend_header\n",
            &["list count type 'float'"],
        ),
        (
            "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar float vertex_indices\nend_header\n",
            &["face index type 'float'"],
        ),
        ("ply\nelement vertex 0\nend_header\n", &["no format line"]),
    ];
    for (text, frags) in cases {
        assert_msg(&err(text.as_bytes()), frags);
    }
}

#[test]
fn missing_vertex_element_or_coordinates() {
    let e = err(b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n");
    assert_eq!(e, PlyError::MissingVertexElement);
    assert_msg(&e, &["no vertex element"]);
    for (missing, header) in [
        ("x", "property float y\nproperty float z\n"),
        ("y", "property float x\nproperty float z\n"),
        ("z", "property float x\nproperty float y\n"),
        (
            "z",
            "property float x\nproperty float y\nproperty list uchar float z\n",
        ),
    ] {
        let text = format!("ply\nformat ascii 1.0\nelement vertex 0\n{header}end_header\n");
        let e = err(text.as_bytes());
        assert_msg(&e, &[&format!("no scalar '{missing}' property")]);
    }
}

#[test]
fn face_without_index_list() {
    let text = "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n\
        element face 0\nproperty list uchar int indices\nend_header\n";
    assert_msg(&err(text.as_bytes()), &["vertex_indices"]);
}

#[test]
fn truncated_binary_vertices_names_counts() {
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\n\
        property float x\nproperty float y\nproperty float z\nend_header\n";
    let data = vec![0u8; 412 * 12 + 5];
    let e = err(&ply(header, &data));
    assert_eq!(
        e.to_string(),
        "truncated binary data: header declares 1000 vertices but data ends after 412"
    );
}

#[test]
fn truncated_binary_faces() {
    let data = std_le_data();
    for cut in 0..data.len() {
        let e = err(&ply(STD_LE_HEADER, &data[..cut]));
        assert_msg(&e, &["truncated binary data"]);
        if cut >= 48 {
            assert_msg(&e, &["2 faces", &format!("after {}", (cut - 48) / 13)]);
        }
    }
}

#[test]
fn header_lies_about_counts() {
    // Declares far more faces than the data holds, in all three formats.
    let (p, t) = unit_quad();
    for f in ALL_FORMATS {
        let good = write(&p, &t, f);
        let text = String::from_utf8_lossy(&good).into_owned();
        let lying = text.replacen("element face 2", "element face 4000000000", 1);
        let bytes = if f == PlyFormat::Ascii {
            lying.into_bytes()
        } else {
            let hlen = text.find("end_header\n").unwrap() + 11;
            let mut b = lying.as_bytes()[..lying.find("end_header\n").unwrap() + 11].to_vec();
            b.extend_from_slice(&good[hlen..]);
            b
        };
        let e = err(&bytes);
        assert_msg(&e, &["truncated", "4000000000 faces", "ends after 2"]);
        let lying_v = String::from_utf8_lossy(&good).replacen(
            "element vertex 4",
            "element vertex 18446744073709551615",
            1,
        );
        if f == PlyFormat::Ascii {
            assert_msg(
                &err(lying_v.as_bytes()),
                &["truncated ASCII data", "vertices"],
            );
        }
    }
    let header = STD_LE_HEADER.replace("vertex 4", "vertex 18446744073709551615");
    assert_msg(
        &err(&ply(&header, &std_le_data())),
        &["truncated binary data", "vertices", "after 6"],
    );
}

#[test]
fn absurd_list_counts() {
    // uint count of 4 billion on the face list, and on a skipped list.
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list uint int vertex_indices\nend_header\n";
    let mut d = le_f32(&[0.0; 9]);
    d.extend_from_slice(&u32::MAX.to_le_bytes());
    d.extend_from_slice(&[0; 12]);
    assert_msg(
        &err(&ply(header, &d)),
        &["truncated binary data", "1 faces", "after 0"],
    );

    let header = "ply\nformat binary_little_endian 1.0\nelement blob 1\nproperty list uint double data\n\
        element vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
    let mut d = u32::MAX.to_le_bytes().to_vec();
    d.extend_from_slice(&[0; 64]);
    assert_msg(
        &err(&ply(header, &d)),
        &["truncated binary data", "'blob' elements"],
    );

    // Negative counts.
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list int int vertex_indices\nend_header\n";
    let mut d = le_f32(&[0.0; 9]);
    d.extend_from_slice(&(-5i32).to_le_bytes());
    assert_msg(
        &err(&ply(header, &d)),
        &["face 0", "negative list count -5"],
    );
    let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list char int vertex_indices\nend_header\n0 0 0\n-1 0\n";
    assert_msg(&err(text.as_bytes()), &["negative list count -1"]);
    // ASCII count too large for its type.
    let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n300 0 0 0\n";
    assert_msg(&err(text.as_bytes()), &["invalid uchar value '300'"]);
    // ASCII absurd count: runs out of tokens.
    let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1\nproperty list uint int vertex_indices\nend_header\n0 0 0\n4294967295 0 0 0\n";
    assert_msg(
        &err(text.as_bytes()),
        &["truncated ASCII data", "1 faces", "after 0"],
    );
}

#[test]
fn index_out_of_range_and_negative() {
    let mut d = std_le_data();
    // Second face, second index -> 40000.
    let off = 48 + 13 + 1 + 4;
    d[off..off + 4].copy_from_slice(&40000i32.to_le_bytes());
    let e = err(&ply(STD_LE_HEADER, &d));
    assert_eq!(
        e.to_string(),
        "face 1 vertex index 40000 out of range (4 vertices)"
    );

    let mut d = std_le_data();
    d[48 + 1..48 + 5].copy_from_slice(&(-1i32).to_le_bytes());
    let e = err(&ply(STD_LE_HEADER, &d));
    assert_eq!(e.to_string(), "face 0 has negative vertex index -1");

    // uint index 2^31 + 1 is large, not negative.
    let header = STD_LE_HEADER.replace("uchar int", "uchar uint");
    let mut d = std_le_data();
    d[48 + 1..48 + 5].copy_from_slice(&((1u32 << 31) + 1).to_le_bytes());
    assert_msg(
        &err(&ply(&header, &d)),
        &["face 0 vertex index 2147483649 out of range"],
    );

    // Index == vertex count.
    let mut d = std_le_data();
    d[48 + 9..48 + 13].copy_from_slice(&4i32.to_le_bytes());
    assert_msg(
        &err(&ply(STD_LE_HEADER, &d)),
        &["face 0 vertex index 4 out of range (4 vertices)"],
    );

    // In a polygon (general path) and in ASCII; and in a skipped degenerate face.
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        element face 3\nproperty list uchar int vertex_indices\nend_header\n\
        0 0 0\n0 0 0\n0 0 0\n3 0 1 2\n4 0 1 2 3\n2 0 1\n";
    assert_msg(
        &err(text.as_bytes()),
        &["face 1 vertex index 3 out of range (3 vertices)"],
    );
    let text = text
        .replace("4 0 1 2 3", "3 0 1 2")
        .replace("2 0 1\n", "2 0 -7\n");
    assert_msg(
        &err(text.as_bytes()),
        &["face 2 has negative vertex index -7"],
    );
}

#[test]
fn non_numeric_ascii_tokens() {
    let base = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty int z\n\
        element face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let cases: &[(&str, &[&str])] = &[
        (
            "0 0 0\n1 abc 0\n3 0 1 1\n",
            &["line 11", "invalid float value 'abc'", "vertex 1"],
        ),
        (
            "0 0 0\n1 1 1.5\n3 0 1 1\n",
            &["invalid int value '1.5'", "vertex 1"],
        ),
        (
            "0 0 0\n1 1 1\nx 0 1 1\n",
            &["line 12", "invalid uchar value 'x'", "face 0"],
        ),
        (
            "0 0 0\n1 1 1\n3 0 1 one\n",
            &["invalid int value 'one'", "face 0"],
        ),
        ("0 0 0\n1 1 1\n3 0 1 \u{e9}\n", &["invalid int value"]),
        (
            "0 0 0\n1 1 99999999999\n3 0 1 1\n",
            &["invalid int value '99999999999'"],
        ),
    ];
    for (data, frags) in cases {
        let text = format!("{base}{data}");
        assert_msg(&err(text.as_bytes()), frags);
    }
}

#[test]
fn truncated_ascii() {
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
        end_header\n0 0 0\n1 1 1\n2 2";
    assert_eq!(
        err(text.as_bytes()).to_string(),
        "truncated ASCII data: header declares 3 vertices but data ends after 2"
    );
}

#[test]
fn truncated_lists_on_skipped_and_vertex_elements() {
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n\
        property list uchar float extra\nend_header\n";
    let mut d = le_f32(&[1.0, 2.0, 3.0]);
    d.push(1);
    d.extend_from_slice(&1.0f32.to_le_bytes());
    d.extend_from_slice(&le_f32(&[4.0, 5.0, 6.0]));
    d.push(2);
    d.extend_from_slice(&1.0f32.to_le_bytes());
    assert_msg(
        &err(&ply(header, &d)),
        &["2 vertices but data ends after 1"],
    );
    d.extend_from_slice(&1.0f32.to_le_bytes());
    let m = load(&ply(header, &d));
    assert_eq!(m.positions, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
}

#[test]
fn huge_declared_counts_do_not_preallocate() {
    // A vertex element with lists (general path) declaring 2^60 records and a face element
    // declaring 2^60 faces: must fail fast without allocating.
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 1152921504606846976\nproperty float x\nproperty float y\nproperty float z\n\
        property list uchar uchar l\nend_header\n";
    assert_msg(&err(&ply(header, &[0u8; 100])), &["truncated", "after 7"]);
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n\
        element face 1152921504606846976\nproperty list uchar int vertex_indices\nend_header\n";
    assert_msg(&err(&ply(header, &[0u8; 100])), &["truncated", "after 100"]);
    let text = "ply\nformat ascii 1.0\nelement vertex 1152921504606846976\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    assert_msg(&err(text.as_bytes()), &["truncated ASCII", "after 1"]);
}

#[test]
fn more_vertices_than_u32_declared_is_just_truncated() {
    let header = "ply\nformat binary_little_endian 1.0\nelement vertex 4294967297\nproperty float x\nproperty float y\nproperty float z\n\
        element face 0\nproperty list uchar int vertex_indices\nend_header\n";
    assert_msg(
        &err(header.as_bytes()),
        &["truncated", "4294967297 vertices", "after 0"],
    );
}
