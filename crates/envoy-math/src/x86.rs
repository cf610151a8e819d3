//! Native x86 lane types over `std::arch` vectors: [`F32x4Sse`] (`__m128`), [`F32x8Avx`]
//! (`__m256`) and [`F32x16Avx512`] (`__m512`), with masks [`M32x4Sse`], [`M32x8Avx`] and
//! [`M16Avx512`] (an AVX-512 `k` register).
//!
//! They implement [`Float`] with exactly the per-lane IEEE semantics of the portable types
//! ([`crate::F32x4`] …), but every operation is one intrinsic, so generic kernels compile to
//! clean vector code inside a matching `#[target_feature]` function (see [`crate::Isa`]).
//!
//! # Soundness
//!
//! An AVX or AVX-512 instruction on a CPU without it is undefined behaviour, and the trait
//! methods are safe. So a value of [`F32x8Avx`] / [`M32x8Avx`] / [`F32x16Avx512`] is a
//! *proof*: every constructor (`splat`, `from_array`, `load`, `Default`, …) checks the CPU
//! (`is_x86_feature_detected!`, a cached flag, free when the feature is enabled at compile time)
//! and panics without it; the fields are private, and operations only combine existing values.
//! [`M16Avx512`] is a plain `u16` bit mask needing no check, and [`F32x4Sse`] needs only SSE2,
//! which every x86-64 CPU has (it is only compiled where SSE2 is a compile-time feature).
//!
//! The types are fast only where inlined into code compiled for their ISA
//! ([`crate::Isa::Avx2`] for the 8-wide, [`crate::Isa::Avx512`] for the 16-wide); elsewhere
//! each intrinsic stays an out-of-line call (correct, slow).

use crate::Lane;
use crate::simd::{Float, Mask};
#[cfg(target_arch = "x86")]
use core::arch::x86::*;
#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::*;
use core::fmt;
use core::mem::MaybeUninit;
use core::ops::{Add, BitAnd, BitOr, BitXor, Div, Mul, Neg, Not, Sub};
use core::sync::atomic::{AtomicBool, Ordering};

// Cached detection results, set by the first successful check. The hot-path check is one
// relaxed load and a branch to a cold function: no call on the fast path, so no register
// spills around it (SysV saves no vector registers across calls).
static AVX2_OK: AtomicBool = AtomicBool::new(false);
static AVX512_OK: AtomicBool = AtomicBool::new(false);

/// True when the CPU has AVX2 and FMA (what [`F32x8Avx`] needs).
pub fn has_avx2() -> bool {
    let ok =
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    if ok {
        AVX2_OK.store(true, Ordering::Relaxed);
    }
    ok
}

/// True when the CPU has AVX-512 F/BW/DQ/VL, AVX2 and FMA (what [`F32x16Avx512`] needs).
pub fn has_avx512() -> bool {
    let ok = has_avx2()
        && std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512dq")
        && std::arch::is_x86_feature_detected!("avx512vl");
    if ok {
        AVX512_OK.store(true, Ordering::Relaxed);
    }
    ok
}

#[cold]
#[inline(never)]
fn avx2_slow() {
    if !has_avx2() {
        panic!("F32x8Avx used on a CPU without AVX2 + FMA (check `Isa::is_available` first)")
    }
}

#[cold]
#[inline(never)]
fn avx512_slow() {
    if !has_avx512() {
        panic!(
            "F32x16Avx512 used on a CPU without AVX-512 F/BW/DQ/VL (check `Isa::is_available` first)"
        )
    }
}

#[inline(always)]
fn require_avx2() {
    if !AVX2_OK.load(Ordering::Relaxed) {
        avx2_slow()
    }
}

#[inline(always)]
fn require_avx512() {
    if !AVX512_OK.load(Ordering::Relaxed) {
        avx512_slow()
    }
}

// ---------------------------------------------------------------------------------------------
// SSE: 4 lanes. SSE2 is a compile-time feature here, so the intrinsics are safe to call.
// ---------------------------------------------------------------------------------------------

/// Four `f32` lanes in an SSE register (`__m128`); see the [module documentation](self).
#[derive(Clone, Copy)]
#[repr(transparent)]
pub struct F32x4Sse(__m128);

/// The comparison mask of [`F32x4Sse`]: all-ones or zero per lane, in an `__m128`.
#[derive(Clone, Copy)]
#[repr(transparent)]
pub struct M32x4Sse(__m128);

impl F32x4Sse {
    #[inline(always)]
    fn arr(self) -> [f32; 4] {
        // SAFETY: `__m128` and `[f32; 4]` have the same size and every bit pattern is valid.
        unsafe { core::mem::transmute(self.0) }
    }
}

impl fmt::Debug for F32x4Sse {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("F32x4Sse").field(&self.arr()).finish()
    }
}

impl PartialEq for F32x4Sse {
    fn eq(&self, o: &Self) -> bool {
        self.arr() == o.arr()
    }
}

impl Default for F32x4Sse {
    #[inline(always)]
    fn default() -> Self {
        Self::splat(0.0)
    }
}

impl fmt::Debug for M32x4Sse {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "M32x4Sse({:#06b})", self.bitmask())
    }
}

impl PartialEq for M32x4Sse {
    fn eq(&self, o: &Self) -> bool {
        self.bitmask() == o.bitmask()
    }
}

macro_rules! binops {
    ($t:ident, $add:ident, $sub:ident, $mul:ident, $div:ident) => {
        impl Add for $t {
            type Output = Self;
            #[inline(always)]
            fn add(self, o: Self) -> Self {
                // SAFETY: see the type's constructor checks (module documentation).
                Self(unsafe { $add(self.0, o.0) })
            }
        }
        impl Sub for $t {
            type Output = Self;
            #[inline(always)]
            fn sub(self, o: Self) -> Self {
                // SAFETY: see the type's constructor checks (module documentation).
                Self(unsafe { $sub(self.0, o.0) })
            }
        }
        impl Mul for $t {
            type Output = Self;
            #[inline(always)]
            fn mul(self, o: Self) -> Self {
                // SAFETY: see the type's constructor checks (module documentation).
                Self(unsafe { $mul(self.0, o.0) })
            }
        }
        impl Div for $t {
            type Output = Self;
            #[inline(always)]
            fn div(self, o: Self) -> Self {
                // SAFETY: see the type's constructor checks (module documentation).
                Self(unsafe { $div(self.0, o.0) })
            }
        }
    };
}

