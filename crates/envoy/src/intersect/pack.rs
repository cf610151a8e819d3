//! Triangle packs: one ray against `N` triangles at once (`N` = 1, 4, 8, 16).
//!
//! A [`TrianglePack<N>`] holds up to `N` triangles in structure-of-arrays form (plain `f32`
//! arrays). The kernels — [`Watertight`], [`Pluecker`] and [`MollerTrumbore`], all
//! [`PackKernel`]s — load a pack into any [`Float`] lane type `C` of width `N` (`f32`, the
//! portable [`F32x4`], [`F32x8`], [`F32x16`], or the native `envoy_math::x86` types) and
//! perform, lane by lane, *exactly* the floating-point operations of their scalar twins
//! [`WatertightRay::intersect`], [`intersect_pluecker`] and [`intersect_moller_trumbore`] (no
//! FMA, no approximate reciprocal, same association order). Their hits, misses, `t`, `u` and
//! `v` are therefore bit-identical to running the scalar kernel over the pack's triangles in
//! order while shrinking `tmax` to each hit (so ties in `t` go to the later triangle, as in the
//! scalar leaf loop), on every width and every [`Isa`]. [`Watertight`] is the one to use in BVH
//! leaves: it is the kernel the scalar traversal and the brute-force oracle use.
//!
//! # Calling them
//!
//! * From scalar code, with run-time dispatch: [`intersect_packs`] takes an [`AvailableIsa`]
//!   (obtained once, e.g. `AvailableIsa::from_env()`), a kernel type and a slice of packs, and
//!   returns the nearest hit. Each call is one predictable `match` plus a call into a
//!   `#[target_feature]` function; this is the drop-in replacement for a leaf's scalar loop.
//! * In a traversal, where one ray meets many leaves: prepare the ray once
//!   ([`PreparedRay::new`]: the watertight axis permutation, shear and their divisions) and
//!   call [`intersect_packs_prepared`] per leaf; each call then only broadcasts it.
//! * From code that is itself compiled per ISA (a whole traversal monomorphised inside a
//!   `#[target_feature]` function): build a [`PackRay`] once and call [`PackKernel::intersect`]
//!   directly; it is `#[inline(always)]` and inherits the caller's target features.
//!
//! Padding lanes (a pack holding fewer than `N` triangles) have NaN vertices, so they never
//! hit.

use super::WatertightRay;
use super::triangle::{intersect_moller_trumbore, intersect_pluecker};
use super::watertight::plane_t;
use crate::Ray;
#[cfg(all(
    any(target_arch = "x86", target_arch = "x86_64"),
    target_feature = "sse2"
))]
use envoy_math::Isa;
use envoy_math::{AvailableIsa, F32x4, F32x8, F32x16, Float, Mask, Vec3};

/// Up to `N` triangles, structure-of-arrays: `v0[c][i]` is coordinate `c` (x, y, z) of
/// triangle `i`'s first vertex, `prim[i]` its id. Plain arrays, so one pack can be computed on by
/// any lane type of width `N` (portable or native, see [`PackDispatch`]).
///
/// Padding lanes hold NaN vertices. Every kernel rejects NaN triangles by construction
/// (watertight: all-NaN edge values fail the min/max sign test; Plücker: NaN edge values make
/// `eps` NaN, failing both sign tests; Möller–Trumbore: a NaN determinant fails `|det| > 0`), so
/// padding never hits and costs no mask operation.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(64))]
pub struct TrianglePack<const N: usize> {
    /// First vertices, per coordinate.
    pub v0: [[f32; N]; 3],
    /// Second vertices, per coordinate.
    pub v1: [[f32; N]; 3],
    /// Third vertices, per coordinate.
    pub v2: [[f32; N]; 3],
    /// Primitive ids (0 in padding lanes).
    pub prim: [u32; N],
    /// Number of triangles held; lanes `len..N` are padding.
    pub len: u32,
}

/// A one-wide [`TrianglePack`]: the scalar kernels in pack form.
pub type TrianglePack1 = TrianglePack<1>;
/// A four-wide [`TrianglePack`] (SSE-sized).
pub type TrianglePack4 = TrianglePack<4>;
/// An eight-wide [`TrianglePack`] (AVX2-sized).
pub type TrianglePack8 = TrianglePack<8>;
/// A sixteen-wide [`TrianglePack`] (AVX-512-sized).
pub type TrianglePack16 = TrianglePack<16>;

impl<const N: usize> TrianglePack<N> {
    /// Number of triangles a pack holds.
    pub const WIDTH: usize = N;

    /// A pack of `tris` with ids `ids` (equal lengths, at most `N`; panics otherwise).
    /// Lanes past `tris.len()` are padding.
    #[inline]
    pub fn new(tris: &[[Vec3; 3]], ids: &[u32]) -> Self {
        assert!(
            tris.len() <= N && tris.len() == ids.len(),
            "a pack of width {N} got {} triangles and {} ids",
            tris.len(),
            ids.len()
        );
        let mut pack = Self::padding();
        for (lane, (&tri, &id)) in tris.iter().zip(ids).enumerate() {
            pack.set_lane(lane, tri, id);
        }
        pack
    }

    /// Writes into `slot` the pack of the triangles `ids`, each fetched by `triangle`; the
    /// first `u32::MAX` id ends the list (the lanes from there on are padding).
    /// [`TrianglePack::new`] without the staging copy of the triangles, straight into place:
    /// the wide layouts write every pack of a build through it (a pack built in a local and
    /// then stored would be copied once more, 192 bytes for `N = 4`).
    #[inline(always)]
    pub(crate) fn gather_into<'a>(
        slot: &'a mut std::mem::MaybeUninit<Self>,
        ids: &[u32; N],
        triangle: impl FnMut(u32) -> [Vec3; 3],
    ) -> &'a mut Self {
        let pack = slot.write(Self::padding());
        pack.fill(ids, triangle);
        pack
    }

    /// Sets the lanes of `ids` (up to the first `u32::MAX`) in a pack of padding.
    #[inline(always)]
    fn fill(&mut self, ids: &[u32; N], mut triangle: impl FnMut(u32) -> [Vec3; 3]) {
        for (lane, &id) in ids.iter().enumerate() {
            if id == u32::MAX {
                break;
            }
            self.set_lane(lane, triangle(id), id);
        }
    }

    /// A pack of padding lanes only.
    #[inline(always)]
    fn padding() -> Self {
        Self {
            v0: [[f32::NAN; N]; 3],
            v1: [[f32::NAN; N]; 3],
            v2: [[f32::NAN; N]; 3],
            prim: [0; N],
            len: 0,
        }
    }

    /// Puts triangle `tri` with id `id` in `lane`, the first lane past the held ones.
    #[inline(always)]
    fn set_lane(&mut self, lane: usize, tri: [Vec3; 3], id: u32) {
        for (dst, v) in [
            (&mut self.v0, tri[0]),
            (&mut self.v1, tri[1]),
            (&mut self.v2, tri[2]),
        ] {
            dst[0][lane] = v.x;
            dst[1][lane] = v.y;
            dst[2][lane] = v.z;
        }
        self.prim[lane] = id;
        self.len = lane as u32 + 1;
    }

    /// Number of triangles held (the rest are padding).
    #[inline]
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// True when the pack holds no triangle.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Triangle `i`'s vertices (NaN for a padding lane; panics when `i >= N`).
    #[inline]
    pub fn triangle(&self, i: usize) -> [Vec3; 3] {
        let v = |p: &[[f32; N]; 3]| Vec3::new(p[0][i], p[1][i], p[2][i]);
        [v(&self.v0), v(&self.v1), v(&self.v2)]
    }

    /// The three vertices, loaded into lane type `C`.
    #[inline(always)]
    pub fn load<C: Float<Array = [f32; N]>>(&self) -> [Vec3<C>; 3] {
        let v = |p: &[[f32; N]; 3]| {
            Vec3::new(
                C::load_array(&p[0]),
                C::load_array(&p[1]),
                C::load_array(&p[2]),
            )
        };
        [v(&self.v0), v(&self.v1), v(&self.v2)]
    }
}

