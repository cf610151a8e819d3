//! Parallel radix sort of integer keys (and of (key, value) pairs).
//!
//! The LBVH sorts one integer per primitive, `code << 32 | id` (see [`super::lbvh`]): packing the
//! id into the key's low bits moves 8 bytes per element and pass instead of 12 for separate key
//! and value arrays, and the sorted keys are then also the distinct keys the radix tree needs.
//! The sort is stable, so its result does not depend on how the work was cut, and therefore not
//! on the number of threads.
//!
//! Digits have [`DIGIT_BITS`] bits. One counting pass up front counts *every* digit of every
//! part of the input (one part per thread) at once; it finds the digits that are the same for
//! all keys (their passes are skipped).
//!
//! - **MSD first** (large inputs): one parallel scatter by the most significant varying
//!   digit — each part gets its own output range per bucket from an exclusive prefix sum over
//!   (bucket, part) — leaves ~n/1024 keys per bucket; every bucket then sorts itself by the
//!   remaining digits, least significant first, while it sits in L1/L2, and buckets run in
//!   parallel. Only the first scatter goes through DRAM.
//! - **LSD** for fewer than `MSD_MIN_KEYS` keys (the MSD pass's buckets cost more than they
//!   save there), or when one bucket would hold more than a quarter of the keys (or there is
//!   only one varying digit): one parallel scatter per digit over the whole array; the parts
//!   recount their digits before each pass after the first (with one part, the first counts
//!   serve all).
//!
//! Measured on the 1M sphere's 30-bit keys (2-core EPYC, medians of 11, interleaved): LSD
//! 9.1 / 8.1 ms on 1 / 2 threads, MSD first 8.2 / 4.6 ms. On a slower 2-core EPYC (Zen 1,
//! 2.0 GHz) the same sort took 27.7 ms on one thread, bound by the chains of increments through
//! memory that each pass is (see `local_lsd`); running two independent chains per loop took it
//! to 21.7 ms (random packed keys: 31 → 23.5 ms; `--example sort_compare`). Against `rayon`'s
//! `par_sort_unstable` on 10^6 packed random 30-bit keys, see `--example sort_compare` (numbers
//! in the LBVH module documentation).

use rayon::prelude::*;

/// Bits per digit. 11-bit digits need three passes for 30-bit codes, as 10-bit ones do, but 10
/// bits keep the scatter's 1024 write streams (64 KiB of open cache lines) closer to L1 than
/// 2048 would; 8-bit digits need four passes, which cost more than the extra streams.
/// Measured on the LBVH's 10^6 sphere keys, one thread, 2-core EPYC, medians of 11 interleaved:
/// 8 bits 11.8 ms, 10 bits 9.4 ms, 11 bits 10.6 ms.
pub const DIGIT_BITS: u32 = 10;
/// Bits per digit inside one MSD bucket (see `local_lsd`).
const LOCAL_BITS: u32 = 10;
/// Fewest keys per part: below this, splitting the work costs more than it saves.
const MIN_PART: usize = 1 << 15;
/// Fewest keys for the MSD-first sort; fewer are sorted LSD. Each of the MSD pass's 1024
/// buckets costs a fixed price (its own task, and two 1024-entry digit tables to clear and
/// sum), about 1.5 ms in all on one thread, which only an array far beyond the caches repays.
/// Measured with `--example sort_compare` (random packed 30-bit keys, 2-core Zen 5 EPYC, one
/// thread, medians of 7, MSD → LSD): 30K keys 1.62 → 0.13 ms, 66K 1.76 → 0.30, 300K 3.13 →
/// 1.63, 600K 8.83 → 5.20 (two threads: 300K 2.37 → 1.41, 600K 4.18 → 3.42); at 1M MSD first
/// is the faster, 10.1 against 11.0 ms (two threads 4.9 against 6.3), and at 2M 19.0 against
/// 25.0.
const MSD_MIN_KEYS: usize = 3 << 18;

/// An unsigned integer key that [`radix_sort_keys`] can sort.
pub trait RadixKey: Copy + Default + Send + Sync + Ord {
    /// The low bits of `self >> shift`, as many as `mask` has.
    fn digit(self, shift: u32, mask: usize) -> usize;
    /// Bits `lo .. hi` of `self`, as a number.
    fn bits(self, lo: u32, hi: u32) -> u128;
}

impl RadixKey for u64 {
    #[inline(always)]
    fn digit(self, shift: u32, mask: usize) -> usize {
        ((self >> shift) as usize) & mask
    }
    #[inline(always)]
    fn bits(self, lo: u32, hi: u32) -> u128 {
        (self as u128 >> lo) & ((1u128 << (hi - lo)) - 1)
    }
}

