//! Stack-based, ordered traversal of a [`WideBvh`]: one ray against `W` child boxes per SIMD
//! step. The nodes are read through [`WideNodeRead`], so the same walk serves the plain
//! [`crate::bvh::WideNode`] and the compressed [`crate::bvh::QuantizedNode`] (whose planes are
//! decoded in SIMD as they are loaded).
//!
//! Per node, the ray's slab distances to all `W` children are computed at once in lane type `B`
//! (`W` wide), giving a hit mask and each child's entry distance. Then, as in Embree's BVHN
//! traversal, the common cases are handled without sorting: no child hit → pop; one → descend
//! with no stack traffic; two → push the farther, descend into the nearer; more → push them
//! all, sort those few entries by distance (nearest on top) and pop the nearest. Any-hit
//! queries descend into the farther of two and leave three or more unsorted (see
//! [`WideTraversal::step`]). Popped entries farther than the closest hit so far are dropped.
//! Leaves are handed to the [`LeafQuery`] (triangle packs, tested in SIMD by the caller's
//! kernel).
//!
//! [`WideTraversal::step_sorted`] is the same walk without those branches: every node pushes
//! all its hit children through a sorting network ([`Float::sort_to_stack_like`]) and the
//! walk pops the top, so the only branches left are "leaf or node" and the pop's `tmax`
//! check. It is slower for one ray alone (the network lengthens each step's chain of
//! dependent work), and faster where a batch interleaves incoherent rays, whose hit counts
//! are unpredictable: there a mispredicted branch discards the work of every ray in flight
//! (see `BatchMode::choose` in `triangle_bvh::wide` for the figures).
//!
//! The box test is the conservative one of the binary traversal ([`super::bvh2_stack`]):
//! `(plane − origin) · (1/dir)`, widened by `2γ(3)` relative, so rounding never culls a box the
//! ray touches; the `0·∞` NaN of a ray lying in a slab plane is dropped by operand order (the
//! `maxps` rule of [`Float::fast_max`] returns the second operand on NaN).

use super::{Counters, LeafQuery};
use crate::Ray;
use crate::build::MAX_TREE_DEPTH;
use crate::bvh::{ChildRef, PlaneRow, WideNodeRead};
use envoy_math::{Float, Mask, gamma, prefetch};
use std::mem::MaybeUninit;

/// Relative widening of slab distances (see the binary traversal's `SLACK`).
const SLACK: f32 = 2.0 * gamma(3);

/// Stack entries: at most `W − 1` pending per level plus one node's full set of children.
pub(crate) const STACK_SIZE: usize = MAX_TREE_DEPTH as usize * 7 + 8;

/// A pending subtree and its entry distance.
pub(crate) type StackEntry = (ChildRef, f32);

/// A traversal stack; entries below the traversal's `sp` are initialised.
///
/// Uninitialised on purpose (hence the `unsafe` reads below, each covered by that invariant):
/// zeroing its 7 KiB for every ray cost 3.4× on in-cache primary rays (10k-triangle sphere, one
/// thread: 24.1 Mrays/s uninitialised, 7.0 zeroed; sponza primary 20.2 vs 6.0).
pub(crate) type Stack = [MaybeUninit<StackEntry>; STACK_SIZE];

/// A fresh, uninitialised stack (nothing is written until pushed).
#[inline(always)]
pub(crate) const fn new_stack() -> Stack {
    [const { MaybeUninit::uninit() }; STACK_SIZE]
}

/// The stack of [`WideTraversal::step_sorted`], structure-of-arrays (the sorting network
/// stores a node's children and their distances as two vectors), with room above the top for
/// a whole node's push. Entries below the traversal's `sp` are initialised; uninitialised
/// otherwise, as [`Stack`] is.
pub(crate) struct SortedStack {
    refs: [MaybeUninit<u32>; STACK_SIZE + 8],
    dists: [MaybeUninit<f32>; STACK_SIZE + 8],
}

impl SortedStack {
    /// A fresh, uninitialised stack.
    pub(crate) const NEW: Self = Self {
        refs: [const { MaybeUninit::uninit() }; STACK_SIZE + 8],
        dists: [const { MaybeUninit::uninit() }; STACK_SIZE + 8],
    };
}