binops!(F32x4Sse, _mm_add_ps, _mm_sub_ps, _mm_mul_ps, _mm_div_ps);

impl Neg for F32x4Sse {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_xor_ps(self.0, _mm_set1_ps(-0.0))) }
    }
}

impl Lane for F32x4Sse {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_set1_ps(v)) }
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            // `minps` returns its second operand where either is NaN; patch lanes where `o` is NaN.
            let r = _mm_min_ps(self.0, o.0);
            let o_nan = M32x4Sse(_mm_cmpunord_ps(o.0, o.0));
            Self::select(o_nan, self, Self(r))
        }
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            let r = _mm_max_ps(self.0, o.0);
            let o_nan = M32x4Sse(_mm_cmpunord_ps(o.0, o.0));
            Self::select(o_nan, self, Self(r))
        }
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        self * a + b
    }
    #[inline(always)]
    fn abs(self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_andnot_ps(_mm_set1_ps(-0.0), self.0)) }
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_sqrt_ps(self.0)) }
    }
}

impl Float for F32x4Sse {
    const WIDTH: usize = 4;
    type Mask = M32x4Sse;
    type Index = [u32; 4];
    type Array = [f32; 4];

    #[inline(always)]
    fn from_array(a: [f32; 4]) -> Self {
        // SAFETY: `[f32; 4]` and `__m128` have the same size; every bit pattern is valid.
        Self(unsafe { core::mem::transmute::<[f32; 4], __m128>(a) })
    }
    #[inline(always)]
    fn load_array(a: &[f32; 4]) -> Self {
        // SAFETY: `a` is 16 readable bytes; `loadu` has no alignment requirement.
        Self(unsafe { _mm_loadu_ps(a.as_ptr()) })
    }
    #[inline(always)]
    fn load_u8_like(self, b: &[u8]) -> Self {
        let b: [u8; 4] = b[..4].try_into().expect("four bytes");
        // SAFETY: SSE2 is a compile-time target feature here (module `cfg`); no memory is
        // read by the intrinsics (the bytes arrive in a register).
        unsafe {
            let zero = _mm_setzero_si128();
            let v = _mm_cvtsi32_si128(i32::from_le_bytes(b));
            let v = _mm_unpacklo_epi16(_mm_unpacklo_epi8(v, zero), zero);
            Self(_mm_cvtepi32_ps(v))
        }
    }
    #[inline(always)]
    fn to_array(self) -> [f32; 4] {
        self.arr()
    }
    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        Self::load_array(s[..4].try_into().expect("four lanes"))
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        s[..4].copy_from_slice(&self.arr());
    }
    #[inline(always)]
    fn extract(self, i: usize) -> f32 {
        self.arr()[i]
    }
    #[inline(always)]
    fn replace(self, i: usize, v: f32) -> Self {
        let mut a = self.arr();
        a[i] = v;
        self.load_array_like(&a)
    }
    #[inline(always)]
    fn simd_lt(self, o: Self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { M32x4Sse(_mm_cmplt_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn simd_le(self, o: Self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { M32x4Sse(_mm_cmple_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn simd_gt(self, o: Self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { M32x4Sse(_mm_cmpgt_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn simd_ge(self, o: Self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { M32x4Sse(_mm_cmpge_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn simd_eq(self, o: Self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { M32x4Sse(_mm_cmpeq_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn simd_ne(self, o: Self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { M32x4Sse(_mm_cmpneq_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn select(m: M32x4Sse, a: Self, b: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            // SSE2 has no `blendv`; LLVM forms one where SSE4.1 is enabled.
            Self(_mm_or_ps(_mm_and_ps(m.0, a.0), _mm_andnot_ps(m.0, b.0)))
        }
    }
    #[inline(always)]
    fn fast_min(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_min_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn fast_max(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_max_ps(self.0, o.0)) }
    }
    #[inline(always)]
    fn rcp(self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_div_ps(_mm_set1_ps(1.0), self.0)) }
    }
    #[inline(always)]
    fn fma(self, a: Self, b: Self) -> Self {
        let (x, y, z) = (self.arr(), a.arr(), b.arr());
        Self::from_array(core::array::from_fn(|i| f32::mul_add(x[i], y[i], z[i])))
    }
    #[inline(always)]
    fn copysign(self, s: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            let sign = _mm_set1_ps(-0.0);
            Self(_mm_or_ps(
                _mm_andnot_ps(sign, self.0),
                _mm_and_ps(sign, s.0),
            ))
        }
    }
    #[inline(always)]
    fn sign_mask(self) -> M32x4Sse {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            M32x4Sse(_mm_castsi128_ps(_mm_srai_epi32::<31>(_mm_castps_si128(
                self.0,
            ))))
        }
    }
    #[inline(always)]
    fn reduce_min(self) -> f32 {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            let nan = self.is_nan();
            let x = Self::select(nan, Self::splat(f32::INFINITY), self).0;
            let m = _mm_min_ps(x, _mm_movehl_ps(x, x));
            let m = _mm_min_ss(m, _mm_shuffle_ps::<1>(m, m));
            _mm_cvtss_f32(m)
        }
    }
    #[inline(always)]
    fn reduce_max(self) -> f32 {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            let nan = self.is_nan();
            let x = Self::select(nan, Self::splat(f32::NEG_INFINITY), self).0;
            let m = _mm_max_ps(x, _mm_movehl_ps(x, x));
            let m = _mm_max_ss(m, _mm_shuffle_ps::<1>(m, m));
            _mm_cvtss_f32(m)
        }
    }
}

impl BitAnd for M32x4Sse {
    type Output = Self;
    #[inline(always)]
    fn bitand(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_and_ps(self.0, o.0)) }
    }
}
impl BitOr for M32x4Sse {
    type Output = Self;
    #[inline(always)]
    fn bitor(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_or_ps(self.0, o.0)) }
    }
}
impl BitXor for M32x4Sse {
    type Output = Self;
    #[inline(always)]
    fn bitxor(self, o: Self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_xor_ps(self.0, o.0)) }
    }
}
impl Not for M32x4Sse {
    type Output = Self;
    #[inline(always)]
    fn not(self) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_xor_ps(self.0, _mm_castsi128_ps(_mm_set1_epi32(-1)))) }
    }
}

