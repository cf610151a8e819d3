//! The builders' box in one SSE register pair: [`SimdBox`], shared by the binned builder and
//! the spatial-split builder's binning and clipping.

use envoy_math::{Aabb, Float, Lane, Mask, Vec3};

/// Four `f32` lanes, of which the builders use three (x, y, z; the fourth stays 0): one SSE
/// register on x86-64 (SSE2 is part of the base ISA, so no run-time dispatch is needed), the
/// portable type elsewhere. Every operation below is one vector instruction on x86-64, so a
/// box union is two instructions instead of six.
#[cfg(target_arch = "x86_64")]
pub(crate) type F4 = envoy_math::x86::F32x4Sse;
#[cfg(not(target_arch = "x86_64"))]
pub(crate) type F4 = envoy_math::F32x4;

/// A box as the builder stores it: the minimum corner and the *negated* maximum corner, so
/// that the union of two boxes is a single lane-wise minimum over both halves (the trick of
/// Embree's and tinybvh's binning). The empty box is all +∞. 32 bytes, one per primitive.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
pub(crate) struct SimdBox {
    /// The minimum corner (lane 3 unused).
    pub(crate) lo: F4,
    /// The maximum corner, negated (lane 3 unused).
    pub(crate) neg_hi: F4,
}

impl SimdBox {
    /// The empty box (+∞ everywhere).
    #[inline(always)]
    pub(crate) fn empty() -> Self {
        Self {
            lo: F4::splat(f32::INFINITY),
            neg_hi: F4::splat(f32::INFINITY),
        }
    }

    #[inline(always)]
    pub(crate) fn from_aabb(b: &Aabb) -> Self {
        Self {
            lo: F4::from_array([b.min.x, b.min.y, b.min.z, 0.0]),
            neg_hi: F4::from_array([-b.max.x, -b.max.y, -b.max.z, 0.0]),
        }
    }

    #[inline(always)]
    pub(crate) fn to_aabb(self) -> Aabb {
        let (l, h) = (self.lo.to_array(), (-self.neg_hi).to_array());
        Aabb::new(Vec3::new(l[0], l[1], l[2]), Vec3::new(h[0], h[1], h[2]))
    }

    /// Twice the box centre (`min + max`): centres are only compared and binned, so the
    /// halving is never needed.
    #[inline(always)]
    pub(crate) fn centre2(&self) -> F4 {
        self.lo - self.neg_hi
    }

    #[inline(always)]
    pub(crate) fn union(self, o: Self) -> Self {
        Self {
            lo: self.lo.fast_min(o.lo),
            neg_hi: self.neg_hi.fast_min(o.neg_hi),
        }
    }

    #[inline(always)]
    pub(crate) fn grow(&mut self, p: F4) {
        self.lo = self.lo.fast_min(p);
        self.neg_hi = self.neg_hi.fast_min(-p);
    }

    /// The overlap of both (may be empty: see [`SimdBox::or_empty`]).
    #[inline(always)]
    pub(crate) fn intersection(self, o: Self) -> Self {
        Self {
            lo: self.lo.fast_max(o.lo),
            neg_hi: self.neg_hi.fast_max(o.neg_hi),
        }
    }

    /// True when min ≤ max on every axis (the empty box is not valid).
    #[inline(always)]
    pub(crate) fn is_valid(&self) -> bool {
        self.lo.simd_le(-self.neg_hi).bitmask() & 0b111 == 0b111
    }

    /// The box, or the empty box when it is not valid (so that every empty box is all +∞,
    /// as unions and [`SimdBox::half_area`] expect).
    #[inline(always)]
    pub(crate) fn or_empty(self) -> Self {
        if self.is_valid() { self } else { Self::empty() }
    }

    /// [`SimdBox::to_aabb`], giving [`Aabb::EMPTY`] for an invalid box.
    #[cfg(test)]
    pub(crate) fn to_aabb_or_empty(self) -> Aabb {
        if self.is_valid() {
            self.to_aabb()
        } else {
            Aabb::EMPTY
        }
    }

    /// The minimum on axis `axis`.
    #[inline(always)]
    pub(crate) fn min_at(&self, axis: usize) -> f32 {
        self.lo.extract(axis)
    }

    /// The maximum on axis `axis`.
    #[inline(always)]
    pub(crate) fn max_at(&self, axis: usize) -> f32 {
        -self.neg_hi.extract(axis)
    }

    /// The box with its minimum on axis `A` set to `v`.
    #[inline(always)]
    pub(crate) fn with_min<const A: usize>(self, v: f32) -> Self {
        Self {
            lo: self.lo.replace(A, v),
            ..self
        }
    }

    /// The box with its maximum on axis `A` set to `v`.
    #[inline(always)]
    pub(crate) fn with_max<const A: usize>(self, v: f32) -> Self {
        Self {
            neg_hi: self.neg_hi.replace(A, -v),
            ..self
        }
    }

    /// `max − min` per axis.
    #[inline(always)]
    pub(crate) fn extent(&self) -> F4 {
        -self.neg_hi - self.lo
    }

    /// Half the surface area (`SahCost`'s unit); 0 for the empty box.
    #[inline(always)]
    pub(crate) fn half_area(&self) -> f32 {
        let e = self.extent().to_array();
        let a = e[0] * e[1] + e[1] * e[2] + e[2] * e[0];
        if e[0] >= 0.0 { a } else { 0.0 }
    }
}
