//! Packet traversal of the BVH8: `K` coherent rays (8 with AVX2, 16 with AVX-512) walk the tree
//! together, SIMD over the rays, as in Wald, Slusallek, Benthin & Wagner, "Interactive
//! Rendering with Coherent Ray Tracing" (2001) and Embree's hybrid packet traversal (Wald et
//! al., "Embree: A Kernel Framework for Efficient CPU Ray Tracing", 2014).
//!
//! A packet is split by direction octant (rays of one octant enter every box by the same planes,
//! so each plane is one broadcast), and each octant's lanes walk as one group:
//!
//! * **Nodes.** Each used child box is tested against all active lanes at once (the conservative
//!   slab test of [`crate::traverse`], slack folded into the reciprocals as in the single-ray
//!   walk). Children hit by some lane are visited near to far along the packet's majority
//!   direction (the sum of its directions: the order of their entry corners projected on it),
//!   each with the per-lane entry distances kept on the stack, so a lane whose closest hit has
//!   moved in front of a subtree drops out of it when it is popped.
//! * **Leaves.** When enough lanes are active and the group's rays share the watertight axis
//!   permutation (the usual case for camera rays), each triangle is tested against the whole
//!   group by the watertight packet kernel ([`watertight_packet_hits`]); otherwise each active
//!   lane tests the leaf's packs on its own, 1 ray × 4 triangles, as a single ray would.
//! * **Divergence.** When a subtree is entered by only a few lanes, each of them finishes it as
//!   a single ray ([`WideTraversal`] started at that subtree, carrying its closest hit so far).
//!   Lanes with `tmin < 0` (whose slab test the single-ray walk widens differently) and groups
//!   of few lanes are traced as single rays from the start.
//!
//! Results are those of single rays, ray by ray: every kernel is bit-identical to the single-ray
//! kernel, every box test is conservative (no hit is culled), and ties in `t` go to the
//! triangle later in leaf order whatever order the leaves are visited in (see `PackQuery`).
//! Any-hit lanes stop at their first hit.

use super::wide::{PackQuery, WideTriangles};
use crate::bvh::{ChildRef, WideNode};
use crate::intersect::{
    PackHit, PackRay, PreparedRay, RayPacket, TrianglePack, WatertightPacket,
    watertight_packet_hits_in_pack,
};
use crate::traverse::{Counters, LeafQuery, WideTraversal, new_stack};
use crate::{Hit, Ray};
#[cfg(all(
    any(target_arch = "x86", target_arch = "x86_64"),
    target_feature = "sse2"
))]
use envoy_math::Isa;
use envoy_math::{AvailableIsa, Float, Mask, Vec3, gamma};
use std::mem::MaybeUninit;

/// Relative widening of slab distances (the single-ray walk's `SLACK`).
const SLACK: f32 = 2.0 * gamma(3);

/// Stack entries: at most `W − 1` pending per level plus one node's full set of children.
const STACK_SIZE: usize = crate::build::MAX_TREE_DEPTH as usize * 7 + 8;

/// One packet of up to `K = C::WIDTH` rays and their closest hits so far.
struct Packet<'a, C: Float, L: Float, const P: usize, const ANY: bool> {
    rays: &'a [Ray],
    packs: &'a [TrianglePack<P>],
    /// Origins, directions, `tmin`, and `tmax` shrunk to each lane's closest hit.
    packet: RayPacket<C>,
    /// Per lane: barycentrics of the closest hit.
    u: C,
    v: C,
    /// Per lane: the hit triangle (`u32::MAX`: none yet) and its place in leaf order.
    prim: C::Index,
    key: C::Index,
    /// Valid rays prepared for the pack kernel (single-lane tests and single-ray walks), each
    /// when first needed ([`Packet::prepare`]). The packet kernel's frame is made over the
    /// packet at once ([`WatertightPacket::from_packet`]).
    prepared: [Option<PreparedRay>; 16],
    _pack_lanes: std::marker::PhantomData<L>,
}

