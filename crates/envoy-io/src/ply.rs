//! PLY (Stanford polygon file format): reading ASCII / binary little-endian / binary big-endian,
//! and writing triangle meshes.
//!
//! The reader takes `x`, `y`, `z` (any scalar type) from the first `vertex` element and the
//! `vertex_indices` (or `vertex_index`) list from the first `face` element. Everything else —
//! other properties, other elements, list properties anywhere — is skipped by walking it.
//! The common layout (`float x,y,z` + `list uchar int vertex_indices`, binary) has a fast path.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::Path;

use crate::{IoError, MeshData};

/// Errors found in PLY data (no file path: [`IoError::Ply`] adds it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PlyError {
    /// The data does not start with a `ply` line.
    #[error("not a PLY file (first line is not 'ply')")]
    NotPly,
    /// The data ends before an `end_header` line.
    #[error("header has no end_header line")]
    MissingEndHeader,
    /// A header line is malformed.
    #[error("header line {line}: {message}")]
    Header {
        /// 1-based header line number.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
    /// The header has no `format` line.
    #[error("header has no format line")]
    MissingFormat,
    /// The header declares no `vertex` element.
    #[error("header declares no vertex element")]
    MissingVertexElement,
    /// The vertex element lacks `x`, `y` or `z` (or has it as a list).
    #[error("vertex element has no scalar '{0}' property")]
    MissingVertexProperty(&'static str),
    /// The face element has no `vertex_indices` / `vertex_index` list property.
    #[error("face element has no vertex_indices (or vertex_index) list property")]
    MissingFaceIndices,
    /// More vertices than `u32` indices can address.
    #[error("{0} vertices is more than 32-bit indices can address")]
    TooManyVertices(usize),
    /// The data ends before all records the header declares.
    #[error(
        "truncated {format} data: header declares {declared} {} but data ends after {complete}",
        plural(.element)
    )]
    Truncated {
        /// `"binary"` or `"ASCII"`.
        format: &'static str,
        /// The element being read.
        element: String,
        /// How many records the header declares.
        declared: usize,
        /// How many complete records the data holds.
        complete: usize,
    },
    /// A face refers to a negative vertex index.
    #[error("face {face} has negative vertex index {index}")]
    NegativeIndex {
        /// 0-based face number, in file order.
        face: usize,
        /// The offending index.
        index: i64,
    },
    /// A face refers to a vertex past the end of the vertex element.
    #[error("face {face} vertex index {index} out of range ({vertex_count} vertices)")]
    IndexOutOfRange {
        /// 0-based face number, in file order.
        face: usize,
        /// The offending index.
        index: i64,
        /// How many vertices the file declares.
        vertex_count: usize,
    },
    /// A list property has a negative element count.
    #[error("{} {record}: negative list count {count}", singular(.element))]
    NegativeListCount {
        /// The element holding the list.
        element: String,
        /// 0-based record number within the element.
        record: usize,
        /// The count read.
        count: i64,
    },
    /// An ASCII value does not parse as its declared type (or is out of its range).
    #[error(
        "line {line}: invalid {ty} value '{token}' in {} {record}",
        singular(.element)
    )]
    BadAsciiValue {
        /// 1-based line number in the whole file.
        line: usize,
        /// The declared PLY type.
        ty: &'static str,
        /// The token (cut to 40 characters).
        token: String,
        /// The element being read.
        element: String,
        /// 0-based record number within the element.
        record: usize,
    },
}

fn plural(element: &str) -> String {
    match element {
        "vertex" => "vertices".into(),
        "face" => "faces".into(),
        other => format!("'{other}' elements"),
    }
}

fn singular(element: &str) -> String {
    match element {
        "vertex" | "face" => element.into(),
        other => format!("element '{other}'"),
    }
}

/// PLY storage format, for [`write_ply`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PlyFormat {
    /// `format ascii 1.0`: text.
    Ascii,
    /// `format binary_little_endian 1.0`.
    BinaryLittleEndian,
    /// `format binary_big_endian 1.0`.
    BinaryBigEndian,
}

