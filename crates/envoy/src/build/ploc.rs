//! Parallel locally-ordered clustering after Meister & Bittner, "Parallel Locally-Ordered
//! Clustering for Bounding Volume Hierarchy Construction" (IEEE TVCG 2018) (`--builder ploc`).
//!
//! A bottom-up (agglomerative) builder: every primitive starts as a cluster, and clusters that
//! are each other's best partner merge, many at once, until one is left.
//!
//! 1. **Order**: primitives are sorted along the Morton curve with the LBVH's keys and radix
//!    sort ([`super::lbvh`] steps 1–2), so clusters close in the array are close in space.
//! 2. **Nearest neighbour**: each cluster looks at the [`SEARCH_RADIUS`] clusters on either
//!    side and picks the one whose merged box has the smallest surface area (ties: the lower
//!    position, which makes the order strict). Every pair in a window is scored once and counts
//!    for both ends; the array is cut into blocks, each re-scoring the radius's worth of pairs
//!    that reach in from its left.
//! 3. **Merge**: two clusters that chose each other merge; the new node takes the left one's
//!    place. The globally cheapest pair is always mutual, so each round merges at least once.
//! 4. **Compaction**: a parallel prefix sum over the blocks' counts gives every surviving or
//!    new cluster its place in the next round's array and every merge its children pair in the
//!    node array, so the rounds need no locks and do not depend on the thread count.
//!
//! The merged children are written as pairs of a [`Bvh2`] (with one primitive per leaf) as they
//! form; `leaf_collapse` then collapses leaves by SAH and lays the tree out depth
//! first. PLOC does not bound the tree's depth: on the rare input where it would exceed
//! [`super::MAX_TREE_DEPTH`] the caller falls back to the binned builder.

use super::BuildOptions;
use super::lbvh::{LbvhKey, ids_in_key_order, sort_keys};
use crate::bvh::{Bvh2, Bvh2Node};
use envoy_math::Aabb;
use rayon::prelude::*;

/// How many clusters on each side a cluster considers as partners (the paper's `r`; 16 is its
/// quality setting, close to full-sweep SAH trees).
pub const SEARCH_RADIUS: usize = 16;
/// Clusters per block of a round's parallel passes.
const BLOCK: usize = 1 << 13;

/// One cluster of a round: its node record (leaf or internal, as it will be stored) and the
/// height of its subtree in nodes.
#[derive(Clone, Copy)]
struct Cluster {
    node: Bvh2Node,
    height: u32,
}

/// Builds the PLOC tree over the valid primitives (`ids`, ascending, or all of `boxes` when
/// `None`; at least one) into `out`, `centre_sums` bounding `min + max` of their boxes. Returns
/// `false`, leaving `out` unspecified, when the tree would be deeper than
/// [`super::MAX_TREE_DEPTH`].
pub(crate) fn build_into(
    boxes: &[Aabb],
    ids: Option<&[u32]>,
    centre_sums: &Aabb,
    options: &BuildOptions,
    out: &mut Bvh2,
) -> bool {
    let sorted = match options.morton_bits {
        super::MortonBits::Bits30 => sorted_ids::<u64>(boxes, ids, centre_sums),
        super::MortonBits::Bits63 => sorted_ids::<u128>(boxes, ids, centre_sums),
    };
    let Some(tree) = cluster(boxes, sorted) else {
        return false;
    };
    super::leaf_collapse::collapse_into(&tree, options, &mut Default::default(), out);
    true
}

/// The primitives in Morton order.
fn sorted_ids<K: LbvhKey>(boxes: &[Aabb], ids: Option<&[u32]>, centre_sums: &Aabb) -> Vec<u32> {
    let mut keys: Vec<K> = Vec::new();
    sort_keys(boxes, ids, centre_sums, &mut keys, &mut Vec::new());
    let mut sorted = Vec::new();
    ids_in_key_order(&keys, &mut sorted);
    sorted
}