impl<'a, C, L, const P: usize, const ANY: bool> Packet<'a, C, L, P, ANY>
where
    C: Float,
    L: Float<Array = [f32; P]>,
{
    /// Lane `i`'s ray prepared for the pack kernel (`i` a valid lane), made on first use: as
    /// for single rays, most camera rays of a scene with background never reach a leaf, and
    /// for them the watertight set-up (divisions, the axis permutation) would be made for
    /// nothing.
    #[inline(always)]
    fn prepare(&mut self, i: usize) -> PreparedRay {
        if let Some(prepared) = self.prepared[i] {
            return prepared;
        }
        let r = &self.rays[i];
        let prepared = PreparedRay::new(r.origin, r.dir, r.tmin);
        self.prepared[i] = Some(prepared);
        prepared
    }

    /// Lane `i`'s state as a single-ray leaf query (`i` a valid lane).
    #[inline(always)]
    fn lane_query(&mut self, i: usize) -> PackQuery<'a, L, P, ANY> {
        let prepared = &self.prepare(i);
        let tmax = self.packet.tmax.extract(i);
        let hit = self.has_hit(i).then(|| PackHit {
            t: tmax,
            u: self.u.extract(i),
            v: self.v.extract(i),
            prim: self.prim.as_ref()[i],
            lane: 0,
        });
        PackQuery {
            packs: self.packs,
            ray: Some(PackRay::from_prepared(prepared)),
            source: self.rays[i],
            tmax,
            hit,
            key: self.key.as_ref()[i],
        }
    }

    /// Takes lane `i`'s state back from a single-ray query.
    #[inline(always)]
    fn store_lane(&mut self, i: usize, q: &PackQuery<'_, L, P, ANY>) {
        if let Some(h) = q.hit {
            self.packet.tmax = self.packet.tmax.replace(i, h.t);
            self.u = self.u.replace(i, h.u);
            self.v = self.v.replace(i, h.v);
            self.prim.as_mut()[i] = h.prim;
            self.key.as_mut()[i] = q.key;
        }
    }

    /// True when lane `i` has a hit (for any-hit queries: is done).
    #[inline(always)]
    fn has_hit(&self, i: usize) -> bool {
        self.prim.as_ref()[i] != u32::MAX
    }

    /// Lane `i` through the leaf `(first, count)` on its own.
    #[inline(always)]
    fn leaf_single<Cn: Counters>(&mut self, i: usize, first: u32, count: u32, counters: &mut Cn) {
        let mut q = self.lane_query(i);
        counters.primitives_tested(q.leaf_primitives(first, count));
        q.leaf(first, count);
        self.store_lane(i, &q);
    }

    /// The lanes `lanes` through the leaf `(first, count)` together, with `frame`'s watertight
    /// constants. Returns the lanes hit.
    #[inline(always)]
    fn leaf_packet<Cn: Counters>(
        &mut self,
        lanes: u64,
        frame: &WatertightPacket<C>,
        first: u32,
        count: u32,
        counters: &mut Cn,
    ) -> u64 {
        let mut packet = self.packet;
        packet.active = packet.tmin.mask_from_bitmask_like(lanes);
        let mut hit_lanes = 0;
        for k in first..first + count {
            let pack = &self.packs[k as usize];
            for j in 0..pack.len() {
                counters.primitives_tested(lanes.count_ones());
                let (ok, t, u, v) = watertight_packet_hits_in_pack(&packet, frame, pack, j);
                let mut bits = ok.bitmask();
                if bits == 0 {
                    continue;
                }
                let key = k * P as u32 + j as u32;
                if !ANY {
                    // Ties with an earlier hit later in leaf order keep that hit (rare: a
                    // scalar check only where some lane's `t` equals its `tmax`).
                    let mut ties = (ok & t.simd_eq(packet.tmax)).bitmask();
                    while ties != 0 {
                        let i = ties.trailing_zeros() as usize;
                        ties &= ties - 1;
                        if self.has_hit(i) && key < self.key.as_ref()[i] {
                            bits &= !(1 << i);
                        }
                    }
                }
                let ok = t.mask_from_bitmask_like(bits);
                packet.tmax = C::select(ok, t, packet.tmax);
                self.u = C::select(ok, u, self.u);
                self.v = C::select(ok, v, self.v);
                let mut b = bits;
                while b != 0 {
                    let i = b.trailing_zeros() as usize;
                    b &= b - 1;
                    self.prim.as_mut()[i] = pack.prim[j];
                    self.key.as_mut()[i] = key;
                }
                hit_lanes |= bits;
                if ANY {
                    // Lanes with a hit are done.
                    packet.active = t.mask_from_bitmask_like(lanes & !hit_lanes);
                    if packet.active.none() {
                        self.packet.tmax = packet.tmax;
                        return hit_lanes;
                    }
                }
            }
        }
        self.packet.tmax = packet.tmax;
        hit_lanes
    }
}

