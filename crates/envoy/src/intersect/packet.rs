//! Ray packets: `N` rays against one triangle or one box at once, SIMD over the rays.
//!
//! The counterpart of [`super::TrianglePack`] (one ray × `N` triangles): here each lane of a
//! [`Float`] type `C` is a different ray of a [`RayPacket`], and the triangle or box is
//! broadcast. This is the form coherent rays (camera rays, shadow rays towards one light) are
//! traced in by packet traversal, which tests one node's box against the whole packet.
//!
//! As with packs, every kernel performs lane by lane *exactly* the floating-point operations of
//! its scalar twin — [`super::WatertightRay::intersect`], [`super::intersect_pluecker`],
//! [`super::intersect_moller_trumbore`] and the traversal's conservative slab test — so a packet gives, ray by ray, bit-identical hits, misses, `t`, `u`
//! and `v` to tracing its rays one at a time, on every width and ISA. Lanes whose ray is not
//! valid ([`Ray::is_valid`]: NaN, zero direction, `tmin > tmax`) or that hold no ray are
//! inactive: they never hit.

#[cfg(test)]
use super::triangle::{intersect_moller_trumbore, intersect_pluecker};
use super::watertight::{plane_distance, plane_normal};
use super::{PreparedRay, TrianglePack, WatertightRay};
use crate::Ray;
use envoy_math::{Aabb, Float, Mask, Vec3, gamma};

/// Relative widening of slab distances: the traversal's conservative box test.
const SLACK: f32 = 2.0 * gamma(3);

/// Up to `N` rays in structure-of-arrays form (`N` = the lane count of `C`).
#[derive(Clone, Copy, Debug)]
pub struct RayPacket<C: Float> {
    /// Origins.
    pub origin: Vec3<C>,
    /// Directions.
    pub dir: Vec3<C>,
    /// `1 / dir`, per component (what the box test multiplies by).
    pub inv_dir: Vec3<C>,
    /// Near ends.
    pub tmin: C,
    /// Far ends: a kernel shrinks a lane's `tmax` to each hit it reports, so that later
    /// triangles must be closer (ties go to the later triangle, as in a scalar leaf loop).
    pub tmax: C,
    /// Lanes holding a valid ray.
    pub active: C::Mask,
}

impl<C: Float> RayPacket<C> {
    /// The packet of `rays` (at most `N`; lanes past `rays.len()` are inactive). Panics when
    /// given more rays than lanes.
    pub fn new(rays: &[Ray]) -> Self {
        let lanes = C::WIDTH;
        assert!(rays.len() <= lanes, "{} rays for {lanes} lanes", rays.len());
        let column = |f: &dyn Fn(&Ray) -> f32| {
            let mut a = C::splat(0.0).to_array();
            for (slot, r) in a.as_mut().iter_mut().zip(rays) {
                *slot = f(r);
            }
            C::from_array(a)
        };
        let active = rays
            .iter()
            .enumerate()
            .filter(|(_, r)| r.is_valid())
            .fold(0u64, |m, (i, _)| m | 1 << i);
        let inv = |r: &Ray| r.dir.recip();
        Self {
            origin: Vec3::new(
                column(&|r| r.origin.x),
                column(&|r| r.origin.y),
                column(&|r| r.origin.z),
            ),
            dir: Vec3::new(
                column(&|r| r.dir.x),
                column(&|r| r.dir.y),
                column(&|r| r.dir.z),
            ),
            inv_dir: Vec3::new(
                column(&|r| inv(r).x),
                column(&|r| inv(r).y),
                column(&|r| inv(r).z),
            ),
            tmin: column(&|r| r.tmin),
            tmax: column(&|r| r.tmax),
            active: C::Mask::from_bitmask(active),
        }
    }
}

/// Per-lane closest hits of a packet so far; lanes of a miss keep their initial values.
#[derive(Clone, Copy, Debug)]
pub struct PacketHits<C: Float> {
    /// Weight of the second vertex.
    pub u: C,
    /// Weight of the third vertex.
    pub v: C,
    /// The hit triangle's id (`u32::MAX` for no hit yet).
    pub prim: C::Index,
}

impl<C: Float> Default for PacketHits<C> {
    fn default() -> Self {
        let mut prim = C::Index::default();
        prim.as_mut().fill(u32::MAX);
        Self {
            u: C::splat(0.0),
            v: C::splat(0.0),
            prim,
        }
    }
}