// ---------------------------------------------------------------------------------------------
// Header
// ---------------------------------------------------------------------------------------------

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Scalar::I8 => "char",
            Scalar::U8 => "uchar",
            Scalar::I16 => "short",
            Scalar::U16 => "ushort",
            Scalar::I32 => "int",
            Scalar::U32 => "uint",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }

    fn is_int(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    /// Inclusive value range of an integer type.
    fn int_range(self) -> (i64, i64) {
        match self {
            Scalar::I8 => (i8::MIN.into(), i8::MAX.into()),
            Scalar::U8 => (0, u8::MAX.into()),
            Scalar::I16 => (i16::MIN.into(), i16::MAX.into()),
            Scalar::U16 => (0, u16::MAX.into()),
            Scalar::I32 => (i32::MIN.into(), i32::MAX.into()),
            Scalar::U32 => (0, u32::MAX.into()),
            Scalar::F32 | Scalar::F64 => (i64::MIN, i64::MAX),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

impl Element {
    /// Record size when every property is a scalar.
    fn fixed_size(&self) -> Option<usize> {
        self.props.iter().try_fold(0usize, |acc, p| match p.kind {
            Kind::Scalar(t) => Some(acc + t.size()),
            Kind::List { .. } => None,
        })
    }

    /// Smallest possible binary record size (lists empty).
    fn min_binary_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(t) => t.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum()
    }

    fn scalar_prop(&self, name: &str) -> Option<(usize, Scalar)> {
        self.props
            .iter()
            .enumerate()
            .find_map(|(i, p)| match p.kind {
                Kind::Scalar(t) if p.name == name => Some((i, t)),
                _ => None,
            })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Debug)]
struct Header {
    format: Format,
    elements: Vec<Element>,
    /// Byte offset where the element data starts.
    data_start: usize,
}

fn header_err(line: usize, message: impl Into<String>) -> PlyError {
    PlyError::Header {
        line,
        message: message.into(),
    }
}

fn parse_header(bytes: &[u8]) -> Result<Header, PlyError> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let Some(rest) = bytes.get(pos..).filter(|r| !r.is_empty()) else {
            return Err(if line_no == 0 {
                PlyError::NotPly
            } else {
                PlyError::MissingEndHeader
            });
        };
        let (mut line, next) = match rest.iter().position(|&b| b == b'\n') {
            Some(i) => (&rest[..i], pos + i + 1),
            None => (rest, bytes.len()),
        };
        line_no += 1;
        if let [head @ .., b'\r'] = line {
            line = head;
        }
        let Ok(text) = std::str::from_utf8(line) else {
            return Err(if line_no == 1 {
                PlyError::NotPly
            } else {
                header_err(
                    line_no,
                    "not valid text (binary data before end_header, or no end_header?)",
                )
            });
        };
        let mut toks = text.split_ascii_whitespace();
        let keyword = toks.next();
        if line_no == 1 {
            if keyword != Some("ply") || toks.next().is_some() {
                return Err(PlyError::NotPly);
            }
            pos = next;
            continue;
        }
        match keyword {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                format = Some(match toks.next() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::BinaryLe,
                    Some("binary_big_endian") => Format::BinaryBe,
                    Some(other) => {
                        return Err(header_err(line_no, format!("unknown format '{other}'")));
                    }
                    None => return Err(header_err(line_no, "format line names no format")),
                });
            }
            Some("element") => {
                let (Some(name), Some(count)) = (toks.next(), toks.next()) else {
                    return Err(header_err(line_no, "expected 'element NAME COUNT'"));
                };
                let count = count
                    .parse::<u64>()
                    .ok()
                    .and_then(|c| usize::try_from(c).ok())
                    .ok_or_else(|| {
                        header_err(line_no, format!("invalid element count '{count}'"))
                    })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let Some(element) = elements.last_mut() else {
                    return Err(header_err(line_no, "property before any element"));
                };
                let ty = |s: Option<&str>| -> Result<Scalar, PlyError> {
                    let s = s.ok_or_else(|| header_err(line_no, "incomplete property line"))?;
                    Scalar::parse(s)
                        .ok_or_else(|| header_err(line_no, format!("unknown property type '{s}'")))
                };
                let first = toks.next();
                let kind = if first == Some("list") {
                    let count = ty(toks.next())?;
                    let item = ty(toks.next())?;
                    if !count.is_int() {
                        return Err(header_err(
                            line_no,
                            format!("list count type '{}' is not an integer type", count.name()),
                        ));
                    }
                    Kind::List { count, item }
                } else {
                    Kind::Scalar(ty(first)?)
                };
                let Some(name) = toks.next() else {
                    return Err(header_err(line_no, "property has no name"));
                };
                if let Kind::List { item, .. } = kind {
                    let is_index_list = element.name == "face"
                        && (name == "vertex_indices" || name == "vertex_index");
                    if is_index_list && !item.is_int() {
                        return Err(header_err(
                            line_no,
                            format!("face index type '{}' is not an integer type", item.name()),
                        ));
                    }
                }
                element.props.push(Property {
                    name: name.to_string(),
                    kind,
                });
            }
            Some("end_header") => {
                let format = format.ok_or(PlyError::MissingFormat)?;
                return Ok(Header {
                    format,
                    elements,
                    data_start: next,
                });
            }
            Some(other) => {
                let shown: String = other.chars().take(40).collect();
                return Err(header_err(line_no, format!("unknown keyword '{shown}'")));
            }
        }
        pos = next;
    }
}

