//! Transparent decompression of `.gz` and `.zst` files.

use std::io::{self, Read};

use crate::Compression;

/// Largest output size taken from a stream's own size field as an up-front allocation hint; a
/// bigger claim is still decoded, just without the hint (so a lying header costs nothing).
const MAX_HINT: u64 = 1 << 31;

/// Decompresses a whole in-memory stream (all frames / members, concatenated).
pub(crate) fn decompress(raw: &[u8], compression: Compression) -> io::Result<Vec<u8>> {
    match compression {
        Compression::Zstd => {
            // When the (first) frame records its size, as the zstd tool's output does, decode
            // in one call straight into an exactly-sized buffer; if that fails (a lying size,
            // more frames, corruption) decode again by streaming, which reports the real error.
            if let Ok(Some(n)) = zstd::zstd_safe::get_frame_content_size(raw)
                && n <= MAX_HINT
            {
                let mut out = Vec::with_capacity(n as usize);
                if zstd::bulk::Decompressor::new()?
                    .decompress_to_buffer(raw, &mut out)
                    .is_ok()
                {
                    return Ok(out);
                }
            }
            let hint = match zstd::zstd_safe::get_frame_content_size(raw) {
                Ok(Some(n)) if n <= MAX_HINT => n as usize,
                _ => raw.len().saturating_mul(4),
            };
            let mut out = Vec::with_capacity(hint);
            zstd::stream::read::Decoder::with_buffer(raw)?.read_to_end(&mut out)?;
            Ok(out)
        }
        Compression::Gzip => {
            // The gzip trailer stores the (last member's) size modulo 2^32: only a hint.
            let hint = match raw.len().checked_sub(4).and_then(|i| raw.get(i..)) {
                Some(t) => u32::from_le_bytes([t[0], t[1], t[2], t[3]]) as usize,
                None => 0,
            };
            let hint = hint.min(raw.len().saturating_mul(1032));
            let mut out = Vec::with_capacity(hint);
            flate2::read::MultiGzDecoder::new(raw).read_to_end(&mut out)?;
            Ok(out)
        }
    }
}