/// Packs `tris` in order, `N` at a time (the last pack padded); triangle `k` gets id `k`.
pub fn build_packs<const N: usize>(tris: &[[Vec3; 3]]) -> Vec<TrianglePack<N>> {
    let ids: Vec<u32> = (0..tris.len() as u32).collect();
    build_packs_with_ids(tris, &ids)
}

/// Packs `tris` in order, `N` at a time (the last pack padded), with ids `ids` (same length
/// as `tris`; panics otherwise).
pub fn build_packs_with_ids<const N: usize>(
    tris: &[[Vec3; 3]],
    ids: &[u32],
) -> Vec<TrianglePack<N>> {
    assert_eq!(tris.len(), ids.len(), "one id per triangle");
    assert!(N > 0, "packs are at least one wide");
    tris.chunks(N)
        .zip(ids.chunks(N))
        .map(|(t, i)| TrianglePack::new(t, i))
        .collect()
}

/// A ray prepared once, in scalar code, for every pack kernel and every [`Isa`]: origin,
/// direction, `tmin`, and the [`Watertight`] kernel's per-ray constants — the axis
/// permutation `[kx, ky, kz]` and the shear `(sx, sy, sz)`, computed exactly as
/// [`WatertightRay::new`] computes them (same axis choice, same `dir[kz] < 0` swap, same
/// divisions).
///
/// Plain `f32`s, so one value serves every lane type: prepare it once per ray (before the BVH
/// traversal) and pass it to [`intersect_packs_prepared`] at every leaf; each call only
/// broadcasts it ([`PackRay::from_prepared`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PreparedRay {
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    perm: [usize; 3],
    origin_perm: [f32; 3],
    shear: [f32; 3],
}

impl PreparedRay {
    /// The ray `origin + t·dir`, `t ≥ tmin` (`tmax` is given per call). Any input is accepted;
    /// NaN or zero directions make every kernel miss, as their scalar twins do.
    #[inline(always)]
    pub fn new(origin: Vec3, dir: Vec3, tmin: f32) -> Self {
        // Exactly `WatertightRay::new`.
        let d = dir.abs();
        let kz = if d.x >= d.y && d.x >= d.z {
            0
        } else if d.y >= d.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        let da = dir.to_array();
        // Keep the winding of the permuted frame when the main axis points backwards.
        if da[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        let o = origin.to_array();
        Self {
            origin,
            dir,
            tmin,
            perm: [kx, ky, kz],
            origin_perm: [o[kx], o[ky], o[kz]],
            shear: [da[kx] / da[kz], da[ky] / da[kz], 1.0 / da[kz]],
        }
    }

    /// The origin.
    #[inline(always)]
    pub fn origin(&self) -> Vec3 {
        self.origin
    }

    /// The direction.
    #[inline(always)]
    pub fn dir(&self) -> Vec3 {
        self.dir
    }

    /// The smallest accepted `t`.
    #[inline(always)]
    pub fn tmin(&self) -> f32 {
        self.tmin
    }

    /// The watertight axis permutation `[kx, ky, kz]`: `kz` is the direction's largest
    /// component, `kx`/`ky` swapped when `dir[kz] < 0`.
    #[inline(always)]
    pub fn perm(&self) -> [usize; 3] {
        self.perm
    }

    /// The origin in the permuted axes, `[o[kx], o[ky], o[kz]]`.
    #[inline(always)]
    pub fn origin_perm(&self) -> [f32; 3] {
        self.origin_perm
    }

    /// The watertight shear `[sx, sy, sz] = [d[kx]/d[kz], d[ky]/d[kz], 1/d[kz]]`. The kernels
    /// read only `sx` and `sy`: since `t` is taken from the triangle's plane, `sz` is kept for
    /// callers of this accessor alone.
    #[inline(always)]
    pub fn shear(&self) -> [f32; 3] {
        self.shear
    }
}

/// A ray prepared for pack tests, in every lane of `C`: origin, direction and `tmin` (what
/// [`Pluecker`] and [`MollerTrumbore`] read) and the [`Watertight`] constants of its
/// [`PreparedRay`]. Built inside the per-ISA code; kernels that do not read a field let the
/// compiler drop its computation.
#[derive(Clone, Copy, Debug)]
pub struct PackRay<C: Float> {
    /// The origin in every lane.
    pub origin: Vec3<C>,
    /// The direction in every lane.
    pub dir: Vec3<C>,
    /// `tmin` in every lane.
    pub tmin: C,
    /// The origin in the watertight permuted axes, `(o[kx], o[ky], o[kz])`, in every lane.
    pub origin_perm: Vec3<C>,
    /// The watertight shear `(sx, sy, sz)` in every lane (see [`PreparedRay::shear`]).
    pub shear: Vec3<C>,
    /// The watertight axis permutation `[kx, ky, kz]` (see [`PreparedRay::perm`]): which of a
    /// pack's component rows the kernel loads.
    pub perm: [usize; 3],
}

impl<C: Float> PackRay<C> {
    /// The ray `origin + t·dir`, `t ≥ tmin`, in every lane (`tmax` is given per test).
    #[inline(always)]
    pub fn new(origin: Vec3, dir: Vec3, tmin: f32) -> Self {
        Self::from_prepared(&PreparedRay::new(origin, dir, tmin))
    }

    /// `ray` broadcast to every lane.
    #[inline(always)]
    pub fn from_prepared(ray: &PreparedRay) -> Self {
        // One checked constructor; the other broadcasts reuse its proof (`splat_like`), so a
        // native type's CPU check runs once per ray, not thirteen times.
        let tmin = C::splat(ray.tmin);
        Self {
            origin: Vec3::broadcast_like(tmin, ray.origin),
            dir: Vec3::broadcast_like(tmin, ray.dir),
            tmin,
            origin_perm: Vec3::broadcast_like(tmin, ray.origin_perm.into()),
            shear: Vec3::broadcast_like(tmin, ray.shear.into()),
            perm: ray.perm,
        }
    }
}

/// The nearest hit in a pack (or a slice of packs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PackHit {
    /// Distance along the ray.
    pub t: f32,
    /// Weight of the second vertex.
    pub u: f32,
    /// Weight of the third vertex.
    pub v: f32,
    /// The hit triangle's id (`TrianglePack::prim` of its lane).
    pub prim: u32,
    /// The hit triangle's lane in its pack.
    pub lane: u32,
}

/// A 1-ray × N-triangle intersection kernel, generic over the lane type `C` it computes in.
pub trait PackKernel {
    /// The kernel's name, for reports.
    const NAME: &'static str;

    /// The nearest hit of the ray with the pack's triangles at `t` in `[ray.tmin, tmax]` (ties
    /// to the highest lane), exactly as the kernel's scalar twin run lane by lane with `tmax`
    /// shrinking to each hit. `#[inline(always)]`: it takes the caller's target features.
    fn intersect<C: Float<Array = [f32; N]>, const N: usize>(
        ray: &PackRay<C>,
        pack: &TrianglePack<N>,
        tmax: f32,
    ) -> Option<PackHit>;

    /// The scalar twin (the reference the pack kernel matches), on one triangle.
    fn scalar(
        origin: Vec3,
        dir: Vec3,
        tmin: f32,
        tmax: f32,
        tri: &[Vec3; 3],
    ) -> Option<super::TriangleHit>;
}

/// The watertight Plücker kernel of [`intersect_pluecker`], over packs.
#[derive(Clone, Copy, Debug, Default)]
pub struct Pluecker;

/// The Möller–Trumbore kernel of [`intersect_moller_trumbore`], over packs (not watertight).
#[derive(Clone, Copy, Debug, Default)]
pub struct MollerTrumbore;

