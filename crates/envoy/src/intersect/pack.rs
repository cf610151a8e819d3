//! Triangle packs: one ray against `N` triangles at once (`N` = 1, 4, 8, 16).
//!
//! A [`TrianglePack<N>`] holds up to `N` triangles in structure-of-arrays form (plain `f32`
//! arrays). The kernels — [`Pluecker`] and [`MollerTrumbore`], both [`PackKernel`]s — load a
//! pack into any [`Float`] lane type `C` of width `N` (`f32`, the portable [`F32x4`], [`F32x8`],
//! [`F32x16`], or the native `envoy_math::x86` types) and perform, lane by lane, *exactly* the floating-point operations of their scalar twins
//! [`intersect_pluecker`] and [`intersect_moller_trumbore`] (no FMA, no approximate reciprocal,
//! same association order). Their hits, misses, `t`, `u` and `v` are therefore bit-identical to
//! running the scalar kernel over the pack's triangles in order while shrinking `tmax` to each
//! hit (so ties in `t` go to the later triangle, as in the scalar leaf loop), on every width and
//! every [`Isa`].
//!
//! # Calling them
//!
//! * From scalar code, with run-time dispatch: [`intersect_packs`] takes an [`AvailableIsa`]
//!   (obtained once, e.g. `AvailableIsa::from_env()`), a kernel type and a slice of packs, and
//!   returns the nearest hit. Each call is one predictable `match` plus a call into a
//!   `#[target_feature]` function; this is the drop-in replacement for a leaf's scalar loop.
//! * From code that is itself compiled per ISA (a whole traversal monomorphised inside a
//!   `#[target_feature]` function): call [`PackKernel::intersect`] directly; it is
//!   `#[inline(always)]` and inherits the caller's target features.
//!
//! Padding lanes (a pack holding fewer than `N` triangles) have NaN vertices, so they never
//! hit.