/// What the reader needs from the header, validated.
struct Layout {
    vertex: usize,
    /// Property indices of x, y, z in the vertex element, with their types.
    xyz: [(usize, Scalar); 3],
    /// Face element and the property index of its vertex-index list.
    face: Option<(usize, usize)>,
    vertex_count: usize,
}

fn layout(header: &Header) -> Result<Layout, PlyError> {
    let vertex = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or(PlyError::MissingVertexElement)?;
    let ve = &header.elements[vertex];
    let get = |n: &'static str| ve.scalar_prop(n).ok_or(PlyError::MissingVertexProperty(n));
    let xyz = [get("x")?, get("y")?, get("z")?];
    let face = match header.elements.iter().position(|e| e.name == "face") {
        None => None,
        Some(fi) => {
            let fe = &header.elements[fi];
            let pi = fe
                .props
                .iter()
                .position(|p| {
                    matches!(p.kind, Kind::List { .. })
                        && (p.name == "vertex_indices" || p.name == "vertex_index")
                })
                .ok_or(PlyError::MissingFaceIndices)?;
            Some((fi, pi))
        }
    };
    let vertex_count = ve.count;
    Ok(Layout {
        vertex,
        xyz,
        face,
        vertex_count,
    })
}

// ---------------------------------------------------------------------------------------------
// Faces: validation and triangulation, shared by the binary and ASCII readers
// ---------------------------------------------------------------------------------------------

struct FaceSink {
    vertex_count: u64,
    tris: Vec<[u32; 3]>,
    polygons: usize,
    polygon_tris: usize,
    skipped: usize,
    /// Scratch polygon.
    poly: Vec<u32>,
}

impl FaceSink {
    fn new(vertex_count: usize) -> Self {
        FaceSink {
            vertex_count: vertex_count as u64,
            tris: Vec::new(),
            polygons: 0,
            polygon_tris: 0,
            skipped: 0,
            poly: Vec::new(),
        }
    }

    #[inline]
    fn check(&self, face: usize, index: i64) -> Result<u32, PlyError> {
        if index < 0 {
            Err(PlyError::NegativeIndex { face, index })
        } else if index as u64 >= self.vertex_count || index > i64::from(u32::MAX) {
            Err(PlyError::IndexOutOfRange {
                face,
                index,
                vertex_count: self.vertex_count as usize,
            })
        } else {
            Ok(index as u32)
        }
    }

    /// Emits the polygon in `self.poly`.
    fn emit(&mut self) {
        let p = &self.poly;
        match p.len() {
            0..=2 => self.skipped += 1,
            3 => self.tris.push([p[0], p[1], p[2]]),
            n => {
                self.polygons += 1;
                self.polygon_tris += n - 2;
                for k in 1..n - 1 {
                    self.tris.push([p[0], p[k], p[k + 1]]);
                }
            }
        }
    }