/// The watertight kernel of [`WatertightRay::intersect`] (Woop, Benthin & Wald 2013), over
/// packs: the kernel for BVH leaves, bit-identical to the scalar kernel that traversal and the
/// brute-force oracle use.
///
/// Per ray, the axis permutation `(kx, ky, kz)` and the shear `(sx, sy, sz)` are scalars
/// ([`PreparedRay`]): the kernel loads the pack's component arrays `v*[kx]`, `v*[ky]`,
/// `v*[kz]` (a choice of rows, no gather) and broadcasts the shear. Per pack then: 9
/// subtractions (vertex − origin), 6 multiply-subtracts for the shear, three 2D cross products
/// for the edge functions `u, v, w`, a min/max sign test, and — only when some lane is inside
/// — the determinant and `t`, the distance to each triangle's plane, `(v0 − o)·n / (d·n)`
/// (two edges, their cross product, two dot products and one division), then one scalar
/// division for the winning lane's barycentrics. No FMA, no approximate reciprocal, the
/// scalar kernel's association order throughout.
///
/// The scalar kernel recomputes an edge function in `f64` where its `f32` value is exactly
/// `±0.0`. Here that is the rare path: when a lane that passed the sign test has a zero edge
/// (its min or max edge value is `0`), those lanes' edges are recomputed by scalar code (the
/// same `f32` transform, then the `f64` product difference) and the sign test is redone. The
/// hot path stays pure SIMD.
///
/// Ties in `t` go to the highest lane, and across packs to the later pack (a hit at exactly
/// `tmax` is accepted): the scalar leaf loop's rule, in which the later triangle wins.
#[derive(Clone, Copy, Debug, Default)]
pub struct Watertight;

/// Picks the nearest lane of `ok` by `t` (ties to the highest lane); `ok` must be non-empty
/// and `t` non-NaN in it.
#[inline(always)]
fn nearest<C: Float>(ok: C::Mask, t: C) -> usize {
    let bits = ok.bitmask();
    if bits & bits.wrapping_sub(1) == 0 {
        // One lane: the usual case, no reduction.
        return bits.trailing_zeros() as usize;
    }
    let tm = C::select(ok, t, C::splat(f32::INFINITY));
    let best = tm.reduce_min();
    let lanes = (tm.simd_eq(C::splat(best)) & ok).bitmask();
    63 - lanes.leading_zeros() as usize
}

impl PackKernel for Pluecker {
    const NAME: &'static str = "pluecker";

    #[inline(always)]
    fn intersect<C: Float<Array = [f32; N]>, const N: usize>(
        ray: &PackRay<C>,
        pack: &TrianglePack<N>,
        tmax: f32,
    ) -> Option<PackHit> {
        let [p0, p1, p2] = pack.load::<C>();
        // Lane-wise the operations of `intersect_pluecker`, in the same order.
        let d = ray.dir;
        let v0 = p0 - ray.origin;
        let v1 = p1 - ray.origin;
        let v2 = p2 - ray.origin;
        let e0 = v2 - v0;
        let e1 = v0 - v1;
        let e2 = v1 - v2;
        let u = e0.cross(v2 + v0).dot(d);
        let v = e1.cross(v0 + v1).dot(d);
        let w = e2.cross(v1 + v2).dot(d);
        let uvw = u + v + w;
        let eps = C::splat(f32::EPSILON) * uvw.abs();
        // `fast_min` differs from the scalar's NaN-ignoring `min` only where u, v or w is NaN;
        // then `uvw` and `eps` are NaN and both comparisons fail either way.
        let lo = u.fast_min(v).fast_min(w);
        let hi = u.fast_max(v).fast_max(w);
        let inside = lo.simd_ge(-eps) | hi.simd_le(eps);
        if inside.none() {
            return None;
        }
        let ng = e2.cross(e1);
        let den = ng.dot(d);
        let zero = C::splat(0.0);
        let t = v0.dot(ng) / den;
        let ok = inside
            & den.simd_ne(zero)
            & uvw.simd_ne(zero)
            & t.simd_ge(ray.tmin)
            & t.simd_le(C::splat(tmax));
        if ok.none() {
            return None;
        }
        let lane = nearest(ok, t);
        let inv = 1.0 / uvw.extract(lane);
        Some(PackHit {
            t: t.extract(lane),
            u: (u.extract(lane) * inv).clamp(0.0, 1.0),
            v: (v.extract(lane) * inv).clamp(0.0, 1.0),
            prim: pack.prim[lane],
            lane: lane as u32,
        })
    }

    #[inline(always)]
    fn scalar(
        origin: Vec3,
        dir: Vec3,
        tmin: f32,
        tmax: f32,
        tri: &[Vec3; 3],
    ) -> Option<super::TriangleHit> {
        intersect_pluecker(origin, dir, tmin, tmax, tri)
    }
}

impl PackKernel for MollerTrumbore {
    const NAME: &'static str = "moller-trumbore";

    #[inline(always)]
    fn intersect<C: Float<Array = [f32; N]>, const N: usize>(
        ray: &PackRay<C>,
        pack: &TrianglePack<N>,
        tmax: f32,
    ) -> Option<PackHit> {
        let [p0, p1, p2] = pack.load::<C>();
        // Lane-wise the operations of `intersect_moller_trumbore`, in the same order.
        let d = ray.dir;
        let zero = C::splat(0.0);
        let one = C::splat(1.0);
        let e1 = p1 - p0;
        let e2 = p2 - p0;
        let p = d.cross(e2);
        let det = e1.dot(p);
        // `det != 0 && !det.is_nan()`, as one compare.
        let ok = det.abs().simd_gt(zero);
        let inv_det = det.rcp();
        let s = ray.origin - p0;
        let u = s.dot(p) * inv_det;
        let ok = ok & u.simd_ge(zero) & u.simd_le(one);
        if ok.none() {
            return None;
        }
        let q = s.cross(e1);
        let v = d.dot(q) * inv_det;
        let t = e2.dot(q) * inv_det;
        let ok = ok
            & v.simd_ge(zero)
            & (u + v).simd_le(one)
            & t.simd_ge(ray.tmin)
            & t.simd_le(C::splat(tmax));
        if ok.none() {
            return None;
        }
        let lane = nearest(ok, t);
        Some(PackHit {
            t: t.extract(lane),
            u: u.extract(lane),
            v: v.extract(lane),
            prim: pack.prim[lane],
            lane: lane as u32,
        })
    }

    #[inline(always)]
    fn scalar(
        origin: Vec3,
        dir: Vec3,
        tmin: f32,
        tmax: f32,
        tri: &[Vec3; 3],
    ) -> Option<super::TriangleHit> {
        intersect_moller_trumbore(origin, dir, tmin, tmax, tri)
    }
}

impl PackKernel for Watertight {
    const NAME: &'static str = "watertight";

