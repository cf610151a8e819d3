//! The [`Lane`] trait: what a `Vec3` component must offer.

use core::ops::{Add, Div, Mul, Neg, Sub};

/// One component type of a [`crate::Vec3`]: a single `f32`, or (with the SIMD layer) a
/// structure-of-arrays vector of several `f32` lanes that all take the same operation.
pub trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// Every lane set to `v`.
    fn splat(v: f32) -> Self;
    /// Lane-wise minimum; where one side is NaN the other is returned (IEEE `minNum`).
    fn min(self, other: Self) -> Self;
    /// Lane-wise maximum; where one side is NaN the other is returned (IEEE `maxNum`).
    fn max(self, other: Self) -> Self;
    /// Lane-wise `self * a + b`, fused where the hardware has FMA.
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// Lane-wise absolute value.
    fn abs(self) -> Self;
    /// Lane-wise square root.
    fn sqrt(self) -> Self;
}

impl Lane for f32 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        f32::min(self, other)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        f32::max(self, other)
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        // A plain multiply-add: `f32::mul_add` becomes a slow libm call where FMA is not a
        // compile-time target feature, and the scalar path must stay fast everywhere.
        self * a + b
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f32::abs(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
}
