//! Wide lanes: the [`Float`] and [`Mask`] traits and their 1-, 4-, 8- and 16-wide types.
//!
//! # Design
//!
//! Two families implement [`Float`]:
//!
//! * **Portable** — [`F32x4`], [`F32x8`], [`F32x16`] (masks [`M32x4`], [`M32x8`], [`M32x16`]):
//!   aligned arrays of `f32` / `u32` with lane-wise loops. No `unsafe`, no `std::arch`; sound
//!   and available on every target. They are the `Isa::Scalar` path and the non-x86 fallback.
//! * **Native x86** — `x86::F32x4Sse`, `x86::F32x8Avx`, `x86::F32x16Avx512`: one `std::arch`
//!   intrinsic per operation, with identical per-lane IEEE semantics (a proptest checks every
//!   operation bit for bit against the portable types).
//!
//! Generic kernels are written once over `L: Float`, marked `#[inline(always)]`, and
//! instantiated inside a `#[target_feature(enable = …)]` function per [`crate::Isa`], chosen at
//! run time. Measured on this project's kernels, the portable arrays alone are *not* enough:
//! LLVM's SLP vectoriser splits a 16-lane kernel into a mix of zmm/ymm/xmm/scalar pieces with
//! heavy spilling (the 16-wide Plücker pack ran no faster than the scalar loop), while the
//! native types compile to one instruction per operation and no spills. So native types do the
//! work where the ISA has them, and portable arrays are the always-correct fallback.
//!
//! Neither family fuses or approximates anything unless asked ([`Float::fma`]), so a wide
//! kernel gives results *bit-identical* to its scalar twin.
//!
//! Portable masks are `u32` lanes holding `0` (false) or `!0` (true), the SSE / AVX convention.
//!
//! `f32` with mask `bool` is the one-lane case, so generic kernels also run scalar.

use crate::Lane;
use core::fmt::Debug;
use core::mem::MaybeUninit;
use core::ops::{BitAnd, BitOr, BitXor, Not};

/// A lane mask: the result of comparing two [`Float`]s, one boolean per lane.
pub trait Mask:
    Copy
    + Debug
    + PartialEq
    + BitAnd<Output = Self>
    + BitOr<Output = Self>
    + BitXor<Output = Self>
    + Not<Output = Self>
{
    /// Number of lanes.
    const WIDTH: usize;
    /// Every lane set to `b`.
    fn splat(b: bool) -> Self;
    /// A mask from a bit pattern: lane `i` is set when bit `i` of `bits` is.
    fn from_bitmask(bits: u64) -> Self;
    /// The mask as bits: bit `i` is set when lane `i` is (`movmsk`).
    fn bitmask(self) -> u64;
    /// Lane `i` (panics when `i >= WIDTH`).
    fn test(self, i: usize) -> bool;
    /// `self & !other`.
    #[inline(always)]
    fn and_not(self, other: Self) -> Self {
        self & !other
    }
    /// True when any lane is set.
    #[inline(always)]
    fn any(self) -> bool {
        self.bitmask() != 0
    }
    /// True when every lane is set.
    #[inline(always)]
    fn all(self) -> bool {
        self.bitmask() == u64::MAX >> (64 - Self::WIDTH)
    }
    /// True when no lane is set.
    #[inline(always)]
    fn none(self) -> bool {
        !self.any()
    }
}

/// A [`Lane`] with comparisons, masks, selects, reductions and memory access: what SIMD
/// kernels need beyond arithmetic. Implemented by `f32` (one lane) and [`F32x4`], [`F32x8`],
/// [`F32x16`].
pub trait Float: Lane + Debug + PartialEq {
    /// Number of lanes.
    const WIDTH: usize;
    /// The comparison result type.
    type Mask: Mask;
    /// One `u32` per lane (`[u32; WIDTH]`): primitive ids and such.
    type Index: Copy + Debug + PartialEq + Default + AsRef<[u32]> + AsMut<[u32]>;
    /// The lanes as a plain array, `[f32; WIDTH]`: the storage form shared by every lane type
    /// of one width (portable and native), so data built once can be computed on by any.
    type Array: Copy + Debug + PartialEq + AsRef<[f32]> + AsMut<[f32]>;

