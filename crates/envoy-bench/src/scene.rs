//! What is benchmarked: meshes (files or built-ins) and ray sets (the standard ones plus
//! shadow rays).

use anyhow::{Context, Result, bail};
use envoy::rays::{Pcg32, RayKind, generate_rays};
use envoy::{Aabb, Hit, Ray, TriangleMesh, Vec3};
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// Triangles in `builtin:soup`.
pub const SOUP_TRIANGLES: usize = 200_000;

/// Loads a mesh file (PLY or OBJ, optionally `.gz` / `.zst`) or a built-in mesh:
/// `builtin:sphere` (1M triangles), `builtin:sphere-small` (10k) or `builtin:soup` (200k random
/// triangles). Loader warnings go to stderr.
pub fn load_mesh(spec: &str) -> Result<TriangleMesh<'static>> {
    if let Some(name) = spec.strip_prefix("builtin:") {
        return match name {
            "sphere" => Ok(envoy::procedural::sphere(501, 1000)),
            "sphere-small" => Ok(envoy::procedural::sphere(51, 100)),
            "soup" => Ok(triangle_soup(SOUP_TRIANGLES, 0x50_0B)),
            _ => bail!("unknown built-in mesh '{name}' (available: sphere, sphere-small, soup)"),
        };
    }
    let path = Path::new(spec);
    let data = envoy_io::load_mesh(path)?;
    for w in &data.warnings {
        eprintln!("warning: {}: {w}", path.display());
    }
    TriangleMesh::new(data.positions, data.indices)
        .with_context(|| format!("{}: invalid mesh", path.display()))
}

/// A short name for a mesh spec: the file stem (`dragon`) or the built-in's name (`sphere`).
pub fn mesh_name(spec: &str) -> String {
    if let Some(name) = spec.strip_prefix("builtin:") {
        return name.to_string();
    }
    let file = Path::new(spec)
        .file_name()
        .map_or_else(|| spec.to_string(), |f| f.to_string_lossy().into_owned());
    let mut name = file.as_str();
    for ext in [".gz", ".zst", ".ply", ".obj"] {
        name = name.strip_suffix(ext).unwrap_or(name);
    }
    name.to_string()
}

/// `count` random triangles in the unit cube: centres uniform, vertices at a random offset of
/// length 0.005–0.03 from the centre, so triangles overlap and vary in size and orientation.
pub fn triangle_soup(count: usize, seed: u64) -> TriangleMesh<'static> {
    let mut rng = Pcg32::new(seed);
    let cube = Aabb::new(Vec3::ZERO, Vec3::ONE);
    let mut positions = Vec::with_capacity(3 * count);
    let mut indices = Vec::with_capacity(count);
    for i in 0..count as u32 {
        let c = rng.point_in(&cube);
        for _ in 0..3 {
            let r = 0.005 + 0.025 * rng.next_f32();
            positions.push((c + rng.unit_vector() * r).into());
        }
        indices.push([3 * i, 3 * i + 1, 3 * i + 2]);
    }
    TriangleMesh::new(positions, indices).expect("indices are in range by construction")
}

/// One ray set of the benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RaySet {
    /// One of Envoy's standard sets ([`envoy::rays`]).
    Standard(RayKind),
    /// From each primary hit toward a point light above the scene (any-hit is the query that
    /// matters): origin offset along the geometric normal, toward the camera's side.
    Shadow,
    /// From each primary hit in a cosine-distributed random direction about the geometric
    /// normal (the camera's side), origin offset as for shadow rays: a path tracer's first
    /// diffuse bounce, incoherent but starting on the surface (as in tinybvh's benchmark).
    Bounce,
}

impl RaySet {
    /// Name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            RaySet::Standard(k) => k.name(),
            RaySet::Shadow => "shadow",
            RaySet::Bounce => "bounce",
        }
    }
}

impl fmt::Display for RaySet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for RaySet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s.eq_ignore_ascii_case("shadow") {
            return Ok(RaySet::Shadow);
        }
        if s.eq_ignore_ascii_case("bounce") {
            return Ok(RaySet::Bounce);
        }
        s.parse::<RayKind>()
            .map(RaySet::Standard)
            .map_err(|e| format!("{e}, shadow or bounce"))
    }
}

/// The point light shadow rays aim at: above and to one side of the bounds, two bounding
/// radii from their centre.
pub fn light_position(bounds: &Aabb) -> Vec3 {
    let radius = (bounds.extent().length() * 0.5).max(1e-6);
    bounds.center() + Vec3::new(0.3, 1.0, 0.5).normalize() * (2.0 * radius)
}

/// Shadow rays for the primary rays `primary` whose closest hits are `hits`: one per hit,
/// from the hit point moved `1e-4 ·` (bounds diagonal) along the geometric normal (on the side
/// the primary ray came from) to the light, ending at the light. Misses make no shadow ray.
pub fn shadow_rays(mesh: &TriangleMesh<'_>, primary: &[Ray], hits: &[Hit]) -> Vec<Ray> {
    let light = light_position(&mesh.summary().bounds);
    surface_points(mesh, primary, hits)
        .map(|(origin, _)| {
            let to = light - origin;
            let dist = to.length();
            Ray::segment(origin, to / dist, 0.0, dist)
        })
        .collect()
}

