//! Stack-based, ordered traversal of a [`WideBvh`]: one ray against `W` child boxes per SIMD
//! step.
//!
//! Per node, the ray's slab distances to all `W` children are computed at once in lane type `B`
//! (`W` wide), giving a hit mask and each child's entry distance. Then, as in Embree's BVHN
//! traversal, the common cases are handled without sorting: no child hit → pop; one → descend
//! with no stack traffic; two → push the farther, descend into the nearer; more → push them
//! all, sort those few entries by distance (nearest on top) and pop the nearest. Popped entries
//! farther than the closest hit so far are dropped. Leaves are handed to the [`LeafQuery`]
//! (triangle packs, tested in SIMD by the caller's kernel).
//!
//! The box test is the conservative one of the binary traversal ([`super::bvh2_stack`]):
//! `(plane − origin) · (1/dir)`, widened by `2γ(3)` relative, so rounding never culls a box the
//! ray touches; the `0·∞` NaN of a ray lying in a slab plane is dropped by operand order (the
//! `maxps` rule of [`Float::fast_max`] returns the second operand on NaN).

use super::{Counters, LeafQuery};
use crate::Ray;
use crate::build::MAX_TREE_DEPTH;
use crate::bvh::{ChildRef, WideNode};
use envoy_math::{Float, Mask, gamma, prefetch};
use std::mem::MaybeUninit;

/// Relative widening of slab distances (see the binary traversal's `SLACK`).
const SLACK: f32 = 2.0 * gamma(3);

/// Stack entries: at most `W − 1` pending per level plus one node's full set of children.
const STACK_SIZE: usize = MAX_TREE_DEPTH as usize * 7 + 8;

/// Walks the wide tree `nodes` with `ray`, calling `query.leaf(first_pack, pack_count)` for each
/// leaf reached, nearest first. `proof` is any value of `B` (it proves `B`'s ISA is usable, so
/// loads inside the loop need no CPU check). The ray must be valid ([`Ray::is_valid`]).
#[inline(always)]
pub(crate) fn traverse_wide<B, const W: usize, Q, C>(
    proof: B,
    nodes: &[WideNode<W>],
    ray: &Ray,
    query: &mut Q,
    counters: &mut C,
) where
    B: Float<Array = [f32; W]>,
    Q: LeafQuery,
    C: Counters,
{
    debug_assert!(W <= 8);
    if nodes.is_empty() {
        return;
    }
    let inv = ray.dir.recip().to_array();
    let org = ray.origin.to_array();
    // Per axis: the bounds side (0 = min row, 1 = max row) the ray enters by.
    let near_side: [usize; 3] = std::array::from_fn(|a| inv[a].is_sign_negative() as usize);
    // Written out: `array::map` is not always inlined, and a call out of this ISA's code
    // costs a `vzeroupper` and a reload of everything.
    let o = [
        proof.splat_like(org[0]),
        proof.splat_like(org[1]),
        proof.splat_like(org[2]),
    ];
    let id = [
        proof.splat_like(inv[0]),
        proof.splat_like(inv[1]),
        proof.splat_like(inv[2]),
    ];
    let slack = proof.splat_like(SLACK);
    let one = proof.splat_like(1.0);
    let neg_inf = proof.splat_like(f32::NEG_INFINITY);
    let pos_inf = proof.splat_like(f32::INFINITY);
    let tmin = proof.splat_like(ray.tmin);

    // Entries below `sp` are initialised.
    let mut stack = [const { MaybeUninit::<(ChildRef, f32)>::uninit() }; STACK_SIZE];
    let mut sp = 0usize;
    let mut cur = ChildRef::node(0);
    loop {
        // Descend through nodes until a leaf, or until no child is hit.
        let reached_leaf = loop {
            if cur.is_leaf() {
                break true;
            }
            let node = &nodes[cur.index()];
            counters.node_visited();
            let b = &node.bounds;
            let dist = |side: usize, a: usize| (proof.load_array_like(&b[side][a]) - o[a]) * id[a];
            let near = dist(near_side[0], 0)
                .fast_max(dist(near_side[1], 1).fast_max(dist(near_side[2], 2).fast_max(neg_inf)));
            let far = dist(1 - near_side[0], 0).fast_min(
                dist(1 - near_side[1], 1).fast_min(dist(1 - near_side[2], 2).fast_min(pos_inf)),
            );
            // Scaling (not adding) keeps ±inf (parallel rays, empty slots) infinite.
            let near = (near * (one - slack.copysign(near))).fast_max(tmin);
            let far = (far * (one + slack.copysign(far))).fast_min(proof.splat_like(query.tmax()));
            let mut mask = near.simd_le(far).bitmask();
            if mask == 0 {
                break false;
            }
            let d = near.to_array();
            let c0 = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            if mask == 0 {
                cur = node.children[c0];
                continue;
            }
            let c1 = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            if mask == 0 {
                let (a, f) = if d[c1] < d[c0] { (c1, c0) } else { (c0, c1) };
                prefetch_ref(nodes, query, node.children[f]);
                stack[sp] = MaybeUninit::new((node.children[f], d[f]));
                sp += 1;
                cur = node.children[a];
                continue;
            }
            // Three or more: push all, then insertion-sort the new entries so that distances
            // decrease towards the top (the nearest is popped first).
            let base = sp;
            for c in [c0, c1] {
                prefetch_ref(nodes, query, node.children[c]);
                stack[sp] = MaybeUninit::new((node.children[c], d[c]));
                sp += 1;
            }
            while mask != 0 {
                let c = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                prefetch_ref(nodes, query, node.children[c]);
                stack[sp] = MaybeUninit::new((node.children[c], d[c]));
                sp += 1;
            }
            for i in base + 1..sp {
                // SAFETY: `base..sp` were all written just above.
                let e = unsafe { stack[i].assume_init() };
                let mut j = i;
                // SAFETY: `j - 1` is in `base..i`, written above.
                while j > base && unsafe { stack[j - 1].assume_init().1 } < e.1 {
                    stack[j] = stack[j - 1];
                    j -= 1;
                }
                stack[j] = MaybeUninit::new(e);
            }
            sp -= 1;
            // SAFETY: `sp < ` the old `sp`, an entry written above.
            cur = unsafe { stack[sp].assume_init().0 };
        };
        if reached_leaf {
            counters.node_visited();
            let (first, count) = cur.packs();
            counters.primitives_tested(query.leaf_primitives(first as u32, count as u32));
            if query.leaf(first as u32, count as u32) && Q::ANY_HIT {
                return;
            }
        }
        // Pop the nearest pending entry that can still hold a closer hit.
        loop {
            if sp == 0 {
                return;
            }
            sp -= 1;
            // SAFETY: entries below the old `sp` are initialised (the stack's invariant).
            let (r, t) = unsafe { stack[sp].assume_init() };
            if t <= query.tmax() {
                cur = r;
                break;
            }
        }
    }
}

/// Starts loading what `r` refers to (a node, or a leaf's first pack), for an entry that is
/// pushed now and visited later: its memory latency then overlaps the work in between.
#[inline(always)]
fn prefetch_ref<const W: usize, Q: LeafQuery>(nodes: &[WideNode<W>], query: &Q, r: ChildRef) {
    if r.is_leaf() {
        query.prefetch_leaf(r.packs().0 as u32);
    } else if let Some(n) = nodes.get(r.index()) {
        prefetch(n);
    }
}
