//! A small renderer: one camera ray per pixel, shaded by normal or by ambient occlusion.

use crate::common::progress;
use envoy::rays::{Camera, Pcg32};
use envoy::{Ray, TriangleBvh, TriangleMesh, Vec3};
use rayon::prelude::*;
use std::path::Path;

/// How pixels are shaded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Shading {
    /// The geometric normal, facing the camera, mapped to colour.
    Normal,
    /// Ambient occlusion: the fraction of a cosine-weighted hemisphere that is open.
    Ao,
}

/// An RGB image, 8 bits per channel.
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major RGB bytes.
    pub rgb: Vec<u8>,
}

/// Render settings.
pub struct RenderSettings {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Shading mode.
    pub shading: Shading,
    /// Ambient-occlusion rays per pixel.
    pub ao_samples: u32,
}

/// Renders `mesh` (with its BVH) from the standard camera, on the current rayon pool.
pub fn render(mesh: &TriangleMesh<'_>, bvh: &TriangleBvh, s: &RenderSettings) -> Image {
    let bounds = bvh.bounds();
    let cam = Camera::looking_at(&bounds);
    let ao_range = if bounds.is_valid() {
        0.15 * bounds.extent().length()
    } else {
        1.0
    };
    let bar = progress(s.height as u64, "rendering");
    let (w, h) = (s.width.max(1), s.height.max(1));
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    rgb.par_chunks_mut((w * 3) as usize)
        .enumerate()
        .for_each(|(y, row)| {
            let mut rng = Pcg32::new(y as u64);
            for x in 0..w {
                let ray = cam.ray(x, y as u32, w, h);
                let c = shade(mesh, bvh, &ray, s, ao_range, &mut rng);
                let px = &mut row[(x * 3) as usize..(x * 3 + 3) as usize];
                for (p, v) in px.iter_mut().zip(c.to_array()) {
                    // Gamma 2.2 for display.
                    *p = (v.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0 + 0.5) as u8;
                }
            }
            bar.inc(1);
        });
    bar.finish_and_clear();
    Image {
        width: w,
        height: h,
        rgb,
    }
}

fn shade(
    mesh: &TriangleMesh<'_>,
    bvh: &TriangleBvh,
    ray: &Ray,
    s: &RenderSettings,
    ao_range: f32,
    rng: &mut Pcg32,
) -> Vec3 {
    let Some(hit) = bvh.intersect(ray) else {
        // Background: a soft vertical gradient.
        let t = 0.5 * (ray.dir.y + 1.0);
        return Vec3::new(0.9, 0.93, 1.0) * (0.6 + 0.4 * t);
    };
    let [a, b, c] = mesh.triangle(hit.prim as usize);
    let mut n = (b - a).cross(c - a).normalize();
    if n.dot(ray.dir) > 0.0 {
        n = -n;
    }
    match s.shading {
        Shading::Normal => (n + Vec3::ONE) * 0.5,
        Shading::Ao => {
            let p = ray.at(hit.t);
            // Offset along the normal, scaled to the point's magnitude, to escape the surface.
            let eps = 1e-4 * (p.abs().max_element() + ao_range);
            let origin = p + n * eps;
            let (t1, t2) = orthonormal_basis(n);
            let samples = s.ao_samples.max(1);
            let open = (0..samples)
                .filter(|_| {
                    // Cosine-weighted hemisphere sample (Malley's method).
                    let r = rng.next_f32().sqrt();
                    let phi = 2.0 * std::f32::consts::PI * rng.next_f32();
                    let (x, y) = (r * phi.cos(), r * phi.sin());
                    let z = (1.0 - x * x - y * y).max(0.0).sqrt();
                    let dir = t1 * x + t2 * y + n * z;
                    !bvh.occluded(&Ray::segment(origin, dir, 0.0, ao_range))
                })
                .count();
            let ao = open as f32 / samples as f32;
            let key = 0.35 + 0.65 * n.dot(Vec3::new(0.3, 0.9, 0.3).normalize()).max(0.0);
            Vec3::new(0.95, 0.9, 0.82) * (ao * (0.3 + 0.7 * key))
        }
    }
}

/// Two unit vectors completing `n` to an orthonormal frame (Duff et al. 2017).
fn orthonormal_basis(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (
        Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        Vec3::new(b, sign + n.y * n.y * a, -n.y),
    )
}

/// Writes the image as an 8-bit RGB PNG.
pub fn write_png(path: &Path, img: &Image) -> anyhow::Result<()> {
    use anyhow::Context;
    let file = std::fs::File::create(path)
        .with_context(|| format!("{}: cannot create file", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), img.width, img.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .with_context(|| format!("{}: cannot write PNG", path.display()))?;
    writer
        .write_image_data(&img.rgb)
        .with_context(|| format!("{}: cannot write PNG", path.display()))?;
    writer
        .finish()
        .with_context(|| format!("{}: cannot write PNG", path.display()))?;
    Ok(())
}
