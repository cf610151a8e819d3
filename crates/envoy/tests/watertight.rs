//! Watertightness on closed meshes: every ray from a point strictly inside a closed surface
//! must hit it — random directions, and rays aimed exactly at the mesh's vertices and at the
//! midpoints of its shared edges (computed in f32 from the mesh positions), where a
//! non-watertight test lets rays slip through cracks. Checked for the BVH and for the
//! brute-force oracle, which uses the same kernel.

mod common;

use common::*;
use envoy::intersect::BruteForce;
use envoy::procedural::{MeshBuilder, sphere};
use envoy::rays::Pcg32;
use envoy::{BuildOptions, Builder, Ray, TriangleBvh, TriangleMesh, Vec3};
use rayon::prelude::*;
use std::collections::HashMap;

/// A closed test mesh and a way to draw points strictly inside it.
struct Closed {
    name: String,
    mesh: TriangleMesh<'static>,
    /// Returns a point at least some margin inside the surface.
    inside: Box<dyn Fn(&mut Pcg32) -> Vec3>,
}

/// Distance from `c` to the nearest triangle plane (f64): the radius of the largest ball
/// around `c` inside a convex mesh.
fn inradius(mesh: &TriangleMesh<'_>, c: Vec3) -> f64 {
    let f = |p: Vec3| [p.x as f64, p.y as f64, p.z as f64];
    mesh.triangles()
        .map(|[a, b, cc]| {
            let (a, b, cc, c) = (f(a), f(b), f(cc), f(c));
            let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let e2 = [cc[0] - a[0], cc[1] - a[1], cc[2] - a[2]];
            let n = [
                e1[1] * e2[2] - e1[2] * e2[1],
                e1[2] * e2[0] - e1[0] * e2[2],
                e1[0] * e2[1] - e1[1] * e2[0],
            ];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            ((a[0] - c[0]) * n[0] + (a[1] - c[1]) * n[1] + (a[2] - c[2]) * n[2]).abs() / len
        })
        .fold(f64::INFINITY, f64::min)
}

fn closed_sphere(center: Vec3, radius: f32, rings: u32, segments: u32) -> Closed {
    let mesh = if center == Vec3::ZERO && radius == 1.0 {
        sphere(rings, segments)
    } else {
        let mut b = MeshBuilder::new();
        b.sphere(center, radius, rings, segments);
        b.build()
    };
    let r = (0.9 * inradius(&mesh, center)) as f32;
    assert!(r > 0.0);
    Closed {
        name: format!("sphere({rings}, {segments}) r={radius} at {center:?}"),
        mesh,
        inside: Box::new(move |rng| {
            // The centre itself sometimes, else uniform-ish in the inscribed ball.
            if rng.next_u32() % 16 == 0 {
                center
            } else {
                center + rng.unit_vector() * (r * rng.next_f32())
            }
        }),
    }
}

fn closed_torus(center: Vec3, big_r: f32, small_r: f32, major: u32, minor: u32) -> Closed {
    let mut b = MeshBuilder::new();
    b.torus(center, big_r, small_r, major, minor);
    let mesh = b.build();
    // The faceted tube contains a tube of radius r·cos(π/minor) − (R + r)·(1 − cos(π/major))
    // around the core circle; stay within half of that.
    let pi = std::f32::consts::PI;
    let safe =
        small_r * (pi / minor as f32).cos() - (big_r + small_r) * (1.0 - (pi / major as f32).cos());
    assert!(safe > 0.0, "torus too coarse for the interior bound");
    let safe = 0.5 * safe;
    Closed {
        name: format!("torus({big_r}, {small_r}, {major}, {minor}) at {center:?}"),
        mesh,
        inside: Box::new(move |rng| {
            let u = 2.0 * pi * rng.next_f32();
            let core = center + Vec3::new(big_r * u.cos(), 0.0, big_r * u.sin());
            core + rng.unit_vector() * (safe * rng.next_f32())
        }),
    }
}