    fn warnings(&self, out: &mut Vec<String>) {
        if self.polygons > 0 {
            out.push(format!(
                "{} polygons with more than 3 vertices were fan-triangulated into {} triangles",
                self.polygons, self.polygon_tris
            ));
        }
        if self.skipped > 0 {
            out.push(format!(
                "{} faces with fewer than 3 vertices were skipped",
                self.skipped
            ));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Binary
// ---------------------------------------------------------------------------------------------

trait ByteOrder {
    fn u16(b: [u8; 2]) -> u16;
    fn u32(b: [u8; 4]) -> u32;
    fn u64(b: [u8; 8]) -> u64;
}

struct Le;
struct Be;

impl ByteOrder for Le {
    #[inline(always)]
    fn u16(b: [u8; 2]) -> u16 {
        u16::from_le_bytes(b)
    }
    #[inline(always)]
    fn u32(b: [u8; 4]) -> u32 {
        u32::from_le_bytes(b)
    }
    #[inline(always)]
    fn u64(b: [u8; 8]) -> u64 {
        u64::from_le_bytes(b)
    }
}

impl ByteOrder for Be {
    #[inline(always)]
    fn u16(b: [u8; 2]) -> u16 {
        u16::from_be_bytes(b)
    }
    #[inline(always)]
    fn u32(b: [u8; 4]) -> u32 {
        u32::from_be_bytes(b)
    }
    #[inline(always)]
    fn u64(b: [u8; 8]) -> u64 {
        u64::from_be_bytes(b)
    }
}

/// `N` bytes of `b` at `o`; the caller guarantees `o + N <= b.len()`.
#[inline(always)]
fn arr<const N: usize>(b: &[u8], o: usize) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&b[o..o + N]);
    a
}

/// Reads an integer-typed scalar at `b[o..]` (the caller guarantees the bytes exist).
#[inline]
fn int_at<E: ByteOrder>(t: Scalar, b: &[u8], o: usize) -> i64 {
    match t {
        Scalar::I8 => i64::from(b[o] as i8),
        Scalar::U8 => i64::from(b[o]),
        Scalar::I16 => i64::from(E::u16(arr(b, o)) as i16),
        Scalar::U16 => i64::from(E::u16(arr(b, o))),
        Scalar::I32 => i64::from(E::u32(arr(b, o)) as i32),
        Scalar::U32 => i64::from(E::u32(arr(b, o))),
        // Never used for floats (the header check rejects float counts/indices).
        Scalar::F32 => f32::from_bits(E::u32(arr(b, o))) as i64,
        Scalar::F64 => f64::from_bits(E::u64(arr(b, o))) as i64,
    }
}

/// Reads any scalar at `b[o..]` as `f32` (the caller guarantees the bytes exist).
#[inline]
fn f32_at<E: ByteOrder>(t: Scalar, b: &[u8], o: usize) -> f32 {
    match t {
        Scalar::F32 => f32::from_bits(E::u32(arr(b, o))),
        Scalar::F64 => f64::from_bits(E::u64(arr(b, o))) as f32,
        _ => int_at::<E>(t, b, o) as f32,
    }
}

struct BinReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> BinReader<'a> {
    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    /// Takes `n` bytes, or `None` (without moving) when fewer remain.
    #[inline]
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.data.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }
}

fn truncated(format: &'static str, el: &Element, complete: usize) -> PlyError {
    PlyError::Truncated {
        format,
        element: el.name.clone(),
        declared: el.count,
        complete,
    }
}

/// Which part of a record the walker should hand back.
enum Want {
    Nothing,
    /// The vertex coordinates at these property indices.
    Xyz([(usize, Scalar); 3]),
    /// The face-index list at this property index.
    Indices(usize),
}

/// Walks one binary record of `el` with list properties. Fills `xyz` / `sink.poly` as `want` asks.
/// Returns `Ok(false)` when the data ends inside the record.
#[inline]
fn walk_record_bin<E: ByteOrder>(
    r: &mut BinReader<'_>,
    el: &Element,
    record: usize,
    want: &Want,
    xyz: &mut [f32; 3],
    sink: Option<&mut FaceSink>,
) -> Result<bool, PlyError> {
    let mut sink = sink;
    for (pi, prop) in el.props.iter().enumerate() {
        match prop.kind {
            Kind::Scalar(t) => {
                let Some(b) = r.take(t.size()) else {
                    return Ok(false);
                };
                if let Want::Xyz(coords) = want {
                    for (c, &(ci, ct)) in coords.iter().enumerate() {
                        if ci == pi {
                            xyz[c] = f32_at::<E>(ct, b, 0);
                        }
                    }
                }
            }
            Kind::List { count, item } => {
                let Some(b) = r.take(count.size()) else {
                    return Ok(false);
                };
                let n = int_at::<E>(count, b, 0);
                if n < 0 {
                    return Err(PlyError::NegativeListCount {
                        element: el.name.clone(),
                        record,
                        count: n,
                    });
                }
                let Some(body) = (n as u64)
                    .checked_mul(item.size() as u64)
                    .and_then(|len| usize::try_from(len).ok())
                    .and_then(|len| r.take(len))
                else {
                    return Ok(false);
                };
                if let (Want::Indices(ii), Some(sink)) = (want, sink.as_deref_mut())
                    && *ii == pi
                {
                    sink.poly.clear();
                    for o in (0..body.len()).step_by(item.size()) {
                        let v = sink.check(record, int_at::<E>(item, body, o))?;
                        sink.poly.push(v);
                    }
                    sink.emit();
                }
            }
        }
    }
    Ok(true)
}

