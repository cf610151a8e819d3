//! Raw record files: a headerless array of fixed-size little-endian records.
//!
//! Ray files hold 8 `f32` per record (32 bytes), hit files 16 bytes per record. Records must be
//! made of 4-byte fields only (`f32`, `u32`, `i32`): on a big-endian host every 4-byte word is
//! byte-swapped on the way in and out, which is only right for such records.

use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;

use crate::IoError;

/// Checks that `T` can be stored in a record file on this host.
fn check_record_type<T: bytemuck::Pod>(path: &Path) -> Result<usize, IoError> {
    let size = size_of::<T>();
    let reason = if size == 0 {
        "zero-sized record type".to_string()
    } else if cfg!(target_endian = "big") && !size.is_multiple_of(4) {
        format!("{size}-byte record is not made of 4-byte words (needed on big-endian hosts)")
    } else {
        return Ok(size);
    };
    Err(IoError::UnsupportedRecord {
        path: path.to_path_buf(),
        reason,
    })
}

/// Byte-swaps every 4-byte word (converts between little-endian and big-endian words).
#[cfg(target_endian = "big")]
fn swap_words(bytes: &mut [u8]) {
    for w in bytes.chunks_exact_mut(4) {
        w.reverse();
    }
}

/// Reads a whole record file into a `Vec<T>`.
///
/// The file is a headerless array of little-endian records of `size_of::<T>()` bytes each,
/// whose fields must all be 4 bytes wide (e.g. `f32`/`u32`; see the module docs). A file whose
/// length is not a multiple of the record size is an error naming the file, its length and the
/// record size: `rays.bin: length 100 is not a multiple of the 32-byte record size`.
pub fn read_records<T: bytemuck::Pod>(path: &Path) -> Result<Vec<T>, IoError> {
    let size = check_record_type::<T>(path)?;
    let mut file = File::open(path).map_err(|e| IoError::io(path, e))?;
    let len = file.metadata().map_err(|e| IoError::io(path, e))?.len();
    if len % size as u64 != 0 {
        return Err(IoError::RecordLength {
            path: path.to_path_buf(),
            len,
            record_size: size,
        });
    }
    let count = usize::try_from(len / size as u64).map_err(|_| {
        IoError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::OutOfMemory, "file too large"),
        )
    })?;
    let mut records: Vec<T> = vec![T::zeroed(); count];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut records);
    file.read_exact(bytes).map_err(|e| IoError::io(path, e))?;
    // The file must not have grown since we sized the buffer.
    let mut probe = [0u8; 1];
    match file.read(&mut probe) {
        Ok(0) => {}
        Ok(_) => {
            return Err(IoError::io(
                path,
                std::io::Error::other("file changed size while being read"),
            ));
        }
        Err(e) => return Err(IoError::io(path, e)),
    }
    #[cfg(target_endian = "big")]
    swap_words(bytes);
    Ok(records)
}

/// Writes `records` as a headerless little-endian record file (replacing any existing file).
///
/// See [`read_records`] for the format.
pub fn write_records<T: bytemuck::Pod>(path: &Path, records: &[T]) -> Result<(), IoError> {
    check_record_type::<T>(path)?;
    let bytes: &[u8] = bytemuck::cast_slice(records);
    #[cfg(target_endian = "big")]
    let swapped = {
        let mut b = bytes.to_vec();
        swap_words(&mut b);
        b
    };
    #[cfg(target_endian = "big")]
    let bytes: &[u8] = &swapped;
    let mut file = File::create(path).map_err(|e| IoError::io(path, e))?;
    file.write_all(bytes).map_err(|e| IoError::io(path, e))?;
    file.flush().map_err(|e| IoError::io(path, e))
}