    /// A value from its lanes.
    fn from_array(a: Self::Array) -> Self;
    /// A value from its lanes in memory (one vector load for the native types).
    #[inline(always)]
    fn load_array(a: &Self::Array) -> Self {
        Self::from_array(*a)
    }
    /// The lanes as an array.
    fn to_array(self) -> Self::Array;
    /// [`Float::load_array`], taking `self` (whose value is ignored) as evidence that this lane
    /// type is usable: the native x86 types check the CPU in every constructor, and an
    /// existing value already proves the check passed, so this form skips it — one vector load
    /// in a hot loop instead of a load, a flag test and a branch.
    #[inline(always)]
    fn load_array_like(self, a: &Self::Array) -> Self {
        let _ = self;
        Self::load_array(a)
    }
    /// [`crate::Lane::splat`], taking `self` (whose value is ignored) as evidence that this
    /// lane type is usable, like [`Float::load_array_like`]: no CPU check for native types.
    #[inline(always)]
    fn splat_like(self, v: f32) -> Self {
        let _ = self;
        Self::splat(v)
    }

    /// [`Mask::from_bitmask`] for this type's mask, taking `self` (whose value is ignored) as
    /// evidence that the type is usable, like [`Float::load_array_like`]: no CPU check for
    /// native types (the packet traversal makes a mask from lane bits at every node).
    #[inline(always)]
    fn mask_from_bitmask_like(self, bits: u64) -> Self::Mask {
        let _ = self;
        Self::Mask::from_bitmask(bits)
    }

    /// Rows of eight values (records such as rays) turned into eight vectors, one per column:
    /// lane `i` of result `c` is `rows[i][c]`, and lanes past the last row are 0. `self` is
    /// evidence of the ISA as in [`Float::load_array_like`]. Panics when there are more rows
    /// than lanes. A full AVX row set is 8 loads and 24 shuffles, where inserting value by
    /// value takes two instructions per value.
    #[inline(always)]
    fn transpose_rows_like(self, rows: &[[f32; 8]]) -> [Self; 8] {
        transpose_rows_by_value(self, rows)
    }

    /// The first `WIDTH` bytes of `b` as lanes (`b[i] as f32`, exact), taking `self` as
    /// evidence of the ISA like [`Float::load_array_like`]; panics when `b` is shorter. One
    /// zero-extend and one convert for the native types: how quantised boxes are decoded.
    #[inline(always)]
    fn load_u8_like(self, b: &[u8]) -> Self {
        let mut a = self.to_array();
        for (x, &q) in a.as_mut().iter_mut().zip(&b[..Self::WIDTH]) {
            *x = q as f32;
        }
        Self::from_array(a)
    }
    /// Loads `WIDTH` values from the front of `s` (panics when `s` is shorter).
    fn load(s: &[f32]) -> Self;
    /// Stores the lanes into the front of `s` (panics when `s` is shorter).
    fn store(self, s: &mut [f32]);
    /// Lane `i` (panics when `i >= WIDTH`).
    fn extract(self, i: usize) -> f32;
    /// This value with lane `i` set to `v` (panics when `i >= WIDTH`).
    fn replace(self, i: usize, v: f32) -> Self;

    /// Lane-wise `self < o` (false where either is NaN).
    fn simd_lt(self, o: Self) -> Self::Mask;
    /// Lane-wise `self <= o` (false where either is NaN).
    fn simd_le(self, o: Self) -> Self::Mask;
    /// Lane-wise `self > o` (false where either is NaN).
    fn simd_gt(self, o: Self) -> Self::Mask;
    /// Lane-wise `self >= o` (false where either is NaN).
    fn simd_ge(self, o: Self) -> Self::Mask;
    /// Lane-wise `self == o` (false where either is NaN).
    fn simd_eq(self, o: Self) -> Self::Mask;
    /// Lane-wise `self != o` (true where either is NaN).
    fn simd_ne(self, o: Self) -> Self::Mask;
    /// Lane-wise "is NaN".
    #[inline(always)]
    fn is_nan(self) -> Self::Mask {
        self.simd_ne(self)
    }