fn read_vertices_bin<E: ByteOrder>(
    r: &mut BinReader<'_>,
    el: &Element,
    xyz: [(usize, Scalar); 3],
    out: &mut Vec<[f32; 3]>,
) -> Result<(), PlyError> {
    if let Some(stride) = el.fixed_size() {
        // stride >= 3: x, y, z are at least one byte each.
        let Some(block) = el.count.checked_mul(stride).and_then(|n| r.take(n)) else {
            return Err(truncated("binary", el, r.remaining() / stride));
        };
        let offsets: Vec<usize> = el
            .props
            .iter()
            .scan(0usize, |o, p| {
                let here = *o;
                if let Kind::Scalar(t) = p.kind {
                    *o += t.size();
                }
                Some(here)
            })
            .collect();
        let [(xi, xt), (yi, yt), (zi, zt)] = xyz;
        let (ox, oy, oz) = (offsets[xi], offsets[yi], offsets[zi]);
        out.reserve_exact(el.count);
        if xt == Scalar::F32 && yt == Scalar::F32 && zt == Scalar::F32 {
            if stride == 12 && (ox, oy, oz) == (0, 4, 8) {
                out.extend(block.chunks_exact(12).map(|c| {
                    [
                        f32::from_bits(E::u32(arr(c, 0))),
                        f32::from_bits(E::u32(arr(c, 4))),
                        f32::from_bits(E::u32(arr(c, 8))),
                    ]
                }));
            } else {
                out.extend(block.chunks_exact(stride).map(|c| {
                    [
                        f32::from_bits(E::u32(arr(c, ox))),
                        f32::from_bits(E::u32(arr(c, oy))),
                        f32::from_bits(E::u32(arr(c, oz))),
                    ]
                }));
            }
        } else {
            out.extend(block.chunks_exact(stride).map(|c| {
                [
                    f32_at::<E>(xt, c, ox),
                    f32_at::<E>(yt, c, oy),
                    f32_at::<E>(zt, c, oz),
                ]
            }));
        }
        return Ok(());
    }
    // Lists on the vertex element: walk each record.
    let cap = el.count.min(r.remaining() / el.min_binary_size().max(1));
    out.reserve(cap);
    let want = Want::Xyz(xyz);
    for i in 0..el.count {
        let mut p = [0f32; 3];
        if !walk_record_bin::<E>(r, el, i, &want, &mut p, None)? {
            return Err(truncated("binary", el, i));
        }
        out.push(p);
    }
    Ok(())
}

fn read_faces_bin<E: ByteOrder>(
    r: &mut BinReader<'_>,
    el: &Element,
    list_prop: usize,
    sink: &mut FaceSink,
) -> Result<(), PlyError> {
    let Kind::List {
        count: ct,
        item: it,
    } = el.props[list_prop].kind
    else {
        return Err(PlyError::MissingFaceIndices);
    };
    // Reserve for the common all-triangles case, bounded by what the data could hold.
    let tri_size = el.min_binary_size() + 3 * it.size();
    sink.tris
        .reserve(el.count.min(r.remaining() / tri_size + 1));
    let fast = el.props.len() == 1 && ct == Scalar::U8 && matches!(it, Scalar::I32 | Scalar::U32);
    // Indices below `limit` are valid as read: for `int`, values >= 2^31 are negative.
    let limit = if it == Scalar::I32 {
        sink.vertex_count.min(1 << 31)
    } else {
        sink.vertex_count
    };
    let want = Want::Indices(list_prop);
    let mut dummy = [0f32; 3];
    for f in 0..el.count {
        if fast
            && let Some(c) = r.data.get(r.pos..r.pos + 13)
            && c[0] == 3
        {
            let a = E::u32(arr(c, 1));
            let b = E::u32(arr(c, 5));
            let d = E::u32(arr(c, 9));
            if u64::from(a) < limit && u64::from(b) < limit && u64::from(d) < limit {
                sink.tris.push([a, b, d]);
                r.pos += 13;
                continue;
            }
        }
        if !walk_record_bin::<E>(r, el, f, &want, &mut dummy, Some(sink))? {
            return Err(truncated("binary", el, f));
        }
    }
    Ok(())
}

fn skip_element_bin<E: ByteOrder>(r: &mut BinReader<'_>, el: &Element) -> Result<(), PlyError> {
    if el.props.is_empty() {
        return Ok(());
    }
    if let Some(stride) = el.fixed_size() {
        return match el.count.checked_mul(stride).and_then(|n| r.take(n)) {
            Some(_) => Ok(()),
            None => Err(truncated("binary", el, r.remaining() / stride)),
        };
    }
    let mut dummy = [0f32; 3];
    for i in 0..el.count {
        if !walk_record_bin::<E>(r, el, i, &Want::Nothing, &mut dummy, None)? {
            return Err(truncated("binary", el, i));
        }
    }
    Ok(())
}

