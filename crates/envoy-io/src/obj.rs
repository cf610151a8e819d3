//! Wavefront OBJ reading (positions and faces only).
//!
//! A small dedicated parser rather than `tobj`: we need only `v` and `f`, want every malformed
//! input to be a clear error, and want one merged mesh with global vertex numbering (which is
//! exactly OBJ's own numbering across objects and groups).

use crate::MeshData;

/// Errors found in OBJ data (no file path: [`crate::IoError::Obj`] adds it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ObjError {
    /// A `v` line does not hold three numbers.
    #[error("line {line}: invalid vertex: {message}")]
    BadVertex {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A face vertex is not `a`, `a/b`, `a/b/c` or `a//c` with integer `a`, `b`, `c`.
    #[error("line {line}: invalid face vertex '{token}'")]
    BadFaceVertex {
        /// 1-based line number.
        line: usize,
        /// The token (cut to 40 characters).
        token: String,
    },
    /// A face uses vertex index 0 (OBJ numbers vertices from 1).
    #[error("line {line}: face {face} vertex index 0 is invalid (OBJ indices start at 1)")]
    ZeroIndex {
        /// 1-based line number.
        line: usize,
        /// 0-based face number, in file order.
        face: usize,
    },
    /// A face refers to a vertex that does not exist (relative indices count back from the
    /// vertices defined so far; absolute ones are checked against the whole file).
    #[error("line {line}: face {face} vertex index {index} out of range ({vertex_count} vertices)")]
    IndexOutOfRange {
        /// 1-based line number.
        line: usize,
        /// 0-based face number, in file order.
        face: usize,
        /// The index as written (1-based, or negative for relative).
        index: i64,
        /// How many vertices it was checked against.
        vertex_count: usize,
    },
    /// A line that is not an OBJ statement at all (control characters or non-ASCII bytes
    /// where a keyword should be): binary or corrupt data.
    #[error("line {line}: not an OBJ statement (binary or corrupt data?)")]
    Garbage {
        /// 1-based line number.
        line: usize,
    },
    /// More vertices than 32-bit indices can address.
    #[error("more than 2^32 vertices")]
    TooManyVertices,
}

/// Statements that are valid OBJ but carry nothing we load; ignored silently.
const IGNORED: &[&[u8]] = &[
    b"vt",
    b"vn",
    b"vp",
    b"o",
    b"g",
    b"s",
    b"mg",
    b"usemtl",
    b"mtllib",
    b"maplib",
    b"usemap",
    b"l",
    b"p",
    b"lod",
    b"bevel",
    b"c_interp",
    b"d_interp",
    b"trace_obj",
    b"shadow_obj",
    b"ctech",
    b"stech",
    b"cstype",
    b"deg",
    b"bmat",
    b"step",
    b"curv",
    b"curv2",
    b"surf",
    b"parm",
    b"trim",
    b"hole",
    b"scrv",
    b"sp",
    b"end",
    b"con",
    b"call",
    b"csh",
];

fn tokens(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|b| b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
}

fn show(tok: &[u8]) -> String {
    String::from_utf8_lossy(tok).chars().take(40).collect()
}

fn parse_f32(tok: &[u8]) -> Option<f32> {
    std::str::from_utf8(tok).ok()?.parse().ok()
}

/// Parses an optionally signed decimal integer (no overflow: `None` past `i64`).
#[inline]
fn parse_i64(tok: &[u8]) -> Option<i64> {
    let (neg, digits) = match tok {
        [b'-', rest @ ..] => (true, rest),
        [b'+', rest @ ..] => (false, rest),
        _ => (false, tok),
    };
    if digits.is_empty() {
        return None;
    }
    let mut v: i64 = 0;
    for &d in digits {
        if !d.is_ascii_digit() {
            return None;
        }
        v = v.checked_mul(10)?.checked_add(i64::from(d - b'0'))?;
    }
    Some(if neg { -v } else { v })
}

/// Parses a face vertex `a`, `a/b`, `a/b/c` or `a//c`; returns `a`.
fn face_vertex(tok: &[u8]) -> Option<i64> {
    let mut parts = tok.split(|&b| b == b'/');
    let a = parse_i64(parts.next()?)?;
    let mut rest = 0;
    for p in parts {
        rest += 1;
        if rest > 2 || (!p.is_empty() && parse_i64(p).is_none()) {
            return None;
        }
    }
    Some(a)
}