/// Traces `rays` (at most `C::WIDTH`, at most 16) through the tree `nodes` with leaves `packs`
/// as one packet, into `hits`. `B` is the single-ray walk's box lane type, `L` the pack lane
/// type.
#[inline(always)]
pub(super) fn trace_packet<B, C, L, const P: usize, const ANY: bool, Cn>(
    nodes: &[WideNode<8>],
    packs: &[TrianglePack<P>],
    rays: &[Ray],
    hits: &mut [Hit],
    counters: &mut Cn,
) where
    B: Float<Array = [f32; 8]>,
    C: Float,
    L: Float<Array = [f32; P]>,
    Cn: Counters,
{
    debug_assert!(rays.len() <= C::WIDTH && C::WIDTH <= 16);
    let proof = C::splat(0.0);
    let mut p = Packet::<C, L, P, ANY> {
        rays,
        packs,
        packet: transpose(proof, rays),
        u: proof,
        v: proof,
        prim: C::Index::default(),
        key: C::Index::default(),
        prepared: [None; 16],
        _pack_lanes: std::marker::PhantomData,
    };
    p.prim.as_mut().fill(u32::MAX);
    for _ in rays {
        counters.ray_traced();
    }
    let valid = if nodes.is_empty() {
        0
    } else {
        valid_lanes(&p.packet) & ((1u64 << rays.len()) - 1)
    };
    debug_assert_eq!(
        valid,
        rays.iter()
            .enumerate()
            .filter(|(_, r)| r.is_valid() && !nodes.is_empty())
            .fold(0, |m, (i, _)| m | 1 << i)
    );
    // Lanes with `tmin < 0` go alone; the others by the octant of their direction, read off
    // the signs of the reciprocals (`1/±0 = ±∞` keeps the zero's sign; valid rays have no NaN).
    let zero = proof.splat_like(0.0);
    let mut singles = p.packet.tmin.simd_lt(zero).bitmask() & valid;
    let rest = valid & !singles;
    let inv = &p.packet.inv_dir;
    let negative = [
        inv.x.simd_lt(zero).bitmask(),
        inv.y.simd_lt(zero).bitmask(),
        inv.z.simd_lt(zero).bitmask(),
    ];
    let octants: [u64; 8] = std::array::from_fn(|o| {
        let side = |a: usize| {
            if o >> a & 1 == 1 {
                negative[a]
            } else {
                !negative[a]
            }
        };
        rest & side(0) & side(1) & side(2)
    });
    for (o, &lanes) in octants.iter().enumerate() {
        if lanes.count_ones() as usize <= min_group(C::WIDTH) {
            singles |= lanes;
        } else if lanes != 0 {
            trace_group::<B, C, L, P, ANY, Cn>(&mut p, nodes, lanes, o, counters);
        }
    }
    let bproof = B::splat(0.0);
    let mut stack = new_stack();
    while singles != 0 {
        let i = singles.trailing_zeros() as usize;
        singles &= singles - 1;
        let mut q = p.lane_query(i);
        let mut walk = WideTraversal::new(bproof, &rays[i]);
        while walk.step(nodes, &mut q, counters, &mut stack) {}
        p.store_lane(i, &q);
    }
    // Misses take `Hit::MISS`'s values in SIMD (its `prim`, `u32::MAX`, is already there),
    // then each vector is stored once and read lane by lane with no branch per lane: at a
    // silhouette, hits and misses alternate unpredictably.
    // The test of `Packet::has_hit`, over the whole array at once: calling it per lane
    // bounds-checks every index (3 more instructions per primary ray on the 1M sphere).
    let prim = p.prim.as_ref();
    let hit_bits = prim
        .iter()
        .enumerate()
        .fold(0u64, |m, (i, &id)| m | u64::from(id != u32::MAX) << i);
    let hit = proof.mask_from_bitmask_like(hit_bits);
    let t = C::select(hit, p.packet.tmax, proof.splat_like(Hit::MISS.t)).to_array();
    let (u, v) = (
        C::select(hit, p.u, zero).to_array(),
        C::select(hit, p.v, zero).to_array(),
    );
    let (t, u, v) = (t.as_ref(), u.as_ref(), v.as_ref());
    for (i, hit) in hits.iter_mut().enumerate() {
        *hit = Hit {
            t: t[i],
            prim: prim[i],
            u: u[i],
            v: v[i],
        };
    }
}

/// The lanes of `packet` that hold a valid ray, [`Ray::is_valid`] in SIMD: finite origin,
/// finite non-zero direction, `tmin ≤ tmax` (neither NaN).
#[inline(always)]
fn valid_lanes<C: Float>(packet: &RayPacket<C>) -> u64 {
    let (o, d) = (&packet.origin, &packet.dir);
    let zero = o.x.splat_like(0.0);
    let finite = finite(o.x) & finite(o.y) & finite(o.z) & finite(d.x) & finite(d.y) & finite(d.z);
    let nonzero = !(d.x.simd_eq(zero) & d.y.simd_eq(zero) & d.z.simd_eq(zero));
    let span = packet.tmin.simd_le(packet.tmax) & packet.tmax.simd_eq(packet.tmax);
    (finite & nonzero & span).bitmask()
}

/// Lanes neither infinite nor NaN.
#[inline(always)]
fn finite<C: Float>(x: C) -> C::Mask {
    x.simd_lt(x.splat_like(f32::INFINITY)) & x.simd_gt(x.splat_like(f32::NEG_INFINITY))
}

/// The packet of `rays` (at most `C::WIDTH`), every lane inactive (groups choose their lanes):
/// [`RayPacket::new`]'s fields, each ray's eight values ([`Ray`] is eight `f32`) transposed
/// into eight vectors. The reciprocal directions are one vector division (the same IEEE
/// quotient per lane as the scalar one).
#[inline(always)]
fn transpose<C: Float>(proof: C, rays: &[Ray]) -> RayPacket<C> {
    let cols = proof.transpose_rows_like(bytemuck::cast_slice(rays));
    let dir = Vec3::new(cols[3], cols[4], cols[5]);
    let one = proof.splat_like(1.0);
    RayPacket {
        origin: Vec3::new(cols[0], cols[1], cols[2]),
        dir,
        inv_dir: Vec3::new(one / dir.x, one / dir.y, one / dir.z),
        tmin: cols[6],
        tmax: cols[7],
        active: proof.mask_from_bitmask_like(0),
    }
}

/// Groups of at most this many lanes (of `k`) are traced as single rays: below it, the box and
/// triangle tests over all `k` lanes cost more than the lanes' own tests.
#[inline(always)]
const fn min_group(k: usize) -> usize {
    k / 8
}

/// At most this many active lanes test a leaf one by one (1 ray × 4 triangles each) rather than
/// together (`K` rays × 1 triangle, once per triangle).
#[inline(always)]
const fn max_single_leaf_lanes(k: usize) -> usize {
    k / 4
}

/// Each lane's distance to the plane at `plane` (one axis) from origin `o` with the scaled
/// reciprocal direction `id`. A plain function: a closure LLVM declines to inline loses the
/// caller's target features.
#[inline(always)]
fn slab<C: Float>(plane: f32, o: C, id: C) -> C {
    (o.splat_like(plane) - o) * id
}