/// Records the lanes `ok` of a kernel's result in `packet` and `hits`.
#[inline(always)]
fn record<C: Float>(
    packet: &mut RayPacket<C>,
    hits: &mut PacketHits<C>,
    ok: C::Mask,
    (t, u, v): (C, C, C),
    prim: u32,
) {
    packet.tmax = C::select(ok, t, packet.tmax);
    hits.u = C::select(ok, u, hits.u);
    hits.v = C::select(ok, v, hits.v);
    let mut bits = ok.bitmask();
    while bits != 0 {
        hits.prim.as_mut()[bits.trailing_zeros() as usize] = prim;
        bits &= bits - 1;
    }
}

/// The watertight Plücker test of [`super::intersect_pluecker`] for every ray of `packet` against
/// triangle `tri` (id `prim`): lanes that hit within `[tmin, tmax]` get `tmax = t` and their
/// hit recorded in `hits`. Returns the lanes hit.
#[inline(always)]
pub fn intersect_packet_pluecker<C: Float>(
    packet: &mut RayPacket<C>,
    hits: &mut PacketHits<C>,
    tri: &[Vec3; 3],
    prim: u32,
) -> C::Mask {
    let s = packet.tmin;
    let splat = |p: Vec3| Vec3::broadcast_like(s, p);
    let d = packet.dir;
    // Lane-wise the operations of `intersect_pluecker`, in the same order.
    let v0 = splat(tri[0]) - packet.origin;
    let v1 = splat(tri[1]) - packet.origin;
    let v2 = splat(tri[2]) - packet.origin;
    let e0 = v2 - v0;
    let e1 = v0 - v1;
    let e2 = v1 - v2;
    let u = e0.cross(v2 + v0).dot(d);
    let v = e1.cross(v0 + v1).dot(d);
    let w = e2.cross(v1 + v2).dot(d);
    let uvw = u + v + w;
    let eps = s.splat_like(f32::EPSILON) * uvw.abs();
    // The scalar's NaN-ignoring `min`/`max`: where u, v or w is NaN, `eps` is NaN and both
    // comparisons fail whichever operand the lane operation keeps.
    let lo = u.fast_min(v).fast_min(w);
    let hi = u.fast_max(v).fast_max(w);
    let inside = packet.active & (lo.simd_ge(-eps) | hi.simd_le(eps));
    if inside.none() {
        return inside;
    }
    let ng = e2.cross(e1);
    let den = ng.dot(d);
    let zero = s.splat_like(0.0);
    let t = v0.dot(ng) / den;
    let ok = inside
        & den.simd_ne(zero)
        & uvw.simd_ne(zero)
        & t.simd_ge(packet.tmin)
        & t.simd_le(packet.tmax)
        & t.abs().simd_lt(s.splat_like(f32::INFINITY));
    if ok.none() {
        return ok;
    }
    let inv = s.splat_like(1.0) / uvw;
    record(
        packet,
        hits,
        ok,
        (t, clamp01(u * inv), clamp01(v * inv)),
        prim,
    );
    ok
}

/// The watertight test's per-ray constants (Woop, Benthin & Wald 2013; see
/// [`super::Watertight`]) for a packet whose rays share one axis permutation `[kx, ky, kz]`, as
/// coherent rays do (the permutation follows the direction's largest component and its sign):
/// the permuted origins and the shears, one ray per lane, computed exactly as
/// [`WatertightRay::new`] computes them. With the permutation shared, a triangle's vertex rows are
/// chosen once for the whole packet and broadcast; no per-lane gather is needed.
#[derive(Clone, Copy, Debug)]
pub struct WatertightPacket<C: Float> {
    /// The shared axis permutation.
    pub perm: [usize; 3],
    /// `(o[kx], o[ky], o[kz])` per lane.
    pub origin_perm: Vec3<C>,
    /// `(d[kx]/d[kz], d[ky]/d[kz], 1/d[kz])` per lane.
    pub shear: Vec3<C>,
}

impl<C: Float> WatertightPacket<C> {
    /// The constants of `rays[i]` in lane `i` for the lanes of `lanes` (bit `i`: ray `i`), or
    /// `None` when their permutations differ. Other lanes hold zeros (give them an inactive
    /// lane in the [`RayPacket`]). Panics when given more rays than lanes.
    pub fn new(rays: &[Ray], lanes: u64) -> Option<Self> {
        assert!(
            rays.len() <= C::WIDTH,
            "{} rays for {} lanes",
            rays.len(),
            C::WIDTH
        );
        let mut prepared = [None; 64];
        for (i, r) in rays.iter().enumerate().filter(|(i, _)| lanes >> i & 1 == 1) {
            prepared[i] = Some(PreparedRay::new(r.origin, r.dir, r.tmin));
        }
        Self::from_prepared(&prepared[..rays.len()], lanes)
    }