use super::triangle::{intersect_moller_trumbore, intersect_pluecker};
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
/// Padding lanes hold NaN vertices. Both kernels reject NaN triangles by construction
/// (Plücker: NaN edge values make `eps` NaN, failing both sign tests; Möller–Trumbore: a NaN
/// determinant fails `|det| > 0`), so padding never hits and costs no mask operation.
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
    pub fn new(tris: &[[Vec3; 3]], ids: &[u32]) -> Self {
        assert!(
            tris.len() <= N && tris.len() == ids.len(),
            "a pack of width {N} got {} triangles and {} ids",
            tris.len(),
            ids.len()
        );
        let mut pack = Self {
            v0: [[f32::NAN; N]; 3],
            v1: [[f32::NAN; N]; 3],
            v2: [[f32::NAN; N]; 3],
            prim: [0; N],
            len: tris.len() as u32,
        };
        for (i, (tri, &id)) in tris.iter().zip(ids).enumerate() {
            for (dst, v) in [
                (&mut pack.v0, tri[0]),
                (&mut pack.v1, tri[1]),
                (&mut pack.v2, tri[2]),
            ] {
                dst[0][i] = v.x;
                dst[1][i] = v.y;
                dst[2][i] = v.z;
            }
            pack.prim[i] = id;
        }
        pack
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

/// A ray prepared for pack tests: origin, direction and `tmin` broadcast to every lane.
#[derive(Clone, Copy, Debug)]
pub struct PackRay<C: Float> {
    /// The origin in every lane.
    pub origin: Vec3<C>,
    /// The direction in every lane.
    pub dir: Vec3<C>,
    /// `tmin` in every lane.
    pub tmin: C,
}

impl<C: Float> PackRay<C> {
    /// The ray `origin + t·dir`, `t ≥ tmin`, in every lane (`tmax` is given per test).
    #[inline(always)]
    pub fn new(origin: Vec3, dir: Vec3, tmin: f32) -> Self {
        Self {
            origin: Vec3::broadcast(origin),
            dir: Vec3::broadcast(dir),
            tmin: C::splat(tmin),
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

/// Picks the nearest lane of `ok` by `t` (ties to the highest lane); `ok` must be non-empty
/// and `t` non-NaN in it.
#[inline(always)]
fn nearest<C: Float>(ok: C::Mask, t: C) -> usize {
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

/// The nearest hit over `packs` in `[tmin, tmax]`, computed in lane type `C`, in the same
/// generic form as the kernels (`#[inline(always)]`: it takes the caller's target features).
/// Later packs win ties.
#[inline(always)]
pub fn intersect_packs_generic<K: PackKernel, C: Float<Array = [f32; N]>, const N: usize>(
    origin: Vec3,
    dir: Vec3,
    tmin: f32,
    mut tmax: f32,
    packs: &[TrianglePack<N>],
) -> Option<PackHit> {
    let ray = PackRay::<C>::new(origin, dir, tmin);
    let mut hit = None;
    for pack in packs {
        if let Some(h) = K::intersect(&ray, pack, tmax) {
            tmax = h.t;
            hit = Some(h);
        }
    }
    hit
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
}

/// Defines the per-ISA `#[target_feature]` entry points of one width. The feature lists must
/// match what `Isa::is_available` checks for each level.
macro_rules! dispatch_width {
    ($n:literal, $portable:ty, $sse:ty, $avx2:ty, $avx512:ty) => {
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
                #[cfg(all(
                    any(target_arch = "x86", target_arch = "x86_64"),
                    target_feature = "sse2"
                ))]
                {
                    /// # Safety
                    /// The CPU must support SSE4.2.
                    #[target_feature(enable = "sse4.2")]
                    unsafe fn sse42<K: PackKernel>(
                        o: Vec3,
                        d: Vec3,
                        tmin: f32,
                        tmax: f32,
                        packs: &[TrianglePack<$n>],
                    ) -> Option<PackHit> {
                        intersect_packs_generic::<K, $sse, $n>(o, d, tmin, tmax, packs)
                    }
                    /// # Safety
                    /// The CPU must support AVX2 and FMA.
                    #[target_feature(enable = "avx2,fma")]
                    unsafe fn avx2<K: PackKernel>(
                        o: Vec3,
                        d: Vec3,
                        tmin: f32,
                        tmax: f32,
                        packs: &[TrianglePack<$n>],
                    ) -> Option<PackHit> {
                        intersect_packs_generic::<K, $avx2, $n>(o, d, tmin, tmax, packs)
                    }
                    /// # Safety
                    /// The CPU must support AVX-512 F/BW/DQ/VL, AVX2 and FMA.
                    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                    unsafe fn avx512<K: PackKernel>(
                        o: Vec3,
                        d: Vec3,
                        tmin: f32,
                        tmax: f32,
                        packs: &[TrianglePack<$n>],
                    ) -> Option<PackHit> {
                        intersect_packs_generic::<K, $avx512, $n>(o, d, tmin, tmax, packs)
                    }
                    match isa.get() {
                        // SAFETY: an `AvailableIsa` is only made for a level the CPU has.
                        Isa::Sse42 => return unsafe { sse42::<K>(o, d, tmin, tmax, packs) },
                        // SAFETY: as above (AVX2 + FMA detected).
                        Isa::Avx2 => return unsafe { avx2::<K>(o, d, tmin, tmax, packs) },
                        // SAFETY: as above (AVX-512 F/BW/DQ/VL, AVX2, FMA detected).
                        Isa::Avx512 => return unsafe { avx512::<K>(o, d, tmin, tmax, packs) },
                        Isa::Scalar => {}
                    }
                }
                let _ = isa;
                intersect_packs_generic::<K, $portable, $n>(o, d, tmin, tmax, packs)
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
            intersect_packs::<K, _>(isa, r.0, r.1, r.2, r.3, &packs)
                .map(|h| (h.t.to_bits(), h.u.to_bits(), h.v.to_bits(), h.prim))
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
            }
        }

        /// The generator must exercise hits as well as misses, or the equivalence test is
        /// vacuous.
        #[test]
        fn generator_produces_hits_and_misses() {
            use proptest::strategy::ValueTree;
            let mut runner = proptest::test_runner::TestRunner::deterministic();
            let (mut hits, mut mt_hits, n) = (0, 0, 2000);
            for _ in 0..n {
                let (tris, r) = scene().new_tree(&mut runner).unwrap().current();
                hits += reference::<Pluecker>(&tris, r).is_some() as usize;
                mt_hits += reference::<MollerTrumbore>(&tris, r).is_some() as usize;
            }
            eprintln!("pluecker hits {hits}/{n}, moller-trumbore hits {mt_hits}/{n}");
            assert!(hits > n / 10 && hits < n * 9 / 10, "{hits}/{n}");
            assert!(mt_hits > n / 10 && mt_hits < n * 9 / 10, "{mt_hits}/{n}");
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
                    if i.abs() < 4 && j.abs() < 4 {
                        assert!(
                            reference::<Pluecker>(&tris, r).is_some(),
                            "watertight at {i},{j}"
                        );
                    }
                }
            }
        }
    }
}