/// Clusters the primitives `sorted` (in curve order) into a tree with one primitive per leaf,
/// or `None` when it would be deeper than [`super::MAX_TREE_DEPTH`].
fn cluster(boxes: &[Aabb], sorted: Vec<u32>) -> Option<Bvh2> {
    let n = sorted.len();
    let mut clusters: Vec<Cluster> = sorted
        .par_iter()
        .enumerate()
        .with_min_len(1 << 12)
        .map(|(i, &id)| Cluster {
            node: Bvh2Node::leaf(boxes[id as usize], i as u32, 1),
            height: 1,
        })
        .collect();
    // Slot 0 is the root's; merges append children pairs from slot 1 on.
    let mut nodes = vec![Bvh2Node::leaf(Aabb::EMPTY, 0, 1); 2 * n - 1];
    let mut next_pair = 1usize;
    let mut nearest = vec![0u32; n];
    let mut next = Vec::with_capacity(n);
    while clusters.len() > 1 {
        let m = clusters.len();
        let nearest = &mut nearest[..m];
        nearest
            .par_chunks_mut(BLOCK)
            .enumerate()
            .for_each(|(b, nn)| nearest_in_block(&clusters, b * BLOCK, nn));
        let nearest = &*nearest;
        // Per block: clusters kept (a merge keeps its left one) and merges.
        let counts: Vec<(usize, usize)> = (0..m.div_ceil(BLOCK))
            .into_par_iter()
            .map(|b| {
                (b * BLOCK..((b + 1) * BLOCK).min(m)).fold((0, 0), |(k, g), i| {
                    match fate(nearest, i) {
                        Fate::Keep => (k + 1, g),
                        Fate::MergeLeft => (k + 1, g + 1),
                        Fate::MergeRight => (k, g),
                    }
                })
            })
            .collect();
        let kept: usize = counts.iter().map(|c| c.0).sum();
        let merges: usize = counts.iter().map(|c| c.1).sum();
        debug_assert!(merges > 0, "the cheapest pair is always mutual");
        next.clear();
        next.resize(
            kept,
            Cluster {
                node: Bvh2Node::leaf(Aabb::EMPTY, 0, 1),
                height: 0,
            },
        );
        // Each block writes its kept clusters and its merges' pairs to its own stretch.
        let mut regions = Vec::with_capacity(counts.len());
        let (mut rest_c, mut rest_n) =
            (&mut next[..], &mut nodes[next_pair..next_pair + 2 * merges]);
        let mut pair = next_pair;
        for &(k, g) in &counts {
            let (c, rc) = rest_c.split_at_mut(k);
            let (p, rn) = rest_n.split_at_mut(2 * g);
            regions.push((c, p, pair));
            (rest_c, rest_n) = (rc, rn);
            pair += 2 * g;
        }
        let clusters_ref = &clusters;
        regions
            .into_par_iter()
            .enumerate()
            .for_each(|(b, (out_c, out_p, first_pair))| {
                let (mut kc, mut kp) = (0, 0);
                for i in b * BLOCK..((b + 1) * BLOCK).min(m) {
                    let c = clusters_ref[i];
                    match fate(nearest, i) {
                        Fate::Keep => {
                            out_c[kc] = c;
                            kc += 1;
                        }
                        Fate::MergeLeft => {
                            let o = clusters_ref[nearest[i] as usize];
                            out_p[kp] = c.node;
                            out_p[kp + 1] = o.node;
                            out_c[kc] = Cluster {
                                node: Bvh2Node::internal(
                                    c.node.bounds.union_finite(o.node.bounds),
                                    (first_pair + kp) as u32,
                                ),
                                height: 1 + c.height.max(o.height),
                            };
                            kc += 1;
                            kp += 2;
                        }
                        Fate::MergeRight => {}
                    }
                }
            });
        next_pair += 2 * merges;
        std::mem::swap(&mut clusters, &mut next);
    }
    debug_assert_eq!(next_pair, 2 * n - 1);
    let root = clusters[0];
    if root.height > super::MAX_TREE_DEPTH {
        return None;
    }
    nodes[0] = root.node;
    Some(Bvh2 {
        nodes,
        prim_indices: sorted,
    })
}

/// What a round does with one cluster.
enum Fate {
    /// No mutual partner: carried over.
    Keep,
    /// Merges with its partner on the right; the new cluster takes this place.
    MergeLeft,
    /// Merges with its partner on the left, which takes the new cluster.
    MergeRight,
}

#[inline(always)]
fn fate(nearest: &[u32], i: usize) -> Fate {
    let j = nearest[i] as usize;
    if nearest[j] as usize != i {
        Fate::Keep
    } else if i < j {
        Fate::MergeLeft
    } else {
        Fate::MergeRight
    }
}