impl Mask for M32x4Sse {
    const WIDTH: usize = 4;
    #[inline(always)]
    fn splat(b: bool) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { Self(_mm_castsi128_ps(_mm_set1_epi32(-(b as i32)))) }
    }
    #[inline(always)]
    fn from_bitmask(bits: u64) -> Self {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe {
            let b = |i: u32| -(((bits >> i) & 1) as i32);
            Self(_mm_castsi128_ps(_mm_setr_epi32(b(0), b(1), b(2), b(3))))
        }
    }
    #[inline(always)]
    fn bitmask(self) -> u64 {
        // SAFETY: SSE and SSE2 are compile-time target features here (module `cfg`).
        unsafe { _mm_movemask_ps(self.0) as u64 }
    }
    #[inline(always)]
    fn test(self, i: usize) -> bool {
        assert!(i < 4, "lane {i} out of range 0..4");
        self.bitmask() >> i & 1 != 0
    }
}

// ---------------------------------------------------------------------------------------------
// AVX2 + FMA: 8 lanes.
// ---------------------------------------------------------------------------------------------

/// Eight `f32` lanes in an AVX register (`__m256`); constructing one panics on a CPU without
/// AVX2 + FMA. See the [module documentation](self).
#[derive(Clone, Copy)]
#[repr(transparent)]
pub struct F32x8Avx(__m256);

/// The comparison mask of [`F32x8Avx`]: all-ones or zero per lane, in an `__m256`.
#[derive(Clone, Copy)]
#[repr(transparent)]
pub struct M32x8Avx(__m256);

// SAFETY (for every `unsafe` block on `F32x8Avx` / `M32x8Avx` below): values of these types
// exist only after `require_avx2` succeeded (constructors) or were computed from such values,
// so the CPU supports AVX, AVX2 and FMA, the only features the intrinsics need. Pointer-taking
// intrinsics additionally get in-bounds pointers, as noted where used.

impl F32x8Avx {
    #[inline(always)]
    fn arr(self) -> [f32; 8] {
        // SAFETY: same size, every bit pattern valid.
        unsafe { core::mem::transmute(self.0) }
    }
}

impl fmt::Debug for F32x8Avx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("F32x8Avx").field(&self.arr()).finish()
    }
}

impl PartialEq for F32x8Avx {
    fn eq(&self, o: &Self) -> bool {
        self.arr() == o.arr()
    }
}

impl Default for F32x8Avx {
    #[inline(always)]
    fn default() -> Self {
        Self::splat(0.0)
    }
}

impl fmt::Debug for M32x8Avx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "M32x8Avx({:#010b})", self.bitmask())
    }
}

impl PartialEq for M32x8Avx {
    fn eq(&self, o: &Self) -> bool {
        self.bitmask() == o.bitmask()
    }
}

binops!(
    F32x8Avx,
    _mm256_add_ps,
    _mm256_sub_ps,
    _mm256_mul_ps,
    _mm256_div_ps
);

impl Neg for F32x8Avx {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_xor_ps(self.0, _mm256_set1_ps(-0.0)) })
    }
}

impl Lane for F32x8Avx {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        require_avx2();
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_set1_ps(v) })
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let r = _mm256_min_ps(self.0, o.0);
            Self(_mm256_blendv_ps(
                r,
                self.0,
                _mm256_cmp_ps::<_CMP_UNORD_Q>(o.0, o.0),
            ))
        }
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let r = _mm256_max_ps(self.0, o.0);
            Self(_mm256_blendv_ps(
                r,
                self.0,
                _mm256_cmp_ps::<_CMP_UNORD_Q>(o.0, o.0),
            ))
        }
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        self * a + b
    }
    #[inline(always)]
    fn abs(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_andnot_ps(_mm256_set1_ps(-0.0), self.0) })
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_sqrt_ps(self.0) })
    }
}

macro_rules! cmp256 {
    ($name:ident, $imm:ident) => {
        #[inline(always)]
        fn $name(self, o: Self) -> M32x8Avx {
            // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
            M32x8Avx(unsafe { _mm256_cmp_ps::<$imm>(self.0, o.0) })
        }
    };
}

impl Float for F32x8Avx {
    const SORTS_IN_REGISTERS: bool = true;