/// The slab test of every lane (origins `o`, scaled reciprocals `id_near` / `id_far`, all in
/// the octant whose entry sides are `ns`, range `tmin..tmax`) against child `s` of `node`:
/// the lanes whose ray enters the box, and each lane's entry distance.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn lanes_entering<C: Float>(
    node: &WideNode<8>,
    s: usize,
    ns: [usize; 3],
    o: &[C; 3],
    id_near: &[C; 3],
    id_far: &[C; 3],
    tmin: C,
    tmax: C,
) -> (C::Mask, C) {
    let b = &node.bounds;
    let neg_inf = tmin.splat_like(f32::NEG_INFINITY);
    let pos_inf = tmin.splat_like(f32::INFINITY);
    let near = slab(b[ns[0]][0][s], o[0], id_near[0]).fast_max(
        slab(b[ns[1]][1][s], o[1], id_near[1])
            .fast_max(slab(b[ns[2]][2][s], o[2], id_near[2]).fast_max(neg_inf)),
    );
    let far = slab(b[1 - ns[0]][0][s], o[0], id_far[0]).fast_min(
        slab(b[1 - ns[1]][1][s], o[1], id_far[1])
            .fast_min(slab(b[1 - ns[2]][2][s], o[2], id_far[2]).fast_min(pos_inf)),
    );
    let near = near.fast_max(tmin);
    let far = far.fast_min(tmax);
    (near.simd_le(far), near)
}

/// Starts loading what `c` refers to: a node, or a leaf's first pack.
#[inline(always)]
fn prefetch_child<const P: usize>(nodes: &[WideNode<8>], packs: &[TrianglePack<P>], c: ChildRef) {
    if c.is_leaf() {
        if let Some(pack) = packs.get(c.packs().0) {
            envoy_math::prefetch(pack);
        }
    } else if let Some(node) = nodes.get(c.index()) {
        envoy_math::prefetch(node);
    }
}

