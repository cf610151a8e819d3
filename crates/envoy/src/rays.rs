//! The standard ray sets every benchmark and test uses, generated from a seed.
//!
//! - **primary**: a pinhole camera outside the bounds, looking at their centre; one ray per
//!   pixel of a square image, row by row from the top-left (for `count` rays the image is
//!   `⌈√count⌉` pixels wide and the first `count` pixels are emitted).
//! - **incoherent**: origin uniform in the bounds, direction uniform on the sphere.
//! - **center**: origin at the bounds' centre, direction uniform on the sphere.
//!
//! All rays span `[0, +inf)`. The same kind, bounds, count and seed give the same rays on every
//! machine (the generator is a fixed PCG32, no platform floating-point functions but `sqrt`,
//! `sin`, `cos`).

use crate::Ray;
use envoy_math::{Aabb, Vec3};
use std::fmt;
use std::str::FromStr;

/// One of the standard ray sets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RayKind {
    /// Camera rays through the pixels of a square image.
    Primary,
    /// Random origin in the bounds, random direction.
    Incoherent,
    /// Origin at the bounds' centre, random direction.
    Center,
}

impl RayKind {
    /// Every kind, in the order reports list them.
    pub const ALL: [RayKind; 3] = [RayKind::Primary, RayKind::Incoherent, RayKind::Center];

    /// The kind's name on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            RayKind::Primary => "primary",
            RayKind::Incoherent => "incoherent",
            RayKind::Center => "center",
        }
    }
}

impl fmt::Display for RayKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for RayKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        RayKind::ALL
            .into_iter()
            .find(|k| k.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                format!("unknown ray kind '{s}' (expected primary, incoherent or center)")
            })
    }
}

/// A small, fast, seedable generator: PCG32 (O'Neill 2014, `XSH RR` output).
#[derive(Clone, Debug)]
pub struct Pcg32 {
    state: u64,
    inc: u64,
}

impl Pcg32 {
    /// A generator from a seed; different seeds give independent-looking streams.
    pub fn new(seed: u64) -> Self {
        let mut g = Self {
            state: 0,
            inc: (seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) << 1) | 1,
        };
        g.next_u32();
        g.state = g.state.wrapping_add(seed);
        g.next_u32();
        g
    }

    /// The next 32 random bits.
    pub fn next_u32(&mut self) -> u32 {
        let old = self.state;
        self.state = old
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(self.inc);
        let xorshifted = (((old >> 18) ^ old) >> 27) as u32;
        let rot = (old >> 59) as u32;
        xorshifted.rotate_right(rot)
    }

    /// A uniform `f32` in `[0, 1)`.
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
    }

    /// A direction uniform on the unit sphere.
    pub fn unit_vector(&mut self) -> Vec3 {
        let z = 1.0 - 2.0 * self.next_f32();
        let r = (1.0 - z * z).max(0.0).sqrt();
        let phi = 2.0 * std::f32::consts::PI * self.next_f32();
        Vec3::new(r * phi.cos(), r * phi.sin(), z)
    }

    /// A point uniform in `b`.
    pub fn point_in(&mut self, b: &Aabb) -> Vec3 {
        let e = b.extent();
        b.min + Vec3::new(self.next_f32(), self.next_f32(), self.next_f32()).mul_elem(e)
    }
}

/// A pinhole camera: eye, orthonormal frame and field of view.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    /// Position of the eye.
    pub eye: Vec3,
    /// Unit view direction.
    pub forward: Vec3,
    /// Unit right vector of the image plane.
    pub right: Vec3,
    /// Unit up vector of the image plane.
    pub up: Vec3,
    /// `tan(fov/2)`: half the image plane's height at distance 1.
    pub tan_half_fov: f32,
}