    /// [`WatertightPacket::new`] for the lanes `lanes` of `packet` (valid rays), computed
    /// over all lanes at once: the axis permutation from per-lane comparisons (the rule of
    /// [`WatertightRay::new`]), the shears by three vector divisions, which round as the
    /// scalar ones do. Preparing each lane on its own (three scalar divisions each) was about
    /// a tenth of a packet walk of sponza's camera rays (perf). Other lanes hold zeros.
    #[inline(always)]
    pub fn from_packet(packet: &RayPacket<C>, lanes: u64) -> Option<Self> {
        let d = packet.dir;
        let (ax, ay, az) = (d.x.abs(), d.y.abs(), d.z.abs());
        let x_main = (ax.simd_ge(ay) & ax.simd_ge(az)).bitmask() & lanes;
        let y_main = ay.simd_ge(az).bitmask() & lanes & !x_main;
        let z_main = lanes & !x_main & !y_main;
        let kz = if x_main == lanes {
            0
        } else if y_main == lanes {
            1
        } else if z_main == lanes {
            2
        } else {
            return None;
        };
        let dirs = [d.x, d.y, d.z];
        let zero = d.x.splat_like(0.0);
        let backwards = dirs[kz].simd_lt(zero).bitmask() & lanes;
        let (mut kx, mut ky) = ((kz + 1) % 3, (kz + 2) % 3);
        // Keep the winding of the permuted frame when the main axis points backwards.
        if backwards == lanes {
            std::mem::swap(&mut kx, &mut ky);
        } else if backwards != 0 {
            return None;
        }
        let m = zero.mask_from_bitmask_like(lanes);
        let o = [packet.origin.x, packet.origin.y, packet.origin.z];
        let keep = |x: C| C::select(m, x, zero);
        let one = zero.splat_like(1.0);
        Some(Self {
            perm: [kx, ky, kz],
            origin_perm: Vec3::new(keep(o[kx]), keep(o[ky]), keep(o[kz])),
            shear: Vec3::new(
                keep(dirs[kx] / dirs[kz]),
                keep(dirs[ky] / dirs[kz]),
                keep(one / dirs[kz]),
            ),
        })
    }

    /// [`WatertightPacket::new`] from rays already prepared for the pack kernel: lane `i` is
    /// `prepared[i]` for each bit `i` of `lanes` (lanes without a prepared ray are skipped).
    /// Inlined, so that it runs in the caller's SIMD instruction set (out of line it lost the
    /// caller's target features and cost 10% of a packet traversal of primary rays). Panics
    /// when given more rays than lanes.
    #[inline(always)]
    pub fn from_prepared(prepared: &[Option<PreparedRay>], lanes: u64) -> Option<Self> {
        assert!(
            prepared.len() <= C::WIDTH,
            "{} rays for {} lanes",
            prepared.len(),
            C::WIDTH
        );
        let mut perm = None;
        let (mut o, mut sh) = ([C::splat(0.0).to_array(); 3], [C::splat(0.0).to_array(); 3]);
        let mut l = lanes;
        while l != 0 {
            let i = l.trailing_zeros() as usize;
            l &= l - 1;
            let Some(Some(p)) = prepared.get(i) else {
                continue;
            };
            if *perm.get_or_insert(p.perm()) != p.perm() {
                return None;
            }
            let (org, shear) = (p.origin_perm(), p.shear());
            for a in 0..3 {
                o[a].as_mut()[i] = org[a];
                sh[a].as_mut()[i] = shear[a];
            }
        }
        Some(Self {
            perm: perm.unwrap_or([0, 1, 2]),
            origin_perm: Vec3::new(
                C::from_array(o[0]),
                C::from_array(o[1]),
                C::from_array(o[2]),
            ),
            shear: Vec3::new(
                C::from_array(sh[0]),
                C::from_array(sh[1]),
                C::from_array(sh[2]),
            ),
        })
    }
}

/// The watertight test of `packet`'s active lanes against `tri`, not recorded: the lanes that
/// hit within `[tmin, tmax]`, and their `t`, `u`, `v`. Lane-wise the operations of
/// [`WatertightRay::intersect`] in the same order; the rare lanes with an edge value of exactly
/// `±0.0` (which the scalar kernel recomputes in `f64`) are answered by the scalar kernel itself.
#[inline(always)]
pub fn watertight_packet_hits<C: Float>(
    packet: &RayPacket<C>,
    frame: &WatertightPacket<C>,
    tri: &[Vec3; 3],
) -> (C::Mask, C, C, C) {
    packet_hits(packet, frame, tri)
}

