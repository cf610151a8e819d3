//! Envoy's file formats.
//!
//! * Triangle meshes: [`load_mesh`] reads `.ply` (ASCII, binary little- and big-endian) and `.obj`,
//!   optionally wrapped in `.gz` or `.zst` compression (`bunny.ply.zst`); [`load_ply_bytes`] and
//!   [`load_obj_bytes`] parse in-memory bytes. [`write_ply`] / [`write_ply_to`] write PLY files.
//! * Raw record files ([`read_records`], [`write_records`]): headerless arrays of little-endian
//!   fixed-size records (rays, hits), made of 4-byte fields.
//!
//! Loaders never panic on bad input: every malformed file is an error whose message names the
//! problem (and, for the path-taking functions, the file).
//!
//! This crate is standalone: it does not depend on the other Envoy crates.

use std::fmt;
use std::path::{Path, PathBuf};

mod compress;
mod obj;
mod ply;
mod records;

pub use obj::{ObjError, load_obj_bytes};
pub use ply::{PlyError, PlyFormat, load_ply_bytes, write_ply, write_ply_to};
pub use records::{read_records, write_records};

/// A loaded triangle mesh: positions and triangle vertex indices, exactly as read (no welding,
/// no reordering, unreferenced vertices kept).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MeshData {
    /// Vertex positions, in file order, converted to `f32`.
    pub positions: Vec<[f32; 3]>,
    /// Triangles as indices into `positions`; every index is `< positions.len()`.
    pub indices: Vec<[u32; 3]>,
    /// Non-fatal oddities met while loading: polygons with more than 3 vertices that were
    /// fan-triangulated, faces with fewer than 3 vertices that were skipped, ignored trailing
    /// data, and the like. One entry per kind of oddity, with counts.
    pub warnings: Vec<String>,
    /// How many vertices have at least one NaN or infinite coordinate (after conversion to
    /// `f32`). They are loaded as-is; deciding what to do with them is up to the caller.
    pub non_finite_vertices: usize,
}

impl MeshData {
    /// Recomputes [`MeshData::non_finite_vertices`] from `positions`.
    fn count_non_finite(&mut self) {
        self.non_finite_vertices = self
            .positions
            .iter()
            .filter(|p| !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()))
            .count();
    }
}

/// Compression wrapped around a file, detected from its extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    /// gzip (`.gz`).
    Gzip,
    /// Zstandard (`.zst`).
    Zstd,
}

impl fmt::Display for Compression {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Compression::Gzip => "gzip",
            Compression::Zstd => "zstd",
        })
    }
}

/// Errors of the path-taking functions. Every message starts with the file's path.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IoError {
    /// The file could not be opened, read, created or written.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file's extension is not one that [`load_mesh`] understands.
    #[error(
        "{}: unrecognised mesh file extension (expected .ply or .obj, optionally followed by .gz or .zst)",
        .path.display()
    )]
    UnknownExtension {
        /// The file.
        path: PathBuf,
    },
    /// The compressed stream is corrupt or truncated.
    #[error("{}: corrupt {compression} stream: {source}", .path.display())]
    Decompress {
        /// The file.
        path: PathBuf,
        /// Which compression the extension announced.
        compression: Compression,
        /// The decoder's error.
        source: std::io::Error,
    },
    /// The (decompressed) PLY data is malformed.
    #[error("{}: {source}", .path.display())]
    Ply {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        source: PlyError,
    },
    /// The (decompressed) OBJ data is malformed.
    #[error("{}: {source}", .path.display())]
    Obj {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        source: ObjError,
    },
    /// A record file's length is not a whole number of records.
    #[error(
        "{}: length {len} is not a multiple of the {record_size}-byte record size",
        .path.display()
    )]
    RecordLength {
        /// The file.
        path: PathBuf,
        /// The file's length in bytes.
        len: u64,
        /// `size_of` the record type.
        record_size: usize,
    },
    /// The record type cannot be stored in a record file (zero-sized, or, on a big-endian
    /// host, not a whole number of 4-byte words).
    #[error("{}: unsupported record type: {reason}", .path.display())]
    UnsupportedRecord {
        /// The file.
        path: PathBuf,
        /// Why the type is unsupported.
        reason: String,
    },
    /// An in-memory mesh handed to [`write_ply`] is invalid (an index out of range).
    #[error("{}: invalid mesh: {message}", .path.display())]
    InvalidMesh {
        /// The file that was being written.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl IoError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        IoError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// The mesh formats [`load_mesh`] knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum MeshFormat {
    Ply,
    Obj,
}

/// Splits a file name into (format, compression) by its extensions, case-insensitively.
fn detect(path: &Path) -> Option<(MeshFormat, Option<Compression>)> {
    let name = path.file_name()?.to_string_lossy().to_ascii_lowercase();
    let (rest, compression) = if let Some(rest) = name.strip_suffix(".gz") {
        (rest, Some(Compression::Gzip))
    } else if let Some(rest) = name.strip_suffix(".zst") {
        (rest, Some(Compression::Zstd))
    } else {
        (name.as_str(), None)
    };
    let format = if rest.ends_with(".ply") {
        MeshFormat::Ply
    } else if rest.ends_with(".obj") {
        MeshFormat::Obj
    } else {
        return None;
    };
    Some((format, compression))
}

/// Loads a triangle mesh, choosing the format by extension (case-insensitive): `.ply`, `.obj`,
/// and either of those followed by `.gz` or `.zst` (e.g. `dragon.ply.zst`), decompressed
/// transparently.
///
/// Errors name the file and the problem, e.g.
/// `bunny.ply: face 12 vertex index 40000 out of range (35947 vertices)`.
pub fn load_mesh(path: &Path) -> Result<MeshData, IoError> {
    let Some((format, compression)) = detect(path) else {
        return Err(IoError::UnknownExtension {
            path: path.to_path_buf(),
        });
    };
    let raw = std::fs::read(path).map_err(|e| IoError::io(path, e))?;
    let bytes = match compression {
        None => raw,
        Some(c) => compress::decompress(&raw, c).map_err(|source| IoError::Decompress {
            path: path.to_path_buf(),
            compression: c,
            source,
        })?,
    };
    match format {
        MeshFormat::Ply => load_ply_bytes(&bytes).map_err(|source| IoError::Ply {
            path: path.to_path_buf(),
            source,
        }),
        MeshFormat::Obj => load_obj_bytes(&bytes).map_err(|source| IoError::Obj {
            path: path.to_path_buf(),
            source,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extension_detection() {
        let d = |s: &str| detect(Path::new(s));
        assert_eq!(d("a.ply"), Some((MeshFormat::Ply, None)));
        assert_eq!(d("dir.obj/A.PLY"), Some((MeshFormat::Ply, None)));
        assert_eq!(d("a.Obj"), Some((MeshFormat::Obj, None)));
        assert_eq!(
            d("x/dragon.ply.zst"),
            Some((MeshFormat::Ply, Some(Compression::Zstd)))
        );
        assert_eq!(
            d("m.OBJ.GZ"),
            Some((MeshFormat::Obj, Some(Compression::Gzip)))
        );
        assert_eq!(d("a.zst"), None);
        assert_eq!(d("a.ply.bz2"), None);
        assert_eq!(d("ply"), None);
        assert_eq!(d(""), None);
    }
}