/// A walk's stack and the step that uses it: lets one batch driver run either step.
pub(crate) trait WalkStack: Sized {
    /// A fresh stack.
    const NEW: Self;
    /// One step of `walk` ([`WideTraversal::step`] or [`WideTraversal::step_sorted`]).
    fn step<B, const W: usize, N, Q, C>(
        walk: &mut WideTraversal<B>,
        nodes: &[N],
        query: &mut Q,
        counters: &mut C,
        stack: &mut Self,
    ) -> bool
    where
        B: Float<Array = [f32; W]>,
        N: WideNodeRead<W>,
        Q: LeafQuery,
        C: Counters;
}

impl WalkStack for Stack {
    const NEW: Self = new_stack();
    #[inline(always)]
    fn step<B, const W: usize, N, Q, C>(
        walk: &mut WideTraversal<B>,
        nodes: &[N],
        query: &mut Q,
        counters: &mut C,
        stack: &mut Self,
    ) -> bool
    where
        B: Float<Array = [f32; W]>,
        N: WideNodeRead<W>,
        Q: LeafQuery,
        C: Counters,
    {
        walk.step(nodes, query, counters, stack)
    }
}

impl WalkStack for SortedStack {
    const NEW: Self = SortedStack::NEW;
    #[inline(always)]
    fn step<B, const W: usize, N, Q, C>(
        walk: &mut WideTraversal<B>,
        nodes: &[N],
        query: &mut Q,
        counters: &mut C,
        stack: &mut Self,
    ) -> bool
    where
        B: Float<Array = [f32; W]>,
        N: WideNodeRead<W>,
        Q: LeafQuery,
        C: Counters,
    {
        walk.step_sorted(nodes, query, counters, stack)
    }
}

/// One ray's walk through a wide tree, advanced one node or leaf at a time by
/// [`WideTraversal::step`]: the form that lets a batch interleave several rays, so that the
/// memory latency of one ray's next node overlaps the work on the others (each step prefetches
/// what the next step of the same ray reads).
pub(crate) struct WideTraversal<B> {
    /// Origin, per axis, in every lane.
    o: [B; 3],
    /// Reciprocal direction per axis, in every lane, for entry distances: scaled down by the
    /// slack for rays with `tmin ≥ 0` (see [`WideTraversal::new`]), plain otherwise.
    id_near: [B; 3],
    /// The same for exit distances, scaled up by the slack.
    id_far: [B; 3],
    /// True for rays with `tmin < 0`: their distances are widened
    /// after the fact, by magnitude.
    widen_after: bool,
    /// Per axis: the row of planes the ray enters by (the min corners for a positive
    /// direction), and the one it leaves by.
    near: [PlaneRow; 3],
    far: [PlaneRow; 3],
    tmin: B,
    /// What the next step visits.
    cur: ChildRef,
    /// Stack depth.
    sp: usize,
}

impl<B: Float> WideTraversal<B> {
    /// The walk of a valid ray ([`Ray::is_valid`]) from the root. `proof` is any value of `B`
    /// (it proves `B`'s ISA is usable, so no operation needs a CPU check).
    #[inline(always)]
    pub(crate) fn new(proof: B, ray: &Ray) -> Self {
        let mut walk = Self {
            o: [proof; 3],
            id_near: [proof; 3],
            id_far: [proof; 3],
            widen_after: false,
            // Placeholders (`restart` sets them), written out: `array::map` is not always
            // inlined, and its code then runs for every ray.
            near: [
                PlaneRow::new(0, 0),
                PlaneRow::new(0, 1),
                PlaneRow::new(0, 2),
            ],
            far: [
                PlaneRow::new(1, 0),
                PlaneRow::new(1, 1),
                PlaneRow::new(1, 2),
            ],
            tmin: proof,
            cur: ChildRef::node(0),
            sp: 0,
        };
        walk.restart(proof, ray);
        walk
    }

