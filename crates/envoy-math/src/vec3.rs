//! [`Vec3<L>`]: a three-vector generic over its lane type.

use crate::{Float, Lane};
use core::ops::{Add, AddAssign, Div, Index, Mul, Neg, Sub, SubAssign};

/// A three-component vector whose components are of lane type `L` (`f32` by default).
///
/// With `L = f32` this is an ordinary point or direction; with a wide lane it is a
/// structure-of-arrays pack of several vectors, processed together.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C)]
pub struct Vec3<L = f32> {
    /// The x component.
    pub x: L,
    /// The y component.
    pub y: L,
    /// The z component.
    pub z: L,
}

// SAFETY: `Vec3<f32>` is `repr(C)` with three `f32` fields: no padding, every bit pattern valid.
unsafe impl bytemuck::Zeroable for Vec3<f32> {}
// SAFETY: as above; `f32` is `Pod`, and a `repr(C)` struct of three of them has no padding.
unsafe impl bytemuck::Pod for Vec3<f32> {}

/// One of the three coordinate axes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Axis {
    /// The x axis (index 0).
    X = 0,
    /// The y axis (index 1).
    Y = 1,
    /// The z axis (index 2).
    Z = 2,
}

impl Axis {
    /// All three axes, in order.
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];
    /// The axis as an index 0, 1 or 2.
    #[inline]
    pub const fn index(self) -> usize {
        self as usize
    }
}

impl<L: Lane> Vec3<L> {
    /// A vector from its three components.
    #[inline(always)]
    pub const fn new(x: L, y: L, z: L) -> Self {
        Self { x, y, z }
    }
    /// All three components equal to `v`.
    #[inline(always)]
    pub fn splat(v: L) -> Self {
        Self::new(v, v, v)
    }
    /// The dot product.
    #[inline(always)]
    pub fn dot(self, o: Self) -> L {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    /// The cross product `self × o`.
    #[inline(always)]
    pub fn cross(self, o: Self) -> Self {
        Self::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }
    /// Component-wise minimum.
    #[inline(always)]
    pub fn min(self, o: Self) -> Self {
        Self::new(self.x.min(o.x), self.y.min(o.y), self.z.min(o.z))
    }
    /// Component-wise maximum.
    #[inline(always)]
    pub fn max(self, o: Self) -> Self {
        Self::new(self.x.max(o.x), self.y.max(o.y), self.z.max(o.z))
    }
    /// Component-wise product.
    #[inline(always)]
    pub fn mul_elem(self, o: Self) -> Self {
        Self::new(self.x * o.x, self.y * o.y, self.z * o.z)
    }
    /// Component-wise absolute value.
    #[inline(always)]
    pub fn abs(self) -> Self {
        Self::new(self.x.abs(), self.y.abs(), self.z.abs())
    }
    /// Squared Euclidean length.
    #[inline(always)]
    pub fn length_squared(self) -> L {
        self.dot(self)
    }
    /// Euclidean length.
    #[inline(always)]
    pub fn length(self) -> L {
        self.dot(self).sqrt()
    }
    /// `self` scaled by the lane `s`.
    #[inline(always)]
    pub fn scale(self, s: L) -> Self {
        Self::new(self.x * s, self.y * s, self.z * s)
    }
}

impl<L: Float> Vec3<L> {
    /// Every lane set to the scalar vector `v`.
    #[inline(always)]
    pub fn broadcast(v: Vec3<f32>) -> Self {
        Self::new(L::splat(v.x), L::splat(v.y), L::splat(v.z))
    }
    /// [`Vec3::broadcast`] without a CPU check: `proof` is any value of `L`, which shows its
    /// ISA is usable ([`Float::splat_like`]). The form for hot paths with native lane types.
    #[inline(always)]
    pub fn broadcast_like(proof: L, v: Vec3<f32>) -> Self {
        Self::new(
            proof.splat_like(v.x),
            proof.splat_like(v.y),
            proof.splat_like(v.z),
        )
    }
    /// Lane `i` as a scalar vector (panics when `i >= L::WIDTH`).
    #[inline(always)]
    pub fn lane(self, i: usize) -> Vec3<f32> {
        Vec3::new(self.x.extract(i), self.y.extract(i), self.z.extract(i))
    }
    /// This vector with lane `i` set to `v` (panics when `i >= L::WIDTH`).
    #[inline(always)]
    pub fn replace_lane(self, i: usize, v: Vec3<f32>) -> Self {
        Self::new(
            self.x.replace(i, v.x),
            self.y.replace(i, v.y),
            self.z.replace(i, v.z),
        )
    }
    /// Lane-wise `if m { a } else { b }`, per component.
    #[inline(always)]
    pub fn select(m: L::Mask, a: Self, b: Self) -> Self {
        Self::new(
            L::select(m, a.x, b.x),
            L::select(m, a.y, b.y),
            L::select(m, a.z, b.z),
        )
    }
    /// Component-wise correctly rounded reciprocal.
    #[inline(always)]
    pub fn rcp(self) -> Self {
        Self::new(self.x.rcp(), self.y.rcp(), self.z.rcp())
    }
}

impl Vec3<f32> {
    /// The zero vector.
    pub const ZERO: Self = Self::new(0.0, 0.0, 0.0);
    /// The vector (1, 1, 1).
    pub const ONE: Self = Self::new(1.0, 1.0, 1.0);