/// Walks the tree with the lanes `lanes` of `p`, all in direction octant `octant`.
#[inline(always)]
fn trace_group<B, C, L, const P: usize, const ANY: bool, Cn>(
    p: &mut Packet<'_, C, L, P, ANY>,
    nodes: &[WideNode<8>],
    mut lanes: u64,
    octant: usize,
    counters: &mut Cn,
) where
    B: Float<Array = [f32; 8]>,
    C: Float,
    L: Float<Array = [f32; P]>,
    Cn: Counters,
{
    let proof = p.packet.tmin;
    let ns = [octant & 1, octant >> 1 & 1, octant >> 2 & 1];
    // The packet kernel's watertight frame over the group's lanes, made when the group first
    // reaches a leaf with enough lanes for it (`None` inside: the lanes' axis permutations
    // differ, so each lane tests leaves on its own).
    let group = lanes;
    let mut frame: Option<Option<WatertightPacket<C>>> = None;
    // The slack folded into the reciprocals (every lane here has `tmin ≥ 0`; see the
    // single-ray walk).
    let inv = [p.packet.inv_dir.x, p.packet.inv_dir.y, p.packet.inv_dir.z];
    let o = [p.packet.origin.x, p.packet.origin.y, p.packet.origin.z];
    let scale = (1.0 - SLACK, 1.0 + SLACK);
    let (down, up) = (proof.splat_like(scale.0), proof.splat_like(scale.1));
    // Written out: `array::map` is not always inlined (see the single-ray walk).
    let id_near = [inv[0] * down, inv[1] * down, inv[2] * down];
    let id_far = [inv[0] * up, inv[1] * up, inv[2] * up];
    // The packet's direction, for the order children are visited in: the sum of its first and
    // last lanes' directions (the group is one octant, so this points between all of them).
    // Only the order depends on it, never a result.
    let (first, last) = (
        lanes.trailing_zeros() as usize,
        63 - lanes.leading_zeros() as usize,
    );
    let md = (p.rays[first].dir + p.rays[last].dir).to_array();
    let pos_inf = proof.splat_like(f32::INFINITY);
    let bproof = B::splat(0.0);
    let frustum = Frustum::new(bproof, group, &o, &inv, scale, proof, ns);
    let mut single_stack = new_stack();
    let mut refs: [MaybeUninit<ChildRef>; STACK_SIZE] =
        [const { MaybeUninit::uninit() }; STACK_SIZE];
    let mut dists: [MaybeUninit<C>; STACK_SIZE] = [const { MaybeUninit::uninit() }; STACK_SIZE];
    let mut sp = 0usize;
    let mut cur = ChildRef::node(0);
    let mut cur_lanes = lanes;
    loop {
        // Visit `cur` with the lanes `cur_lanes` (non-empty, all entering its box).
        let n_active = cur_lanes.count_ones() as usize;
        for _ in 0..n_active {
            counters.node_visited();
        }
        if cur.is_leaf() {
            let (first, count) = cur.packs();
            let (first, count) = (first as u32, count as u32);
            let as_packet = n_active > max_single_leaf_lanes(C::WIDTH);
            if as_packet && frame.is_none() {
                frame = Some(WatertightPacket::<C>::from_packet(&p.packet, group));
            }
            match &frame {
                Some(Some(f)) if as_packet => {
                    let hit = p.leaf_packet(cur_lanes, f, first, count, counters);
                    if ANY {
                        lanes &= !hit;
                    }
                }
                _ => {
                    let mut l = cur_lanes;
                    while l != 0 {
                        let i = l.trailing_zeros() as usize;
                        l &= l - 1;
                        p.leaf_single(i, first, count, counters);
                        if ANY && p.has_hit(i) {
                            lanes &= !(1 << i);
                        }
                    }
                }
            }
        } else if n_active <= min_group(C::WIDTH) {
            // Diverged: each lane finishes this subtree on its own.
            let mut l = cur_lanes;
            while l != 0 {
                let i = l.trailing_zeros() as usize;
                l &= l - 1;
                let mut q = p.lane_query(i);
                let mut walk = WideTraversal::new(bproof, &p.rays[i]);
                walk.start_at(cur);
                while walk.step(nodes, &mut q, counters, &mut single_stack) {}
                p.store_lane(i, &q);
                if ANY && p.has_hit(i) {
                    lanes &= !(1 << i);
                }
            }
        } else {
            let node = &nodes[cur.index()];
            let b = &node.bounds;
            let active = proof.mask_from_bitmask_like(cur_lanes);
            let tmin = p.packet.tmin;
            let tmax = p.packet.tmax;
            // Children hit by some lane: reference, per-lane entry distances, order key.
            let mut found: [(ChildRef, f32); 8] = [(ChildRef::EMPTY, 0.0); 8];
            let mut found_d: [MaybeUninit<C>; 8] = [const { MaybeUninit::uninit() }; 8];
            let mut n = 0;
            // Only the children that some lane of the group may hit, by one test of all
            // eight boxes against the group's frustum; each of those against every lane.
            let mut candidates = match &frustum {
                Some(f) => f.candidates(node, ns, tmax, active),
                None => u64::MAX,
            } & 0xff;
            while candidates != 0 {
                let s = candidates.trailing_zeros() as usize;
                candidates &= candidates - 1;
                let c = node.children[s];
                if c == ChildRef::EMPTY {
                    continue;
                }
                let (hit, near) = lanes_entering(node, s, ns, &o, &id_near, &id_far, tmin, tmax);
                let hit = active & hit;
                if hit.none() {
                    continue;
                }
                let key = b[ns[0]][0][s] * md[0] + b[ns[1]][1][s] * md[1] + b[ns[2]][2][s] * md[2];
                found[n] = (c, key);
                // Its memory starts loading now, while the other children are tested and
                // nearer subtrees walked: the loads of leaf packs not yet in cache were a
                // fifth of the packet walk's time (perf, 1M sphere, primary rays), and this
                // took 66–69 → 61–63 ns per ray in the host's fast state (alternating runs;
                // prefetching every pack of a leaf instead of the first: no difference).
                prefetch_child(nodes, p.packs, c);
                found_d[n] = MaybeUninit::new(C::select(hit, near, pos_inf));
                n += 1;
            }
            if n > 0 {
                // Nearest last: insertion sort by key, descending.
                for i in 1..n {
                    let (e, d) = (found[i], found_d[i]);
                    let mut j = i;
                    while j > 0 && found[j - 1].1 < e.1 {
                        found[j] = found[j - 1];
                        found_d[j] = found_d[j - 1];
                        j -= 1;
                    }
                    found[j] = e;
                    found_d[j] = d;
                }
                for i in 0..n - 1 {
                    refs[sp] = MaybeUninit::new(found[i].0);
                    dists[sp] = found_d[i];
                    sp += 1;
                }
                // SAFETY: entries `0..n` of `found_d` were written above.
                let d = unsafe { found_d[n - 1].assume_init() };
                cur = found[n - 1].0;
                cur_lanes = (d.simd_le(p.packet.tmax) & d.mask_from_bitmask_like(lanes)).bitmask();
                if cur_lanes != 0 {
                    continue;
                }
            }
        }
        // Pop the next entry some live lane still enters.
        let mut next = None;
        while sp > 0 {
            sp -= 1;
            // SAFETY: entries below the old `sp` were written when pushed.
            let (r, d) = unsafe { (refs[sp].assume_init(), dists[sp].assume_init()) };
            let m = (d.simd_le(p.packet.tmax) & d.mask_from_bitmask_like(lanes)).bitmask();
            if m != 0 {
                next = Some((r, m));
                break;
            }
        }
        match next {
            Some((r, m)) => {
                cur = r;
                cur_lanes = m;
            }
            None => return,
        }
    }
}