    #[inline(always)]
    fn intersect<C: Float<Array = [f32; N]>, const N: usize>(
        ray: &PackRay<C>,
        pack: &TrianglePack<N>,
        tmax: f32,
    ) -> Option<PackHit> {
        // Lane-wise the operations of `WatertightRay::intersect`, in the same order.
        let (k, o, s) = (ray.perm, ray.origin_perm, ray.shear);
        let (ax, ay) = sheared(&pack.v0, k, o, s);
        let (bx, by) = sheared(&pack.v1, k, o, s);
        let (cx, cy) = sheared(&pack.v2, k, o, s);
        let mut u = cx * by - cy * bx; // opposite v0 (weight of v0)
        let mut v = ax * cy - ay * cx; // opposite v1 (weight of v1)
        let mut w = bx * ay - by * ax; // opposite v2 (weight of v2)
        // Constants from an existing value: no CPU check in the loop (`Float::splat_like`).
        let zero = s.x.splat_like(0.0);
        // The scalar rejects `any < 0 && any > 0`. With min/max that is `lo < 0 && hi > 0`
        // wherever u, v, w are not NaN; a lane with a NaN edge value has a NaN determinant and
        // misses either way (and padding lanes, all NaN, fail `inside` already).
        let mut lo = u.fast_min(v).fast_min(w);
        let mut hi = u.fast_max(v).fast_max(w);
        let mut inside = lo.simd_ge(zero) | hi.simd_le(zero);
        if inside.none() {
            return None;
        }
        // A lane that passed has a zero edge iff its min or max is zero (a rejected lane has
        // lo < 0 < hi, and recomputing a zero edge cannot let it pass).
        let zeros = (lo.simd_eq(zero) | hi.simd_eq(zero)).bitmask();
        if zeros != 0 {
            let mut uvw = [u.to_array(), v.to_array(), w.to_array()];
            let scalar = |v: Vec3<C>| [v.x.extract(0), v.y.extract(0), v.z.extract(0)];
            // The permutation as bytes: passed in a register, not stored on every pack.
            let k8 = k.map(|i| i as u8);
            exact_zero_edges(pack, k8, scalar(o), scalar(s), zeros, &mut uvw);
            u = C::from_array(uvw[0]);
            v = C::from_array(uvw[1]);
            w = C::from_array(uvw[2]);
            lo = u.fast_min(v).fast_min(w);
            hi = u.fast_max(v).fast_max(w);
            inside = lo.simd_ge(zero) | hi.simd_le(zero);
        }
        let det = u + v + w;
        let [p0, p1, p2] = pack.load::<C>();
        let t = plane_t(p0, p1, p2, ray.origin, ray.dir);
        // The scalar misses where `det` is 0 or NaN, or `t` is outside `[tmin, tmax]` or not
        // finite; `tmax = +inf` is lowered to `f32::MAX` to reject `t = +inf`.
        let tmax_finite = if tmax == f32::INFINITY {
            f32::MAX
        } else {
            tmax
        };
        let ok = inside
            & det.abs().simd_gt(zero)
            & t.simd_ge(ray.tmin)
            & t.simd_le(s.x.splat_like(tmax_finite))
            & t.simd_gt(s.x.splat_like(f32::NEG_INFINITY));
        if ok.none() {
            return None;
        }
        let lane = nearest(ok, t);
        // Only the winning lane's barycentrics are needed: one scalar division (the same bits
        // as dividing every lane), not a vector one per test.
        let inv = 1.0 / det.extract(lane);
        Some(PackHit {
            t: t.extract(lane),
            u: (v.extract(lane) * inv).clamp(0.0, 1.0),
            v: (w.extract(lane) * inv).clamp(0.0, 1.0),
            prim: pack.prim[lane],
            lane: lane as u32,
        })
    }

    #[inline(always)]
    fn scalar(
        origin: Vec3,
        dir: Vec3,
        tmin: f32,
        tmax: f32,
        tri: &[Vec3; 3],
    ) -> Option<super::TriangleHit> {
        WatertightRay::new(&Ray::segment(origin, dir, tmin, tmax)).intersect(tri, tmin, tmax)
    }
}

/// A pack's vertices `p` (one of `v0`/`v1`/`v2`) in the watertight frame: `(x, y)` across the
/// ray and the unscaled `z` along it, from the component rows `[kx, ky, kz]` (a choice of
/// rows, no gather), the permuted origin `o` and the shear `s`. A plain function, not a
/// closure, so that it always inlines into the caller's `#[target_feature]` code.
#[inline(always)]
fn sheared<C: Float<Array = [f32; N]>, const N: usize>(
    p: &[[f32; N]; 3],
    [kx, ky, kz]: [usize; 3],
    o: Vec3<C>,
    s: Vec3<C>,
) -> (C, C) {
    // `load_array_like`: the shear proves the lane type usable, so no CPU check per load.
    let az = s.x.load_array_like(&p[kz]) - o.z;
    let ax = s.x.load_array_like(&p[kx]) - o.x;
    let ay = s.x.load_array_like(&p[ky]) - o.y;
    (ax - s.x * az, ay - s.y * az)
}

#[cfg(test)]
thread_local! {
    /// Edge values recomputed in `f64` by [`exact_zero_edges`] on this thread (for tests).
    static EXACT_EDGES: core::cell::Cell<u64> = const { core::cell::Cell::new(0) };
}

/// The watertight kernel's rare path: in the lanes of `lanes`, every edge value of `uvw`
/// (rows `u`, `v`, `w`) that is exactly `±0.0` is recomputed in `f64` from the lane's
/// transformed vertices, as `WatertightRay::intersect` does. Scalar code, kept out of line;
/// `perm`, `o` and `s` are the ray's permutation, permuted origin and shear.
#[cold]
#[inline(never)]
fn exact_zero_edges<const N: usize>(
    pack: &TrianglePack<N>,
    perm: [u8; 3],
    o: [f32; 3],
    s: [f32; 3],
    mut lanes: u64,
    uvw: &mut [[f32; N]; 3],
) {
    let [kx, ky, kz] = perm.map(usize::from);
    // Lane `i` of `p` across the ray: the operations of `sheared` (and `WatertightRay`).
    let xy = |p: &[[f32; N]; 3], i: usize| {
        let az = p[kz][i] - o[2];
        [(p[kx][i] - o[0]) - s[0] * az, (p[ky][i] - o[1]) - s[1] * az]
    };
    while lanes != 0 {
        let i = lanes.trailing_zeros() as usize;
        lanes &= lanes - 1;
        let (a, b, c) = (xy(&pack.v0, i), xy(&pack.v1, i), xy(&pack.v2, i));
        for (e, p, q) in [(0, b, c), (1, c, a), (2, a, b)] {
            if uvw[e][i] == 0.0 {
                uvw[e][i] = (q[0] as f64 * p[1] as f64 - q[1] as f64 * p[0] as f64) as f32;
                #[cfg(test)]
                EXACT_EDGES.with(|n| n.set(n.get() + 1));
            }
        }
    }
}

/// How a dispatch entry point receives its ray: raw `(origin, dir, tmin)`, prepared inside the
/// per-ISA code (so constants a kernel does not read are never computed), or a
/// [`PreparedRay`] made once per ray by the caller.
trait RaySource: Copy {
    /// The ray in every lane of `C`.
    fn pack_ray<C: Float>(self) -> PackRay<C>;
}

impl RaySource for (Vec3, Vec3, f32) {
    #[inline(always)]
    fn pack_ray<C: Float>(self) -> PackRay<C> {
        PackRay::new(self.0, self.1, self.2)
    }
}

impl RaySource for &PreparedRay {
    #[inline(always)]
    fn pack_ray<C: Float>(self) -> PackRay<C> {
        PackRay::from_prepared(self)
    }
}

/// The leaf loop shared by every entry point: `K` over `packs`, `tmax` shrinking to each hit.
#[inline(always)]
fn intersect_packs_with<K: PackKernel, R: RaySource, C: Float<Array = [f32; N]>, const N: usize>(
    ray: R,
    mut tmax: f32,
    packs: &[TrianglePack<N>],
) -> Option<PackHit> {
    let ray = ray.pack_ray::<C>();
    let mut hit = None;
    for pack in packs {
        if let Some(h) = K::intersect(&ray, pack, tmax) {
            tmax = h.t;
            hit = Some(h);
        }
    }
    hit
}

/// The nearest hit over `packs` in `[tmin, tmax]`, computed in lane type `C`, in the same
/// generic form as the kernels (`#[inline(always)]`: it takes the caller's target features).
/// Later packs win ties.
#[inline(always)]
pub fn intersect_packs_generic<K: PackKernel, C: Float<Array = [f32; N]>, const N: usize>(
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    tmax: f32,
    packs: &[TrianglePack<N>],
) -> Option<PackHit> {
    intersect_packs_with::<K, _, C, N>((origin, dir, tmin), tmax, packs)
}

/// [`intersect_packs_generic`] for a ray prepared once by the caller ([`PreparedRay`]).
#[inline(always)]
pub fn intersect_packs_prepared_generic<
    K: PackKernel,
    C: Float<Array = [f32; N]>,
    const N: usize,
>(
    ray: &PreparedRay,
    tmax: f32,
    packs: &[TrianglePack<N>],
) -> Option<PackHit> {
    intersect_packs_with::<K, _, C, N>(ray, tmax, packs)
}

