//! Parallel least-significant-digit radix sort of (key, value) pairs.
//!
//! Each pass sorts by one 8-bit digit: the input is cut into fixed-size chunks, every chunk
//! counts its digits (in parallel), an exclusive prefix sum over (digit, chunk) gives each chunk
//! its own output range per digit, and the chunks scatter their pairs there (in parallel, into
//! disjoint ranges). The sort is stable, so the result does not depend on the number of
//! threads. Passes whose digit is the same for every key are skipped.
//!
//! 8-bit digits (256 buckets) beat 10- and 11-bit ones here although they need one more pass
//! for 30-bit keys: the scatter then writes to few enough streams to stay in L1. Against
//! `rayon`'s `par_sort_unstable` on the same 10^6 (key, id) pairs (`--example sort_compare`):
//! 20.0 vs 27.2 ms on one thread, 9.1 vs 12.9 ms on two.

use rayon::prelude::*;

const DIGIT_BITS: u32 = 8;
const BUCKETS: usize = 1 << DIGIT_BITS;
/// Pairs per chunk: each chunk's histogram (1 KiB) and its working set stay in L1/L2.
const CHUNK: usize = 1 << 15;

/// A slice that several threads write to at provably disjoint positions.
struct DisjointWriter<T> {
    ptr: *mut T,
    len: usize,
}

// SAFETY: the writer is only used to write `Copy` values at positions that the prefix sum gives
// to exactly one chunk; no position is written twice or read while writes are in flight.
unsafe impl<T: Send> Sync for DisjointWriter<T> {}

impl<T: Copy> DisjointWriter<T> {
    fn new(slice: &mut [T]) -> Self {
        Self {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
        }
    }

    /// Writes `v` at `i`.
    ///
    /// # Safety
    /// No other thread may write or read position `i` during this sort pass.
    #[inline(always)]
    unsafe fn write(&self, i: usize, v: T) {
        assert!(i < self.len, "radix scatter out of range");
        // SAFETY: `i` is in bounds (checked above) and, by the caller's contract, no other
        // access to position `i` happens concurrently.
        unsafe { self.ptr.add(i).write(v) }
    }
}

/// Sorts `keys` ascending, permuting `values` alongside, looking at the low `key_bits` bits of
/// the keys only (higher bits must be zero). Stable. Runs on the current rayon pool.
pub fn radix_sort_pairs(keys: &mut Vec<u64>, values: &mut Vec<u32>, key_bits: u32) {
    radix_sort_pairs_with(keys, values, key_bits, &mut Vec::new(), &mut Vec::new());
}

/// As [`radix_sort_pairs`], with the two working buffers supplied by the caller so that repeated
/// sorts reuse their memory (fresh pages cost more than the sort itself on some machines).
pub fn radix_sort_pairs_with(
    keys: &mut Vec<u64>,
    values: &mut Vec<u32>,
    key_bits: u32,
    keys_tmp: &mut Vec<u64>,
    values_tmp: &mut Vec<u32>,
) {
    assert_eq!(keys.len(), values.len());
    let n = keys.len();
    if n < 2 {
        return;
    }
    // Every slot is written by the pass before it is read, so the contents do not matter.
    keys_tmp.resize(n, 0);
    values_tmp.resize(n, 0);
    let mut shift = 0;
    while shift < key_bits {
        if sort_pass(keys, values, keys_tmp, values_tmp, shift) {
            std::mem::swap(keys, keys_tmp);
            std::mem::swap(values, values_tmp);
        }
        shift += DIGIT_BITS;
    }
}

/// One pass on the digit at `shift`, from `(keys, values)` into `(keys_out, values_out)`.
/// Returns false (and writes nothing) when every key has the same digit there.
fn sort_pass(
    keys: &[u64],
    values: &[u32],
    keys_out: &mut [u64],
    values_out: &mut [u32],
    shift: u32,
) -> bool {
    let digit = |k: u64| ((k >> shift) as usize) & (BUCKETS - 1);
    let histograms: Vec<Vec<u32>> = keys
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut h = vec![0u32; BUCKETS];
            for &k in chunk {
                h[digit(k)] += 1;
            }
            h
        })
        .collect();

    let totals: Vec<usize> = (0..BUCKETS)
        .map(|d| histograms.iter().map(|h| h[d] as usize).sum())
        .collect();
    if totals.contains(&keys.len()) {
        return false;
    }

    // offsets[c][d]: where chunk c writes its first pair with digit d.
    let mut offsets = vec![vec![0usize; BUCKETS]; histograms.len()];
    let mut start = 0;
    for d in 0..BUCKETS {
        for (c, h) in histograms.iter().enumerate() {
            offsets[c][d] = start;
            start += h[d] as usize;
        }
    }

    let key_writer = DisjointWriter::new(keys_out);
    let value_writer = DisjointWriter::new(values_out);
    keys.par_chunks(CHUNK)
        .zip(values.par_chunks(CHUNK))
        .zip(offsets.into_par_iter())
        .for_each(|((ks, vs), mut next)| {
            for (&k, &v) in ks.iter().zip(vs) {
                let d = digit(k);
                let at = next[d];
                next[d] += 1;
                // SAFETY: `at` lies in the range the prefix sum gave to this chunk's digit `d`
                // pairs; ranges of different (chunk, digit) are disjoint and each is filled once.
                unsafe {
                    key_writer.write(at, k);
                    value_writer.write(at, v);
                }
            }
        });
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rays::Pcg32;

    fn check(keys: Vec<u64>, bits: u32) {
        let mut values: Vec<u32> = (0..keys.len() as u32).collect();
        let mut expected: Vec<(u64, u32)> = keys.iter().copied().zip(values.clone()).collect();
        expected.sort(); // by key, then by original index: what a stable sort gives
        let mut k = keys;
        radix_sort_pairs(&mut k, &mut values, bits);
        let got: Vec<(u64, u32)> = k.into_iter().zip(values).collect();
        assert_eq!(got, expected);
    }

    #[test]
    fn sorts_random_keys_stably() {
        let mut rng = Pcg32::new(5);
        for (n, bits) in [
            (0, 30),
            (1, 30),
            (2, 30),
            (1000, 30),
            (200_000, 30),
            (100_000, 63),
        ] {
            let mask = if bits == 64 {
                u64::MAX
            } else {
                (1u64 << bits) - 1
            };
            let keys = (0..n)
                .map(|_| (((rng.next_u32() as u64) << 32) | rng.next_u32() as u64) & mask)
                .collect();
            check(keys, bits);
        }
    }

    #[test]
    fn sorts_many_duplicates_and_equal_keys() {
        let mut rng = Pcg32::new(9);
        check(
            (0..100_000).map(|_| (rng.next_u32() % 7) as u64).collect(),
            30,
        );
        check(vec![42; 70_000], 30);
    }

    #[test]
    fn same_result_on_one_and_two_threads() {
        let mut rng = Pcg32::new(1);
        let keys: Vec<u64> = (0..300_000).map(|_| (rng.next_u32() >> 2) as u64).collect();
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut k = keys.clone();
            let mut v: Vec<u32> = (0..k.len() as u32).collect();
            pool.install(|| radix_sort_pairs(&mut k, &mut v, 30));
            (k, v)
        };
        assert_eq!(run(1), run(2));
    }
}