    /// Starts over for `ray` (valid), in place.
    #[inline(always)]
    pub(crate) fn restart(&mut self, proof: B, ray: &Ray) {
        let inv = ray.dir.recip().to_array();
        let org = ray.origin.to_array();
        // With `tmin ≥ 0` the slack can be folded into the reciprocal: an entry distance that
        // matters is ≥ 0 and shrinks when scaled by `1 − SLACK`, an exit distance that matters
        // is ≥ 0 and grows by `1 + SLACK`; a negative one stays negative either way, so it
        // stays on the same side of `tmin`. The four roundings of `(b − o)·(1/d)(1 ± SLACK)`
        // are within the slack. Rays that start behind their origin are widened after the
        // subtraction instead (two extra operations per bound and node).
        self.widen_after = ray.tmin < 0.0;
        let (down, up) = if self.widen_after {
            (1.0, 1.0)
        } else {
            (1.0 - SLACK, 1.0 + SLACK)
        };
        // Written out: `array::map` is not always inlined, and a call out of this ISA's code
        // costs a `vzeroupper` and a reload of everything.
        for a in 0..3 {
            self.o[a] = proof.splat_like(org[a]);
            self.id_near[a] = proof.splat_like(inv[a] * down);
            self.id_far[a] = proof.splat_like(inv[a] * up);
            let side = inv[a].is_sign_negative() as usize;
            self.near[a] = PlaneRow::new(side, a);
            self.far[a] = PlaneRow::new(1 - side, a);
        }
        self.tmin = proof.splat_like(ray.tmin);
        self.cur = ChildRef::node(0);
        self.sp = 0;
    }

    /// Makes the walk start over at `r` (a node or leaf of the tree) instead of the root, with
    /// an empty stack: how a packet traversal hands one ray's part of a subtree to a single-ray
    /// walk.
    #[inline(always)]
    pub(crate) fn start_at(&mut self, r: ChildRef) {
        self.cur = r;
        self.sp = 0;
    }