/// The pack widths with run-time dispatch: which lane type computes a `TrianglePack<N>` under
/// each [`Isa`]. `Scalar` always uses the portable types ([`F32x4`] …, or `f32` for `N = 1`);
/// the x86 levels use the native type of width `N` where the level has one (SSE: 4; AVX2: 4,
/// 8; AVX-512: 4, 8, 16) and the portable type compiled for that level otherwise.
pub trait PackDispatch: Sized {
    /// The nearest hit over `packs` with kernel `K` under `isa`; see [`intersect_packs`].
    fn intersect_slice<K: PackKernel>(
        isa: AvailableIsa,
        origin: Vec3,
        dir: Vec3,
        tmin: f32,
        tmax: f32,
        packs: &[Self],
    ) -> Option<PackHit>;

    /// The nearest hit over `packs` with kernel `K` under `isa`, for a prepared ray; see
    /// [`intersect_packs_prepared`].
    fn intersect_slice_prepared<K: PackKernel>(
        isa: AvailableIsa,
        ray: &PreparedRay,
        tmax: f32,
        packs: &[Self],
    ) -> Option<PackHit>;
}

/// Defines the per-ISA `#[target_feature]` entry points of one width. The feature lists must
/// match what `Isa::is_available` checks for each level.
macro_rules! dispatch_width {
    ($n:literal, $portable:ty, $sse:ty, $avx2:ty, $avx512:ty) => {
        impl TrianglePack<$n> {
            /// The ISA dispatch of both entry points.
            #[inline(always)]
            fn dispatch<K: PackKernel, R: RaySource>(
                isa: AvailableIsa,
                ray: R,
                tmax: f32,
                packs: &[Self],
            ) -> Option<PackHit> {
                #[cfg(all(
                    any(target_arch = "x86", target_arch = "x86_64"),
                    target_feature = "sse2"
                ))]
                {
                    /// # Safety
                    /// The CPU must support SSE4.2.
                    #[target_feature(enable = "sse4.2")]
                    unsafe fn sse42<K: PackKernel, R: RaySource>(
                        ray: R,
                        tmax: f32,
                        packs: &[TrianglePack<$n>],
                    ) -> Option<PackHit> {
                        intersect_packs_with::<K, R, $sse, $n>(ray, tmax, packs)
                    }
                    /// # Safety
                    /// The CPU must support AVX2 and FMA.
                    #[target_feature(enable = "avx2,fma")]
                    unsafe fn avx2<K: PackKernel, R: RaySource>(
                        ray: R,
                        tmax: f32,
                        packs: &[TrianglePack<$n>],
                    ) -> Option<PackHit> {
                        intersect_packs_with::<K, R, $avx2, $n>(ray, tmax, packs)
                    }
                    /// # Safety
                    /// The CPU must support AVX-512 F/BW/DQ/VL, AVX2 and FMA.
                    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                    unsafe fn avx512<K: PackKernel, R: RaySource>(
                        ray: R,
                        tmax: f32,
                        packs: &[TrianglePack<$n>],
                    ) -> Option<PackHit> {
                        intersect_packs_with::<K, R, $avx512, $n>(ray, tmax, packs)
                    }
                    match isa.get() {
                        // SAFETY: an `AvailableIsa` is only made for a level the CPU has.
                        Isa::Sse42 => return unsafe { sse42::<K, R>(ray, tmax, packs) },
                        // SAFETY: as above (AVX2 + FMA detected).
                        Isa::Avx2 => return unsafe { avx2::<K, R>(ray, tmax, packs) },
                        // SAFETY: as above (AVX-512 F/BW/DQ/VL, AVX2, FMA detected).
                        Isa::Avx512 => return unsafe { avx512::<K, R>(ray, tmax, packs) },
                        Isa::Scalar => {}
                    }
                }
                let _ = isa;
                intersect_packs_with::<K, R, $portable, $n>(ray, tmax, packs)
            }
        }

        impl PackDispatch for TrianglePack<$n> {
            #[inline]
            fn intersect_slice<K: PackKernel>(
                isa: AvailableIsa,
                o: Vec3,
                d: Vec3,
                tmin: f32,
                tmax: f32,
                packs: &[Self],
            ) -> Option<PackHit> {
                Self::dispatch::<K, _>(isa, (o, d, tmin), tmax, packs)
            }

            #[inline]
            fn intersect_slice_prepared<K: PackKernel>(
                isa: AvailableIsa,
                ray: &PreparedRay,
                tmax: f32,
                packs: &[Self],
            ) -> Option<PackHit> {
                Self::dispatch::<K, _>(isa, ray, tmax, packs)
            }
        }
    };
}

#[cfg(all(
    any(target_arch = "x86", target_arch = "x86_64"),
    target_feature = "sse2"
))]
use envoy_math::x86::{F32x4Sse, F32x8Avx, F32x16Avx512};

dispatch_width!(1, f32, f32, f32, f32);
dispatch_width!(4, F32x4, F32x4Sse, F32x4Sse, F32x4Sse);
dispatch_width!(8, F32x8, F32x8, F32x8Avx, F32x8Avx);
dispatch_width!(16, F32x16, F32x16, F32x16, F32x16Avx512);

/// The nearest hit of the ray `origin + t·dir`, `t` in `[tmin, tmax]`, over `packs`, with
/// kernel `K`, compiled for `isa`. Bit-identical to the scalar kernel over the packs' triangles
/// in order with `tmax` shrinking to each hit, whatever `isa` and width.
///
/// ```
/// use envoy::intersect::{build_packs, intersect_packs, Pluecker, TrianglePack8};
/// use envoy::Vec3;
/// use envoy_math::AvailableIsa;
///
/// let tris = [[Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0)]];
/// let packs: Vec<TrianglePack8> = build_packs(&tris);
/// let isa = AvailableIsa::from_env(); // once, not per ray
/// let (o, d) = (Vec3::new(0.2, 0.2, -1.0), Vec3::new(0.0, 0.0, 1.0));
/// let hit = intersect_packs::<Pluecker, _>(isa, o, d, 0.0, f32::INFINITY, &packs).unwrap();
/// assert_eq!((hit.prim, hit.t), (0, 1.0));
/// ```
#[inline]
pub fn intersect_packs<K: PackKernel, P: PackDispatch>(
    isa: AvailableIsa,
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    tmax: f32,
    packs: &[P],
) -> Option<PackHit> {
    P::intersect_slice::<K>(isa, origin, dir, tmin, tmax, packs)
}

/// [`intersect_packs`] for a ray prepared once ([`PreparedRay`]): the form for a BVH leaf
/// loop, where the same ray meets many leaves. The per-ray work (the watertight permutation,
/// shear and their divisions) is done once by [`PreparedRay::new`]; each call broadcasts the
/// prepared values, dispatches on `isa` and runs the kernel over the leaf's packs.
///
/// ```
/// use envoy::intersect::{
///     build_packs_with_ids, intersect_packs_prepared, PreparedRay, TrianglePack16, Watertight,
/// };
/// use envoy::Vec3;
/// use envoy_math::AvailableIsa;
///
/// // Build time: one leaf's triangles and their primitive ids, packed 16 at a time.
/// let leaf_tris = [[Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0)]];
/// let leaf_ids = [42];
/// let packs: Vec<TrianglePack16> = build_packs_with_ids(&leaf_tris, &leaf_ids);
///
/// let isa = AvailableIsa::from_env(); // once, not per ray
/// let (o, d) = (Vec3::new(0.2, 0.2, -1.0), Vec3::new(0.0, 0.0, 1.0));
/// let ray = PreparedRay::new(o, d, 0.0); // once per ray
/// let mut tmax = f32::INFINITY;
/// // Per leaf reached by the traversal:
/// if let Some(h) = intersect_packs_prepared::<Watertight, _>(isa, &ray, tmax, &packs) {
///     tmax = h.t; // shrink the ray; (h.prim, h.t, h.u, h.v) is the closest hit so far
///     assert_eq!((h.prim, h.t), (42, 1.0));
/// }
/// assert_eq!(tmax, 1.0);
/// ```
#[inline]
pub fn intersect_packs_prepared<K: PackKernel, P: PackDispatch>(
    isa: AvailableIsa,
    ray: &PreparedRay,
    tmax: f32,
    packs: &[P],
) -> Option<PackHit> {
    P::intersect_slice_prepared::<K>(isa, ray, tmax, packs)
}