impl RadixKey for u128 {
    #[inline(always)]
    fn digit(self, shift: u32, mask: usize) -> usize {
        ((self >> shift) as usize) & mask
    }
    #[inline(always)]
    fn bits(self, lo: u32, hi: u32) -> u128 {
        let w = hi - lo;
        (self >> lo)
            & if w >= 128 {
                u128::MAX
            } else {
                (1u128 << w) - 1
            }
    }
}

/// A slice that several threads write to at provably disjoint positions.
struct DisjointWriter<T> {
    ptr: *mut T,
    len: usize,
}

// SAFETY: the writer is only used to write `Copy` values at positions that the prefix sum gives
// to exactly one part; no position is written twice or read while writes are in flight.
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
        // A wrong prefix sum would be a bug here, not bad user data; the check costs one
        // well-predicted compare per key (measured: within noise).
        assert!(i < self.len, "radix scatter out of range");
        // SAFETY: `i` is in bounds (checked above) and, by the caller's contract, no other
        // access to position `i` happens concurrently.
        unsafe { self.ptr.add(i).write(v) }
    }
}

/// Counts of every digit (`[digit index][bucket]`) of `keys`, for the digits starting at
/// `shifts`.
fn count_all_digits<K: RadixKey, const B: usize>(keys: &[K], shifts: &[u32]) -> Vec<[u32; B]> {
    let mut h = vec![[0u32; B]; shifts.len()];
    for &k in keys {
        for (h, &s) in h.iter_mut().zip(shifts) {
            h[k.digit(s, B - 1)] += 1;
        }
    }
    h
}

/// Sorts `keys` ascending by their bits `lo_bit .. hi_bit` (other bits are ignored and keys
/// equal there keep their order: the sort is stable), using `tmp` as the second buffer (its
/// memory is reused across calls; its contents do not matter). Runs on the current rayon pool.
pub fn radix_sort_keys<K: RadixKey>(keys: &mut Vec<K>, tmp: &mut Vec<K>, lo_bit: u32, hi_bit: u32) {
    sort_with::<K, DIGIT_BITS, { 1 << DIGIT_BITS }>(keys, tmp, lo_bit, hi_bit, MSD_MIN_KEYS);
}

/// [`radix_sort_keys`] with digits of `D` bits (`B` = 2^`D` buckets; both because a const
/// generic cannot yet be computed from another).
fn sort_with<K: RadixKey, const D: u32, const B: usize>(
    keys: &mut Vec<K>,
    tmp: &mut Vec<K>,
    lo_bit: u32,
    hi_bit: u32,
    msd_min: usize,
) {
    let n = keys.len();
    if n < 2 || hi_bit <= lo_bit {
        return;
    }
    let shifts: Vec<u32> = (lo_bit..hi_bit).step_by(D as usize).collect();
    let parts = rayon::current_num_threads().min(n / MIN_PART).max(1);
    let part_len = n.div_ceil(parts);

    // Every digit of every part in one read of the keys.
    let first: Vec<Vec<[u32; B]>> = keys
        .par_chunks(part_len)
        .map(|c| count_all_digits::<K, B>(c, &shifts))
        .collect();
    // A digit that one bucket holds entirely does not reorder anything: skip its pass.
    let varies: Vec<bool> = (0..shifts.len())
        .map(|d| {
            (0..B)
                .map(|b| first.iter().map(|h| h[d][b] as usize).sum::<usize>())
                .all(|t| t < n)
        })
        .collect();

    // Every slot is written by the pass before it is read, so the contents do not matter.
    crate::memory::par_resize(tmp, n, K::default());

    let Some(top) = (0..shifts.len()).rev().find(|&d| varies[d]) else {
        return;
    };
    let lower: Vec<u32> = (0..top).filter(|&d| varies[d]).map(|d| shifts[d]).collect();
    let totals: Vec<usize> = (0..B)
        .map(|b| first.iter().map(|h| h[top][b] as usize).sum())
        .collect();
    if n >= msd_min && !lower.is_empty() && totals.iter().all(|&t| t <= n / 4) {
        // Most significant digit first, then each bucket on its own (see the module docs).
        let hist: Vec<[u32; B]> = first.iter().map(|h| h[top]).collect();
        scatter(keys, tmp, &hist, part_len, shifts[top]);
        let (mut ks, mut ts) = (Vec::new(), Vec::new());
        let (mut krest, mut trest) = (&mut keys[..], &mut tmp[..]);
        for &t in &totals {
            if t == 0 {
                continue;
            }
            let (a, b) = krest.split_at_mut(t);
            ks.push(a);
            krest = b;
            let (a, b) = trest.split_at_mut(t);
            ts.push(a);
            trest = b;
        }
        ks.into_par_iter()
            .zip(ts.into_par_iter())
            .for_each_init(Vec::new, |counts, (k, t)| {
                local_lsd::<K, LOCAL_BITS, { 1 << LOCAL_BITS }>(
                    t,
                    k,
                    true,
                    (lo_bit, shifts[top]),
                    counts,
                )
            });
        return;
    }
    // Plain LSD: one pass per digit over the whole array (a digit held by one bucket was
    // skipped above; a bucket holding most keys would leave one thread with most work).
    let mut counted_order = true; // `first` counts the current order
    for (d, &shift) in shifts.iter().enumerate() {
        if !varies[d] {
            continue;
        }
        let hist: Vec<[u32; B]> = if counted_order || parts == 1 {
            // With one part, counts never change from pass to pass.
            first.iter().map(|h| h[d]).collect()
        } else {
            keys.par_chunks(part_len)
                .map(|c| count_all_digits::<K, B>(c, &[shift])[0])
                .collect()
        };
        scatter(keys, tmp, &hist, part_len, shift);
        std::mem::swap(keys, tmp);
        counted_order = false;
    }
}