    /// A bitonic sorting network on the eight keys in one register (six layers of shuffle,
    /// unsigned min, max and blend), then the payload and values permuted into stack order and
    /// stored whole: no branch on the lanes' values.
    #[inline(always)]
    fn sort_to_stack_like(
        self,
        mask: u64,
        payload: &[u32],
        refs: &mut [MaybeUninit<u32>],
        dists: &mut [MaybeUninit<f32>],
        largest_on_top: bool,
    ) -> usize {
        crate::simd::assert_stack_room(8, payload, refs, dists);
        // SAFETY: `self` exists, so AVX2 was checked (the type's SAFETY note); the three
        // slices hold at least 8 `u32` / `f32` (asserted), which the unaligned loads and
        // stores read and write, and `MaybeUninit` may be written with any bits.
        unsafe {
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let seven = _mm256_set1_epi32(7);
            let ones = _mm256_set1_epi32(-1);
            let set = _mm256_castps_si256(M32x8Avx::from_bitmask_checked(mask).0);
            let mut bits = _mm256_castps_si256(self.0);
            if largest_on_top {
                bits = _mm256_xor_si256(bits, ones);
            }
            // `stack_key` in set lanes; all ones (after every key) in the others. A set lane
            // whose key is also all ones is lane 7, so the first `n` sorted keys still name
            // each set lane once.
            let keys = _mm256_or_si256(_mm256_andnot_si256(seven, bits), lane);
            let mut v = _mm256_or_si256(keys, _mm256_andnot_si256(set, ones));
            // One compare-exchange layer: lane i against lane `i ^ j` (the shuffle), keeping
            // the max where the blend's bit is set. The six layers are those of a bitonic
            // sort of 8, ascending.
            macro_rules! layer {
                ($partner:expr, $take_max:literal) => {{
                    let p = $partner;
                    v = _mm256_blend_epi32::<$take_max>(
                        _mm256_min_epu32(v, p),
                        _mm256_max_epu32(v, p),
                    );
                }};
            }
            layer!(_mm256_shuffle_epi32::<0xB1>(v), 0x66); // i ^ 1, runs of 2
            layer!(_mm256_shuffle_epi32::<0x4E>(v), 0x3C); // i ^ 2, runs of 4
            layer!(_mm256_shuffle_epi32::<0xB1>(v), 0x5A); // i ^ 1, runs of 4
            layer!(_mm256_permute4x64_epi64::<0x4E>(v), 0xF0); // i ^ 4, all 8
            layer!(_mm256_shuffle_epi32::<0x4E>(v), 0xCC); // i ^ 2
            layer!(_mm256_shuffle_epi32::<0xB1>(v), 0xAA); // i ^ 1
            let order = _mm256_and_si256(v, seven);
            let n = (mask & 0xFF).count_ones() as i32;
            // Stack slot j takes the lane of rank n − 1 − j, so the smallest key is on top.
            let rank = _mm256_and_si256(_mm256_sub_epi32(_mm256_set1_epi32(n - 1), lane), seven);
            let stacked = _mm256_permutevar8x32_epi32(order, rank);
            let payload = _mm256_loadu_si256(payload.as_ptr().cast());
            _mm256_storeu_si256(
                refs.as_mut_ptr().cast(),
                _mm256_permutevar8x32_epi32(payload, stacked),
            );
            _mm256_storeu_ps(
                dists.as_mut_ptr().cast(),
                _mm256_permutevar8x32_ps(self.0, stacked),
            );
            n as usize
        }
    }

    #[inline(always)]
    fn mask_from_bitmask_like(self, bits: u64) -> M32x8Avx {
        // `self` exists, so AVX2 was checked (the type's SAFETY note).
        M32x8Avx::from_bitmask_checked(bits)
    }
    #[inline(always)]
    fn transpose_rows_like(self, rows: &[[f32; 8]]) -> [Self; 8] {
        let Ok(rows) = <&[[f32; 8]; 8]>::try_from(rows) else {
            // A partial set: value by value (the trait's form).
            return crate::simd::transpose_rows_by_value(self, rows);
        };
        // SAFETY: `self` exists, so AVX was checked (the type's SAFETY note); each row is 32
        // readable bytes and `loadu` is unaligned.
        unsafe {
            let r = rows.map(|row| _mm256_loadu_ps(row.as_ptr()));
            // Pairs of rows interleaved, then quadruples, then the 128-bit halves exchanged:
            // the usual 8×8 transpose.
            let t = [
                _mm256_unpacklo_ps(r[0], r[1]),
                _mm256_unpackhi_ps(r[0], r[1]),
                _mm256_unpacklo_ps(r[2], r[3]),
                _mm256_unpackhi_ps(r[2], r[3]),
                _mm256_unpacklo_ps(r[4], r[5]),
                _mm256_unpackhi_ps(r[4], r[5]),
                _mm256_unpacklo_ps(r[6], r[7]),
                _mm256_unpackhi_ps(r[6], r[7]),
            ];
            let u = [
                _mm256_shuffle_ps::<0x44>(t[0], t[2]),
                _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
                _mm256_shuffle_ps::<0x44>(t[1], t[3]),
                _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
                _mm256_shuffle_ps::<0x44>(t[4], t[6]),
                _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
                _mm256_shuffle_ps::<0x44>(t[5], t[7]),
                _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
            ];
            [
                Self(_mm256_permute2f128_ps::<0x20>(u[0], u[4])),
                Self(_mm256_permute2f128_ps::<0x20>(u[1], u[5])),
                Self(_mm256_permute2f128_ps::<0x20>(u[2], u[6])),
                Self(_mm256_permute2f128_ps::<0x20>(u[3], u[7])),
                Self(_mm256_permute2f128_ps::<0x31>(u[0], u[4])),
                Self(_mm256_permute2f128_ps::<0x31>(u[1], u[5])),
                Self(_mm256_permute2f128_ps::<0x31>(u[2], u[6])),
                Self(_mm256_permute2f128_ps::<0x31>(u[3], u[7])),
            ]
        }
    }
    const WIDTH: usize = 8;
    type Mask = M32x8Avx;
    type Index = [u32; 8];
    type Array = [f32; 8];