/// The reference for the pack kernels: `K`'s scalar kernel over `tris` in order, `tmax`
/// shrinking to each hit; returns the hit and the index of its triangle.
pub fn intersect_scalar_sequence<K: PackKernel>(
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    mut tmax: f32,
    tris: &[[Vec3; 3]],
) -> Option<(super::TriangleHit, usize)> {
    let mut hit = None;
    for (k, tri) in tris.iter().enumerate() {
        if let Some(h) = K::scalar(origin, dir, tmin, tmax, tri) {
            tmax = h.t;
            hit = Some((h, k));
        }
    }
    hit
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gathered_packs_equal_packs_made_from_copies() {
        let tri = |i: u32| {
            let f = i as f32;
            [
                Vec3::new(f, 0.0, 1.0),
                Vec3::new(0.0, f, 2.0),
                Vec3::new(1.0, 2.0, f),
            ]
        };
        for ids in [
            [3, 7, 9, 11],
            [3, 7, u32::MAX, u32::MAX],
            [u32::MAX; 4],
            [5, u32::MAX, 8, 9],
        ] {
            let n = ids.iter().take_while(|&&i| i != u32::MAX).count();
            let tris: Vec<_> = ids[..n].iter().map(|&i| tri(i)).collect();
            // Debug output, since the NaN padding never compares equal.
            let made = format!("{:?}", TrianglePack::<4>::new(&tris, &ids[..n]));
            assert_eq!(
                format!(
                    "{:?}",
                    TrianglePack::<4>::gather_into(&mut std::mem::MaybeUninit::uninit(), &ids, tri)
                ),
                made,
                "{ids:?}"
            );
        }
    }

    fn tri(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> [Vec3; 3] {
        [a.into(), b.into(), c.into()]
    }

    #[test]
    fn padding_never_hits_and_ids_survive() {
        let tris = [
            tri([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
            tri([0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]),
        ];
        let pack = TrianglePack::<8>::new(&tris, &[7, 9]);
        assert_eq!(pack.len(), 2);
        assert_eq!(pack.triangle(1), tris[1]);
        let o = Vec3::new(0.2, 0.2, 2.0);
        let d = Vec3::new(0.0, 0.0, -1.0);
        for isa in AvailableIsa::all() {
            let h = intersect_packs::<Pluecker, _>(isa, o, d, 0.0, f32::INFINITY, &[pack]);
            assert_eq!(h.map(|h| (h.prim, h.t)), Some((9, 1.0)), "{isa}");
            let h = intersect_packs::<MollerTrumbore, _>(isa, o, d, 0.0, f32::INFINITY, &[pack]);
            assert_eq!(h.map(|h| (h.prim, h.t)), Some((9, 1.0)), "{isa}");
            let h = intersect_packs::<Watertight, _>(isa, o, d, 0.0, f32::INFINITY, &[pack]);
            assert_eq!(h.map(|h| (h.prim, h.t)), Some((9, 1.0)), "{isa}");
            let h = intersect_packs::<Watertight, _>(isa, o, d, 0.0, 0.5, &[pack]);
            assert_eq!(h, None);
            // A pack of padding only.
            let empty = TrianglePack::<16>::new(&[], &[]);
            let h = intersect_packs::<Watertight, _>(isa, o, d, 0.0, f32::INFINITY, &[empty]);
            assert_eq!(h, None);
            let h = intersect_packs::<Pluecker, _>(isa, o, d, 0.0, 0.5, &[pack]);
            assert_eq!(h, None);
        }
    }

    #[test]
    fn ties_go_to_the_later_triangle() {
        let t = tri([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        let pack = TrianglePack::<4>::new(&[t, t, t], &[1, 2, 3]);
        let o = Vec3::new(0.2, 0.2, 1.0);
        let d = Vec3::new(0.0, 0.0, -1.0);
        let h = intersect_packs::<Pluecker, _>(AvailableIsa::best(), o, d, 0.0, 9.0, &[pack]);
        assert_eq!(h.unwrap().prim, 3);
        let r = intersect_scalar_sequence::<Pluecker>(o, d, 0.0, 9.0, &[t, t, t]);
        assert_eq!(r.unwrap().1, 2);
        for isa in AvailableIsa::all() {
            let h = intersect_packs::<Watertight, _>(isa, o, d, 0.0, 9.0, &[pack]);
            assert_eq!(h.unwrap().prim, 3, "{isa}");
            // Across packs: the later pack wins a tie, and a hit at exactly `tmax` counts.
            let one = TrianglePack::<4>::new(&[t], &[5]);
            let h = intersect_packs::<Watertight, _>(isa, o, d, 0.0, 1.0, &[pack, one]);
            assert_eq!(h.map(|h| (h.prim, h.t)), Some((5, 1.0)), "{isa}");
        }
        let r = intersect_scalar_sequence::<Watertight>(o, d, 0.0, 9.0, &[t, t, t]);
        assert_eq!(r.unwrap().1, 2);
    }

    mod equivalence {
        use super::super::*;
        use envoy_math::Isa;
        use proptest::prelude::*;

        /// Coordinates that hit the interesting cases: small integers (shared vertices, exact
        /// edges, axis-aligned planes), signed zeros, ordinary floats and non-finite values.
        fn coord() -> impl Strategy<Value = f32> {
            prop_oneof![
                6 => (-3i32..=3).prop_map(|i| i as f32),
                1 => Just(-0.0f32),
                6 => -4.0f32..4.0,
                1 => prop_oneof![
                    Just(f32::NAN),
                    Just(f32::INFINITY),
                    Just(f32::NEG_INFINITY),
                    Just(1e-30f32),
                    Just(3e38f32),
                ],
            ]
        }

        fn vec3() -> impl Strategy<Value = Vec3> {
            (coord(), coord(), coord()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
        }

        /// A triangle, sometimes made degenerate (repeated vertex, collinear, point).
        fn triangle() -> impl Strategy<Value = [Vec3; 3]> {
            (vec3(), vec3(), vec3(), 0u8..8).prop_map(|(a, b, c, kind)| match kind {
                0 => [a, b, a],
                1 => [a, b, a + (b - a) * 2.0],
                2 => [a, a, a],
                _ => [a, b, c],
            })
        }

        /// A ray, sometimes aimed exactly at a vertex or edge midpoint of `tris[0]`, or
        /// parallel to its plane.
        fn ray(t0: [Vec3; 3]) -> impl Strategy<Value = (Vec3, Vec3, f32, f32)> {
            (
                vec3(),
                vec3(),
                0u8..8,
                prop_oneof![Just(0.0f32), Just(-1.0), 0.0f32..3.0, Just(f32::NAN)],
                prop_oneof![
                    3 => Just(f32::INFINITY),
                    1 => 0.0f32..10.0,
                    1 => Just(f32::NAN)
                ],
            )
                .prop_map(move |(o, d, kind, tmin, tmax)| {
                    let d = match kind {
                        0 => t0[0] - o,
                        1 => (t0[0] + t0[1]) * 0.5 - o,
                        2 => t0[1] - t0[0],
                        3 => t0[2] - o,
                        _ => d,
                    };
                    (o, d, tmin, tmax)
                })
        }

        fn scene() -> impl Strategy<Value = (Vec<[Vec3; 3]>, (Vec3, Vec3, f32, f32))> {
            prop::collection::vec(triangle(), 1..40).prop_flat_map(|tris| {
                let r = ray(tris[0]);
                (Just(tris), r)
            })
        }

        /// [`coord`], plus near-integers `i·(1 + k·ε)`: their products round to equal `f32`s
        /// while differing exactly, so edge values come out `0` in `f32` but not in `f64`.
        fn wt_coord() -> impl Strategy<Value = f32> {
            prop_oneof![
                5 => coord(),
                2 => (-2i32..=2, 0u32..4)
                    .prop_map(|(i, k)| i as f32 * (1.0 + k as f32 * f32::EPSILON)),
            ]
        }

        fn wt_vec3() -> impl Strategy<Value = Vec3> {
            (wt_coord(), wt_coord(), wt_coord()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
        }

        /// Directions along or between axes, other components `±0.0`: every choice of `kz`,
        /// ties in `|d|` (resolved by the scalar's order), and negative main axes.
        fn axis_dir() -> impl Strategy<Value = Vec3> {
            (
                0usize..3,
                prop_oneof![Just(1.0f32), Just(-1.0), Just(2.5), Just(-0.5)],
                prop::array::uniform3(any::<bool>()),
                0u8..4,
            )
                .prop_map(|(k, s, neg, ties)| {
                    let z = |n: bool| if n { -0.0f32 } else { 0.0 };
                    let mut d = [z(neg[0]), z(neg[1]), z(neg[2])];
                    d[k] = s;
                    let flip = |n: bool| if n { -s } else { s };
                    match ties {
                        1 => d[(k + 1) % 3] = flip(neg[1]),
                        2 => d[(k + 2) % 3] = flip(neg[2]),
                        3 => {
                            d[(k + 1) % 3] = flip(neg[1]);
                            d[(k + 2) % 3] = flip(neg[2]);
                        }
                        _ => {}
                    }
                    d.into()
                })
        }

        fn wt_triangle() -> impl Strategy<Value = [Vec3; 3]> {
            (wt_vec3(), wt_vec3(), wt_vec3(), 0u8..10).prop_map(|(a, b, c, kind)| match kind {
                0 => [a, b, a],
                1 => [a, b, a + (b - a) * 2.0],
                2 => [a, a, a],
                // Axis-aligned (integer-grid) right triangles: shared edges and vertices.
                3 => [
                    a,
                    a + Vec3::new(1.0, 0.0, 0.0),
                    a + Vec3::new(0.0, 1.0, 0.0),
                ],
                _ => [a, b, c],
            })
        }

        fn wt_ray(t0: [Vec3; 3]) -> impl Strategy<Value = (Vec3, Vec3, f32, f32)> {
            (
                wt_vec3(),
                wt_vec3(),
                axis_dir(),
                0u8..12,
                prop_oneof![
                    Just(0.0f32),
                    Just(-1.0),
                    Just(f32::NEG_INFINITY),
                    0.0f32..3.0,
                    Just(f32::NAN)
                ],
                prop_oneof![
                    3 => Just(f32::INFINITY),
                    1 => 0.0f32..10.0,
                    1 => (0i32..4).prop_map(|i| i as f32),
                    1 => Just(f32::NAN)
                ],
            )
                .prop_map(move |(o, d, ad, kind, tmin, tmax)| {
                    let e = t0[1] - t0[0];
                    match kind {
                        0 => (o, t0[0] - o, tmin, tmax),
                        1 => (o, (t0[0] + t0[1]) * 0.5 - o, tmin, tmax),
                        2 => (o, e, tmin, tmax),
                        3 => (o, t0[2] - o, tmin, tmax),
                        // Along an edge, starting before it.
                        4 => (t0[0] - e, e, tmin, tmax),
                        // Axis-parallel from anywhere.
                        5 => (o, ad, tmin, tmax),
                        // Axis-parallel exactly through a vertex or an edge midpoint.
                        6 => (t0[0] - ad * 2.0, ad, tmin, tmax),
                        7 => ((t0[1] + t0[2]) * 0.5 - ad * 3.0, ad, tmin, tmax),
                        // From an integer grid point at a vertex.
                        8 => {
                            let g = Vec3::new(o.x.round(), o.y.round(), o.z.round());
                            (g, t0[1] - g, tmin, tmax)
                        }
                        _ => (o, d, tmin, tmax),
                    }
                })
        }

        fn wt_scene() -> impl Strategy<Value = (Vec<[Vec3; 3]>, (Vec3, Vec3, f32, f32))> {
            prop::collection::vec(wt_triangle(), 1..40).prop_flat_map(|tris| {
                let r = wt_ray(tris[0]);
                (Just(tris), r)
            })
        }

        type Key = Option<(u32, u32, u32, u32)>;

        fn reference<K: PackKernel>(tris: &[[Vec3; 3]], r: (Vec3, Vec3, f32, f32)) -> Key {
            intersect_scalar_sequence::<K>(r.0, r.1, r.2, r.3, tris)
                .map(|(h, k)| (h.t.to_bits(), h.u.to_bits(), h.v.to_bits(), k as u32))
        }

        fn packed<K: PackKernel, const N: usize>(
            isa: AvailableIsa,
            tris: &[[Vec3; 3]],
            r: (Vec3, Vec3, f32, f32),
        ) -> Key
        where
            TrianglePack<N>: PackDispatch,
        {
            let packs: Vec<TrianglePack<N>> = build_packs(tris);
            let key = |h: PackHit| (h.t.to_bits(), h.u.to_bits(), h.v.to_bits(), h.prim);
            let raw = intersect_packs::<K, _>(isa, r.0, r.1, r.2, r.3, &packs).map(key);
            let ray = PreparedRay::new(r.0, r.1, r.2);
            let prepared = intersect_packs_prepared::<K, _>(isa, &ray, r.3, &packs).map(key);
            assert_eq!(raw, prepared, "{} x{N} {isa}: prepared ray", K::NAME);
            raw
        }

        fn check_all<K: PackKernel>(tris: &[[Vec3; 3]], r: (Vec3, Vec3, f32, f32)) {
            let want = reference::<K>(tris, r);
            for isa in AvailableIsa::all() {
                assert_eq!(packed::<K, 1>(isa, tris, r), want, "{} x1 {isa}", K::NAME);
                assert_eq!(packed::<K, 4>(isa, tris, r), want, "{} x4 {isa}", K::NAME);
                assert_eq!(packed::<K, 8>(isa, tris, r), want, "{} x8 {isa}", K::NAME);
                assert_eq!(packed::<K, 16>(isa, tris, r), want, "{} x16 {isa}", K::NAME);
            }
        }

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(3000))]

            /// Every width × every available ISA (and forced scalar) gives bit-identical
            /// hits — t, u, v, primitive — and misses to the scalar kernel.
            #[test]
            fn packs_match_scalar_kernels((tris, r) in scene()) {
                check_all::<Pluecker>(&tris, r);
                check_all::<MollerTrumbore>(&tris, r);
                check_all::<Watertight>(&tris, r);
            }

            /// The watertight kernel on scenes aimed at its own corner cases: near-integer
            /// coordinates (exact-zero `f32` edges, the `f64` path), axis-parallel and
            /// tied-axis directions with signed zeros (every `kz`, the `dir[kz] < 0` swap),
            /// rays along edges and through vertices, `tmin = -inf`.
            #[test]
            fn watertight_packs_match_scalar((tris, r) in wt_scene()) {
                check_all::<Watertight>(&tris, r);
            }
        }

        /// The generator must exercise hits as well as misses, or the equivalence test is
        /// vacuous.
        #[test]
        fn generator_produces_hits_and_misses() {
            use proptest::strategy::ValueTree;
            let mut runner = proptest::test_runner::TestRunner::deterministic();
            let (mut hits, mut mt_hits, mut wt_hits, n) = (0, 0, 0, 2000);
            for _ in 0..n {
                let (tris, r) = scene().new_tree(&mut runner).unwrap().current();
                hits += reference::<Pluecker>(&tris, r).is_some() as usize;
                mt_hits += reference::<MollerTrumbore>(&tris, r).is_some() as usize;
                wt_hits += reference::<Watertight>(&tris, r).is_some() as usize;
            }
            eprintln!(
                "pluecker hits {hits}/{n}, moller-trumbore hits {mt_hits}/{n}, \
                 watertight hits {wt_hits}/{n}"
            );
            assert!(hits > n / 10 && hits < n * 9 / 10, "{hits}/{n}");
            assert!(mt_hits > n / 10 && mt_hits < n * 9 / 10, "{mt_hits}/{n}");
            assert!(wt_hits > n / 10 && wt_hits < n * 9 / 10, "{wt_hits}/{n}");

            // The watertight scenes must hit, miss, and take the exact (`f64`) edge path.
            let before = super::super::EXACT_EDGES.with(|c| c.get());
            let (mut hits, mut exact_scenes) = (0, 0);
            for _ in 0..n {
                let (tris, r) = wt_scene().new_tree(&mut runner).unwrap().current();
                let e0 = super::super::EXACT_EDGES.with(|c| c.get());
                let packed = packed::<Watertight, 16>(AvailableIsa::best(), &tris, r);
                assert_eq!(packed, reference::<Watertight>(&tris, r));
                hits += packed.is_some() as usize;
                exact_scenes += (super::super::EXACT_EDGES.with(|c| c.get()) > e0) as usize;
            }
            let exact = super::super::EXACT_EDGES.with(|c| c.get()) - before;
            eprintln!(
                "watertight scenes: hits {hits}/{n}, exact-edge path in {exact_scenes}/{n} \
                 ({exact} edges)"
            );
            assert!(hits > n / 10 && hits < n * 9 / 10, "{hits}/{n}");
            assert!(exact_scenes > n / 50, "{exact_scenes}/{n}");
        }

        #[test]
        fn isa_override_is_honoured_and_safe() {
            assert_eq!(AvailableIsa::clamped(Isa::Scalar).get(), Isa::Scalar);
            let best = AvailableIsa::best();
            assert_eq!(AvailableIsa::clamped(Isa::Avx512), best);
        }

        #[test]
        fn grid_rays_through_a_fan_match() {
            // A fan of triangles around a shared vertex, rays exactly through vertices/edges.
            let c = Vec3::new(0.0, 0.0, 0.0);
            let ring: Vec<Vec3> = (0..8)
                .map(|k| {
                    let p = [
                        (1, 0),
                        (1, 1),
                        (0, 1),
                        (-1, 1),
                        (-1, 0),
                        (-1, -1),
                        (0, -1),
                        (1, -1),
                    ];
                    Vec3::new(p[k].0 as f32, p[k].1 as f32, 0.0)
                })
                .collect();
            let tris: Vec<[Vec3; 3]> = (0..8).map(|k| [c, ring[k], ring[(k + 1) % 8]]).collect();
            for i in -4i32..=4 {
                for j in -4i32..=4 {
                    let o = Vec3::new(i as f32 * 0.25, j as f32 * 0.25, 1.0);
                    let d = Vec3::new(0.0, 0.0, -1.0);
                    let r = (o, d, 0.0, f32::INFINITY);
                    check_all::<Pluecker>(&tris, r);
                    check_all::<MollerTrumbore>(&tris, r);
                    check_all::<Watertight>(&tris, r);
                    if i.abs() < 4 && j.abs() < 4 {
                        assert!(
                            reference::<Pluecker>(&tris, r).is_some(),
                            "watertight at {i},{j}"
                        );
                        assert!(
                            reference::<Watertight>(&tris, r).is_some(),
                            "watertight at {i},{j}"
                        );
                    }
                }
            }
        }

        /// A triangle whose edge function `u` is exactly `0` in `f32` but `∓2⁻⁴⁶` in `f64`, so
        /// the exact path decides hit or miss; in every lane position, with ordinary
        /// triangles beside it, every width and ISA.
        #[test]
        fn exact_zero_edge_takes_the_f64_path() {
            let e = f32::EPSILON;
            // Vertices in the plane z = 0, ray down the z axis from the origin's xy: the
            // sheared frame is the identity on x, y, so edge values are the 2D crosses below.
            let b = Vec3::new(-1.0, -(1.0 + e), 0.0);
            let c = Vec3::new(1.0 + e, 1.0 + 2.0 * e, 0.0);
            let (cx, cy, bx, by) = (c.x, c.y, b.x, b.y);
            assert_eq!(cx * by - cy * bx, 0.0, "u must be 0 in f32");
            let exact = cx as f64 * by as f64 - cy as f64 * bx as f64;
            assert!(exact < 0.0 && exact as f32 != 0.0, "{exact}");
            // `u < 0`, `v, w > 0`: a miss, that an f32 `u = 0` would turn into a hit.
            let miss = [Vec3::new(1.0, -1.0, 0.0), b, c];
            // `u < 0`, `v, w < 0`: a (back-face) hit either way, with the f64 `u` in `det`.
            let hit = [Vec3::new(-1.0, 1.0, 0.0), b, c];
            let r = (
                Vec3::new(0.0, 0.0, -1.0),
                Vec3::new(0.0, 0.0, 1.0),
                0.0,
                f32::INFINITY,
            );
            let ray = Ray::new(r.0, r.1);
            assert!(
                WatertightRay::new(&ray)
                    .intersect(&miss, 0.0, f32::INFINITY)
                    .is_none()
            );
            assert!(
                WatertightRay::new(&ray)
                    .intersect(&hit, 0.0, f32::INFINITY)
                    .is_some()
            );
            let far = super::tri([-5.0, -5.0, 3.0], [5.0, -5.0, 3.0], [0.0, 5.0, 3.0]);
            let aside = super::tri([4.0, 4.0, 0.5], [5.0, 4.0, 0.5], [4.0, 5.0, 0.5]);
            for k in 0..20 {
                let mut tris = vec![far; k];
                tris.push(miss);
                tris.extend([aside, far]);
                check_all::<Watertight>(&tris, r);
                tris[k] = hit;
                check_all::<Watertight>(&tris, r);
                assert_eq!(reference::<Watertight>(&tris, r).unwrap().3, k as u32);
                // The same pair with the ray reversed (`dir[kz] < 0`, kx/ky swapped).
                let back = (
                    Vec3::new(0.0, 0.0, 1.0),
                    Vec3::new(0.0, 0.0, -1.0),
                    0.0,
                    9.0,
                );
                check_all::<Watertight>(&tris, back);
            }
            let before = super::super::EXACT_EDGES.with(|c| c.get());
            let _ = packed::<Watertight, 16>(AvailableIsa::best(), &[far, miss, hit], r);
            assert!(super::super::EXACT_EDGES.with(|c| c.get()) > before);
        }

        /// The prepared ray chooses the same frame as `WatertightRay::new`, including ties
        /// and signed zeros (checked through hits on the axis-aligned unit triangles).
        #[test]
        fn prepared_ray_frames() {
            // kz = z, pointing backwards: kx, ky swapped; sx = 0 / -2 = -0, sy = -0 / -2 = +0.
            let ray = PreparedRay::new(Vec3::splat(0.0), Vec3::new(-0.0, 0.0, -2.0), 0.5);
            assert_eq!(ray.perm(), [1, 0, 2]);
            assert_eq!(
                ray.shear().map(f32::to_bits),
                [-0.0f32, 0.0, -0.5].map(f32::to_bits)
            );
            assert_eq!(
                (ray.origin(), ray.dir(), ray.tmin()),
                (Vec3::splat(0.0), Vec3::new(-0.0, 0.0, -2.0), 0.5)
            );
            // |dx| = |dy| = |dz|: x wins; |dy| = |dz| > |dx|: y wins.
            assert_eq!(
                PreparedRay::new(Vec3::splat(0.0), Vec3::splat(-1.0), 0.0).perm(),
                [2, 1, 0]
            );
            assert_eq!(
                PreparedRay::new(Vec3::splat(0.0), Vec3::new(0.5, 1.0, -1.0), 0.0).perm(),
                [2, 0, 1]
            );
            for axis in 0..3 {
                for s in [1.0f32, -1.0] {
                    for zero in [0.0f32, -0.0] {
                        let mut d = [zero; 3];
                        d[axis] = s;
                        let mut o = [0.25f32; 3];
                        o[axis] = -2.0 * s;
                        let mut p = [[0.0f32; 3]; 3];
                        p[1][(axis + 1) % 3] = 1.0;
                        p[2][(axis + 2) % 3] = 1.0;
                        let t: [Vec3; 3] = p.map(Vec3::from);
                        let r = (o.into(), d.into(), 0.0, f32::INFINITY);
                        check_all::<Watertight>(&[t], r);
                        assert!(
                            reference::<Watertight>(&[t], r).is_some(),
                            "{axis} {s} {zero}"
                        );
                    }
                }
            }
        }
    }
}