    /// Lane-wise `if m { a } else { b }`.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    /// Lane-wise `if self < o { self } else { o }`: the x86 `minps` rule (the second operand
    /// where either is NaN). One instruction, where [`Lane::min`]'s NaN-ignoring rule costs three.
    fn fast_min(self, o: Self) -> Self;
    /// Lane-wise `if self > o { self } else { o }`: the x86 `maxps` rule.
    fn fast_max(self, o: Self) -> Self;
    /// Lane-wise correctly rounded `1 / self`.
    fn rcp(self) -> Self;
    /// Lane-wise fused `self * a + b` (one rounding). Only fast inside code compiled with FMA
    /// (`Isa::Avx2` and up); elsewhere it is a library call. Unlike [`Lane::mul_add`], which
    /// rounds twice, this changes results; kernels that must match a scalar reference avoid it.
    fn fma(self, a: Self, b: Self) -> Self;
    /// Lane-wise value with the sign of `s` (`copysign`).
    fn copysign(self, s: Self) -> Self;
    /// Lane-wise "sign bit set" (true for `-0.0`, negative values and negative NaNs).
    fn sign_mask(self) -> Self::Mask;
    /// The smallest lane, ignoring NaN lanes (`+inf` when all are NaN).
    fn reduce_min(self) -> f32;
    /// The largest lane, ignoring NaN lanes (`-inf` when all are NaN).
    fn reduce_max(self) -> f32;

    /// True where [`Float::sort_to_stack_like`] is a sorting network in registers, with no
    /// branch on the lanes' values; false where it is the trait's loop (which branches on
    /// them). A traversal picks its branch-free step only where this is true.
    const SORTS_IN_REGISTERS: bool = false;

    /// Pushes the lanes set in `mask` onto a traversal stack in order of value: for the
    /// `n` lanes set (returned), `payload[lane]` and the lane's value go to `refs[i]` and
    /// `dists[i]`, `i < n`, with the smallest value at `n − 1`, the top (the largest there
    /// with `largest_on_top`). `self` is evidence of the ISA as in
    /// [`Float::load_array_like`].
    ///
    /// Lanes are ordered by their [`stack_key`]: the value's bits with the low
    /// `log2(WIDTH)` replaced by the lane index, compared as unsigned integers. So
    /// non-negative values are ordered by size up to a few ulps (near-equal ones by lane),
    /// and negative ones come after them: an order for visiting, never a test, since the
    /// distance written beside each entry is the lane's exact value. Every implementation
    /// gives the same order.
    ///
    /// May write all `WIDTH` entries of `refs` and `dists` (those from `n` on are
    /// meaningless). Panics when `payload`, `refs` or `dists` is shorter than `WIDTH`.
    #[inline(always)]
    fn sort_to_stack_like(
        self,
        mask: u64,
        payload: &[u32],
        refs: &mut [MaybeUninit<u32>],
        dists: &mut [MaybeUninit<f32>],
        largest_on_top: bool,
    ) -> usize {
        let w = Self::WIDTH;
        assert_stack_room(w, payload, refs, dists);
        let values = self.to_array();
        let values = values.as_ref();
        // Insertion sort of the set lanes' keys, largest first, so that the smallest key
        // ends on top.
        let mut order = [(0u32, 0usize); 64];
        let mut n = 0;
        let mut bits = mask & (u64::MAX >> (64 - w));
        while bits != 0 {
            let lane = bits.trailing_zeros() as usize;
            bits &= bits - 1;
            let key = stack_key(values[lane], lane, w, largest_on_top);
            let mut j = n;
            while j > 0 && order[j - 1].0 < key {
                order[j] = order[j - 1];
                j -= 1;
            }
            order[j] = (key, lane);
            n += 1;
        }
        for (i, &(_, lane)) in order[..n].iter().enumerate() {
            refs[i].write(payload[lane]);
            dists[i].write(values[lane]);
        }
        n
    }
}

/// Panics unless `payload`, `refs` and `dists` each hold `width` entries, the most that
/// [`Float::sort_to_stack_like`] reads or writes.
#[inline(always)]
pub(crate) fn assert_stack_room<R, D>(width: usize, payload: &[u32], refs: &[R], dists: &[D]) {
    assert!(
        payload.len() >= width && refs.len() >= width && dists.len() >= width,
        "sort_to_stack_like needs {width} entries"
    );
}