    #[inline(always)]
    fn from_array(a: [f32; 8]) -> Self {
        Self::load_array(&a)
    }
    #[inline(always)]
    fn load_array(a: &[f32; 8]) -> Self {
        require_avx2();
        // SAFETY: AVX checked just above; `a` is 32 readable bytes, `loadu` is unaligned.
        Self(unsafe { _mm256_loadu_ps(a.as_ptr()) })
    }
    #[inline(always)]
    fn load_array_like(self, a: &[f32; 8]) -> Self {
        // SAFETY: `self` exists, so AVX2 was checked (the type's SAFETY note); `a` is 32
        // readable bytes, `loadu` is unaligned.
        Self(unsafe { _mm256_loadu_ps(a.as_ptr()) })
    }
    #[inline(always)]
    fn splat_like(self, v: f32) -> Self {
        // SAFETY: `self` exists, so AVX2 was checked (the type's SAFETY note).
        Self(unsafe { _mm256_set1_ps(v) })
    }
    #[inline(always)]
    fn load_u8_like(self, b: &[u8]) -> Self {
        let b: [u8; 8] = b[..8].try_into().expect("eight bytes");
        // SAFETY: `self` exists, so AVX2 was checked (the type's SAFETY note); the bytes
        // arrive in a register, no memory is read by the intrinsics.
        unsafe {
            let v = _mm_set_epi64x(0, i64::from_le_bytes(b));
            Self(_mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(v)))
        }
    }
    #[inline(always)]
    fn to_array(self) -> [f32; 8] {
        self.arr()
    }
    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        Self::load_array(s[..8].try_into().expect("eight lanes"))
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        s[..8].copy_from_slice(&self.arr());
    }
    #[inline(always)]
    fn extract(self, i: usize) -> f32 {
        self.arr()[i]
    }
    #[inline(always)]
    fn replace(self, i: usize, v: f32) -> Self {
        let mut a = self.arr();
        a[i] = v;
        self.load_array_like(&a)
    }
    cmp256!(simd_lt, _CMP_LT_OQ);
    cmp256!(simd_le, _CMP_LE_OQ);
    cmp256!(simd_gt, _CMP_GT_OQ);
    cmp256!(simd_ge, _CMP_GE_OQ);
    cmp256!(simd_eq, _CMP_EQ_OQ);
    cmp256!(simd_ne, _CMP_NEQ_UQ);
    #[inline(always)]
    fn select(m: M32x8Avx, a: Self, b: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_blendv_ps(b.0, a.0, m.0) })
    }
    #[inline(always)]
    fn fast_min(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_min_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn fast_max(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_max_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn rcp(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_div_ps(_mm256_set1_ps(1.0), self.0) })
    }
    #[inline(always)]
    fn fma(self, a: Self, b: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_fmadd_ps(self.0, a.0, b.0) })
    }
    #[inline(always)]
    fn copysign(self, s: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let sign = _mm256_set1_ps(-0.0);
            Self(_mm256_or_ps(
                _mm256_andnot_ps(sign, self.0),
                _mm256_and_ps(sign, s.0),
            ))
        }
    }
    #[inline(always)]
    fn sign_mask(self) -> M32x8Avx {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        M32x8Avx(unsafe {
            _mm256_castsi256_ps(_mm256_srai_epi32::<31>(_mm256_castps_si256(self.0)))
        })
    }
    #[inline(always)]
    fn reduce_min(self) -> f32 {
        let x = Self::select(self.is_nan(), self.splat_like(f32::INFINITY), self).0;
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let m = _mm_min_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
            let m = _mm_min_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_min_ss(m, _mm_shuffle_ps::<1>(m, m));
            _mm_cvtss_f32(m)
        }
    }
    #[inline(always)]
    fn reduce_max(self) -> f32 {
        let x = Self::select(self.is_nan(), self.splat_like(f32::NEG_INFINITY), self).0;
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let m = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
            let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_max_ss(m, _mm_shuffle_ps::<1>(m, m));
            _mm_cvtss_f32(m)
        }
    }
}

impl BitAnd for M32x8Avx {
    type Output = Self;
    #[inline(always)]
    fn bitand(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_and_ps(self.0, o.0) })
    }
}
impl BitOr for M32x8Avx {
    type Output = Self;
    #[inline(always)]
    fn bitor(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_or_ps(self.0, o.0) })
    }
}
impl BitXor for M32x8Avx {
    type Output = Self;
    #[inline(always)]
    fn bitxor(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_xor_ps(self.0, o.0) })
    }
}
impl Not for M32x8Avx {
    type Output = Self;
    #[inline(always)]
    fn not(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_xor_ps(self.0, _mm256_castsi256_ps(_mm256_set1_epi32(-1))) })
    }
}

impl M32x8Avx {
    /// [`Mask::from_bitmask`] once AVX2 is known to be there (checked by the caller, or
    /// proven by an existing value of an AVX2 type).
    #[inline(always)]
    fn from_bitmask_checked(bits: u64) -> Self {
        // SAFETY: only called after `require_avx2` or with a value of an AVX2 type in hand,
        // which implies its ISA (see the type's SAFETY note).
        unsafe {
            let lanes = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
            let b = _mm256_and_si256(_mm256_set1_epi32(bits as u8 as i32), lanes);
            Self(_mm256_castsi256_ps(_mm256_cmpeq_epi32(b, lanes)))
        }
    }
}

impl Mask for M32x8Avx {
    const WIDTH: usize = 8;
    #[inline(always)]
    fn splat(b: bool) -> Self {
        require_avx2();
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm256_castsi256_ps(_mm256_set1_epi32(-(b as i32))) })
    }
    #[inline(always)]
    fn from_bitmask(bits: u64) -> Self {
        require_avx2();
        Self::from_bitmask_checked(bits)
    }
    #[inline(always)]
    fn bitmask(self) -> u64 {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        (unsafe { _mm256_movemask_ps(self.0) }) as u32 as u64
    }
    #[inline(always)]
    fn test(self, i: usize) -> bool {
        assert!(i < 8, "lane {i} out of range 0..8");
        self.bitmask() >> i & 1 != 0
    }
    #[inline(always)]
    fn any(self) -> bool {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        (unsafe { _mm256_testz_ps(self.0, self.0) }) == 0
    }
}

// ---------------------------------------------------------------------------------------------
// AVX-512: 16 lanes, masks in `k` registers.
// ---------------------------------------------------------------------------------------------

/// Sixteen `f32` lanes in an AVX-512 register (`__m512`); constructing one panics on a CPU
/// without AVX-512 F/BW/DQ/VL. See the [module documentation](self).
#[derive(Clone, Copy)]
#[repr(transparent)]
pub struct F32x16Avx512(__m512);

/// The comparison mask of [`F32x16Avx512`]: one bit per lane (`__mmask16`). Plain integer
/// logic, so it needs no CPU check of its own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[repr(transparent)]
pub struct M16Avx512(pub u16);

// SAFETY (for every `unsafe` block on `F32x16Avx512` below): values exist only after
// `require_avx512` succeeded or were computed from such values, so the CPU supports AVX-512
// F/BW/DQ/VL (and AVX2, FMA), all the intrinsics need.