/// Sorts one bucket, `src`, by its bits `lo .. hi` in digits of `LD` bits (`LB` = 2^`LD`
/// buckets), low digit first, ping-ponging with `dst`; the result ends in `dst` when
/// `end_in_dst`, else in `src`. `counts` is scratch memory for the digit counts.
///
/// A radix pass is a chain of increments through memory (`count[d] += 1`, `next[d] += 1`), and
/// keys close together in a bucket often share a digit. The loops below therefore run two
/// independent chains side by side: the counts of even and odd keys go to two tables, and the
/// scatter takes the bucket's first half forwards (writing each digit's range from its start)
/// and its second half backwards (writing from the range's end), which keeps the sort stable.
fn local_lsd<K: RadixKey, const LD: u32, const LB: usize>(
    src: &mut [K],
    dst: &mut [K],
    end_in_dst: bool,
    (lo, hi): (u32, u32),
    counts: &mut Vec<[u32; LB]>,
) {
    if src.len() <= 16 {
        // Insertion sort (stable) by the bits still unsorted.
        let out = if end_in_dst {
            dst.copy_from_slice(src);
            dst
        } else {
            src
        };
        out.sort_by_key(|k| k.bits(lo, hi));
        return;
    }
    let shifts: Vec<u32> = (lo..hi).step_by(LD as usize).collect();
    // A digit's counts do not depend on the keys' order, so one read counts every digit.
    let digits = shifts.len();
    counts.clear();
    counts.resize(2 * digits, [0; LB]);
    let (even, odd) = counts.split_at_mut(digits);
    let mut pairs = src.chunks_exact(2);
    for p in &mut pairs {
        for ((e, o), &s) in even.iter_mut().zip(odd.iter_mut()).zip(&shifts) {
            e[p[0].digit(s, LB - 1)] += 1;
            o[p[1].digit(s, LB - 1)] += 1;
        }
    }
    for &k in pairs.remainder() {
        for (e, &s) in even.iter_mut().zip(&shifts) {
            e[k.digit(s, LB - 1)] += 1;
        }
    }
    let n = src.len();
    let half = n / 2;
    let (mut a, mut b) = (src, dst);
    let mut in_dst = false;
    for (d, &shift) in shifts.iter().enumerate() {
        // head[v]: the next slot of digit v from the front; tail[v]: one past the next slot
        // from the back. Made in place from the two count tables, which are not needed after
        // this (fresh arrays cost two 4 KiB clears per digit and bucket: with ~1000 keys per
        // bucket, a third of the local sort's instructions).
        let (head, tail) = (&mut even[d], &mut odd[d]);
        let mut sum = 0;
        let mut whole = false;
        for (h, t) in head.iter_mut().zip(tail.iter_mut()) {
            let c = *h + *t;
            whole |= c == n as u32;
            *h = sum;
            sum += c;
            *t = sum;
        }
        if whole {
            continue; // one digit value holds every key: nothing moves
        }
        for i in 0..half {
            let front = a[i];
            let back = a[n - 1 - i];
            let v = front.digit(shift, LB - 1);
            b[head[v] as usize] = front;
            head[v] += 1;
            let w = back.digit(shift, LB - 1);
            tail[w] -= 1;
            b[tail[w] as usize] = back;
        }
        if n % 2 == 1 {
            // The middle key follows the first half and precedes the second.
            let mid = a[half];
            let v = mid.digit(shift, LB - 1);
            b[head[v] as usize] = mid;
        }
        std::mem::swap(&mut a, &mut b);
        in_dst = !in_dst;
    }
    if in_dst != end_in_dst {
        b.copy_from_slice(a);
    }
}