/// The ordering key of lane `lane` (of `width`) holding `value` in
/// [`Float::sort_to_stack_like`]: `value`'s bits (inverted with `largest_on_top`) with the
/// low `log2(width)` bits replaced by the lane index. Distinct lanes have distinct keys.
#[inline(always)]
pub fn stack_key(value: f32, lane: usize, width: usize, largest_on_top: bool) -> u32 {
    let low = (width.next_power_of_two() - 1) as u32;
    let bits = if largest_on_top {
        !value.to_bits()
    } else {
        value.to_bits()
    };
    (bits & !low) | lane as u32
}

/// [`Float::transpose_rows_like`] value by value: the trait's default, and the native types'
/// form for a partial set of rows.
#[inline(always)]
pub(crate) fn transpose_rows_by_value<F: Float>(proof: F, rows: &[[f32; 8]]) -> [F; 8] {
    assert!(
        rows.len() <= F::WIDTH,
        "{} rows for {} lanes",
        rows.len(),
        F::WIDTH
    );
    let zero = proof.splat_like(0.0).to_array();
    let mut cols = [zero; 8];
    for (i, row) in rows.iter().enumerate() {
        for (c, &x) in cols.iter_mut().zip(row) {
            c.as_mut()[i] = x;
        }
    }
    cols.map(|c| proof.load_array_like(&c))
}

impl Mask for bool {
    const WIDTH: usize = 1;
    #[inline(always)]
    fn splat(b: bool) -> Self {
        b
    }
    #[inline(always)]
    fn from_bitmask(bits: u64) -> Self {
        bits & 1 != 0
    }
    #[inline(always)]
    fn bitmask(self) -> u64 {
        self as u64
    }
    #[inline(always)]
    fn test(self, i: usize) -> bool {
        assert!(i == 0, "lane {i} out of range 0..1");
        self
    }
    #[inline(always)]
    fn any(self) -> bool {
        self
    }
    #[inline(always)]
    fn all(self) -> bool {
        self
    }
}

impl Float for f32 {
    const WIDTH: usize = 1;
    type Mask = bool;
    type Index = [u32; 1];
    type Array = [f32; 1];

    #[inline(always)]
    fn from_array(a: [f32; 1]) -> Self {
        a[0]
    }
    #[inline(always)]
    fn to_array(self) -> [f32; 1] {
        [self]
    }

    #[inline(always)]
    fn load(s: &[f32]) -> Self {
        s[0]
    }
    #[inline(always)]
    fn store(self, s: &mut [f32]) {
        s[0] = self;
    }
    #[inline(always)]
    fn extract(self, i: usize) -> f32 {
        assert!(i == 0, "lane {i} out of range 0..1");
        self
    }
    #[inline(always)]
    fn replace(self, i: usize, v: f32) -> Self {
        assert!(i == 0, "lane {i} out of range 0..1");
        v
    }
    #[inline(always)]
    fn simd_lt(self, o: Self) -> bool {
        self < o
    }
    #[inline(always)]
    fn simd_le(self, o: Self) -> bool {
        self <= o
    }
    #[inline(always)]
    fn simd_gt(self, o: Self) -> bool {
        self > o
    }
    #[inline(always)]
    fn simd_ge(self, o: Self) -> bool {
        self >= o
    }
    #[inline(always)]
    fn simd_eq(self, o: Self) -> bool {
        self == o
    }
    #[inline(always)]
    fn simd_ne(self, o: Self) -> bool {
        self != o
    }
    #[inline(always)]
    fn select(m: bool, a: Self, b: Self) -> Self {
        if m { a } else { b }
    }
    #[inline(always)]
    fn fast_min(self, o: Self) -> Self {
        if self < o { self } else { o }
    }
    #[inline(always)]
    fn fast_max(self, o: Self) -> Self {
        if self > o { self } else { o }
    }
    #[inline(always)]
    fn rcp(self) -> Self {
        1.0 / self
    }
    #[inline(always)]
    fn fma(self, a: Self, b: Self) -> Self {
        f32::mul_add(self, a, b)
    }
    #[inline(always)]
    fn copysign(self, s: Self) -> Self {
        f32::copysign(self, s)
    }
    #[inline(always)]
    fn sign_mask(self) -> bool {
        self.is_sign_negative()
    }
    #[inline(always)]
    fn reduce_min(self) -> f32 {
        f32::min(self, f32::INFINITY)
    }
    #[inline(always)]
    fn reduce_max(self) -> f32 {
        f32::max(self, f32::NEG_INFINITY)
    }
}