/// [`watertight_packet_hits`] against triangle `j` of `pack`, each coordinate broadcast
/// straight from the pack's memory in the frame's axis order (gathering the corners into
/// vectors first and then picking coordinates by the run-time permutation goes through the
/// stack).
#[inline(always)]
pub fn watertight_packet_hits_in_pack<C: Float, const N: usize>(
    packet: &RayPacket<C>,
    frame: &WatertightPacket<C>,
    pack: &TrianglePack<N>,
    j: usize,
) -> (C::Mask, C, C, C) {
    packet_hits(packet, frame, &(pack, j))
}

/// Where the packet kernel reads a triangle's corners from.
trait Corners {
    /// Coordinate `axis` of corner `k`.
    fn coord(&self, k: usize, axis: usize) -> f32;
    /// All three corners (for the kernel's rare scalar path).
    fn corners(&self) -> [Vec3; 3];
}

impl Corners for [Vec3; 3] {
    #[inline(always)]
    fn coord(&self, k: usize, axis: usize) -> f32 {
        self[k].to_array()[axis]
    }
    #[inline(always)]
    fn corners(&self) -> [Vec3; 3] {
        *self
    }
}

impl<const N: usize> Corners for (&TrianglePack<N>, usize) {
    #[inline(always)]
    fn coord(&self, k: usize, axis: usize) -> f32 {
        let (pack, j) = *self;
        [&pack.v0, &pack.v1, &pack.v2][k][axis][j]
    }
    #[inline(always)]
    fn corners(&self) -> [Vec3; 3] {
        self.0.triangle(self.1)
    }
}

/// The body of [`watertight_packet_hits`] for any corner source.
#[inline(always)]
fn packet_hits<C: Float, T: Corners>(
    packet: &RayPacket<C>,
    frame: &WatertightPacket<C>,
    tri: &T,
) -> (C::Mask, C, C, C) {
    let s = frame.shear;
    let (ax, ay) = sheared_packet(frame, tri, 0);
    let (bx, by) = sheared_packet(frame, tri, 1);
    let (cx, cy) = sheared_packet(frame, tri, 2);
    let u = cx * by - cy * bx;
    let v = ax * cy - ay * cx;
    let w = bx * ay - by * ax;
    let zero = s.x.splat_like(0.0);
    let lo = u.fast_min(v).fast_min(w);
    let hi = u.fast_max(v).fast_max(w);
    let inside = packet.active & (lo.simd_ge(zero) | hi.simd_le(zero));
    if inside.none() {
        return (inside, zero, zero, zero);
    }
    let det = u + v + w;
    let inv_det = det.rcp();
    // The triangle's normal once, in scalar: the same bits as every lane computing it.
    let [c0, c1, c2] = tri.corners();
    let n = splat3(zero, plane_normal(c0, c1, c2));
    let mut t = plane_distance(splat3(zero, c0), n, packet.origin, packet.dir);
    // `tmax = +inf` lowered to `f32::MAX` rejects `t = +inf`, as in the pack kernel.
    let inf = s.x.splat_like(f32::INFINITY);
    let tmax = C::select(
        packet.tmax.simd_eq(inf),
        s.x.splat_like(f32::MAX),
        packet.tmax,
    );
    let mut ok = inside
        & det.abs().simd_gt(zero)
        & t.simd_ge(packet.tmin)
        & t.simd_le(tmax)
        & t.simd_gt(s.x.splat_like(f32::NEG_INFINITY));
    let (mut hu, mut hv) = (clamp01(v * inv_det), clamp01(w * inv_det));
    let zeros = (inside & (lo.simd_eq(zero) | hi.simd_eq(zero))).bitmask();
    if zeros != 0 {
        let mut bits = ok.bitmask() & !zeros;
        let mut lanes = zeros;
        while lanes != 0 {
            let i = lanes.trailing_zeros() as usize;
            lanes &= lanes - 1;
            let lane = |v: Vec3<C>| Vec3::new(v.x.extract(i), v.y.extract(i), v.z.extract(i));
            let ray = Ray::segment(
                lane(packet.origin),
                lane(packet.dir),
                packet.tmin.extract(i),
                packet.tmax.extract(i),
            );
            if let Some(h) = scalar_watertight(&ray, &tri.corners()) {
                bits |= 1 << i;
                t = t.replace(i, h.t);
                hu = hu.replace(i, h.u);
                hv = hv.replace(i, h.v);
            }
        }
        ok = C::Mask::from_bitmask(bits);
    }
    (ok, t, hu, hv)
}