/// One pass on the digit at `shift`, from `keys` into `out`, each part of `part_len` keys
/// scattering by its own counts `hist[part]`.
fn scatter<K: RadixKey, const B: usize>(
    keys: &[K],
    out: &mut [K],
    hist: &[[u32; B]],
    part_len: usize,
    shift: u32,
) {
    // heads[p][d]: where part p writes its first key with digit d; tails[p][d]: one past its
    // last. Each part runs two chains, as `local_lsd` does: its first half forwards from the
    // heads, its second half backwards from the tails.
    let mut heads = vec![[0usize; B]; hist.len()];
    let mut tails = vec![[0usize; B]; hist.len()];
    let mut start = 0;
    for d in 0..B {
        for (p, h) in hist.iter().enumerate() {
            heads[p][d] = start;
            start += h[d] as usize;
            tails[p][d] = start;
        }
    }
    let writer = DisjointWriter::new(out);
    keys.par_chunks(part_len)
        .zip(heads.into_par_iter().zip(tails.into_par_iter()))
        .for_each(|(ks, (mut head, mut tail))| {
            let n = ks.len();
            for i in 0..n / 2 {
                let (front, back) = (ks[i], ks[n - 1 - i]);
                let v = front.digit(shift, B - 1);
                let at = head[v];
                head[v] += 1;
                let w = back.digit(shift, B - 1);
                tail[w] -= 1;
                let back_at = tail[w];
                // SAFETY: `at` and `back_at` lie in the range the prefix sum gave to this
                // part's keys with digit `v` (resp. `w`); ranges of different (part, digit) are
                // disjoint, and within one the front chain fills it upwards and the back chain
                // downwards, together exactly once.
                unsafe {
                    writer.write(at, front);
                    writer.write(back_at, back);
                }
            }
            if n % 2 == 1 {
                let mid = ks[n / 2];
                let at = head[mid.digit(shift, B - 1)];
                // SAFETY: as above; the middle key takes the one slot left between the chains.
                unsafe { writer.write(at, mid) };
            }
        });
}

/// Sorts `keys` ascending, permuting `values` alongside, looking at the low `key_bits` bits of
/// the keys only (higher bits must be zero). Stable. Runs on the current rayon pool.
pub fn radix_sort_pairs(keys: &mut Vec<u64>, values: &mut Vec<u32>, key_bits: u32) {
    radix_sort_pairs_with(keys, values, key_bits, &mut Vec::new(), &mut Vec::new());
}