macro_rules! wide {
    ($f:ident, $m:ident, $n:literal, $align:literal) => {
        #[doc = concat!("A pack of ", stringify!($n), " `f32` lanes (", stringify!($align),
                                    "-byte aligned); see the [module documentation](self).")]
        #[derive(Clone, Copy, Debug, PartialEq)]
        #[repr(C, align($align))]
        pub struct $f(pub [f32; $n]);

        #[doc = concat!("The comparison mask of [`", stringify!($f), "`]: ", stringify!($n),
                                    " `u32` lanes, each `0` (false) or `!0` (true).")]
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        #[repr(C, align($align))]
        pub struct $m(pub [u32; $n]);

        impl Default for $f {
            #[inline(always)]
            fn default() -> Self {
                Self([0.0; $n])
            }
        }

        impl Default for $m {
            #[inline(always)]
            fn default() -> Self {
                Self([0; $n])
            }
        }

        impl $f {
            /// Number of lanes.
            pub const LANES: usize = $n;

            /// A pack from a lane function.
            #[inline(always)]
            pub fn from_fn(f: impl FnMut(usize) -> f32) -> Self {
                Self(core::array::from_fn(f))
            }
            #[inline(always)]
            fn map(self, f: impl Fn(f32) -> f32) -> Self {
                let mut r = self.0;
                for x in &mut r {
                    *x = f(*x);
                }
                Self(r)
            }
            #[inline(always)]
            fn zip(self, o: Self, f: impl Fn(f32, f32) -> f32) -> Self {
                let mut r = self.0;
                for (x, y) in r.iter_mut().zip(o.0) {
                    *x = f(*x, y);
                }
                Self(r)
            }
            #[inline(always)]
            fn cmp(self, o: Self, f: impl Fn(f32, f32) -> bool) -> $m {
                let mut r = [0u32; $n];
                for i in 0..$n {
                    r[i] = if f(self.0[i], o.0[i]) { !0 } else { 0 };
                }
                $m(r)
            }
        }

        impl From<[f32; $n]> for $f {
            #[inline(always)]
            fn from(a: [f32; $n]) -> Self {
                Self(a)
            }
        }

        impl From<$f> for [f32; $n] {
            #[inline(always)]
            fn from(a: $f) -> Self {
                a.0
            }
        }

        impl core::ops::Add for $f {
            type Output = Self;
            #[inline(always)]
            fn add(self, o: Self) -> Self {
                self.zip(o, |a, b| a + b)
            }
        }
        impl core::ops::Sub for $f {
            type Output = Self;
            #[inline(always)]
            fn sub(self, o: Self) -> Self {
                self.zip(o, |a, b| a - b)
            }
        }
        impl core::ops::Mul for $f {
            type Output = Self;
            #[inline(always)]
            fn mul(self, o: Self) -> Self {
                self.zip(o, |a, b| a * b)
            }
        }
        impl core::ops::Div for $f {
            type Output = Self;
            #[inline(always)]
            fn div(self, o: Self) -> Self {
                self.zip(o, |a, b| a / b)
            }
        }
        impl core::ops::Neg for $f {
            type Output = Self;
            #[inline(always)]
            fn neg(self) -> Self {
                self.map(|a| -a)
            }
        }

        impl Lane for $f {
            #[inline(always)]
            fn splat(v: f32) -> Self {
                Self([v; $n])
            }
            #[inline(always)]
            fn min(self, o: Self) -> Self {
                self.zip(o, f32::min)
            }
            #[inline(always)]
            fn max(self, o: Self) -> Self {
                self.zip(o, f32::max)
            }
            #[inline(always)]
            fn mul_add(self, a: Self, b: Self) -> Self {
                // Two roundings, like `Lane for f32`: the same results on every ISA.
                self * a + b
            }
            #[inline(always)]
            fn abs(self) -> Self {
                self.map(f32::abs)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                self.map(f32::sqrt)
            }
        }

        impl Float for $f {
            const WIDTH: usize = $n;
            type Mask = $m;
            type Index = [u32; $n];
            type Array = [f32; $n];

            #[inline(always)]
            fn from_array(a: [f32; $n]) -> Self {
                Self(a)
            }
            #[inline(always)]
            fn to_array(self) -> [f32; $n] {
                self.0
            }

            #[inline(always)]
            fn load(s: &[f32]) -> Self {
                let mut r = [0.0; $n];
                r.copy_from_slice(&s[..$n]);
                Self(r)
            }
            #[inline(always)]
            fn store(self, s: &mut [f32]) {
                s[..$n].copy_from_slice(&self.0);
            }
            #[inline(always)]
            fn extract(self, i: usize) -> f32 {
                self.0[i]
            }
            #[inline(always)]
            fn replace(mut self, i: usize, v: f32) -> Self {
                self.0[i] = v;
                self
            }
            #[inline(always)]
            fn simd_lt(self, o: Self) -> $m {
                self.cmp(o, |a, b| a < b)
            }
            #[inline(always)]
            fn simd_le(self, o: Self) -> $m {
                self.cmp(o, |a, b| a <= b)
            }
            #[inline(always)]
            fn simd_gt(self, o: Self) -> $m {
                self.cmp(o, |a, b| a > b)
            }
            #[inline(always)]
            fn simd_ge(self, o: Self) -> $m {
                self.cmp(o, |a, b| a >= b)
            }
            #[inline(always)]
            fn simd_eq(self, o: Self) -> $m {
                self.cmp(o, |a, b| a == b)
            }
            #[inline(always)]
            fn simd_ne(self, o: Self) -> $m {
                self.cmp(o, |a, b| a != b)
            }
            #[inline(always)]
            fn select(m: $m, a: Self, b: Self) -> Self {
                let mut r = b.0;
                for i in 0..$n {
                    // Masks are all-ones or zero, so the sign bit decides (`blendv`).
                    if (m.0[i] as i32) < 0 {
                        r[i] = a.0[i];
                    }
                }
                Self(r)
            }
            #[inline(always)]
            fn fast_min(self, o: Self) -> Self {
                self.zip(o, |a, b| if a < b { a } else { b })
            }
            #[inline(always)]
            fn fast_max(self, o: Self) -> Self {
                self.zip(o, |a, b| if a > b { a } else { b })
            }
            #[inline(always)]
            fn rcp(self) -> Self {
                self.map(|a| 1.0 / a)
            }
            #[inline(always)]
            fn fma(self, a: Self, b: Self) -> Self {
                let mut r = self.0;
                for i in 0..$n {
                    r[i] = f32::mul_add(r[i], a.0[i], b.0[i]);
                }
                Self(r)
            }
            #[inline(always)]
            fn copysign(self, s: Self) -> Self {
                self.zip(s, f32::copysign)
            }
            #[inline(always)]
            fn sign_mask(self) -> $m {
                let mut r = [0u32; $n];
                for i in 0..$n {
                    r[i] = ((self.0[i].to_bits() as i32) >> 31) as u32;
                }
                $m(r)
            }
            #[inline(always)]
            fn reduce_min(self) -> f32 {
                // A tree of lane-wise halves, which vectorises; `min` ignores NaN lanes.
                let mut a = self.0;
                let mut w = $n / 2;
                while w > 0 {
                    for i in 0..w {
                        a[i] = f32::min(a[i], a[i + w]);
                    }
                    w /= 2;
                }
                f32::min(a[0], f32::INFINITY)
            }
            #[inline(always)]
            fn reduce_max(self) -> f32 {
                let mut a = self.0;
                let mut w = $n / 2;
                while w > 0 {
                    for i in 0..w {
                        a[i] = f32::max(a[i], a[i + w]);
                    }
                    w /= 2;
                }
                f32::max(a[0], f32::NEG_INFINITY)
            }
        }

        impl core::ops::BitAnd for $m {
            type Output = Self;
            #[inline(always)]
            fn bitand(self, o: Self) -> Self {
                let mut r = self.0;
                for (x, y) in r.iter_mut().zip(o.0) {
                    *x &= y;
                }
                Self(r)
            }
        }
        impl core::ops::BitOr for $m {
            type Output = Self;
            #[inline(always)]
            fn bitor(self, o: Self) -> Self {
                let mut r = self.0;
                for (x, y) in r.iter_mut().zip(o.0) {
                    *x |= y;
                }
                Self(r)
            }
        }
        impl core::ops::BitXor for $m {
            type Output = Self;
            #[inline(always)]
            fn bitxor(self, o: Self) -> Self {
                let mut r = self.0;
                for (x, y) in r.iter_mut().zip(o.0) {
                    *x ^= y;
                }
                Self(r)
            }
        }
        impl core::ops::Not for $m {
            type Output = Self;
            #[inline(always)]
            fn not(self) -> Self {
                let mut r = self.0;
                for x in &mut r {
                    *x = !*x;
                }
                Self(r)
            }
        }

        impl Mask for $m {
            const WIDTH: usize = $n;
            #[inline(always)]
            fn splat(b: bool) -> Self {
                Self([if b { !0 } else { 0 }; $n])
            }
            #[inline(always)]
            fn from_bitmask(bits: u64) -> Self {
                let mut r = [0u32; $n];
                for i in 0..$n {
                    r[i] = 0u32.wrapping_sub(((bits >> i) & 1) as u32);
                }
                Self(r)
            }
            #[inline(always)]
            fn bitmask(self) -> u64 {
                let mut b = 0u64;
                for i in 0..$n {
                    b |= ((self.0[i] >> 31) as u64) << i;
                }
                b
            }
            #[inline(always)]
            fn test(self, i: usize) -> bool {
                self.0[i] != 0
            }
            #[inline(always)]
            fn any(self) -> bool {
                let mut acc = 0u32;
                for x in self.0 {
                    acc |= x;
                }
                acc != 0
            }
            #[inline(always)]
            fn all(self) -> bool {
                let mut acc = !0u32;
                for x in self.0 {
                    acc &= x;
                }
                acc != 0
            }
        }
    };
}