    /// The vector scaled to unit length (NaN components for the zero vector).
    #[inline]
    pub fn normalize(self) -> Self {
        self * (1.0 / self.length())
    }
    /// The component along `axis`.
    #[inline(always)]
    pub fn axis(self, axis: Axis) -> f32 {
        self[axis.index()]
    }
    /// The largest component.
    #[inline]
    pub fn max_element(self) -> f32 {
        self.x.max(self.y).max(self.z)
    }
    /// The smallest component.
    #[inline]
    pub fn min_element(self) -> f32 {
        self.x.min(self.y).min(self.z)
    }
    /// The axis of the largest component (x on ties).
    #[inline]
    pub fn max_axis(self) -> Axis {
        if self.x >= self.y && self.x >= self.z {
            Axis::X
        } else if self.y >= self.z {
            Axis::Y
        } else {
            Axis::Z
        }
    }
    /// True when every component is finite (not NaN, not infinite).
    #[inline]
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
    /// True when any component is NaN.
    #[inline]
    pub fn is_nan(self) -> bool {
        self.x.is_nan() || self.y.is_nan() || self.z.is_nan()
    }
    /// Component-wise reciprocal `1 / self` (±inf for zero components).
    #[inline(always)]
    pub fn recip(self) -> Self {
        Self::new(1.0 / self.x, 1.0 / self.y, 1.0 / self.z)
    }
    /// The components as an array.
    #[inline(always)]
    pub const fn to_array(self) -> [f32; 3] {
        [self.x, self.y, self.z]
    }
    /// A vector from an array.
    #[inline(always)]
    pub const fn from_array(a: [f32; 3]) -> Self {
        Self::new(a[0], a[1], a[2])
    }
}

impl Index<usize> for Vec3<f32> {
    type Output = f32;
    #[inline(always)]
    fn index(&self, i: usize) -> &f32 {
        match i {
            0 => &self.x,
            1 => &self.y,
            2 => &self.z,
            _ => panic!("Vec3 index {i} out of range 0..3"),
        }
    }
}

impl From<[f32; 3]> for Vec3<f32> {
    #[inline(always)]
    fn from(a: [f32; 3]) -> Self {
        Self::from_array(a)
    }
}

impl From<Vec3<f32>> for [f32; 3] {
    #[inline(always)]
    fn from(v: Vec3<f32>) -> Self {
        v.to_array()
    }
}

#[cfg(feature = "glam")]
impl From<glam::Vec3> for Vec3<f32> {
    #[inline(always)]
    fn from(v: glam::Vec3) -> Self {
        Self::new(v.x, v.y, v.z)
    }
}

#[cfg(feature = "glam")]
impl From<Vec3<f32>> for glam::Vec3 {
    #[inline(always)]
    fn from(v: Vec3<f32>) -> Self {
        glam::Vec3::new(v.x, v.y, v.z)
    }
}

#[cfg(feature = "mint")]
impl From<mint::Vector3<f32>> for Vec3<f32> {
    #[inline(always)]
    fn from(v: mint::Vector3<f32>) -> Self {
        Self::new(v.x, v.y, v.z)
    }
}

#[cfg(feature = "mint")]
impl From<mint::Point3<f32>> for Vec3<f32> {
    #[inline(always)]
    fn from(v: mint::Point3<f32>) -> Self {
        Self::new(v.x, v.y, v.z)
    }
}

#[cfg(feature = "mint")]
impl From<Vec3<f32>> for mint::Vector3<f32> {
    #[inline(always)]
    fn from(v: Vec3<f32>) -> Self {
        mint::Vector3 {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl<L: Lane> Add for Vec3<L> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl<L: Lane> Sub for Vec3<L> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

impl<L: Lane> Neg for Vec3<L> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        Self::new(-self.x, -self.y, -self.z)
    }
}

impl Mul<f32> for Vec3<f32> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, s: f32) -> Self {
        Self::new(self.x * s, self.y * s, self.z * s)
    }
}

impl Mul<Vec3<f32>> for f32 {
    type Output = Vec3<f32>;
    #[inline(always)]
    fn mul(self, v: Vec3<f32>) -> Vec3<f32> {
        v * self
    }
}

impl Div<f32> for Vec3<f32> {
    type Output = Self;
    #[inline(always)]
    fn div(self, s: f32) -> Self {
        Self::new(self.x / s, self.y / s, self.z / s)
    }
}

impl<L: Lane> AddAssign for Vec3<L> {
    #[inline(always)]
    fn add_assign(&mut self, o: Self) {
        *self = *self + o;
    }
}

impl<L: Lane> SubAssign for Vec3<L> {
    #[inline(always)]
    fn sub_assign(&mut self, o: Self) {
        *self = *self - o;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cross_is_right_handed() {
        let x = Vec3::new(1.0, 0.0, 0.0);
        let y = Vec3::new(0.0, 1.0, 0.0);
        assert_eq!(x.cross(y), Vec3::new(0.0, 0.0, 1.0));
        assert_eq!(x.dot(y), 0.0);
    }

    #[test]
    fn max_axis_and_index() {
        let v = Vec3::new(1.0, 5.0, -7.0);
        assert_eq!(v.max_axis(), Axis::Y);
        assert_eq!(v[2], -7.0);
        assert_eq!(v.abs().max_axis(), Axis::Z);
    }

    #[test]
    fn min_max_ignore_nan() {
        let a = Vec3::new(f32::NAN, 1.0, 2.0);
        let b = Vec3::new(3.0, f32::NAN, 0.0);
        assert_eq!(a.min(b), Vec3::new(3.0, 1.0, 0.0));
        assert_eq!(a.max(b), Vec3::new(3.0, 1.0, 2.0));
    }
}