/// A conservative bound of what the slab test computes for any lane of a group, over all
/// eight children of a node in one SIMD pass: a child that no lane can hit is culled at the
/// price of one single-ray box test instead of one packet box test per child (interval
/// arithmetic over the packet's rays, as in Wald, Boulos & Shirley, "Ray Tracing Deformable
/// Scenes Using Dynamic Bounding Volume Hierarchies", ACM TOG 2007).
///
/// Per axis the group's origins lie in `[o_lo, o_hi]` and its scaled reciprocals in
/// `[d_lo, d_hi]`, all of one sign (the group is one octant) and finite (groups with a zero
/// direction component get no frustum). A lane's distance to a plane `P` is
/// `fl(fl(P − o)·d)`; rounding is monotone, so evaluating the same expression at the ends of
/// the intervals bounds it exactly, without slack: the least entry distance is at the origin
/// end farthest along the direction (`o_hi` for a positive direction), at either end of `d`;
/// the greatest exit distance at the other origin end. A child whose least entry distance
/// exceeds its greatest exit distance (or the group's largest `tmax`) is missed by every
/// lane. No NaN arises for a real child (its planes and `o` are finite, `d` is finite and
/// non-zero); an empty slot's infinite planes give a NaN or a miss, and are culled either way.
struct Frustum<B> {
    /// Per axis: the origin bound entry distances are measured from.
    o_near: [B; 3],
    /// Per axis: the origin bound exit distances are measured from.
    o_far: [B; 3],
    /// Per axis: both ends of the entry reciprocals.
    id_near: [[B; 2]; 3],
    /// Per axis: both ends of the exit reciprocals.
    id_far: [[B; 2]; 3],
    /// The least `tmin` of the group.
    tmin: B,
}

impl<B: Float<Array = [f32; 8]>> Frustum<B> {
    /// The frustum of the lanes `group` (each with `tmin ≥ 0`, all in the octant whose entry
    /// sides are `ns`), from the packet's origins `o` and reciprocals `inv`, scaled by `down`
    /// for entry and `up` for exit distances as the walk scales them; `None` when some lane's
    /// scaled reciprocal is infinite.
    #[inline(always)]
    fn new<C: Float>(
        proof: B,
        group: u64,
        o: &[C; 3],
        inv: &[C; 3],
        (down, up): (f32, f32),
        tmin: C,
        ns: [usize; 3],
    ) -> Option<Self> {
        let m = tmin.mask_from_bitmask_like(group);
        let (inf, neg_inf) = (
            tmin.splat_like(f32::INFINITY),
            tmin.splat_like(f32::NEG_INFINITY),
        );
        let lo = |x: C| C::select(m, x, inf).reduce_min();
        let hi = |x: C| C::select(m, x, neg_inf).reduce_max();
        let mut f = Self {
            o_near: [proof; 3],
            o_far: [proof; 3],
            id_near: [[proof; 2]; 3],
            id_far: [[proof; 2]; 3],
            tmin: proof.splat_like(lo(tmin)),
        };
        for a in 0..3 {
            let (o_lo, o_hi) = (proof.splat_like(lo(o[a])), proof.splat_like(hi(o[a])));
            // Side 0 (the min planes) is entered by rays of positive direction.
            (f.o_near[a], f.o_far[a]) = if ns[a] == 0 {
                (o_hi, o_lo)
            } else {
                (o_lo, o_hi)
            };
            // Scaling by a positive constant is monotone, so the scaled ends are the ends of
            // the lanes' scaled values; and when both ends are finite, so is every lane.
            let (i_lo, i_hi) = (lo(inv[a]), hi(inv[a]));
            let (f_lo, f_hi) = (i_lo * up, i_hi * up);
            if !(f_lo.is_finite() && f_hi.is_finite()) {
                return None;
            }
            f.id_near[a] = [proof.splat_like(i_lo * down), proof.splat_like(i_hi * down)];
            f.id_far[a] = [proof.splat_like(f_lo), proof.splat_like(f_hi)];
        }
        Some(f)
    }

    /// The slots of `node` that some lane of `active` (with far ends `tmax`) may hit, as bits.
    #[inline(always)]
    fn candidates<C: Float>(
        &self,
        node: &WideNode<8>,
        ns: [usize; 3],
        tmax: C,
        active: C::Mask,
    ) -> u64 {
        let b = &node.bounds;
        let proof = self.tmin;
        let far_end = C::select(active, tmax, tmax.splat_like(f32::NEG_INFINITY)).reduce_max();
        let mut near = self.tmin;
        let mut far = proof.splat_like(far_end);
        for a in 0..3 {
            let x = proof.load_array_like(&b[ns[a]][a]) - self.o_near[a];
            let [d0, d1] = self.id_near[a];
            near = near.fast_max((x * d0).fast_min(x * d1));
            let y = proof.load_array_like(&b[1 - ns[a]][a]) - self.o_far[a];
            let [d0, d1] = self.id_far[a];
            far = far.fast_min((y * d0).fast_max(y * d1));
        }
        near.simd_le(far).bitmask()
    }
}

/// `rays` into `hits`, `C::WIDTH` consecutive rays a packet.
#[inline(always)]
fn packets_chunk<B, C, L, const ANY: bool, Cn>(
    nodes: &[WideNode<8>],
    packs: &[TrianglePack<4>],
    rays: &[Ray],
    hits: &mut [Hit],
    counters: &mut Cn,
) where
    B: Float<Array = [f32; 8]>,
    C: Float,
    L: Float<Array = [f32; 4]>,
    Cn: Counters,
{
    for (r, h) in rays.chunks(C::WIDTH).zip(hits.chunks_mut(C::WIDTH)) {
        trace_packet::<B, C, L, 4, ANY, Cn>(nodes, packs, r, h, counters);
    }
}