/// As [`radix_sort_pairs`], with working buffers supplied by the caller so that repeated sorts
/// reuse their memory (fresh pages cost more than the sort itself on some machines).
///
/// The pairs are packed into one 128-bit key per element (`key << 32 | value`) and sorted by
/// [`radix_sort_keys`]; `values_tmp` is not needed any more and is left alone.
pub fn radix_sort_pairs_with(
    keys: &mut Vec<u64>,
    values: &mut Vec<u32>,
    key_bits: u32,
    keys_tmp: &mut Vec<u64>,
    values_tmp: &mut Vec<u32>,
) {
    let _ = (keys_tmp, values_tmp);
    assert_eq!(keys.len(), values.len());
    let key_bits = key_bits.min(64);
    let mut packed: Vec<u128> = keys
        .par_iter()
        .zip(values.par_iter())
        .map(|(&k, &v)| ((k as u128) << 32) | v as u128)
        .collect();
    radix_sort_keys(&mut packed, &mut Vec::new(), 32, 32 + key_bits);
    keys.par_iter_mut()
        .zip(values.par_iter_mut())
        .zip(packed.par_iter())
        .for_each(|((k, v), &p)| {
            *k = (p >> 32) as u64;
            *v = p as u32;
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rays::Pcg32;

    /// Sorts `keys` (by their low `bits`) with their indices, by each strategy: as
    /// `radix_sort_pairs` chooses, and MSD first wherever it applies, whatever the length.
    fn check(keys: Vec<u64>, bits: u32) {
        let mut values: Vec<u32> = (0..keys.len() as u32).collect();
        let mut expected: Vec<(u64, u32)> = keys.iter().copied().zip(values.clone()).collect();
        expected.sort(); // by key, then by original index: what a stable sort gives
        let mut k = keys.clone();
        radix_sort_pairs(&mut k, &mut values, bits);
        let got: Vec<(u64, u32)> = k.into_iter().zip(values).collect();
        assert_eq!(got, expected);
        let mut packed: Vec<u128> = keys
            .iter()
            .enumerate()
            .map(|(i, &k)| ((k as u128) << 32) | i as u128)
            .collect();
        sort_with::<u128, DIGIT_BITS, { 1 << DIGIT_BITS }>(
            &mut packed,
            &mut Vec::new(),
            32,
            32 + bits.min(64),
            0,
        );
        let got: Vec<(u64, u32)> = packed
            .iter()
            .map(|&p| ((p >> 32) as u64, p as u32))
            .collect();
        assert_eq!(got, expected, "MSD first");
    }

    fn random_keys(rng: &mut Pcg32, n: usize, bits: u32) -> Vec<u64> {
        let mask = if bits == 64 {
            u64::MAX
        } else {
            (1u64 << bits) - 1
        };
        (0..n)
            .map(|_| (((rng.next_u32() as u64) << 32) | rng.next_u32() as u64) & mask)
            .collect()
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
            (70_000, 64),
        ] {
            let keys = random_keys(&mut rng, n, bits);
            check(keys, bits);
        }
    }

    #[test]
    fn sorts_packed_keys_by_their_high_bits() {
        let mut rng = Pcg32::new(8);
        for bits in [30, 63] {
            let codes = random_keys(&mut rng, 150_000, bits);
            let mut expected: Vec<u128> = codes
                .iter()
                .enumerate()
                .map(|(i, &c)| ((c as u128) << 32) | i as u128)
                .collect();
            let mut keys = expected.clone();
            expected.sort();
            radix_sort_keys(&mut keys, &mut Vec::new(), 32, 32 + bits);
            assert_eq!(keys, expected);
            if bits == 30 {
                let mut k64: Vec<u64> = keys.iter().map(|&k| k as u64).collect();
                k64.reverse();
                radix_sort_keys(&mut k64, &mut Vec::new(), 0, 62);
                assert!(k64.windows(2).all(|w| w[0] < w[1]));
            }
        }
    }

    #[test]
    fn sorts_by_both_strategies_and_tiny_buckets() {
        let mut rng = Pcg32::new(12);
        // ~5 keys per top-digit bucket: the MSD path's small-bucket shortcut (`check` also
        // sorts MSD first).
        check(random_keys(&mut rng, 5000, 30), 30);
        // Most keys in one top-digit bucket, low bits random: the LSD path.
        let skewed = (0..50_000)
            .map(|i| {
                let low = (rng.next_u32() & 0xfffff) as u64;
                if i % 3 == 0 { low | (5 << 20) } else { low }
            })
            .collect();
        check(skewed, 30);
        // One varying digit only.
        check(
            (0..40_000)
                .map(|_| (rng.next_u32() & 0x3ff) as u64 * 3)
                .collect(),
            30,
        );
    }

    #[test]
    fn sorts_buckets_whose_lower_digits_do_not_vary() {
        // Every MSD bucket sees one of its lower digits constant (that pass is skipped, so
        // the bucket's result must be copied to the other buffer); odd lengths leave a middle
        // key between the scatter's two chains.
        let mut rng = Pcg32::new(21);
        for (n, constant_shift) in [(100_001, 10), (99_999, 0), (65_537, 20)] {
            let keys = (0..n)
                .map(|_| {
                    let k = (rng.next_u32() & 0x3fff_ffff) as u64;
                    (k & !(0x3ff << constant_shift)) | (7 << constant_shift)
                })
                .collect();
            check(keys, 30);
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
        let keys: Vec<u64> = (0..300_000)
            .map(|i| ((rng.next_u32() >> 2) as u64) << 32 | i)
            .collect();
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut k = keys.clone();
            let mut m = keys.clone();
            pool.install(|| {
                radix_sort_keys(&mut k, &mut Vec::new(), 32, 62);
                sort_with::<u64, DIGIT_BITS, { 1 << DIGIT_BITS }>(
                    &mut m,
                    &mut Vec::new(),
                    32,
                    62,
                    0,
                );
            });
            assert_eq!(k, m);
            k
        };
        assert_eq!(run(1), run(2));
    }
}
