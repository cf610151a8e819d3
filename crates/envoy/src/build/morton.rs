//! Morton codes (Z-order curve keys) of primitive centres, for the LBVH builder.
//!
//! A centre is quantised to a `2^k` grid over the bounds of all centres and the bits of its
//! three grid coordinates are interleaved (`… z1 y1 x1 z0 y0 x0`), so sorting by the code orders
//! primitives along a Z-shaped space-filling curve: nearby codes are nearby in space (Morton
//! 1966; used for BVHs by Lauterbach et al. 2009 and Karras 2012).

use envoy_math::{Aabb, Vec3};
use rayon::prelude::*;

/// How many bits a Morton code has.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum MortonBits {
    /// 30-bit codes, 10 bits per axis (a 1024³ grid): fewest sort passes.
    #[default]
    Bits30,
    /// 63-bit codes, 21 bits per axis: for very large or very unevenly spread scenes.
    Bits63,
}

impl MortonBits {
    /// Significant bits in a code.
    pub const fn total_bits(self) -> u32 {
        match self {
            MortonBits::Bits30 => 30,
            MortonBits::Bits63 => 63,
        }
    }
    /// Bits per axis.
    pub const fn bits_per_axis(self) -> u32 {
        self.total_bits() / 3
    }
}

/// Spreads the low 10 bits of `v` so that two zero bits separate each (`abc` → `a00b00c`).
#[inline]
pub const fn spread_bits_10(v: u32) -> u32 {
    let mut x = v & 0x3ff;
    x = (x | (x << 16)) & 0x0300_00ff;
    x = (x | (x << 8)) & 0x0300_f00f;
    x = (x | (x << 4)) & 0x030c_30c3;
    x = (x | (x << 2)) & 0x0924_9249;
    x
}

/// `spread_bits_10` for every 10-bit value: one L1-resident lookup per axis replaces the five
/// shift-and-mask steps in the hot loop of 30-bit codes.
static SPREAD_10: [u32; 1024] = {
    let mut t = [0u32; 1024];
    let mut i = 0;
    while i < 1024 {
        t[i] = spread_bits_10(i as u32);
        i += 1;
    }
    t
};

/// [`spread_bits_10`] by table lookup (one L1-resident load instead of five shift-and-mask
/// steps); bits of `v` above the low 10 are ignored.
#[inline(always)]
pub fn spread_bits_10_lookup(v: u32) -> u32 {
    SPREAD_10[(v & 0x3ff) as usize]
}