    /// Visits the current node (testing its children's boxes and choosing the next) or leaf
    /// (handing it to `query`). Returns false when the walk is over: nothing is left that
    /// could hold a closer hit, or, for an any-hit query, a hit was found. `nodes` must not be
    /// empty and `stack` must be the one this walk started with.
    #[inline(always)]
    pub(crate) fn step<const W: usize, N, Q, C>(
        &mut self,
        nodes: &[N],
        query: &mut Q,
        counters: &mut C,
        stack: &mut Stack,
    ) -> bool
    where
        B: Float<Array = [f32; W]>,
        N: WideNodeRead<W>,
        Q: LeafQuery,
        C: Counters,
    {
        counters.node_visited();
        if self.cur.is_leaf() {
            let (first, count) = self.cur.packs();
            counters.primitives_tested(query.leaf_primitives(first as u32, count as u32));
            if query.leaf(first as u32, count as u32) && Q::ANY_HIT {
                return false;
            }
            return self.pop(query, stack);
        }
        let node = &nodes[self.cur.index()];
        let (near, far) = self.entry_exit(node, query.tmax());
        let mut mask = near.simd_le(far).bitmask() & node.slot_mask();
        let children = node.children();
        if mask == 0 {
            return self.pop(query, stack);
        }
        let d = near.to_array();
        let c0 = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        if mask == 0 {
            self.cur = children[c0];
            prefetch_ref(nodes, query, self.cur);
            return true;
        }
        let c1 = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        let mut sp = self.sp;
        if mask == 0 {
            // Closest hit: the nearer first. Any hit: the farther first. Occlusion rays start
            // on a surface, and the boxes around their origin hold that surface, which they
            // pass through; an occluder lies farther on. Nodes / triangles per any-hit ray,
            // near-first → far-first (1 thread, 3·10^5 rays per set): sphere shadow
            // 10.7 / 7.2 → 10.6 / 6.9, incoherent 7.9 / 3.5 → 7.7 / 3.6; dragon shadow
            // 11.3 / 6.7 → 11.2 / 6.5, bounce 11.4 / 6.0 → 11.1 / 5.8; sponza shadow
            // 2.0 / 0.9 → 1.8 / 0.8, incoherent 5.9 / 4.5 → 5.6 / 4.2 (dragon primary
            // 3.4 → 3.5 nodes, the only set with more).
            let (a, f) = if Q::ANY_HIT {
                if d[c1] > d[c0] { (c1, c0) } else { (c0, c1) }
            } else if d[c1] < d[c0] {
                (c1, c0)
            } else {
                (c0, c1)
            };
            prefetch_ref(nodes, query, children[f]);
            stack[sp] = MaybeUninit::new((children[f], d[f]));
            self.sp = sp + 1;
            self.cur = children[a];
            prefetch_ref(nodes, query, self.cur);
            return true;
        }
        // Three or more: push all, then insertion-sort the new entries so that distances
        // decrease towards the top (the nearest is popped first).
        let base = sp;
        for c in [c0, c1] {
            prefetch_ref(nodes, query, children[c]);
            stack[sp] = MaybeUninit::new((children[c], d[c]));
            sp += 1;
        }
        while mask != 0 {
            let c = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            prefetch_ref(nodes, query, children[c]);
            stack[sp] = MaybeUninit::new((children[c], d[c]));
            sp += 1;
        }
        // Any-hit queries skip the sort: any hit ends them, so the order is only a guess, and
        // not sorting is faster (sponza, one thread: shadow rays 25.6 → 34.5 Mrays/s,
        // incoherent 4.7 → 5.9).
        for i in if Q::ANY_HIT { sp..sp } else { base + 1..sp } {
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
        self.sp = sp;
        // SAFETY: `sp` is below the old `sp`: an entry written above.
        self.cur = unsafe { stack[sp].assume_init().0 };
        true
    }

    /// The ray's entry and exit distances for each of `node`'s `W` children, clipped to
    /// `[tmin, tmax]`: a child is hit where entry ≤ exit.
    #[inline(always)]
    fn entry_exit<const W: usize, N>(&self, node: &N, tmax: f32) -> (B, B)
    where
        B: Float<Array = [f32; W]>,
        N: WideNodeRead<W>,
    {
        let proof = self.tmin;
        let (o, nr, fr) = (&self.o, &self.near, &self.far);
        // `slab` is a plain function, not a closure: a closure that LLVM declines to inline
        // loses the caller's target features, and every lane operation in it becomes a call
        // (the 1M-triangle sphere's bvh8q primary rays ran 5× slower that way).
        let (idn, idf) = (&self.id_near, &self.id_far);
        let near = slab(node, proof, o, idn, nr[0], 0).fast_max(
            slab(node, proof, o, idn, nr[1], 1).fast_max(
                slab(node, proof, o, idn, nr[2], 2).fast_max(proof.splat_like(f32::NEG_INFINITY)),
            ),
        );
        let far = slab(node, proof, o, idf, fr[0], 0).fast_min(
            slab(node, proof, o, idf, fr[1], 1).fast_min(
                slab(node, proof, o, idf, fr[2], 2).fast_min(proof.splat_like(f32::INFINITY)),
            ),
        );
        let (near, far) = if self.widen_after {
            // Scaling (not adding) keeps ±inf (parallel rays, empty slots) infinite.
            let slack = proof.splat_like(SLACK);
            let one = proof.splat_like(1.0);
            (
                near * (one - slack.copysign(near)),
                far * (one + slack.copysign(far)),
            )
        } else {
            (near, far)
        };
        let near = near.fast_max(self.tmin);
        let far = far.fast_min(proof.splat_like(tmax));
        (near, far)
    }

    /// [`WideTraversal::step`] without branches on the boxes hit: every hit child is pushed,
    /// ordered by entry distance through a sorting network ([`Float::sort_to_stack_like`]),
    /// and the walk goes on with the top of the stack. Closest-hit queries put the nearest on
    /// top; any-hit queries the farthest (the far-first guess of [`WideTraversal::step`],
    /// for all the children). The tree, the box tests and so the closest hits are those of
    /// `step`; only the order of visits may differ (for distances a few ulps apart), and with
    /// it an any-hit query's hit and the work counted.
    #[inline(always)]
    pub(crate) fn step_sorted<const W: usize, N, Q, C>(
        &mut self,
        nodes: &[N],
        query: &mut Q,
        counters: &mut C,
        stack: &mut SortedStack,
    ) -> bool
    where
        B: Float<Array = [f32; W]>,
        N: WideNodeRead<W>,
        Q: LeafQuery,
        C: Counters,
    {
        counters.node_visited();
        if self.cur.is_leaf() {
            let (first, count) = self.cur.packs();
            counters.primitives_tested(query.leaf_primitives(first as u32, count as u32));
            if query.leaf(first as u32, count as u32) && Q::ANY_HIT {
                return false;
            }
            return self.pop_sorted(nodes, query, stack);
        }
        let node = &nodes[self.cur.index()];
        let (near, far) = self.entry_exit(node, query.tmax());
        let mask = near.simd_le(far).bitmask() & node.slot_mask();
        let children: &[u32] = bytemuck::cast_slice(node.children().as_slice());
        let sp = self.sp;
        // At most `W − 1` entries are pending per level of the tree, so `sp ≤ STACK_SIZE` and
        // the slices hold the 8 ≥ `W` entries above it that the push may write.
        let pushed = near.sort_to_stack_like(
            mask,
            children,
            &mut stack.refs[sp..],
            &mut stack.dists[sp..],
            Q::ANY_HIT,
        );
        self.sp = sp + pushed;
        // With children pushed, their nearest (farthest for any-hit) is on top, and the pop
        // takes it at once: its distance is within `tmax`, as the box test just checked.
        self.pop_sorted(nodes, query, stack)
    }

    /// [`WideTraversal::pop`] for the sorted stack, prefetching what it continues with (that
    /// entry is visited next, and `step_sorted` prefetches nothing when it pushes).
    #[inline(always)]
    fn pop_sorted<N, Q: LeafQuery>(&mut self, nodes: &[N], query: &Q, stack: &SortedStack) -> bool {
        while self.sp > 0 {
            self.sp -= 1;
            // SAFETY: entries below the old `sp` are initialised (the stack's invariant: the
            // push wrote every entry it counted).
            let t = unsafe { stack.dists[self.sp].assume_init() };
            if t <= query.tmax() {
                // SAFETY: as above.
                self.cur = ChildRef(unsafe { stack.refs[self.sp].assume_init() });
                prefetch_ref(nodes, query, self.cur);
                return true;
            }
        }
        false
    }

    /// Continues with the nearest pending entry that can still hold a closer hit; false when
    /// none is left.
    #[inline(always)]
    fn pop<Q: LeafQuery>(&mut self, query: &Q, stack: &Stack) -> bool {
        while self.sp > 0 {
            self.sp -= 1;
            // SAFETY: entries below the old `sp` are initialised (the stack's invariant).
            let (r, t) = unsafe { stack[self.sp].assume_init() };
            if t <= query.tmax() {
                self.cur = r;
                return true;
            }
        }
        false
    }
}

/// The distances along the ray (origin `o`, scaled reciprocal direction `id`) to the `W`
/// children's planes of `row`, which lies on axis `a`.
#[inline(always)]
fn slab<B: Float<Array = [f32; W]>, const W: usize, N: WideNodeRead<W>>(
    node: &N,
    proof: B,
    o: &[B; 3],
    id: &[B; 3],
    row: PlaneRow,
    a: usize,
) -> B {
    debug_assert_eq!(row.axis(), a);
    (node.plane_row(proof, row) - o[a]) * id[a]
}

/// Walks the wide tree `nodes` with `ray`, calling `query.leaf(first_pack, pack_count)` for each
/// leaf reached (nearest first for closest-hit queries). `proof` is any value of `B` (see
/// [`WideTraversal::new`]). The ray must be valid ([`Ray::is_valid`]).
#[inline(always)]
pub(crate) fn traverse_wide<B, const W: usize, N, Q, C>(
    proof: B,
    nodes: &[N],
    ray: &Ray,
    query: &mut Q,
    counters: &mut C,
) where
    B: Float<Array = [f32; W]>,
    N: WideNodeRead<W>,
    Q: LeafQuery,
    C: Counters,
{
    if nodes.is_empty() {
        return;
    }
    let mut stack = new_stack();
    let mut walk = WideTraversal::new(proof, ray);
    while walk.step(nodes, query, counters, &mut stack) {}
}

/// Starts loading what `r` refers to (a node, or a leaf's first pack), for an entry that is
/// pushed now and visited later: its memory latency then overlaps the work in between.
#[inline(always)]
fn prefetch_ref<N, Q: LeafQuery>(nodes: &[N], query: &Q, r: ChildRef) {
    if r.is_leaf() {
        query.prefetch_leaf(r.packs().0 as u32);
    } else if let Some(n) = nodes.get(r.index()) {
        prefetch(n);
    }
}