wide!(F32x4, M32x4, 4, 16);
wide!(F32x8, M32x8, 8, 32);
wide!(F32x16, M32x16, 16, 64);

#[cfg(test)]
mod tests {
    use super::*;

    fn check<L: Float>() {
        let n = L::WIDTH;
        let xs: Vec<f32> = (0..n).map(|i| i as f32 - 2.5).collect();
        let a = L::load(&xs);
        let b = L::splat(0.0);
        let lt = a.simd_lt(b);
        for (i, &x) in xs.iter().enumerate() {
            assert_eq!(lt.test(i), x < 0.0);
            assert_eq!(a.extract(i), x);
        }
        assert_eq!(lt.bitmask(), L::Mask::from_bitmask(lt.bitmask()).bitmask());
        assert!(lt.any());
        assert_eq!(lt.all(), n == 1);
        assert!(L::Mask::splat(true).all() && L::Mask::splat(false).none());
        let s = L::select(lt, L::splat(1.0), L::splat(2.0));
        let mut out = vec![0.0; n];
        s.store(&mut out);
        for (o, x) in out.iter().zip(&xs) {
            assert_eq!(*o, if *x < 0.0 { 1.0 } else { 2.0 });
        }
        assert_eq!(a.reduce_min(), -2.5);
        assert_eq!(a.reduce_max(), xs[n - 1]);
        let nan = a.replace(0, f32::NAN);
        assert!(nan.is_nan().test(0));
        assert_eq!(nan.reduce_min(), if n == 1 { f32::INFINITY } else { -1.5 });
        assert_eq!(L::splat(4.0).rcp().extract(0), 0.25);
        assert_eq!(
            L::splat(2.0).fma(L::splat(3.0), L::splat(1.0)).extract(0),
            7.0
        );
        assert!(L::splat(-0.0).sign_mask().all());
        assert_eq!(L::splat(f32::NAN).fast_min(L::splat(1.0)).extract(0), 1.0);
        assert_eq!(L::splat(3.0).copysign(L::splat(-1.0)).extract(0), -3.0);
    }

    #[test]
    fn every_width_behaves() {
        check::<f32>();
        check::<F32x4>();
        check::<F32x8>();
        check::<F32x16>();
    }

    #[test]
    fn vec3_over_wide_lanes() {
        use crate::Vec3;
        let a = Vec3::<F32x8>::broadcast(Vec3::new(1.0, 0.0, 0.0));
        let b = Vec3::<F32x8>::broadcast(Vec3::new(0.0, 1.0, 0.0));
        let c = a.cross(b);
        for i in 0..8 {
            assert_eq!(c.lane(i), Vec3::new(0.0, 0.0, 1.0));
        }
        assert!(a.dot(b).simd_eq(F32x8::splat(0.0)).all());
    }
}