impl Camera {
    /// The standard camera for `bounds`: 45° field of view, from a fixed direction above and
    /// to one side of the bounds' centre, far enough for the bounding sphere to fill the view.
    pub fn looking_at(bounds: &Aabb) -> Self {
        let center = if bounds.is_valid() {
            bounds.center()
        } else {
            Vec3::ZERO
        };
        let radius = if bounds.is_valid() {
            (bounds.extent().length() * 0.5).max(1e-6)
        } else {
            1.0
        };
        let fov = 45f32.to_radians();
        let offset = Vec3::new(0.45, 0.35, 1.0).normalize();
        let eye = center + offset * (radius / (fov * 0.5).sin());
        Self::look_at(eye, center, Vec3::new(0.0, 1.0, 0.0), fov)
    }

    /// A camera at `eye` looking at `target`, with `up` roughly upward and vertical field of
    /// view `fov` (radians).
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3, fov: f32) -> Self {
        let forward = (target - eye).normalize();
        let mut right = forward.cross(up);
        if right.length_squared() < 1e-12 {
            right = forward.cross(Vec3::new(1.0, 0.0, 0.0));
        }
        let right = right.normalize();
        let up = right.cross(forward);
        Self {
            eye,
            forward,
            right,
            up,
            tan_half_fov: (fov * 0.5).tan(),
        }
    }

    /// The ray through pixel `(x, y)` (centre of the pixel) of a `width × height` image, `y`
    /// counted from the top. The direction is unit length.
    pub fn ray(&self, x: u32, y: u32, width: u32, height: u32) -> Ray {
        let aspect = width as f32 / height as f32;
        let px = ((x as f32 + 0.5) / width as f32 * 2.0 - 1.0) * self.tan_half_fov * aspect;
        let py = (1.0 - (y as f32 + 0.5) / height as f32 * 2.0) * self.tan_half_fov;
        let dir = (self.forward + self.right * px + self.up * py).normalize();
        Ray::new(self.eye, dir)
    }
}

/// The standard ray set `kind` of `count` rays for a scene with `bounds`, from `seed`.
pub fn generate_rays(kind: RayKind, bounds: &Aabb, count: usize, seed: u64) -> Vec<Ray> {
    let mut rng = Pcg32::new(seed);
    let b = if bounds.is_valid() {
        *bounds
    } else {
        Aabb::from_point(Vec3::ZERO)
    };
    match kind {
        RayKind::Primary => {
            let side = (count as f64).sqrt().ceil().max(1.0) as u32;
            let cam = Camera::looking_at(&b);
            (0..count as u64)
                .map(|i| {
                    cam.ray(
                        (i % side as u64) as u32,
                        (i / side as u64) as u32,
                        side,
                        side,
                    )
                })
                .collect()
        }
        RayKind::Incoherent => (0..count)
            .map(|_| {
                let o = rng.point_in(&b);
                Ray::new(o, rng.unit_vector())
            })
            .collect(),
        RayKind::Center => {
            let c = b.center();
            (0..count).map(|_| Ray::new(c, rng.unit_vector())).collect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_rays() {
        let b = Aabb::new(Vec3::ZERO, Vec3::ONE);
        for k in RayKind::ALL {
            let a = generate_rays(k, &b, 100, 7);
            assert_eq!(a, generate_rays(k, &b, 100, 7));
            assert_eq!(a.len(), 100);
            assert!(a.iter().all(|r| r.is_valid()));
        }
        assert_ne!(
            generate_rays(RayKind::Center, &b, 10, 1),
            generate_rays(RayKind::Center, &b, 10, 2)
        );
    }

    #[test]
    fn incoherent_origins_lie_in_bounds() {
        let b = Aabb::new(Vec3::new(-2.0, 0.0, 1.0), Vec3::new(3.0, 0.5, 4.0));
        for r in generate_rays(RayKind::Incoherent, &b, 1000, 3) {
            assert!(b.contains_point(r.origin));
            assert!((r.dir.length() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn primary_camera_is_outside_and_looks_at_centre() {
        let b = Aabb::new(Vec3::ZERO, Vec3::ONE);
        let rays = generate_rays(RayKind::Primary, &b, 64 * 64, 0);
        assert!(!b.contains_point(rays[0].origin));
        let mid = rays[32 * 64 + 32];
        let to_centre = (b.center() - mid.origin).normalize();
        assert!(mid.dir.dot(to_centre) > 0.999);
    }
}