impl WideTriangles<8, 4> {
    /// Closest (`ANY = false`) or any hits of `rays` into `hits` under `isa`, traced as packets
    /// of consecutive rays: 16 with AVX-512, 8 with AVX2 and the portable path, 4 with SSE4.2.
    pub(crate) fn packet_chunk<const ANY: bool, Cn: Counters>(
        &self,
        isa: AvailableIsa,
        rays: &[Ray],
        hits: &mut [Hit],
        counters: &mut Cn,
    ) {
        let (nodes, packs) = (self.tree.nodes.as_slice(), self.packs.as_slice());
        #[cfg(all(
            any(target_arch = "x86", target_arch = "x86_64"),
            target_feature = "sse2"
        ))]
        {
            use envoy_math::F32x8;
            use envoy_math::x86::{F32x4Sse, F32x8Avx, F32x16Avx512};
            /// # Safety
            /// The CPU must support SSE4.2.
            #[target_feature(enable = "sse4.2")]
            unsafe fn sse42<const ANY: bool, Cn: Counters>(
                nodes: &[WideNode<8>],
                packs: &[TrianglePack<4>],
                rays: &[Ray],
                hits: &mut [Hit],
                counters: &mut Cn,
            ) {
                packets_chunk::<F32x8, F32x4Sse, F32x4Sse, ANY, Cn>(
                    nodes, packs, rays, hits, counters,
                )
            }
            /// # Safety
            /// The CPU must support AVX2 and FMA.
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<const ANY: bool, Cn: Counters>(
                nodes: &[WideNode<8>],
                packs: &[TrianglePack<4>],
                rays: &[Ray],
                hits: &mut [Hit],
                counters: &mut Cn,
            ) {
                packets_chunk::<F32x8Avx, F32x8Avx, F32x4Sse, ANY, Cn>(
                    nodes, packs, rays, hits, counters,
                )
            }
            /// # Safety
            /// The CPU must support AVX-512 F/BW/DQ/VL, AVX2 and FMA.
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
            unsafe fn avx512<const ANY: bool, Cn: Counters>(
                nodes: &[WideNode<8>],
                packs: &[TrianglePack<4>],
                rays: &[Ray],
                hits: &mut [Hit],
                counters: &mut Cn,
            ) {
                packets_chunk::<F32x8Avx, F32x16Avx512, F32x4Sse, ANY, Cn>(
                    nodes, packs, rays, hits, counters,
                )
            }
            match isa.get() {
                Isa::Sse42 => {
                    // SAFETY: an `AvailableIsa` is only made for a level the CPU has.
                    return unsafe { sse42::<ANY, Cn>(nodes, packs, rays, hits, counters) };
                }
                Isa::Avx2 => {
                    // SAFETY: as above (AVX2 + FMA detected).
                    return unsafe { avx2::<ANY, Cn>(nodes, packs, rays, hits, counters) };
                }
                Isa::Avx512 => {
                    // SAFETY: as above (AVX-512 F/BW/DQ/VL, AVX2, FMA detected).
                    return unsafe { avx512::<ANY, Cn>(nodes, packs, rays, hits, counters) };
                }
                Isa::Scalar => {}
            }
        }
        let _ = isa;
        use envoy_math::{F32x4, F32x8};
        packets_chunk::<F32x8, F32x8, F32x4, ANY, Cn>(nodes, packs, rays, hits, counters)
    }
}

#[cfg(test)]
mod tests {
    use super::{Frustum, SLACK, lanes_entering};
    use crate::bvh::{ChildRef, WideNode};
    use crate::rays::Pcg32;
    use envoy_math::{F32x8, Float, Mask};

    /// Eight lanes of an octant group as the walk holds them: origins, reciprocals scaled by
    /// the slack, `tmin`, `tmax`.
    struct Lanes {
        o: [[f32; 8]; 3],
        inv: [[f32; 8]; 3],
        tmin: [f32; 8],
        tmax: [f32; 8],
    }

    /// A random number in `[lo, hi)`.
    fn uniform(rng: &mut Pcg32, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * rng.next_f32()
    }

    /// Random lanes in `octant`: a common direction with a per-lane spread, origins spread
    /// around a point (sometimes all equal, sometimes on one of `planes`), direction
    /// components from tiny to huge.
    /// With a `target`, the common direction points from the origins' centre at it (the
    /// octant is then the one of that direction); the octant is returned.
    fn lanes(
        rng: &mut Pcg32,
        octant: usize,
        planes: &[f32],
        target: Option<[f32; 3]>,
    ) -> (Lanes, usize) {
        let mut base = [0, 1, 2].map(|_| uniform(rng, 0.01, 1.0));
        let spread = [0.0, 1e-3, 0.1, 1.0][rng.next_u32() as usize % 4];
        let scale = [1.0, 1e-20, 1e20, 1e-38][rng.next_u32() as usize % 4];
        let centre = [0, 1, 2].map(|_| uniform(rng, -3.0, 3.0));
        let mut octant = octant;
        if let Some(t) = target {
            octant = 0;
            for a in 0..3 {
                let d = t[a] - centre[a];
                base[a] = d.abs();
                octant |= usize::from(d < 0.0) << a;
            }
        }
        let o_spread = [0.0, 1e-4, 0.5, 4.0][rng.next_u32() as usize % 4];
        let mut l = Lanes {
            o: [[0.0; 8]; 3],
            inv: [[0.0; 8]; 3],
            tmin: [0.0; 8],
            tmax: [f32::INFINITY; 8],
        };
        for i in 0..8 {
            for a in 0..3 {
                let sign = if octant >> a & 1 == 1 { -1.0 } else { 1.0 };
                // A component that may be tiny but never zero (zero gives no frustum).
                let d = (base[a] + spread * rng.next_f32()).max(1e-6) * scale * sign;
                let d = if rng.next_u32().is_multiple_of(16) {
                    sign * 1e-30
                } else {
                    d
                };
                l.inv[a][i] = 1.0 / d;
                l.o[a][i] = if rng.next_u32().is_multiple_of(8) {
                    planes[rng.next_u32() as usize % planes.len()]
                } else {
                    centre[a] + o_spread * (rng.next_f32() - 0.5)
                };
            }
            if rng.next_u32().is_multiple_of(4) {
                l.tmin[i] = uniform(rng, 0.0, 2.0);
            }
            if rng.next_u32().is_multiple_of(3) {
                l.tmax[i] = l.tmin[i] + uniform(rng, 0.0, 5.0);
            }
        }
        (l, octant)
    }