/// Vertex `p` in the packet's sheared frames: the operations of the pack kernel's `sheared`.
/// Plain functions, not closures, here and below: a closure LLVM declines to inline loses the
/// caller's target features.
#[inline(always)]
fn sheared_packet<C: Float, T: Corners>(frame: &WatertightPacket<C>, tri: &T, k: usize) -> (C, C) {
    let (s, o, [kx, ky, kz]) = (frame.shear, frame.origin_perm, frame.perm);
    let az = s.x.splat_like(tri.coord(k, kz)) - o.z;
    let ax = s.x.splat_like(tri.coord(k, kx)) - o.x;
    let ay = s.x.splat_like(tri.coord(k, ky)) - o.y;
    (ax - s.x * az, ay - s.y * az)
}

/// `p` in every lane (`proof` proves the lane type usable, so no CPU check).
#[inline(always)]
fn splat3<C: Float>(proof: C, p: Vec3) -> Vec3<C> {
    Vec3::new(
        proof.splat_like(p.x),
        proof.splat_like(p.y),
        proof.splat_like(p.z),
    )
}

/// `f32::clamp(x, 0.0, 1.0)` per lane, NaN included.
#[inline(always)]
fn clamp01<C: Float>(x: C) -> C {
    let (zero, one) = (x.splat_like(0.0), x.splat_like(1.0));
    let x = C::select(x.simd_lt(zero), zero, x);
    C::select(x.simd_gt(one), one, x)
}

/// The scalar watertight kernel for one ray: the packet kernel's rare path, kept out of line.
#[cold]
#[inline(never)]
fn scalar_watertight(ray: &Ray, tri: &[Vec3; 3]) -> Option<super::TriangleHit> {
    WatertightRay::new(ray).intersect(tri, ray.tmin, ray.tmax)
}

/// The watertight test of [`WatertightRay::intersect`] for every active ray of `packet` (which
/// share `frame`'s permutation) against triangle `tri` (id `prim`); as
/// [`intersect_packet_pluecker`], bit for bit the scalar kernel's hits per lane.
#[inline(always)]
pub fn intersect_packet_watertight<C: Float>(
    packet: &mut RayPacket<C>,
    hits: &mut PacketHits<C>,
    frame: &WatertightPacket<C>,
    tri: &[Vec3; 3],
    prim: u32,
) -> C::Mask {
    let (ok, t, u, v) = watertight_packet_hits(packet, frame, tri);
    if ok.any() {
        record(packet, hits, ok, (t, u, v), prim);
    }
    ok
}

/// The Möller–Trumbore test of [`super::intersect_moller_trumbore`] (not watertight) for every ray of
/// `packet` against `tri`; as [`intersect_packet_pluecker`].
#[inline(always)]
pub fn intersect_packet_moller_trumbore<C: Float>(
    packet: &mut RayPacket<C>,
    hits: &mut PacketHits<C>,
    tri: &[Vec3; 3],
    prim: u32,
) -> C::Mask {
    let s = packet.tmin;
    let splat = |p: Vec3| Vec3::broadcast_like(s, p);
    let d = packet.dir;
    let zero = s.splat_like(0.0);
    let one = s.splat_like(1.0);
    // Lane-wise the operations of `intersect_moller_trumbore`, in the same order.
    let p0 = splat(tri[0]);
    let e1 = splat(tri[1]) - p0;
    let e2 = splat(tri[2]) - p0;
    let p = d.cross(e2);
    let det = e1.dot(p);
    let ok = packet.active & det.abs().simd_gt(zero);
    if ok.none() {
        return ok;
    }
    let inv_det = one / det;
    let sv = packet.origin - p0;
    let u = sv.dot(p) * inv_det;
    let ok = ok & u.simd_ge(zero) & u.simd_le(one);
    let q = sv.cross(e1);
    let v = d.dot(q) * inv_det;
    let ok = ok & v.simd_ge(zero) & (u + v).simd_le(one);
    let t = e2.dot(q) * inv_det;
    let ok = ok & t.simd_ge(packet.tmin) & t.simd_le(packet.tmax);
    if ok.any() {
        record(packet, hits, ok, (t, u, v), prim);
    }
    ok
}