/// For every primary hit: the hit point moved `1e-4 ·` (bounds diagonal) off the surface, and
/// the unit geometric normal, both on the side the primary ray came from.
fn surface_points<'a>(
    mesh: &'a TriangleMesh<'_>,
    primary: &'a [Ray],
    hits: &'a [Hit],
) -> impl Iterator<Item = (Vec3, Vec3)> + 'a {
    let eps = 1e-4 * mesh.summary().bounds.extent().length();
    primary
        .iter()
        .zip(hits)
        .filter(|(_, h)| h.is_hit())
        .map(move |(r, h)| {
            let [a, b, c] = mesh.triangle(h.prim as usize);
            let mut n = (b - a).cross(c - a).normalize();
            if n.dot(r.dir) > 0.0 {
                n = -n;
            }
            (r.at(h.t) + n * eps, n)
        })
}

/// Diffuse bounce rays for the primary rays `primary` whose closest hits are `hits`: one per
/// hit, leaving the surface on the side the primary ray came from, in a cosine-weighted
/// direction (Malley's method: a uniform point on the unit disc lifted to the hemisphere),
/// from a fixed seed.
pub fn bounce_rays(mesh: &TriangleMesh<'_>, primary: &[Ray], hits: &[Hit], seed: u64) -> Vec<Ray> {
    let mut rng = envoy::rays::Pcg32::new(seed ^ 0xB0B0);
    surface_points(mesh, primary, hits)
        .map(|(origin, n)| {
            // An orthonormal frame about n (Duff et al. 2017).
            let sign = 1.0f32.copysign(n.z);
            let k = -1.0 / (sign + n.z);
            let t1 = Vec3::new(
                1.0 + sign * n.x * n.x * k,
                sign * n.x * n.y * k,
                -sign * n.x,
            );
            let t2 = Vec3::new(n.x * n.y * k, sign + n.y * n.y * k, -n.y);
            let (u1, u2) = (rng.next_f32(), rng.next_f32());
            let (radius, phi) = (u1.sqrt(), std::f32::consts::TAU * u2);
            let (x, y) = (radius * phi.cos(), radius * phi.sin());
            let z = (1.0 - u1).max(0.0).sqrt();
            let dir = (t1 * x + t2 * y + n * z).normalize();
            Ray::new(origin, dir)
        })
        .collect()
}

/// The standard ray set `kind` for `mesh` (the same rays for every peer).
pub fn standard_rays(kind: RayKind, mesh: &TriangleMesh<'_>, count: usize, seed: u64) -> Vec<Ray> {
    generate_rays(kind, &mesh.summary().bounds, count, seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_parsing() {
        assert_eq!(mesh_name("../shared/meshes/dragon.ply"), "dragon");
        assert_eq!(mesh_name("x/bunny.ply.zst"), "bunny");
        assert_eq!(mesh_name("builtin:sphere"), "sphere");
        for s in ["primary", "incoherent", "center", "shadow", "bounce"] {
            assert_eq!(s.parse::<RaySet>().unwrap().name(), s);
        }
        assert!("nope".parse::<RaySet>().is_err());
        assert!(load_mesh("builtin:nope").is_err());
    }

    #[test]
    fn soup_is_deterministic_and_in_the_cube() {
        let a = triangle_soup(1000, 3);
        let b = triangle_soup(1000, 3);
        assert_eq!(a.positions(), b.positions());
        assert_eq!(a.triangle_count(), 1000);
        let s = a.summary();
        assert!(s.bounds.min.x > -0.05 && s.bounds.max.x < 1.05);
    }

    #[test]
    fn shadow_rays_start_off_the_surface_and_end_at_the_light() {
        let mesh = envoy::procedural::sphere(20, 40);
        let bvh = envoy::TriangleBvh::build(&mesh, &envoy::BuildOptions::default());
        let primary = standard_rays(RayKind::Primary, &mesh, 400, 0);
        let hits: Vec<Hit> = primary
            .iter()
            .map(|r| Hit::from_option(bvh.intersect(r)))
            .collect();
        let shadow = shadow_rays(&mesh, &primary, &hits);
        assert_eq!(shadow.len(), hits.iter().filter(|h| h.is_hit()).count());
        let light = light_position(&mesh.summary().bounds);
        let hit_prims = hits.iter().filter(|h| h.is_hit()).map(|h| h.prim as usize);
        let mut lit = 0;
        for (r, prim) in shadow.iter().zip(hit_prims) {
            assert!((r.at(r.tmax) - light).length() < 1e-3);
            // A ray leaving a convex mesh's facet on its outer side never hits the mesh.
            let [a, b, c] = mesh.triangle(prim);
            if (b - a).cross(c - a).dot(r.dir) > 0.0 {
                assert!(bvh.intersect(r).is_none());
                lit += 1;
            }
        }
        assert!(lit > 0);
        // Bounce rays leave each facet on the camera's side: from a convex mesh they escape.
        let bounce = bounce_rays(&mesh, &primary, &hits, 1);
        assert_eq!(bounce.len(), shadow.len());
        let hit_prims = hits.iter().filter(|h| h.is_hit()).map(|h| h.prim as usize);
        for (r, prim) in bounce.iter().zip(hit_prims) {
            assert!((r.dir.length() - 1.0).abs() < 1e-4);
            let [a, b, c] = mesh.triangle(prim);
            assert!(
                (b - a).cross(c - a).dot(r.dir) > 0.0,
                "leaves on the outside"
            );
            assert!(bvh.intersect(r).is_none());
        }
    }
}