    /// A node with up to eight random boxes (some flat, some slots empty).
    fn node(rng: &mut Pcg32) -> WideNode<8> {
        let mut n = WideNode::<8>::EMPTY;
        for s in 0..8 {
            if rng.next_u32().is_multiple_of(10) {
                continue;
            }
            for a in 0..3 {
                let lo = uniform(rng, -4.0, 4.0);
                let e = if rng.next_u32().is_multiple_of(6) {
                    0.0
                } else {
                    uniform(rng, 0.0, 3.0)
                };
                n.bounds[0][a][s] = lo;
                n.bounds[1][a][s] = lo + e;
            }
            n.children[s] = ChildRef::node(1);
        }
        n
    }

    /// The frustum never culls a child that some active lane of the group enters by the
    /// walk's own per-lane test, whatever the spread of the lanes; and it does cull.
    fn frustum_is_conservative<C: Float<Array = [f32; 8]>, B: Float<Array = [f32; 8]>>() {
        let (proof, bproof) = (C::splat(0.0), B::splat(0.0));
        let mut rng = Pcg32::new(29);
        let (mut culled, mut entered, mut no_frustum) = (0u32, 0u32, 0u32);
        for case in 0..20_000 {
            let node = node(&mut rng);
            let planes: Vec<f32> = node.bounds.iter().flatten().flatten().copied().collect();
            let planes: Vec<f32> = planes.into_iter().filter(|p| p.is_finite()).collect();
            let planes = if planes.is_empty() { vec![0.0] } else { planes };
            // Half the groups aim at a child's centre, so that many boxes are entered.
            let s = rng.next_u32() as usize % 8;
            let target = (case % 2 == 0 && node.children[s] != ChildRef::EMPTY)
                .then(|| [0, 1, 2].map(|a| 0.5 * (node.bounds[0][a][s] + node.bounds[1][a][s])));
            let (l, octant) = lanes(&mut rng, case % 8, &planes, target);
            let group = (rng.next_u32() as u64 & 0xff) | 1 << (case % 8);
            let active = group & (rng.next_u32() as u64 | 1 << group.trailing_zeros());
            let ns = [octant & 1, octant >> 1 & 1, octant >> 2 & 1];
            let v = |a: &[f32; 8]| proof.load_array_like(a);
            let o = [v(&l.o[0]), v(&l.o[1]), v(&l.o[2])];
            let inv = [v(&l.inv[0]), v(&l.inv[1]), v(&l.inv[2])];
            let scale = (1.0 - SLACK, 1.0 + SLACK);
            let (down, up) = (proof.splat_like(scale.0), proof.splat_like(scale.1));
            let id_near = [inv[0] * down, inv[1] * down, inv[2] * down];
            let id_far = [inv[0] * up, inv[1] * up, inv[2] * up];
            let (tmin, tmax) = (v(&l.tmin), v(&l.tmax));
            let Some(f) = Frustum::new(bproof, group, &o, &inv, scale, tmin, ns) else {
                no_frustum += 1;
                continue;
            };
            let candidates = f.candidates(&node, ns, tmax, proof.mask_from_bitmask_like(active));
            for s in 0..8 {
                if node.children[s] == ChildRef::EMPTY {
                    continue;
                }
                let (hit, _) = lanes_entering(&node, s, ns, &o, &id_near, &id_far, tmin, tmax);
                let hit = hit.bitmask() & active;
                if hit != 0 {
                    entered += 1;
                    assert!(
                        candidates >> s & 1 == 1,
                        "case {case}: child {s} entered by lanes {hit:#x} but culled"
                    );
                } else if candidates >> s & 1 == 0 {
                    culled += 1;
                }
            }
        }
        assert!(
            entered > 5_000 && culled > 10_000,
            "{entered} entered, {culled} culled"
        );
        assert!(
            no_frustum > 0 && no_frustum < 2_000,
            "{no_frustum} without a frustum"
        );
    }

    #[test]
    fn frustum_never_culls_a_child_some_lane_enters() {
        frustum_is_conservative::<F32x8, F32x8>();
        #[cfg(all(
            any(target_arch = "x86", target_arch = "x86_64"),
            target_feature = "sse2"
        ))]
        if envoy_math::x86::has_avx2() {
            use envoy_math::x86::F32x8Avx;
            frustum_is_conservative::<F32x8Avx, F32x8Avx>();
        }
    }
}