/// Writes into `nn` the nearest neighbour of clusters `start .. start + nn.len()`: the
/// partner within [`SEARCH_RADIUS`] whose merged box has the least half-area, ties to the
/// lower position. Scores every pair of the window once, for both ends: the boxes are copied
/// into one array per coordinate (padded with infinite boxes past the end, which never win a
/// tie against a real partner), so the [`SEARCH_RADIUS`] areas of a cluster are computed with
/// SIMD lanes.
fn nearest_in_block(clusters: &[Cluster], start: usize, nn: &mut [u32]) {
    const R: usize = SEARCH_RADIUS;
    let m = clusters.len();
    let end = start + nn.len();
    let lo = start.saturating_sub(R);
    let hi = (end + R).min(m);
    let len = hi - lo + R;
    let mut c = [(); 6].map(|_| Vec::with_capacity(len));
    for cl in &clusters[lo..hi] {
        let b = &cl.node.bounds;
        for (v, x) in c
            .iter_mut()
            .zip([b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z])
        {
            v.push(x);
        }
    }
    for (k, v) in c.iter_mut().enumerate() {
        v.resize(
            len,
            if k < 3 {
                f32::NEG_INFINITY
            } else {
                f32::INFINITY
            },
        );
    }
    let [x0, y0, z0, x1, y1, z1] = &c;
    // Plain compare-and-select (one SIMD min or max per lane; the boxes hold no NaN).
    let fmin = |a: f32, b: f32| if a < b { a } else { b };
    let fmax = |a: f32, b: f32| if a > b { a } else { b };
    // Best (area, partner) so far of clusters lo .. end, from partners on their left.
    let mut best_a = vec![f32::INFINITY; end - lo + R];
    let mut best_j = vec![u32::MAX; end - lo + R];
    for i in lo..end {
        let li = i - lo;
        let mut a = [0f32; R];
        for (k, a) in a.iter_mut().enumerate() {
            let j = li + 1 + k;
            let ex = fmax(x1[li], x1[j]) - fmin(x0[li], x0[j]);
            let ey = fmax(y1[li], y1[j]) - fmin(y0[li], y0[j]);
            let ez = fmax(z1[li], z1[j]) - fmin(z0[li], z0[j]);
            let area = ex * ey + ey * ez + ez * ex;
            // A box too large for f32 areas gives NaN or inf: the largest finite area, so
            // that a real partner always beats the padding and "none found" cannot happen.
            *a = if area.is_nan() {
                f32::MAX
            } else {
                area.min(f32::MAX)
            };
        }
        // The padding past the last cluster ranks below every real partner.
        let real = (hi - lo).saturating_sub(li + 1).min(R);
        a[real..].fill(f32::INFINITY);
        // Partners on the right: the first of the least.
        let (mut ra, mut rk) = (a[0], 0);
        for (k, &x) in a.iter().enumerate().skip(1) {
            if x < ra {
                (ra, rk) = (x, k);
            }
        }
        // Earlier (left) partners have lower positions, so they win ties.
        if ra < best_a[li] {
            best_a[li] = ra;
            best_j[li] = (i + 1 + rk) as u32;
        }
        // This cluster as the left partner of the next R (their earlier partners win ties).
        let (ba, bj) = (
            &mut best_a[li + 1..li + 1 + R],
            &mut best_j[li + 1..li + 1 + R],
        );
        for k in 0..R {
            let better = a[k] < ba[k];
            ba[k] = if better { a[k] } else { ba[k] };
            bj[k] = if better { i as u32 } else { bj[k] };
        }
    }
    for (o, &j) in nn.iter_mut().zip(&best_j[start - lo..]) {
        debug_assert!((j as usize) < m);
        *o = j;
    }
}

#[cfg(test)]
mod tests {
    use crate::build::test_support::{assert_same_tree_on_one_and_two_threads, random_boxes};
    use crate::build::{BuildOptions, Builder, build_bvh2};
    use envoy_math::{Aabb, Vec3};

    #[test]
    fn ploc_trees_are_valid_for_small_and_odd_inputs() {
        for leaf in [1, 4, 8] {
            for n in [0, 1, 2, 3, 5, 17, 1000, 20_000] {
                let boxes = random_boxes(n, n as u64 + 1);
                let opts = BuildOptions {
                    max_leaf_size: leaf,
                    ..BuildOptions::with_builder(Builder::Ploc)
                };
                let bvh = build_bvh2(&boxes, &opts);
                bvh.validate(Some(&boxes)).unwrap();
                assert_eq!(bvh.prim_indices.len(), n);
                assert!(bvh.nodes.iter().all(|n| n.count <= leaf));
            }
        }
        let same = vec![Aabb::from_point(Vec3::ONE); 500];
        let bvh = build_bvh2(&same, &BuildOptions::with_builder(Builder::Ploc));
        bvh.validate(Some(&same)).unwrap();
    }

    #[test]
    fn ploc_cost_is_close_to_binned() {
        let boxes = random_boxes(50_000, 5);
        let cost =
            |b| build_bvh2(&boxes, &BuildOptions::with_builder(b)).sah_cost(Default::default());
        let (ploc, binned, lbvh) = (
            cost(Builder::Ploc),
            cost(Builder::Binned),
            cost(Builder::Lbvh),
        );
        assert!(ploc < binned * 1.10, "ploc {ploc} binned {binned}");
        assert!(ploc < lbvh, "ploc {ploc} lbvh {lbvh}");
    }

    #[test]
    fn one_and_two_threads_give_the_same_tree() {
        assert_same_tree_on_one_and_two_threads(&random_boxes(100_000, 3), Builder::Ploc);
    }
}