impl F32x16Avx512 {
    #[inline(always)]
    fn arr(self) -> [f32; 16] {
        // SAFETY: same size, every bit pattern valid.
        unsafe { core::mem::transmute(self.0) }
    }
    #[inline(always)]
    fn bits(self) -> __m512i {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe { _mm512_castps_si512(self.0) }
    }
}

impl fmt::Debug for F32x16Avx512 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("F32x16Avx512").field(&self.arr()).finish()
    }
}

impl PartialEq for F32x16Avx512 {
    fn eq(&self, o: &Self) -> bool {
        self.arr() == o.arr()
    }
}

impl Default for F32x16Avx512 {
    #[inline(always)]
    fn default() -> Self {
        Self::splat(0.0)
    }
}

binops!(
    F32x16Avx512,
    _mm512_add_ps,
    _mm512_sub_ps,
    _mm512_mul_ps,
    _mm512_div_ps
);

impl Neg for F32x16Avx512 {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe {
            _mm512_castsi512_ps(_mm512_xor_si512(self.bits(), _mm512_set1_epi32(i32::MIN)))
        })
    }
}

impl Lane for F32x16Avx512 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        require_avx512();
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_set1_ps(v) })
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let r = _mm512_min_ps(self.0, o.0);
            let o_nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(o.0, o.0);
            Self(_mm512_mask_mov_ps(r, o_nan, self.0))
        }
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let r = _mm512_max_ps(self.0, o.0);
            let o_nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(o.0, o.0);
            Self(_mm512_mask_mov_ps(r, o_nan, self.0))
        }
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        self * a + b
    }
    #[inline(always)]
    fn abs(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe {
            _mm512_castsi512_ps(_mm512_and_si512(self.bits(), _mm512_set1_epi32(i32::MAX)))
        })
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_sqrt_ps(self.0) })
    }
}

macro_rules! cmp512 {
    ($name:ident, $imm:ident) => {
        #[inline(always)]
        fn $name(self, o: Self) -> M16Avx512 {
            // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
            M16Avx512(unsafe { _mm512_cmp_ps_mask::<$imm>(self.0, o.0) })
        }
    };
}

impl Float for F32x16Avx512 {
    const WIDTH: usize = 16;
    type Mask = M16Avx512;
    type Index = [u32; 16];
    type Array = [f32; 16];

    #[inline(always)]
    fn from_array(a: [f32; 16]) -> Self {
        Self::load_array(&a)
    }
    #[inline(always)]
    fn load_array(a: &[f32; 16]) -> Self {
        require_avx512();
        // SAFETY: AVX-512 checked just above; `a` is 64 readable bytes, `loadu` is unaligned.
        Self(unsafe { _mm512_loadu_ps(a.as_ptr()) })
    }
    #[inline(always)]
    fn load_array_like(self, a: &[f32; 16]) -> Self {
        // SAFETY: `self` exists, so AVX-512 was checked (the type's SAFETY note); `a` is 64
        // readable bytes, `loadu` is unaligned.
        Self(unsafe { _mm512_loadu_ps(a.as_ptr()) })
    }
    #[inline(always)]
    fn splat_like(self, v: f32) -> Self {
        // SAFETY: `self` exists, so AVX-512 was checked (the type's SAFETY note).
        Self(unsafe { _mm512_set1_ps(v) })
    }
    #[inline(always)]
    fn load_u8_like(self, b: &[u8]) -> Self {
        let b: &[u8; 16] = b[..16].try_into().expect("sixteen bytes");
        // SAFETY: `self` exists, so AVX-512 was checked (the type's SAFETY note); `b` is 16
        // readable bytes, `loadu` is unaligned.
        unsafe {
            let v = _mm_loadu_si128(b.as_ptr().cast());
            Self(_mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(v)))
        }
    }
    #[inline(always)]
    fn to_array(self) -> [f32; 16] {
        self.arr()
    }
    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        Self::load_array(s[..16].try_into().expect("sixteen lanes"))
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        s[..16].copy_from_slice(&self.arr());
    }
    #[inline(always)]
    fn extract(self, i: usize) -> f32 {
        self.arr()[i]
    }
    #[inline(always)]
    fn replace(self, i: usize, v: f32) -> Self {
        let mut a = self.arr();
        a[i] = v;
        self.load_array_like(&a)
    }
    cmp512!(simd_lt, _CMP_LT_OQ);
    cmp512!(simd_le, _CMP_LE_OQ);
    cmp512!(simd_gt, _CMP_GT_OQ);
    cmp512!(simd_ge, _CMP_GE_OQ);
    cmp512!(simd_eq, _CMP_EQ_OQ);
    cmp512!(simd_ne, _CMP_NEQ_UQ);
    #[inline(always)]
    fn select(m: M16Avx512, a: Self, b: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_mask_blend_ps(m.0, b.0, a.0) })
    }
    #[inline(always)]
    fn fast_min(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_min_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn fast_max(self, o: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_max_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn rcp(self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_div_ps(_mm512_set1_ps(1.0), self.0) })
    }
    #[inline(always)]
    fn fma(self, a: Self, b: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        Self(unsafe { _mm512_fmadd_ps(self.0, a.0, b.0) })
    }
    #[inline(always)]
    fn copysign(self, s: Self) -> Self {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe {
            let mag = _mm512_and_si512(self.bits(), _mm512_set1_epi32(i32::MAX));
            let sign = _mm512_and_si512(s.bits(), _mm512_set1_epi32(i32::MIN));
            Self(_mm512_castsi512_ps(_mm512_or_si512(mag, sign)))
        }
    }
    #[inline(always)]
    fn sign_mask(self) -> M16Avx512 {
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        M16Avx512(unsafe { _mm512_cmplt_epi32_mask(self.bits(), _mm512_setzero_si512()) })
    }
    #[inline(always)]
    fn reduce_min(self) -> f32 {
        let x = Self::select(self.is_nan(), self.splat_like(f32::INFINITY), self);
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe { _mm512_reduce_min_ps(x.0) }
    }
    #[inline(always)]
    fn reduce_max(self) -> f32 {
        let x = Self::select(self.is_nan(), self.splat_like(f32::NEG_INFINITY), self);
        // SAFETY: values of this type imply its ISA (see the type's SAFETY note).
        unsafe { _mm512_reduce_max_ps(x.0) }
    }
}

