//! [`Aabb`]: the axis-aligned bounding box.

use crate::{Axis, Vec3};

/// An axis-aligned bounding box, `min` ≤ `max` per axis when valid.
///
/// [`Aabb::EMPTY`] (min = +inf, max = −inf) is the identity of [`Aabb::union`], so boxes are
/// accumulated by starting from it and growing.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C)]
pub struct Aabb {
    /// The minimum corner.
    pub min: Vec3,
    /// The maximum corner.
    pub max: Vec3,
}

// SAFETY: `Aabb` is `repr(C)` with two `Vec3<f32>` fields (each `Pod`, 12 bytes, align 4): no
// padding, and every bit pattern is a valid value.
unsafe impl bytemuck::Zeroable for Aabb {}
// SAFETY: as above.
unsafe impl bytemuck::Pod for Aabb {}

impl Aabb {
    /// The six coordinates `[min.x, min.y, min.z, max.x, max.y, max.z]`, by reference.
    #[inline(always)]
    pub fn as_array(&self) -> &[f32; 6] {
        bytemuck::cast_ref(self)
    }
}

impl Default for Aabb {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl Aabb {
    /// The empty box: contains nothing, and is the identity for [`Aabb::union`].
    pub const EMPTY: Self = Self {
        min: Vec3::new(f32::INFINITY, f32::INFINITY, f32::INFINITY),
        max: Vec3::new(f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY),
    };

    /// A box from its two corners (not reordered).
    #[inline(always)]
    pub const fn new(min: Vec3, max: Vec3) -> Self {
        Self { min, max }
    }

    /// The smallest box holding one point.
    #[inline(always)]
    pub const fn from_point(p: Vec3) -> Self {
        Self { min: p, max: p }
    }

    /// The smallest box holding every point of `points` (empty for none).
    pub fn from_points<I: IntoIterator<Item = Vec3>>(points: I) -> Self {
        points.into_iter().fold(Self::EMPTY, |b, p| b.grow_point(p))
    }

    /// This box grown to hold `p`.
    #[inline(always)]
    pub fn grow_point(self, p: Vec3) -> Self {
        Self::new(self.min.min(p), self.max.max(p))
    }

    /// The smallest box holding both.
    #[inline(always)]
    pub fn union(self, o: Self) -> Self {
        Self::new(self.min.min(o.min), self.max.max(o.max))
    }

    /// [`Aabb::union`] for boxes known to hold no NaN (such as the validated primitive boxes
    /// inside a builder): plain compare-and-select per coordinate, one `minss`/`maxss` each,
    /// instead of the NaN-aware `f32::min`/`f32::max` sequence. With a NaN the result is
    /// unspecified (but no UB).
    #[inline(always)]
    pub fn union_finite(self, o: Self) -> Self {
        #[inline(always)]
        fn lo(a: f32, b: f32) -> f32 {
            if a < b { a } else { b }
        }
        #[inline(always)]
        fn hi(a: f32, b: f32) -> f32 {
            if a > b { a } else { b }
        }
        Self::new(
            Vec3::new(
                lo(self.min.x, o.min.x),
                lo(self.min.y, o.min.y),
                lo(self.min.z, o.min.z),
            ),
            Vec3::new(
                hi(self.max.x, o.max.x),
                hi(self.max.y, o.max.y),
                hi(self.max.z, o.max.z),
            ),
        )
    }

    /// [`Aabb::grow_point`] for a point known to hold no NaN (see [`Aabb::union_finite`]).
    #[inline(always)]
    pub fn grow_point_finite(self, p: Vec3) -> Self {
        self.union_finite(Self::from_point(p))
    }

    /// The overlap of both (may be empty, i.e. invalid).
    #[inline(always)]
    pub fn intersection(self, o: Self) -> Self {
        Self::new(self.min.max(o.min), self.max.min(o.max))
    }

    /// True when min ≤ max on every axis (a point box is valid; the empty box is not).
    #[inline]
    pub fn is_valid(&self) -> bool {
        self.min.x <= self.max.x && self.min.y <= self.max.y && self.min.z <= self.max.z
    }

    /// True when this box holds nothing.
    #[inline]
    pub fn is_empty(&self) -> bool {
        !self.is_valid()
    }

    /// `max − min` (negative for the empty box).
    #[inline(always)]
    pub fn extent(&self) -> Vec3 {
        self.max - self.min
    }

    /// The centre point.
    #[inline(always)]
    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    /// The full surface area `2·(xy + yz + zx)`; 0 for an empty box.
    #[inline]
    pub fn surface_area(&self) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        let e = self.extent();
        2.0 * (e.x * e.y + e.y * e.z + e.z * e.x)
    }

    /// Half the surface area, `xy + yz + zx` — what SAH ratios need; 0 for an empty box.
    #[inline]
    pub fn half_area(&self) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        let e = self.extent();
        e.x * e.y + e.y * e.z + e.z * e.x
    }

    /// The axis along which the box is longest.
    #[inline]
    pub fn largest_axis(&self) -> Axis {
        self.extent().max_axis()
    }

    /// True when `p` lies inside or on the boundary.
    #[inline]
    pub fn contains_point(&self, p: Vec3) -> bool {
        p.x >= self.min.x
            && p.y >= self.min.y
            && p.z >= self.min.z
            && p.x <= self.max.x
            && p.y <= self.max.y
            && p.z <= self.max.z
    }

    /// True when `o` lies entirely inside this box (an empty `o` always does).
    #[inline]
    pub fn contains(&self, o: &Aabb) -> bool {
        o.is_empty() || (self.contains_point(o.min) && self.contains_point(o.max))
    }

    /// True when every coordinate is finite.
    #[inline]
    pub fn is_finite(&self) -> bool {
        self.min.is_finite() && self.max.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_is_union_identity() {
        let b = Aabb::new(Vec3::new(-1.0, 0.0, 2.0), Vec3::new(1.0, 3.0, 4.0));
        assert_eq!(Aabb::EMPTY.union(b), b);
        assert!(Aabb::EMPTY.is_empty());
        assert_eq!(Aabb::EMPTY.surface_area(), 0.0);
    }

    #[test]
    fn finite_union_matches_union() {
        let a = Aabb::new(Vec3::new(-1.0, 2.0, 0.0), Vec3::new(1.0, 3.0, 0.5));
        let b = Aabb::new(Vec3::new(0.0, -2.0, 0.25), Vec3::new(4.0, 2.5, 0.3));
        assert_eq!(a.union_finite(b), a.union(b));
        assert_eq!(Aabb::EMPTY.union_finite(a), a);
        assert_eq!(
            a.grow_point_finite(Vec3::splat(9.0)),
            a.grow_point(Vec3::splat(9.0))
        );
    }

    #[test]
    fn area_and_axis() {
        let b = Aabb::new(Vec3::ZERO, Vec3::new(1.0, 2.0, 3.0));
        assert_eq!(b.surface_area(), 22.0);
        assert_eq!(b.half_area(), 11.0);
        assert_eq!(b.largest_axis(), Axis::Z);
        assert!(b.contains_point(Vec3::new(1.0, 2.0, 3.0)));
        assert!(!b.contains_point(Vec3::new(1.0, 2.0, 3.1)));
    }

    #[test]
    fn from_points_bounds_all() {
        let b = Aabb::from_points([Vec3::new(1.0, -2.0, 0.5), Vec3::new(-1.0, 4.0, 0.0)]);
        assert_eq!(b.min, Vec3::new(-1.0, -2.0, 0.0));
        assert_eq!(b.max, Vec3::new(1.0, 4.0, 0.5));
    }
}