/// The traversal's conservative slab test for every ray of `packet` against box `b`: per lane,
/// the entry distance into `b` when the ray meets it within `[tmin, tmax]`, else `+inf` (and
/// `+inf` for inactive lanes). Lane by lane equal to the single-ray test of the BVH2 traversal:
/// entry plane chosen by the direction's sign, `0·∞` NaNs dropped, distances widened by
/// `2γ(3)` relative.
#[inline(always)]
pub fn intersect_packet_box<C: Float>(packet: &RayPacket<C>, b: &Aabb) -> C {
    let s = packet.tmin;
    let (o, id) = (packet.origin, packet.inv_dir);
    let lo = b.min.to_array();
    let hi = b.max.to_array();
    let axis = |a: usize, o: C, i: C| {
        let neg = i.sign_mask();
        let (l, h) = (s.splat_like(lo[a]), s.splat_like(hi[a]));
        let near = (C::select(neg, h, l) - o) * i;
        let far = (C::select(neg, l, h) - o) * i;
        (near, far)
    };
    let (nx, fx) = axis(0, o.x, id.x);
    let (ny, fy) = axis(1, o.y, id.y);
    let (nz, fz) = axis(2, o.z, id.z);
    // `Lane::max`/`min` drop NaN operands, as `f32::max`/`min` do in the scalar test.
    let near = nx.max(ny).max(nz);
    let far = fx.min(fy).min(fz);
    let one = s.splat_like(1.0);
    let slack = s.splat_like(SLACK);
    let near = (near * (one - slack.copysign(near))).max(packet.tmin);
    let far = (far * (one + slack.copysign(far))).min(packet.tmax);
    let hit = packet.active & near.simd_le(far);
    C::select(hit, near, s.splat_like(f32::INFINITY))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::intersect::TriangleHit;
    use crate::rays::Pcg32;
    use crate::traverse::BoxRay;
    use envoy_math::{F32x4, F32x8, F32x16};

    fn pluecker_reference(ray: &Ray, tri: &[Vec3; 3]) -> Option<TriangleHit> {
        intersect_pluecker(ray.origin, ray.dir, ray.tmin, ray.tmax, tri)
    }

    fn moller_trumbore_reference(ray: &Ray, tri: &[Vec3; 3]) -> Option<TriangleHit> {
        intersect_moller_trumbore(ray.origin, ray.dir, ray.tmin, ray.tmax, tri)
    }

    type Kernel<C> =
        fn(&mut RayPacket<C>, &mut PacketHits<C>, &[Vec3; 3], u32) -> <C as Float>::Mask;
    type Reference = fn(&Ray, &[Vec3; 3]) -> Option<TriangleHit>;

    /// Rays and triangles that exercise every branch: random, degenerate, parallel, through
    /// vertices and edges, NaN and zero directions, clipped ranges, empty boxes.
    fn cases(seed: u64) -> (Vec<Ray>, Vec<[Vec3; 3]>, Vec<Aabb>) {
        let mut rng = Pcg32::new(seed);
        let mut p =
            || Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 4.0 - Vec3::splat(2.0);
        let mut tris: Vec<[Vec3; 3]> = (0..40).map(|_| [p(), p(), p()]).collect();
        let a = p();
        tris.push([a, a, p()]); // zero area
        tris.push([
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ]);
        tris.push([
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ]);
        let mut rays: Vec<Ray> = Vec::new();
        for i in 0..600 {
            let o = p() * 2.0;
            let target = if i % 3 == 0 {
                let t = tris[i % tris.len()];
                if i % 2 == 0 {
                    t[0]
                } else {
                    (t[0] + t[1]) * 0.5
                }
            } else {
                p()
            };
            let mut r = Ray::new(o, target - o);
            match i % 11 {
                1 => r.tmax = 0.5,
                2 => r.tmin = 0.7,
                3 => r.dir.x = 0.0,
                4 => r.dir = Vec3::new(-0.0, 0.0, 1.0),
                5 => r.dir.y = f32::NAN,
                6 => r.dir = Vec3::ZERO,
                7 => r.tmin = -1.0,
                _ => {}
            }
            rays.push(r);
        }
        // Rays in the z = 0 plane (parallel to the two flat triangles) and along their edge.
        rays.push(Ray::new(
            Vec3::new(-1.0, 0.5, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
        ));
        rays.push(Ray::new(
            Vec3::new(-1.0, 2.0, 1.0),
            Vec3::new(1.0, -1.0, -0.5),
        ));
        let mut boxes: Vec<Aabb> = tris
            .iter()
            .map(|t| Aabb::from_points(t.iter().copied()))
            .collect();
        boxes.push(Aabb::EMPTY);
        boxes.push(Aabb::new(Vec3::ZERO, Vec3::new(1.0, 1.0, 0.0))); // flat
        (rays, tris, boxes)
    }

    /// The lanes of `x` as bits, for exact comparisons.
    fn lane_bits<C: Float>(x: C) -> Vec<u32> {
        x.to_array().as_ref().iter().map(|f| f.to_bits()).collect()
    }

    fn check<C: Float>() {
        let lanes = C::WIDTH;
        let (rays, tris, boxes) = cases(lanes as u64);
        let (mut tri_hits, mut wt_hits, mut box_hits, mut box_misses) = (0, 0, 0, 0);
        for chunk in rays.chunks(lanes) {
            let kernels: [(Kernel<C>, Reference); 2] = [
                (intersect_packet_pluecker::<C>, pluecker_reference),
                (
                    intersect_packet_moller_trumbore::<C>,
                    moller_trumbore_reference,
                ),
            ];
            for (kernel, reference) in kernels {
                // Closest hit over all triangles, packet vs one ray at a time.
                let mut packet = RayPacket::<C>::new(chunk);
                let mut hits = PacketHits::<C>::default();
                for (k, tri) in tris.iter().enumerate() {
                    kernel(&mut packet, &mut hits, tri, k as u32);
                }
                let tmax = packet.tmax.to_array();
                let (u, v) = (hits.u.to_array(), hits.v.to_array());
                for (i, ray) in chunk.iter().enumerate() {
                    let mut r = *ray;
                    let mut want = None;
                    if r.is_valid() {
                        for (k, tri) in tris.iter().enumerate() {
                            if let Some(h) = reference(&r, tri) {
                                r.tmax = h.t;
                                want = Some((h, k as u32));
                            }
                        }
                    }
                    let prim = hits.prim.as_ref()[i];
                    match want {
                        None => assert_eq!(prim, u32::MAX, "lane {i}: {ray:?}"),
                        Some((h, k)) => {
                            tri_hits += 1;
                            assert_eq!(prim, k, "lane {i}: {ray:?}");
                            let got = [tmax.as_ref()[i], u.as_ref()[i], v.as_ref()[i]];
                            assert_eq!(
                                got.map(f32::to_bits),
                                [h.t, h.u, h.v].map(f32::to_bits),
                                "lane {i}: {ray:?}"
                            );
                        }
                    }
                }
            }
            // Watertight: the lanes sharing the first valid ray's permutation, as one packet.
            let perm_of = |r: &Ray| PreparedRay::new(r.origin, r.dir, r.tmin).perm();
            if let Some(first) = chunk.iter().find(|r| r.is_valid()) {
                let lanes = chunk
                    .iter()
                    .enumerate()
                    .filter(|(_, r)| r.is_valid() && perm_of(r) == perm_of(first))
                    .fold(0u64, |m, (i, _)| m | 1 << i);
                let mut packet = RayPacket::<C>::new(chunk);
                packet.active = C::Mask::from_bitmask(lanes);
                let frame = WatertightPacket::<C>::new(chunk, lanes).expect("one permutation");
                // The frame made over the packet's lanes at once is the same, bit for bit; and
                // lanes of two permutations give none either way.
                let simd = WatertightPacket::<C>::from_packet(&packet, lanes).expect("one perm");
                let bits = |v: Vec3<C>| [v.x, v.y, v.z].map(lane_bits);
                assert_eq!(simd.perm, frame.perm);
                assert_eq!(bits(simd.origin_perm), bits(frame.origin_perm));
                assert_eq!(bits(simd.shear), bits(frame.shear));
                let valid = chunk
                    .iter()
                    .enumerate()
                    .filter(|(_, r)| r.is_valid())
                    .fold(0u64, |m, (i, _)| m | 1 << i);
                assert_eq!(
                    WatertightPacket::<C>::from_packet(&packet, valid).is_some(),
                    WatertightPacket::<C>::new(chunk, valid).is_some(),
                    "{chunk:?}"
                );
                let mut hits = PacketHits::<C>::default();
                // The same triangles in packs of four, for the kernel that reads packs.
                let ids: Vec<u32> = (0..tris.len() as u32).collect();
                let packs: Vec<TrianglePack<4>> = tris
                    .chunks(4)
                    .zip(ids.chunks(4))
                    .map(|(t, i)| TrianglePack::new(t, i))
                    .collect();
                for (k, tri) in tris.iter().enumerate() {
                    let direct = watertight_packet_hits(&packet, &frame, tri);
                    let in_pack =
                        watertight_packet_hits_in_pack(&packet, &frame, &packs[k / 4], k % 4);
                    assert_eq!(direct.0.bitmask(), in_pack.0.bitmask(), "triangle {k}");
                    let bits = |(_, t, u, v): (C::Mask, C, C, C)| [t, u, v].map(lane_bits);
                    let hit = direct.0.bitmask();
                    for (a, b) in bits(direct).iter().zip(&bits(in_pack)) {
                        for i in 0..C::WIDTH {
                            if hit >> i & 1 == 1 {
                                assert_eq!(a[i], b[i], "triangle {k}, lane {i}");
                            }
                        }
                    }
                    intersect_packet_watertight(&mut packet, &mut hits, &frame, tri, k as u32);
                }
                let (tmax, u, v) = (packet.tmax.to_array(), hits.u.to_array(), hits.v.to_array());
                for (i, ray) in chunk.iter().enumerate() {
                    let mut want = None;
                    if lanes >> i & 1 == 1 {
                        let wr = WatertightRay::new(ray);
                        let mut tmax = ray.tmax;
                        for (k, tri) in tris.iter().enumerate() {
                            if let Some(h) = wr.intersect(tri, ray.tmin, tmax) {
                                tmax = h.t;
                                want = Some((h, k as u32));
                            }
                        }
                    }
                    let prim = hits.prim.as_ref()[i];
                    match want {
                        None => assert_eq!(prim, u32::MAX, "watertight lane {i}: {ray:?}"),
                        Some((h, k)) => {
                            wt_hits += 1;
                            assert_eq!(prim, k, "watertight lane {i}: {ray:?}");
                            let got = [tmax.as_ref()[i], u.as_ref()[i], v.as_ref()[i]];
                            assert_eq!(
                                got.map(f32::to_bits),
                                [h.t, h.u, h.v].map(f32::to_bits),
                                "watertight lane {i}: {ray:?}"
                            );
                        }
                    }
                }
            }
            // Boxes: the packet's entry distances equal the single-ray test's, bit for bit.
            let packet = RayPacket::<C>::new(chunk);
            for b in &boxes {
                let got = intersect_packet_box(&packet, b).to_array();
                for (i, ray) in chunk.iter().enumerate() {
                    let want = if ray.is_valid() {
                        BoxRay::new(ray).entry(b, ray.tmin, ray.tmax)
                    } else {
                        f32::INFINITY
                    };
                    assert_eq!(
                        got.as_ref()[i].to_bits(),
                        want.to_bits(),
                        "lane {i}: {ray:?} vs {b:?}"
                    );
                    if want.is_finite() {
                        box_hits += 1;
                    } else {
                        box_misses += 1;
                    }
                }
            }
        }
        // The cases reach both outcomes of every test.
        assert!(
            tri_hits > 100 && wt_hits > 20 && box_hits > 1000 && box_misses > 1000,
            "{tri_hits} {wt_hits} {box_hits} {box_misses}"
        );
    }

    #[test]
    fn packets_match_single_rays_on_every_width_and_isa() {
        check::<f32>();
        check::<F32x4>();
        check::<F32x8>();
        check::<F32x16>();
        #[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
        {
            use envoy_math::x86;
            check::<x86::F32x4Sse>();
            if x86::has_avx2() {
                check::<x86::F32x8Avx>();
            }
            if x86::has_avx512() {
                check::<x86::F32x16Avx512>();
            }
        }
    }

    #[test]
    fn inactive_lanes_never_hit() {
        let tri = [
            Vec3::new(-1.0, -1.0, 1.0),
            Vec3::new(1.0, -1.0, 1.0),
            Vec3::new(0.0, 1.0, 1.0),
        ];
        let good = Ray::new(Vec3::ZERO, Vec3::new(0.0, 0.0, 1.0));
        let rays = [good, Ray::new(Vec3::ZERO, Vec3::ZERO), good];
        let mut p = RayPacket::<F32x8>::new(&rays);
        let mut h = PacketHits::default();
        let hit = intersect_packet_pluecker(&mut p, &mut h, &tri, 7);
        assert_eq!(hit.bitmask(), 0b101);
        assert_eq!(&h.prim.as_ref()[..4], &[7, u32::MAX, 7, u32::MAX]);
        let d =
            intersect_packet_box(&p, &Aabb::new(Vec3::splat(-1.0), Vec3::splat(2.0))).to_array();
        assert_eq!(d.as_ref()[1], f32::INFINITY);
        assert_eq!(d.as_ref()[5], f32::INFINITY);
        assert_eq!(d.as_ref()[0], 0.0);
    }
}