impl BitAnd for M16Avx512 {
    type Output = Self;
    #[inline(always)]
    fn bitand(self, o: Self) -> Self {
        Self(self.0 & o.0)
    }
}
impl BitOr for M16Avx512 {
    type Output = Self;
    #[inline(always)]
    fn bitor(self, o: Self) -> Self {
        Self(self.0 | o.0)
    }
}
impl BitXor for M16Avx512 {
    type Output = Self;
    #[inline(always)]
    fn bitxor(self, o: Self) -> Self {
        Self(self.0 ^ o.0)
    }
}
impl Not for M16Avx512 {
    type Output = Self;
    #[inline(always)]
    fn not(self) -> Self {
        Self(!self.0)
    }
}

impl Mask for M16Avx512 {
    const WIDTH: usize = 16;
    #[inline(always)]
    fn splat(b: bool) -> Self {
        Self(if b { u16::MAX } else { 0 })
    }
    #[inline(always)]
    fn from_bitmask(bits: u64) -> Self {
        Self(bits as u16)
    }
    #[inline(always)]
    fn bitmask(self) -> u64 {
        self.0 as u64
    }
    #[inline(always)]
    fn test(self, i: usize) -> bool {
        assert!(i < 16, "lane {i} out of range 0..16");
        self.0 >> i & 1 != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{F32x4, F32x8, F32x16, Isa};
    use proptest::prelude::*;

    fn lane() -> impl Strategy<Value = f32> {
        prop_oneof![
            4 => -8.0f32..8.0,
            1 => (-2i32..=2).prop_map(|i| i as f32),
            1 => prop_oneof![
                Just(f32::NAN),
                Just(-f32::NAN),
                Just(f32::INFINITY),
                Just(f32::NEG_INFINITY),
                Just(0.0f32),
                Just(-0.0f32),
            ],
        ]
    }

    /// Every operation of the native type `N` gives the same bits as the portable `P`.
    fn same<P: Float, N: Float<Array = P::Array>>(a: P::Array, b: P::Array, c: P::Array) {
        let (pa, pb, pc) = (P::from_array(a), P::from_array(b), P::from_array(c));
        let (na, nb, nc) = (N::from_array(a), N::from_array(b), N::from_array(c));
        let bits = |x: &[f32]| x.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        // NaN payloads may differ between instruction sequences; compare NaN-ness there.
        let canon = |x: &[f32]| {
            x.iter()
                .map(|f| if f.is_nan() { u32::MAX } else { f.to_bits() })
                .collect::<Vec<_>>()
        };
        macro_rules! eq {
            ($name:literal, $p:expr, $n:expr) => {
                assert_eq!(
                    canon($p.to_array().as_ref()),
                    canon($n.to_array().as_ref()),
                    "{} on {a:?} {b:?}",
                    $name
                );
            };
        }
        eq!("add", pa + pb, na + nb);
        eq!("sub", pa - pb, na - nb);
        eq!("mul", pa * pb, na * nb);
        eq!("div", pa / pb, na / nb);
        eq!("neg", -pa, -na);
        eq!("abs", pa.abs(), na.abs());
        eq!("sqrt", pa.sqrt(), na.sqrt());
        eq!("mul_add", pa.mul_add(pb, pc), na.mul_add(nb, nc));
        eq!("fma", pa.fma(pb, pc), na.fma(nb, nc));
        eq!("rcp", pa.rcp(), na.rcp());
        eq!("fast_min", pa.fast_min(pb), na.fast_min(nb));
        eq!("fast_max", pa.fast_max(pb), na.fast_max(nb));
        eq!("copysign", pa.copysign(pb), na.copysign(nb));
        // `min`/`max` may order signed zeros either way (IEEE minNum); compare values.
        let val = |x: &[f32]| {
            x.iter()
                .map(|f| if f.is_nan() { f32::MAX } else { *f + 0.0 })
                .collect::<Vec<_>>()
        };
        assert_eq!(
            val(pa.min(pb).to_array().as_ref()),
            val(na.min(nb).to_array().as_ref())
        );
        assert_eq!(
            val(pa.max(pb).to_array().as_ref()),
            val(na.max(nb).to_array().as_ref())
        );
        let m = |p: P::Mask, n: N::Mask| assert_eq!(p.bitmask(), n.bitmask());
        m(pa.simd_lt(pb), na.simd_lt(nb));
        m(pa.simd_le(pb), na.simd_le(nb));
        m(pa.simd_gt(pb), na.simd_gt(nb));
        m(pa.simd_ge(pb), na.simd_ge(nb));
        m(pa.simd_eq(pb), na.simd_eq(nb));
        m(pa.simd_ne(pb), na.simd_ne(nb));
        m(pa.is_nan(), na.is_nan());
        m(pa.sign_mask(), na.sign_mask());
        let pm = pa.simd_lt(pb) ^ pc.is_nan();
        let nm = na.simd_lt(nb) ^ nc.is_nan();
        m(pm, nm);
        m(!pm & pa.simd_ge(pc), !nm & na.simd_ge(nc));
        m(pm | pa.is_nan(), nm | na.is_nan());
        assert_eq!(pm.any(), nm.any());
        assert_eq!(pm.all(), nm.all());
        let k = pm.bitmask();
        assert_eq!(N::Mask::from_bitmask(k).bitmask(), k);
        assert_eq!(na.mask_from_bitmask_like(k).bitmask(), k);
        assert_eq!(
            bits(P::select(pm, pa, pb).to_array().as_ref()),
            bits(N::select(nm, na, nb).to_array().as_ref())
        );
        assert_eq!(
            pa.reduce_min().to_bits() & !0x8000_0000,
            na.reduce_min().to_bits() & !0x8000_0000
        );
        assert_eq!(
            pa.reduce_max().to_bits() & !0x8000_0000,
            na.reduce_max().to_bits() & !0x8000_0000
        );
        for i in 0..N::WIDTH {
            assert_eq!(pa.extract(i).to_bits(), na.extract(i).to_bits());
            assert_eq!(pm.test(i), nm.test(i));
        }
        assert_eq!(
            bits(pa.load_array_like(&b).to_array().as_ref()),
            bits(na.load_array_like(&b).to_array().as_ref())
        );
        assert_eq!(
            bits(pa.splat_like(-0.5).to_array().as_ref()),
            bits(na.splat_like(-0.5).to_array().as_ref())
        );
        // Bytes from the lanes' bits: every value 0..=255 turns up across the cases.
        let bytes: Vec<u8> = a
            .as_ref()
            .iter()
            .map(|f| (f.to_bits() ^ (f.to_bits() >> 13)) as u8)
            .collect();
        let want: Vec<u32> = bytes.iter().map(|&q| (q as f32).to_bits()).collect();
        assert_eq!(bits(pa.load_u8_like(&bytes).to_array().as_ref()), want);
        assert_eq!(bits(na.load_u8_like(&bytes).to_array().as_ref()), want);
        assert_eq!(na.load_u8_like(&[255; 16]).extract(0), 255.0);
        let mut out = vec![0.0; N::WIDTH];
        na.replace(0, 7.0).store(&mut out);
        assert_eq!(out[0], 7.0);
        assert_eq!(N::load(&out).extract(0), 7.0);
    }

    /// Rows transposed by the AVX shuffles equal the portable value-by-value transposition,
    /// for full and partial row sets.
    #[test]
    fn avx_transposition_matches_portable() {
        if !Isa::Avx2.is_available() {
            return;
        }
        let rows: Vec<[f32; 8]> = (0..8)
            .map(|i| core::array::from_fn(|c| (i * 8 + c) as f32 + 0.5 * (c as f32 - 3.0)))
            .collect();
        for n in 0..=8 {
            let want = F32x8::splat(0.0)
                .transpose_rows_like(&rows[..n])
                .map(|v| v.to_array());
            let got = F32x8Avx::splat(0.0)
                .transpose_rows_like(&rows[..n])
                .map(|v| v.to_array());
            assert_eq!(got, want, "{n} rows");
            for (c, col) in want.iter().enumerate() {
                for (i, &x) in col.iter().enumerate() {
                    assert_eq!(x, if i < n { rows[i][c] } else { 0.0 });
                }
            }
        }
    }

    /// A push onto a stack of 8 entries, returning how many it pushed.
    type StackPush<'a> = &'a dyn Fn(&mut [MaybeUninit<u32>], &mut [MaybeUninit<f32>]) -> usize;

    /// The first `n` entries of a push's buffers (initialised before it), distances as bits.
    fn pushed(
        refs: &[MaybeUninit<u32>; 8],
        dists: &[MaybeUninit<f32>; 8],
        n: usize,
    ) -> (Vec<u32>, Vec<u32>) {
        let mut out = (Vec::new(), Vec::new());
        for (r, d) in refs[..n].iter().zip(&dists[..n]) {
            // SAFETY: both buffers were initialised in full before the push, which only
            // overwrites entries.
            let (r, d) = unsafe { (r.assume_init(), d.assume_init()) };
            out.0.push(r);
            out.1.push(d.to_bits());
        }
        out
    }

    proptest! {
        #[test]
        fn sse_matches_portable(a in prop::array::uniform4(lane()), b in prop::array::uniform4(lane()), c in prop::array::uniform4(lane())) {
            same::<F32x4, F32x4Sse>(a, b, c);
        }

        #[test]
        fn avx_matches_portable(a in prop::array::uniform8(lane()), b in prop::array::uniform8(lane()), c in prop::array::uniform8(lane())) {
            if Isa::Avx2.is_available() {
                same::<F32x8, F32x8Avx>(a, b, c);
            }
        }

        /// The AVX sorting network pushes the same entries in the same order as the trait's
        /// loop, which orders the set lanes by `stack_key` (smallest on top), each once.
        #[test]
        fn avx_stack_sort_matches_portable(
            a in prop::array::uniform8(prop_oneof![3 => lane(), 1 => (0u32..4).prop_map(|i| i as f32 * 0.25)]),
            mask in 0u64..512,
            largest_on_top: bool,
        ) {
            let payload: [u32; 8] = core::array::from_fn(|i| 100 + i as u32);
            let sort = |push: StackPush<'_>| {
                let mut refs = [MaybeUninit::new(0u32); 8];
                let mut dists = [MaybeUninit::new(0f32); 8];
                let n = push(&mut refs, &mut dists);
                pushed(&refs, &dists, n)
            };
            let want = sort(&|r, d| F32x8::from_array(a).sort_to_stack_like(mask, &payload, r, d, largest_on_top));
            prop_assert_eq!(want.0.len(), (mask & 0xFF).count_ones() as usize);
            let keys: Vec<u32> = want.0.iter().map(|&p| {
                let lane = (p - 100) as usize;
                prop_assert!(mask >> lane & 1 == 1);
                Ok(crate::simd::stack_key(a[lane], lane, 8, largest_on_top))
            }).collect::<Result<_, _>>()?;
            prop_assert!(keys.windows(2).all(|k| k[0] > k[1]), "{:?}", keys);
            for (&p, &d) in want.0.iter().zip(&want.1) {
                prop_assert_eq!(d, a[(p - 100) as usize].to_bits());
            }
            if Isa::Avx2.is_available() {
                let got = sort(&|r, d| F32x8Avx::from_array(a).sort_to_stack_like(mask, &payload, r, d, largest_on_top));
                prop_assert_eq!(got, want);
            }
        }

        #[test]
        fn avx512_matches_portable(a in prop::array::uniform16(lane()), b in prop::array::uniform16(lane()), c in prop::array::uniform16(lane())) {
            if Isa::Avx512.is_available() {
                same::<F32x16, F32x16Avx512>(a, b, c);
            }
        }
    }
}