/// Parses an OBJ file held in memory into one mesh: every `v` (the optional `w` and any
/// trailing vertex colour are ignored) and every `f`, with `a`, `a/b`, `a/b/c` and `a//c` face
/// vertices and negative (relative) indices. Polygons are fan-triangulated and faces with fewer
/// than 3 vertices skipped, each noted once in [`MeshData::warnings`]. All objects and groups are
/// merged (OBJ numbers vertices file-wide). Other statements (`vt`, `vn`, `o`, `g`, `usemtl`,
/// `l`, ...) are ignored; unknown ones are counted in a warning.
///
/// Never panics; malformed numbers, zero or out-of-range indices and binary data are errors.
pub fn load_obj_bytes(bytes: &[u8]) -> Result<MeshData, ObjError> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let mut mesh = MeshData::default();
    let mut tris: Vec<[u32; 3]> = Vec::new();
    let mut poly: Vec<u32> = Vec::new();
    let mut face = 0usize;
    let (mut polygons, mut polygon_tris, mut skipped) = (0usize, 0usize, 0usize);
    let mut unknown = 0usize;
    let mut first_unknown: Option<(String, usize)> = None;
    // Largest absolute (positive) index seen, with where: checked once all vertices are known,
    // so that (non-standard) forward references still load.
    let mut max_abs: Option<(i64, usize, usize)> = None;

    for (li, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line_no = li + 1;
        let line = match raw.iter().position(|&b| b == b'#') {
            Some(i) => &raw[..i],
            None => raw,
        };
        let mut toks = tokens(line);
        let Some(keyword) = toks.next() else {
            continue;
        };
        match keyword {
            b"v" => {
                let mut p = [0f32; 3];
                for (c, slot) in p.iter_mut().enumerate() {
                    let Some(tok) = toks.next() else {
                        return Err(ObjError::BadVertex {
                            line: line_no,
                            message: format!("expected 3 coordinates, found {c}"),
                        });
                    };
                    *slot = parse_f32(tok).ok_or_else(|| ObjError::BadVertex {
                        line: line_no,
                        message: format!("'{}' is not a number", show(tok)),
                    })?;
                }
                mesh.positions.push(p);
            }
            b"f" | b"fo" => {
                let count = mesh.positions.len() as i64;
                poly.clear();
                for tok in toks {
                    let idx = face_vertex(tok).ok_or_else(|| ObjError::BadFaceVertex {
                        line: line_no,
                        token: show(tok),
                    })?;
                    let out_of_range = |vertex_count: i64| ObjError::IndexOutOfRange {
                        line: line_no,
                        face,
                        index: idx,
                        vertex_count: vertex_count as usize,
                    };
                    let zero_based = match idx {
                        0 => {
                            return Err(ObjError::ZeroIndex {
                                line: line_no,
                                face,
                            });
                        }
                        i if i < 0 => {
                            let v = count + i;
                            if v < 0 {
                                return Err(out_of_range(count));
                            }
                            v
                        }
                        i => {
                            if i > i64::from(u32::MAX) {
                                return Err(out_of_range(count));
                            }
                            if max_abs.is_none_or(|(m, _, _)| i > m) {
                                max_abs = Some((i, line_no, face));
                            }
                            i - 1
                        }
                    };
                    // In range of u32: relative ones are < count <= 2^32, absolute ones checked.
                    poly.push(zero_based as u32);
                }
                match poly.len() {
                    0..=2 => skipped += 1,
                    3 => tris.push([poly[0], poly[1], poly[2]]),
                    n => {
                        polygons += 1;
                        polygon_tris += n - 2;
                        for k in 1..n - 1 {
                            tris.push([poly[0], poly[k], poly[k + 1]]);
                        }
                    }
                }
                face += 1;
            }
            kw if IGNORED.contains(&kw) => {}
            kw if kw.iter().all(|b| b.is_ascii_graphic()) => {
                unknown += 1;
                if first_unknown.is_none() {
                    first_unknown = Some((show(kw), line_no));
                }
            }
            _ => return Err(ObjError::Garbage { line: line_no }),
        }
        if mesh.positions.len() as u64 > u64::from(u32::MAX) + 1 {
            return Err(ObjError::TooManyVertices);
        }
    }
    let n = mesh.positions.len();
    if let Some((index, line, face)) = max_abs
        && index as u64 > n as u64
    {
        return Err(ObjError::IndexOutOfRange {
            line,
            face,
            index,
            vertex_count: n,
        });
    }
    if polygons > 0 {
        mesh.warnings.push(format!(
            "{polygons} polygons with more than 3 vertices were fan-triangulated into {polygon_tris} triangles"
        ));
    }
    if skipped > 0 {
        mesh.warnings.push(format!(
            "{skipped} faces with fewer than 3 vertices were skipped"
        ));
    }
    if let Some((kw, line)) = first_unknown {
        mesh.warnings.push(format!(
            "{unknown} lines with unrecognised statements were ignored (first: '{kw}' at line {line})"
        ));
    }
    mesh.indices = tris;
    mesh.count_non_finite();
    Ok(mesh)
}