fn read_binary<E: ByteOrder>(
    data: &[u8],
    header: &Header,
    lay: &Layout,
    mesh: &mut MeshData,
    sink: &mut FaceSink,
) -> Result<(), PlyError> {
    let mut r = BinReader { data, pos: 0 };
    for (ei, el) in header.elements.iter().enumerate() {
        if ei == lay.vertex {
            read_vertices_bin::<E>(&mut r, el, lay.xyz, &mut mesh.positions)?;
        } else if let Some((_, list_prop)) = lay.face.filter(|&(fi, _)| fi == ei) {
            read_faces_bin::<E>(&mut r, el, list_prop, sink)?;
        } else {
            skip_element_bin::<E>(&mut r, el)?;
        }
    }
    if r.remaining() > 0 {
        mesh.warnings.push(format!(
            "{} bytes of trailing data after the last element were ignored",
            r.remaining()
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// ASCII
// ---------------------------------------------------------------------------------------------

struct Tokens<'a> {
    data: &'a [u8],
    pos: usize,
    /// 1-based line number of the most recent token.
    line: usize,
}

impl<'a> Tokens<'a> {
    #[inline]
    fn next(&mut self) -> Option<&'a [u8]> {
        let d = self.data;
        let mut p = self.pos;
        while let Some(&b) = d.get(p) {
            match b {
                b'\n' => self.line += 1,
                b' ' | b'\t' | b'\r' | 0x0b | 0x0c => {}
                _ => break,
            }
            p += 1;
        }
        if p >= d.len() {
            self.pos = p;
            return None;
        }
        let start = p;
        while let Some(&b) = d.get(p) {
            if matches!(b, b' ' | b'\t' | b'\r' | b'\n' | 0x0b | 0x0c) {
                break;
            }
            p += 1;
        }
        self.pos = p;
        Some(&d[start..p])
    }
}

fn bad_value(tokens: &Tokens<'_>, t: Scalar, tok: &[u8], el: &Element, record: usize) -> PlyError {
    PlyError::BadAsciiValue {
        line: tokens.line,
        ty: t.name(),
        token: String::from_utf8_lossy(tok).chars().take(40).collect(),
        element: el.name.clone(),
        record,
    }
}

fn ascii_int(t: Scalar, tok: &[u8]) -> Option<i64> {
    let v: i64 = std::str::from_utf8(tok).ok()?.parse().ok()?;
    let (lo, hi) = t.int_range();
    (lo..=hi).contains(&v).then_some(v)
}

fn ascii_f32(t: Scalar, tok: &[u8]) -> Option<f32> {
    match t {
        Scalar::F32 => std::str::from_utf8(tok).ok()?.parse().ok(),
        Scalar::F64 => std::str::from_utf8(tok)
            .ok()?
            .parse::<f64>()
            .ok()
            .map(|v| v as f32),
        _ => ascii_int(t, tok).map(|v| v as f32),
    }
}

/// Walks one ASCII record; see [`walk_record_bin`].
fn walk_record_ascii(
    tk: &mut Tokens<'_>,
    el: &Element,
    record: usize,
    want: &Want,
    xyz: &mut [f32; 3],
    mut sink: Option<&mut FaceSink>,
) -> Result<bool, PlyError> {
    for (pi, prop) in el.props.iter().enumerate() {
        match prop.kind {
            Kind::Scalar(_) => {
                let Some(tok) = tk.next() else {
                    return Ok(false);
                };
                if let Want::Xyz(coords) = want {
                    for (c, &(ci, ct)) in coords.iter().enumerate() {
                        if ci == pi {
                            xyz[c] = ascii_f32(ct, tok)
                                .ok_or_else(|| bad_value(tk, ct, tok, el, record))?;
                        }
                    }
                }
            }
            Kind::List { count, item } => {
                let Some(tok) = tk.next() else {
                    return Ok(false);
                };
                let n =
                    ascii_int(count, tok).ok_or_else(|| bad_value(tk, count, tok, el, record))?;
                if n < 0 {
                    return Err(PlyError::NegativeListCount {
                        element: el.name.clone(),
                        record,
                        count: n,
                    });
                }
                let collect = matches!(want, Want::Indices(ii) if *ii == pi);
                if let (true, Some(s)) = (collect, sink.as_deref_mut()) {
                    s.poly.clear();
                }
                // Each item needs a token, so this loop ends when the data does.
                for _ in 0..n {
                    let Some(tok) = tk.next() else {
                        return Ok(false);
                    };
                    if let (true, Some(s)) = (collect, sink.as_deref_mut()) {
                        let v = ascii_int(item, tok)
                            .ok_or_else(|| bad_value(tk, item, tok, el, record))?;
                        let v = s.check(record, v)?;
                        s.poly.push(v);
                    }
                }
                if let (true, Some(s)) = (collect, sink.as_deref_mut()) {
                    s.emit();
                }
            }
        }
    }
    Ok(true)
}

fn read_ascii(
    data: &[u8],
    header: &Header,
    lay: &Layout,
    header_lines: usize,
    mesh: &mut MeshData,
    sink: &mut FaceSink,
) -> Result<(), PlyError> {
    let mut tk = Tokens {
        data,
        pos: 0,
        line: header_lines + 1,
    };
    let mut xyz = [0f32; 3];
    for (ei, el) in header.elements.iter().enumerate() {
        if el.props.is_empty() {
            continue;
        }
        // Every ASCII value takes at least 2 bytes (digit + separator), except the last one.
        let min_record = 2 * el.props.len() - 1;
        let cap = el.count.min((data.len() - tk.pos) / min_record + 1);
        let want = if ei == lay.vertex {
            mesh.positions.reserve(cap);
            Want::Xyz(lay.xyz)
        } else if let Some((_, lp)) = lay.face.filter(|&(fi, _)| fi == ei) {
            sink.tris.reserve(cap);
            Want::Indices(lp)
        } else {
            Want::Nothing
        };
        for i in 0..el.count {
            let s = match want {
                Want::Indices(_) => Some(&mut *sink),
                _ => None,
            };
            if !walk_record_ascii(&mut tk, el, i, &want, &mut xyz, s)? {
                return Err(truncated("ASCII", el, i));
            }
            if let Want::Xyz(_) = want {
                mesh.positions.push(xyz);
            }
        }
    }
    if tk.next().is_some() {
        mesh.warnings.push(format!(
            "trailing data after the last element (from line {}) was ignored",
            tk.line
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Public reader
// ---------------------------------------------------------------------------------------------

/// Parses a PLY file held in memory (ASCII, binary little-endian or binary big-endian).
///
/// Positions come from the `x`, `y`, `z` properties (any scalar type, converted to `f32`) of the
/// `vertex` element; triangles from the `vertex_indices` (or `vertex_index`) list of the `face`
/// element, polygons fan-triangulated and faces with fewer than 3 vertices skipped (each noted
/// once in [`MeshData::warnings`]). A file without a `face` element loads with no triangles and a
/// warning. Other properties and elements are skipped.
///
/// Never panics; truncated or inconsistent data, unknown types, negative or out-of-range indices
/// and unparsable ASCII values are errors.
pub fn load_ply_bytes(bytes: &[u8]) -> Result<MeshData, PlyError> {
    let header = parse_header(bytes)?;
    let lay = layout(&header)?;
    let data = &bytes[header.data_start..];
    let mut mesh = MeshData::default();
    let mut sink = FaceSink::new(lay.vertex_count);
    match header.format {
        Format::BinaryLe => read_binary::<Le>(data, &header, &lay, &mut mesh, &mut sink)?,
        Format::BinaryBe => read_binary::<Be>(data, &header, &lay, &mut mesh, &mut sink)?,
        Format::Ascii => {
            let header_lines = bytes[..header.data_start]
                .iter()
                .filter(|&&b| b == b'\n')
                .count();
            read_ascii(data, &header, &lay, header_lines, &mut mesh, &mut sink)?;
        }
    }
    if lay.face.is_some() && mesh.positions.len() as u64 > u64::from(u32::MAX) + 1 {
        return Err(PlyError::TooManyVertices(mesh.positions.len()));
    }
    if lay.face.is_none() {
        mesh.warnings
            .push("no face element: the mesh has no triangles".to_string());
    }
    sink.warnings(&mut mesh.warnings);
    mesh.indices = sink.tris;
    mesh.count_non_finite();
    Ok(mesh)
}

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

fn invalid_input(message: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, message)
}

fn check_mesh(positions: &[[f32; 3]], indices: &[[u32; 3]]) -> Result<(), String> {
    let n = positions.len() as u64;
    for (t, tri) in indices.iter().enumerate() {
        for &i in tri {
            if u64::from(i) >= n {
                return Err(format!(
                    "triangle {t} vertex index {i} out of range ({n} vertices)"
                ));
            }
        }
    }
    Ok(())
}

/// Writes a triangle mesh as PLY to `w`: `element vertex` with `float x, y, z` and
/// `element face` with `list uchar int vertex_indices` (`uint` when there are more than 2^31
/// vertices). ASCII coordinates are written in the shortest form that reads back exactly.
///
/// An index `>= positions.len()` is an [`io::ErrorKind::InvalidInput`] error (nothing written).
/// `w` is written in large chunks; wrapping it in a `BufWriter` is unnecessary.
pub fn write_ply_to<W: Write>(
    mut w: W,
    positions: &[[f32; 3]],
    indices: &[[u32; 3]],
    format: PlyFormat,
) -> io::Result<()> {
    check_mesh(positions, indices).map_err(invalid_input)?;
    let index_type = if positions.len() as u64 > 1 << 31 {
        "uint"
    } else {
        "int"
    };
    let format_name = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::BinaryBigEndian => "binary_big_endian",
    };
    let header = format!(
        "ply\nformat {format_name} 1.0\ncomment written by envoy-io\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         element face {}\nproperty list uchar {index_type} vertex_indices\nend_header\n",
        positions.len(),
        indices.len()
    );
    w.write_all(header.as_bytes())?;

    const CHUNK: usize = 1 << 16;
    let mut buf: Vec<u8> = Vec::with_capacity(CHUNK + 64);
    let flush = |buf: &mut Vec<u8>, w: &mut W, force: bool| -> io::Result<()> {
        if force || buf.len() >= CHUNK {
            w.write_all(buf)?;
            buf.clear();
        }
        Ok(())
    };
    match format {
        PlyFormat::Ascii => {
            let mut s = String::with_capacity(CHUNK + 64);
            for p in positions {
                // Writing to a String cannot fail.
                let _ = writeln!(s, "{} {} {}", p[0], p[1], p[2]);
                if s.len() >= CHUNK {
                    w.write_all(s.as_bytes())?;
                    s.clear();
                }
            }
            for t in indices {
                let _ = writeln!(s, "3 {} {} {}", t[0], t[1], t[2]);
                if s.len() >= CHUNK {
                    w.write_all(s.as_bytes())?;
                    s.clear();
                }
            }
            w.write_all(s.as_bytes())?;
        }
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            let be = format == PlyFormat::BinaryBigEndian;
            let word = |v: u32| if be { v.to_be_bytes() } else { v.to_le_bytes() };
            for p in positions {
                for c in p {
                    buf.extend_from_slice(&word(c.to_bits()));
                }
                flush(&mut buf, &mut w, false)?;
            }
            for t in indices {
                buf.push(3);
                for &i in t {
                    buf.extend_from_slice(&word(i));
                }
                flush(&mut buf, &mut w, false)?;
            }
            flush(&mut buf, &mut w, true)?;
        }
    }
    w.flush()
}

/// Writes a triangle mesh as a PLY file at `path` (replacing it); see [`write_ply_to`].
pub fn write_ply(
    path: &Path,
    positions: &[[f32; 3]],
    indices: &[[u32; 3]],
    format: PlyFormat,
) -> Result<(), IoError> {
    check_mesh(positions, indices).map_err(|message| IoError::InvalidMesh {
        path: path.to_path_buf(),
        message,
    })?;
    let file = std::fs::File::create(path).map_err(|e| IoError::io(path, e))?;
    write_ply_to(file, positions, indices, format).map_err(|e| IoError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_aliases() {
        for (a, b) in [
            ("char", "int8"),
            ("uchar", "uint8"),
            ("short", "int16"),
            ("ushort", "uint16"),
            ("int", "int32"),
            ("uint", "uint32"),
            ("float", "float32"),
            ("double", "float64"),
        ] {
            assert_eq!(Scalar::parse(a), Scalar::parse(b));
            assert!(Scalar::parse(a).is_some());
        }
        assert_eq!(Scalar::parse("int64"), None);
    }

    #[test]
    fn header_parses_crlf_and_comments() {
        let h = parse_header(
            b"ply\r\nformat ascii 1.0\r\ncomment hi\r\nobj_info x\r\n\r\nelement vertex 2\r\nproperty float x\r\nend_header\r\nDATA",
        )
        .unwrap();
        assert_eq!(h.format, Format::Ascii);
        assert_eq!(h.elements.len(), 1);
        assert_eq!(h.elements[0].count, 2);
        assert_eq!(h.elements[0].props[0].name, "x");
    }
}