/// Every undirected edge with the triangles that use it; panics unless the mesh is closed
/// (each edge used exactly twice).
fn edges(mesh: &TriangleMesh<'_>) -> Vec<(u32, u32)> {
    let mut count: HashMap<(u32, u32), u32> = HashMap::new();
    for t in mesh.indices() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *count.entry((a.min(b), a.max(b))).or_default() += 1;
        }
    }
    assert!(count.values().all(|&c| c == 2), "test mesh is not closed");
    let mut e: Vec<_> = count.into_keys().collect();
    e.sort_unstable();
    e
}

#[derive(Default, Debug)]
struct Tally {
    rays: usize,
    misses: usize,
    first_miss: Option<Ray>,
}

/// Traces every ray, counting those that miss (or hit at t ≤ 0 — impossible from inside).
fn tally(rays: &[Ray], query: impl Fn(&Ray) -> Option<envoy::Hit> + Sync) -> Tally {
    let missed: Vec<Ray> = rays
        .par_iter()
        .filter(|r| !query(r).is_some_and(|h| h.t > 0.0))
        .copied()
        .collect();
    Tally {
        rays: rays.len(),
        misses: missed.len(),
        first_miss: missed.first().copied(),
    }
}

/// The rays for one closed mesh, by category: random directions, aimed at vertices, aimed at
/// edge midpoints, aimed at triangle centroids.
fn rays_for(c: &Closed, random: usize, seed: u64) -> Vec<(Category, Vec<Ray>)> {
    let mut rng = Pcg32::new(seed);
    let mesh = &c.mesh;
    let pos = |i: u32| Vec3::from_array(mesh.positions()[i as usize]);
    let mut random_rays = Vec::with_capacity(random);
    for _ in 0..random {
        let o = (c.inside)(&mut rng);
        random_rays.push(Ray::new(o, rng.unit_vector()));
    }
    let aim = |o: Vec3, p: Vec3| Ray::new(o, p - o);
    let mut vertex_rays = Vec::new();
    for i in 0..mesh.vertex_count() as u32 {
        for _ in 0..2 {
            vertex_rays.push(aim((c.inside)(&mut rng), pos(i)));
        }
    }
    let mut edge_rays = Vec::new();
    for (a, b) in edges(mesh) {
        edge_rays.push(aim((c.inside)(&mut rng), (pos(a) + pos(b)) * 0.5));
    }
    let mut centroid_rays = Vec::new();
    for [a, b, cc] in mesh.triangles() {
        centroid_rays.push(aim((c.inside)(&mut rng), (a + b + cc) * (1.0 / 3.0)));
    }
    vec![
        (Category::Random, random_rays),
        (Category::Vertex, vertex_rays),
        (Category::Edge, edge_rays),
        (Category::Centroid, centroid_rays),
    ]
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Category {
    Random,
    Vertex,
    Edge,
    Centroid,
}

impl Category {
    fn describe(self) -> &'static str {
        match self {
            Category::Random => "in a random direction",
            Category::Vertex => "aimed at a vertex",
            Category::Edge => "aimed at an edge midpoint",
            Category::Centroid => "aimed at a centroid",
        }
    }
}

/// Brute-force triangle tests per ray category (≈ 0.2 s of one core).
const ORACLE_TESTS: usize = 20_000_000;

