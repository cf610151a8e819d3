//! Partition by Morton code: sort the triangles along the Z-order curve and cut the sorted list
//! into runs of at most `K`, at the curve's cell boundaries.
//!
//! The keys are the LBVH's ([`crate::build::lbvh`]: box centres quantised over the centres'
//! bounds, bits interleaved, the triangle id below the code), sorted by the same parallel
//! radix sort ([`crate::build::radix_sort`]). Consecutive triangles on the curve are close in
//! space except where the curve jumps from one octree cell to the next, so runs of exactly `K`
//! (the seed's Z-curve clusters) often straddle a jump and get long, overlapping boxes: on the
//! 1M sphere, primary rays entered 6.8 nodes per ray through such clusters of 64 against 4.2
//! through the clusters cut here. Instead a run longer than `K` is split where its first and
//! last keys first differ (the highest differing bit: the split of Karras's binary radix
//! tree), until every run has at most `K`. A cluster is then a subtree of the radix tree: a
//! cell of the implicit octree (triangles with equal codes are told apart by their ids, as in
//! the LBVH).

use super::Partitioning;
use crate::build::MortonBits;
use crate::build::lbvh::{LbvhKey, ids_in_key_order, sorted_keys};
use envoy_math::Aabb;

/// `ids` (triangles with valid boxes) sorted along the Morton curve of their box centres;
/// ties keep the order of `ids`.
pub fn sort_by_morton(boxes: &[Aabb], ids: Vec<u32>, bits: MortonBits) -> Vec<u32> {
    partition(boxes, ids, usize::MAX, bits).order
}

/// Clusters of at most `k` consecutive triangles along the Morton curve, cut at the radix
/// tree's splits (see the module documentation); `ids` are the triangles with valid boxes.
pub fn partition(boxes: &[Aabb], ids: Vec<u32>, k: usize, bits: MortonBits) -> Partitioning {
    match bits {
        MortonBits::Bits30 => partition_with::<u64>(boxes, &ids, k),
        MortonBits::Bits63 => partition_with::<u128>(boxes, &ids, k),
    }
}

fn partition_with<K: LbvhKey>(boxes: &[Aabb], ids: &[u32], k: usize) -> Partitioning {
    if ids.is_empty() {
        return Partitioning::default();
    }
    let mut keys: Vec<K> = Vec::new();
    sorted_keys(boxes, ids, &mut keys);
    let mut offsets = vec![0];
    radix_cuts(&keys, k.max(1), &mut offsets);
    let mut order = Vec::new();
    ids_in_key_order(&keys, &mut order);
    Partitioning { order, offsets }
}

/// Appends to `offsets` the end of every run of at most `k` that cutting the sorted, distinct
/// `keys` at the radix tree's splits makes, left to right.
pub(crate) fn radix_cuts<K: LbvhKey>(keys: &[K], k: usize, offsets: &mut Vec<u32>) {
    // Depth first, left before right, with an explicit stack of ranges.
    let mut stack = vec![(0usize, keys.len())];
    while let Some((lo, hi)) = stack.pop() {
        if hi - lo <= k {
            offsets.push(hi as u32);
            continue;
        }
        let differ = keys[lo] ^ keys[hi - 1];
        let mid = if differ == K::default() {
            // Equal keys (only in hand-made input; keys hold distinct ids): halve.
            lo + (hi - lo) / 2
        } else {
            // All keys of the range share the bits above the highest differing one; those
            // with it clear (whose xor with the first key is below it) come first.
            let bit = differ.high_bit();
            lo + keys[lo..hi].partition_point(|&x| (x ^ keys[lo]) < bit)
        };
        stack.push((mid, hi));
        stack.push((lo, mid));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cuts(codes: &[u64], k: usize) -> Vec<u32> {
        let mut offsets = vec![0];
        radix_cuts(codes, k, &mut offsets);
        offsets
    }

    #[test]
    fn runs_split_where_the_codes_first_differ() {
        // Two cells of three codes each: cut between them, not after the fourth code.
        assert_eq!(cuts(&[0, 1, 2, 8, 9, 10], 4), vec![0, 3, 6]);
        // Everything fits: one run.
        assert_eq!(cuts(&[0, 1, 2, 8, 9, 10], 6), vec![0, 6]);
        // Equal codes split in halves.
        assert_eq!(cuts(&[5; 7], 2), vec![0, 1, 3, 5, 7]);
        assert_eq!(cuts(&[3], 1), vec![0, 1]);
    }

    #[test]
    fn every_run_is_at_most_k_and_the_runs_cover_everything() {
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut codes: Vec<u64> = (0..5000)
            .map(|i| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                // Some duplicates, some wide gaps.
                if i % 7 == 0 { 42 } else { x >> 34 }
            })
            .collect();
        codes.sort_unstable();
        for k in [1, 2, 3, 16, 64, 1000, 5000] {
            let offsets = cuts(&codes, k);
            assert_eq!(*offsets.last().unwrap() as usize, codes.len());
            for w in offsets.windows(2) {
                assert!(w[0] < w[1] && (w[1] - w[0]) as usize <= k, "k={k}");
            }
        }
    }
}