/// Spreads the low 21 bits of `v` so that two zero bits separate each.
#[inline]
pub fn spread_bits_21(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

/// The Morton code of a point already mapped to the unit cube (coordinates clamped to [0, 1]).
#[inline]
pub fn morton_code(unit: Vec3, bits: MortonBits) -> u64 {
    let scale = ((1u64 << bits.bits_per_axis()) - 1) as f32;
    let q = |c: f32| (c.clamp(0.0, 1.0) * scale) as u64;
    let (x, y, z) = (q(unit.x), q(unit.y), q(unit.z));
    match bits {
        MortonBits::Bits30 => {
            // `q` yields at most 1023 here (clamped), so the lookups are in range.
            (SPREAD_10[x as usize] | (SPREAD_10[y as usize] << 1) | (SPREAD_10[z as usize] << 2))
                as u64
        }
        MortonBits::Bits63 => {
            spread_bits_21(x) | (spread_bits_21(y) << 1) | (spread_bits_21(z) << 2)
        }
    }
}

/// Bounds of the centres of the boxes named by `ids`, in parallel.
pub fn centroid_bounds(boxes: &[Aabb], ids: &[u32]) -> Aabb {
    ids.par_chunks(1 << 14)
        .map(|c| {
            c.iter().fold(Aabb::EMPTY, |b, &i| {
                b.grow_point(boxes[i as usize].center())
            })
        })
        .reduce(|| Aabb::EMPTY, Aabb::union_finite)
}

/// Bounds of `min + max` (twice the centre) of every box, or `None` when some box is empty or
/// not finite. One parallel pass: the LBVH's validity check and centroid bounds at once.
pub fn centre_sum_bounds_if_all_valid(boxes: &[Aabb]) -> Option<Aabb> {
    let check = super::BoxCheck::of(boxes);
    check.all(boxes.len()).then_some(check.centre_sums)
}

/// Bounds of `min + max` (twice the centre) of the boxes named by `ids`, in parallel.
pub fn centre_sum_bounds(boxes: &[Aabb], ids: &[u32]) -> Aabb {
    ids.par_chunks(1 << 14)
        .map(|c| {
            c.iter().fold(Aabb::EMPTY, |b, &i| {
                let x = &boxes[i as usize];
                b.grow_point_finite(x.min + x.max)
            })
        })
        .reduce(|| Aabb::EMPTY, Aabb::union_finite)
}

/// How far apart, on average, the centres of consecutive primitives in `ids` are, as a
/// fraction of the diagonal of those centres' bounds: 0 for a list that walks the scene in
/// small steps, about 1/3 for one in random order. Measured on at most [`ORDER_SAMPLES`]
/// evenly spread consecutive pairs (the bounds too are those of the sampled centres), so it
/// costs microseconds and is deterministic. 0 for fewer than two primitives, for centres that
/// all coincide, and where the distances overflow `f32`.
///
/// Shared meshes, in file order: the procedural sphere 0.002, sponza 0.004, the 3.5M-triangle
/// dragon 0.041, the 871K one 0.043, the bunny 0.14, the armadillo 0.30.
pub fn order_incoherence(boxes: &[Aabb], ids: &[u32]) -> f32 {
    let n = ids.len();
    if n < 2 {
        return 0.0;
    }
    let step = (n / ORDER_SAMPLES).max(1);
    let centre = |i: usize| boxes[ids[i] as usize].center();
    let (mut sum, mut pairs, mut bounds) = (0.0f32, 0u32, Aabb::EMPTY);
    for i in (0..n - 1).step_by(step) {
        let (a, b) = (centre(i), centre(i + 1));
        sum += (b - a).length();
        pairs += 1;
        bounds = bounds.grow_point(a).grow_point(b);
    }
    let diagonal = bounds.extent().length();
    let incoherence = sum / pairs as f32 / diagonal;
    if diagonal > 0.0 && incoherence.is_finite() {
        incoherence
    } else {
        0.0
    }
}

/// Consecutive pairs that [`order_incoherence`] looks at.
pub const ORDER_SAMPLES: usize = 4096;

/// The Morton code of each primitive in `ids` (box centres quantised over `bounds`), computed
/// in parallel into `codes` (whose memory is reused).
pub fn morton_codes(
    boxes: &[Aabb],
    ids: &[u32],
    bounds: &Aabb,
    bits: MortonBits,
    codes: &mut Vec<u64>,
) {
    let e = bounds.extent();
    // A flat axis (all centres in a plane) maps to 0 rather than dividing by zero.
    let inv = |x: f32| if x > 0.0 { 1.0 / x } else { 0.0 };
    let inv_extent = Vec3::new(inv(e.x), inv(e.y), inv(e.z));
    let min = bounds.min;
    ids.par_iter()
        .with_min_len(1 << 12)
        .map(|&i| {
            let c = boxes[i as usize].center();
            morton_code((c - min).mul_elem(inv_extent), bits)
        })
        .collect_into_vec(codes);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spreading_interleaves() {
        assert_eq!(spread_bits_10(0b111), 0b1001001);
        assert_eq!(spread_bits_10(0x3ff), 0x0924_9249);
        assert_eq!(spread_bits_21(0b11), 0b1001);
        assert_eq!(spread_bits_21(0x1f_ffff), 0x1249_2492_4924_9249);
    }

    #[test]
    fn incoherence_measures_the_steps_between_neighbours() {
        let line: Vec<Aabb> = (0..10_000)
            .map(|i| Aabb::from_point(Vec3::new(i as f32, 0.0, 0.0)))
            .collect();
        let ids: Vec<u32> = (0..line.len() as u32).collect();
        // Sampled pairs are one unit apart on a sampled span of about 10^4.
        let walk = order_incoherence(&line, &ids);
        assert!(walk > 0.0 && walk < 1e-3, "{walk}");
        // Random order: the mean distance of two uniform points on a segment is a third of it.
        let mut rng = crate::rays::Pcg32::new(5);
        let mut shuffled = ids.clone();
        for i in (1..shuffled.len()).rev() {
            shuffled.swap(i, rng.next_u32() as usize % (i + 1));
        }
        let random = order_incoherence(&line, &shuffled);
        assert!((0.25..0.42).contains(&random), "{random}");
        // Fewer than two primitives, or all in one point: nothing to measure.
        assert_eq!(order_incoherence(&line, &ids[..1]), 0.0);
        let point = vec![Aabb::from_point(Vec3::ONE); 100];
        assert_eq!(order_incoherence(&point, &ids[..100]), 0.0);
        // Centres so far apart that their distance overflows.
        let far = [
            Aabb::from_point(Vec3::splat(-3e38)),
            Aabb::from_point(Vec3::splat(3e38)),
        ];
        assert_eq!(order_incoherence(&far, &ids[..2]), 0.0);
    }

    #[test]
    fn codes_follow_the_z_curve() {
        for bits in [MortonBits::Bits30, MortonBits::Bits63] {
            assert_eq!(morton_code(Vec3::ZERO, bits), 0);
            let all = morton_code(Vec3::ONE, bits);
            assert_eq!(all, (1u64 << bits.total_bits()) - 1);
            // x is the lowest bit of each triple, z the highest.
            let x = morton_code(Vec3::new(1.0, 0.0, 0.0), bits);
            let z = morton_code(Vec3::new(0.0, 0.0, 1.0), bits);
            assert_eq!(x << 2, z);
            // NaN and out-of-range inputs clamp instead of overflowing.
            let _ = morton_code(Vec3::new(f32::NAN, -5.0, 7.0), bits);
        }
    }
}