/// Runs the closed-mesh check on the BVH (all rays) and the oracle (an evenly spread sample of
/// each category, `ORACLE_TESTS` triangle tests at most); returns the number of rays and one
/// line per category with misses.
fn check_closed(
    c: &Closed,
    categories: &[Category],
    random: usize,
    seed: u64,
) -> (usize, Vec<String>) {
    let trees: Vec<(Builder, TriangleBvh)> = Builder::ALL
        .iter()
        .map(|&b| {
            let opts = BuildOptions::with_builder(b);
            let bvh = TriangleBvh::build(&c.mesh, &opts);
            check_tree(&c.mesh, &bvh, &opts).unwrap();
            (b, bvh)
        })
        .collect();
    let brute = BruteForce::new(&c.mesh);
    let mut report = Vec::new();
    let mut total = 0;
    for (category, rays) in rays_for(c, random, seed) {
        if !categories.contains(&category) {
            continue;
        }
        let what = category.describe();
        total += rays.len();
        let mut tallies = Vec::new();
        for (b, bvh) in &trees {
            tallies.push((format!("BVH ({b})"), tally(&rays, |r| bvh.intersect(r))));
            tallies.push((
                format!("BVH any-hit ({b})"),
                tally(&rays, |r| bvh.intersect_any(r)),
            ));
        }
        let budget = (ORACLE_TESTS / c.mesh.triangle_count()).max(1);
        let stride = rays.len().div_ceil(budget).max(1);
        let sample: Vec<Ray> = rays.iter().step_by(stride).copied().collect();
        tallies.push(("brute force".into(), tally(&sample, |r| brute.intersect(r))));
        for (who, t) in &tallies {
            if t.misses > 0 {
                report.push(format!(
                    "{}: {who}: {} of {} rays {what} missed; first: {:?}",
                    c.name, t.misses, t.rays, t.first_miss
                ));
            }
        }
    }
    (total, report)
}

fn spheres() -> Vec<Closed> {
    [
        (Vec3::ZERO, 1.0, 2, 3),
        (Vec3::ZERO, 1.0, 3, 4),
        (Vec3::ZERO, 1.0, 8, 12),
        (Vec3::ZERO, 1.0, 17, 31),
        (Vec3::ZERO, 1.0, 64, 128),
        (Vec3::ZERO, 1.0, 150, 300),
        (Vec3::new(3.7, -12.25, 0.3), 2.5, 40, 70),
        (Vec3::new(-100.0, 25.0, 400.0), 0.1, 24, 48),
    ]
    .into_iter()
    .map(|(c, r, rings, segments)| closed_sphere(c, r, rings, segments))
    .collect()
}

fn tori() -> Vec<Closed> {
    [
        (Vec3::ZERO, 2.0, 0.5, 16, 8),
        (Vec3::new(0.3, -1.2, 0.7), 1.2, 0.45, 64, 24),
        (Vec3::new(10.0, 5.0, -3.0), 3.0, 1.0, 200, 60),
    ]
    .into_iter()
    .map(|(c, big, small, major, minor)| closed_torus(c, big, small, major, minor))
    .collect()
}

/// Checks every mesh with the rays of `categories` and asserts that none escaped.
fn assert_watertight(meshes: &[Closed], categories: &[Category], min_rays: usize) {
    let (mut total, mut report) = (0, Vec::new());
    for (k, c) in meshes.iter().enumerate() {
        let (n, r) = check_closed(c, categories, 4000, 17 + k as u64);
        total += n;
        report.extend(r);
    }
    eprintln!("{total} rays from inside, {categories:?}");
    assert!(total >= min_rays, "only {total} rays");
    assert!(
        report.is_empty(),
        "rays from inside escaped:\n{}",
        report.join("\n")
    );
}

const NOT_VERTEX: &[Category] = &[Category::Random, Category::Edge, Category::Centroid];

#[test]
fn spheres_are_watertight_at_edges_and_faces() {
    assert_watertight(&spheres(), NOT_VERTEX, 20_000);
}

#[test]
fn spheres_are_watertight_at_vertices() {
    assert_watertight(&spheres(), &[Category::Vertex], 20_000);
}

#[test]
fn tori_are_watertight_at_edges_and_faces() {
    assert_watertight(&tori(), NOT_VERTEX, 20_000);
}

#[test]
fn tori_are_watertight_at_vertices() {
    assert_watertight(&tori(), &[Category::Vertex], 20_000);
}
