//! Hand-made corner cases: rays along edges, through vertices, axis-parallel rays with ±0.0
//! direction components, rays starting on a surface, empty and invalid ranges, NaN and infinite
//! input, degenerate triangles, empty / tiny / identical meshes, flat grids, huge and tiny scales.
//!
//! Every case is checked on the BVH built with every option set (see `common::option_variants`)
//! against the brute-force oracle, besides the case's own expectation.

mod common;

use common::*;
use envoy::intersect::{BruteForce, intersect_watertight};
use envoy::rays::Pcg32;
use envoy::{BuildOptions, Hit, Layout, Ray, RayStats, TriangleBvh, TriangleMesh, Vec3};

/// Builds `mesh` with every option set, checks each tree, and checks each ray against brute
/// force. Returns the default-options BVH for the caller's own assertions.
fn check_all(mesh: &TriangleMesh<'_>, rays: &[Ray]) -> TriangleBvh {
    let brute = BruteForce::new(mesh);
    let want: Vec<Option<Hit>> = rays.iter().map(|r| oracle(&brute, r).unwrap()).collect();
    for opts in option_variants() {
        let bvh = TriangleBvh::build(mesh, &opts);
        check_tree(mesh, &bvh, &opts).unwrap();
        check_rays_and_batch(mesh, &bvh, rays, &want, &format!("options {opts:?}"));
    }
    TriangleBvh::build(mesh, &BuildOptions::default())
}

/// Asserts that both the BVH and the oracle hit `ray`; returns the BVH's hit.
fn must_hit(mesh: &TriangleMesh<'_>, bvh: &TriangleBvh, ray: &Ray, what: &str) -> Hit {
    let brute = BruteForce::new(mesh);
    assert!(
        brute.intersect(ray).is_some(),
        "brute force misses {what}: {ray:?}"
    );
    assert!(bvh.occluded(ray), "occluded() is false for {what}: {ray:?}");
    bvh.intersect(ray)
        .unwrap_or_else(|| panic!("BVH misses {what}: {ray:?}"))
}

fn v(x: f32, y: f32, z: f32) -> Vec3 {
    Vec3::new(x, y, z)
}

fn one_triangle() -> TriangleMesh<'static> {
    TriangleMesh::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        vec![[0, 1, 2]],
    )
    .unwrap()
}

/// A unit square in z = 0 split along its diagonal into two triangles wound the same way.
fn quad() -> TriangleMesh<'static> {
    TriangleMesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ],
        vec![[0, 1, 2], [0, 2, 3]],
    )
    .unwrap()
}

/// A flat `n × n` grid of cells of side `cell` in the plane normal to `axis` at height `h`,
/// starting at `origin` (the other two coordinates).
fn grid(n: u32, cell: f32, axis: usize, h: f32, origin: [f32; 2]) -> TriangleMesh<'static> {
    let mut positions = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let mut p = [0.0; 3];
            p[axis] = h;
            p[(axis + 1) % 3] = origin[0] + i as f32 * cell;
            p[(axis + 2) % 3] = origin[1] + j as f32 * cell;
            positions.push(p);
        }
    }
    let at = |i: u32, j: u32| j * (n + 1) + i;
    let mut indices = Vec::new();
    for j in 0..n {
        for i in 0..n {
            indices.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            indices.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    TriangleMesh::new(positions, indices).unwrap()
}

// ---------------------------------------------------------------------------------------------
// Edges and vertices

#[test]
fn rays_through_a_shared_edge_hit() {
    let mesh = quad();
    let mut rays = Vec::new();
    for i in 0..=200 {
        let s = i as f32 / 200.0;
        // Straight down and slanted, through points of the diagonal (computed in f32).
        for d in [v(0.0, 0.0, -1.0), v(0.3, -0.2, -1.0), v(-1e-3, 2e-3, -0.5)] {
            let p = v(s, s, 0.0);
            rays.push(Ray::new(p - d * 2.0, d));
        }
        // Through points of the outer edges: on the boundary of one triangle only.
        rays.push(Ray::new(v(s, 0.0, 1.0), v(0.0, 0.0, -1.0)));
        rays.push(Ray::new(v(1.0, s, 1.0), v(0.0, 0.0, -1.0)));
    }
    let bvh = check_all(&mesh, &rays);
    for r in &rays[..] {
        // Exact points of the square's edges with exactly representable directions: the
        // tolerant edge test accepts the boundary, so all of these hit.
        let h = must_hit(&mesh, &bvh, r, "ray through an edge of the quad");
        assert!(h.t > 0.0);
    }
}

#[test]
fn rays_along_edges_in_the_plane_miss() {
    // A ray lying in the triangle's plane (along an edge or across it) meets it in a segment,
    // not a point: the kernel reports a miss (`den == 0`), as documented.
    let mesh = one_triangle();
    let rays = [
        Ray::new(v(-1.0, 0.0, 0.0), v(1.0, 0.0, 0.0)),
        Ray::new(v(0.0, -1.0, 0.0), v(0.0, 1.0, 0.0)),
        Ray::new(v(2.0, -1.0, 0.0), v(-1.0, 1.0, 0.0)),
        Ray::new(v(-1.0, 0.25, 0.0), v(1.0, 0.0, 0.0)),
        Ray::new(v(-1.0, 0.25, -0.0), v(1.0, -0.0, 0.0)),
    ];
    let bvh = check_all(&mesh, &rays);
    for r in &rays {
        assert_eq!(bvh.intersect(r), None, "in-plane ray {r:?}");
    }
}

/// A fan of triangles around a centre vertex, wound consistently; `lift` bends it into a cone.
fn fan(center: Vec3, n: u32, lift: f32) -> (TriangleMesh<'static>, Vec<Vec3>) {
    let mut positions = vec![center.to_array()];
    let mut rim = Vec::new();
    for i in 0..n {
        let a = i as f32 / n as f32 * std::f32::consts::TAU;
        let p = center + v(a.cos(), a.sin() * 0.7, lift + 0.1 * (3.0 * a).sin());
        positions.push(p.to_array());
        rim.push(p);
    }
    let indices = (0..n).map(|i| [0, 1 + i, 1 + (i + 1) % n]).collect();
    (TriangleMesh::new(positions, indices).unwrap(), rim)
}

#[test]
fn rays_through_the_centre_vertex_of_a_fan_hit() {
    let mut rng = Pcg32::new(5);
    for (n, lift) in [(3, 0.0), (6, 0.0), (7, -0.3), (13, 0.2), (32, 0.0)] {
        let c = v(0.3, -0.2, 0.1);
        let (mesh, rim) = fan(c, n, lift);
        let mut rays = Vec::new();
        // The fan's rim wobbles by ±0.1 and a lifted fan is a cone, so a ray that is flatter than
        // the surface around the centre may only touch it at the centre point (it does not cross
        // the surface there) and no test can promise a hit. Rays steeper than every slope must.
        let min_dz = if lift == 0.0 { 0.35 } else { 0.75 };
        for _ in 0..400 {
            // From above and below, steeper than the fan; aimed exactly at the centre.
            let mut d = rng.unit_vector();
            if d.z.abs() < min_dz {
                d.z = d.z.signum() * (min_dz + 0.1);
            }
            let dist = 0.01 + 3.0 * rng.next_f32();
            let o = c + d * dist;
            rays.push(Ray::new(o, c - o));
        }
        // Axis-parallel through the centre.
        for d in [v(0.0, 0.0, -1.0), v(-0.0, 0.0, 1.0), v(0.0, -0.0, -2.0)] {
            rays.push(Ray::new(c - d, d));
        }
        let bvh = check_all(&mesh, &rays);
        for r in &rays {
            let h = must_hit(
                &mesh,
                &bvh,
                r,
                &format!("ray through a fan's centre (n={n})"),
            );
            assert!(
                t_close(h.t, 1.0) || (h.t - 1.0).abs() < 1e-4,
                "t = {} for {r:?}",
                h.t
            );
        }
        // Rim vertices lie on the fan's boundary: no guarantee, but the BVH must agree with the
        // oracle (checked by check_all).
        let rim_rays: Vec<Ray> = rim
            .iter()
            .map(|&p| Ray::new(p + v(0.01, 0.02, 1.0), v(-0.01, -0.02, -1.0)))
            .collect();
        check_all(&mesh, &rim_rays);
    }
}

#[test]
fn rays_through_interior_edges_of_a_grid_hit() {
    grid_targets_hit(false);
}

#[test]
fn rays_through_interior_vertices_of_a_grid_hit() {
    grid_targets_hit(true);
}

/// Rays aimed exactly at interior vertices (`vertices`) or interior edge midpoints of a bumpy,
/// tilted grid, from directions every triangle faces, must hit.
fn grid_targets_hit(vertices: bool) {
    // A non-axis-aligned grid (rotated, so vertices are inexact in f32): rays aimed from random
    // points exactly at every interior vertex and every interior edge midpoint must hit.
    let n = 12;
    let mut positions = Vec::new();
    let (ca, sa) = (0.6f32, 0.8f32);
    for j in 0..=n {
        for i in 0..=n {
            let (x, y) = (i as f32 * 0.1, j as f32 * 0.1);
            let z = 0.02 * ((i * 7 + j * 3) % 5) as f32;
            positions.push([ca * x - sa * z, y, sa * x + ca * z]);
        }
    }
    let at = |i: u32, j: u32| j * (n + 1) + i;
    let mut indices = Vec::new();
    for j in 0..n {
        for i in 0..n {
            indices.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            indices.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    let mesh = TriangleMesh::new(positions.clone(), indices).unwrap();
    let p = |i: u32, j: u32| Vec3::from_array(positions[at(i, j) as usize]);
    // (target, is it a vertex?)
    let mut targets = Vec::new();
    for j in 1..n {
        for i in 1..n {
            targets.push((p(i, j), true));
            targets.push(((p(i, j) + p(i + 1, j)) * 0.5, false));
            targets.push(((p(i, j) + p(i, j + 1)) * 0.5, false));
            targets.push(((p(i, j) + p(i + 1, j + 1)) * 0.5, false));
        }
    }
    // Only directions that every triangle faces (n·d ≥ 0.1 for all unit normals n, wound
    // consistently): the surface is then a graph seen from the ray, with no silhouette.
    let normals: Vec<Vec3> = mesh
        .triangles()
        .map(|[a, b, c]| (b - a).cross(c - a).normalize())
        .collect();
    let mut rng = Pcg32::new(11);
    let mut rays = Vec::new();
    for &(t, is_vertex) in targets.iter().filter(|t| t.1 == vertices) {
        let mut k = 0;
        while k < 4 {
            let d = rng.unit_vector();
            if normals.iter().any(|n| n.dot(d) < 0.1) {
                continue;
            }
            k += 1;
            let o = t + d * (0.05 + 2.0 * rng.next_f32());
            rays.push((Ray::new(o, t - o), is_vertex));
        }
    }
    let only_rays: Vec<Ray> = rays.iter().map(|r| r.0).collect();
    let bvh = check_all(&mesh, &only_rays);
    let brute = BruteForce::new(&mesh);
    let (mut vertex_misses, mut edge_misses, mut first) = (0, 0, None);
    for (r, is_vertex) in &rays {
        if bvh.intersect(r).is_none() || brute.intersect(r).is_none() {
            *(if *is_vertex {
                &mut vertex_misses
            } else {
                &mut edge_misses
            }) += 1;
            first.get_or_insert(*r);
        }
    }
    assert!(
        vertex_misses + edge_misses == 0,
        "rays aimed exactly at interior vertices / edge midpoints of a grid slipped through: \
         {vertex_misses} of {} vertex rays, {edge_misses} of {} edge rays; first: {first:?}",
        rays.iter().filter(|r| r.1).count(),
        rays.iter().filter(|r| !r.1).count()
    );
}

// ---------------------------------------------------------------------------------------------
// Axis-parallel rays, flat meshes

#[test]
fn axis_parallel_rays_with_signed_zeros_hit_flat_grids() {
    for axis in 0..3 {
        for (n, cell, h, org) in [(16, 0.25, 0.0, [-2.0, -2.0]), (10, 0.1, 0.7, [0.3, -0.45])] {
            let mesh = grid(n, cell, axis, h, org);
            let mut rays = Vec::new();
            let mut push = |a: f32, b: f32| {
                for sign in [1.0f32, -1.0] {
                    for zeros in [[0.0f32, 0.0], [-0.0, 0.0], [0.0, -0.0], [-0.0, -0.0]] {
                        let mut d = [0.0f32; 3];
                        d[axis] = -sign;
                        d[(axis + 1) % 3] = zeros[0];
                        d[(axis + 2) % 3] = zeros[1];
                        let mut o = [0.0f32; 3];
                        o[axis] = h + sign * 3.0;
                        o[(axis + 1) % 3] = a;
                        o[(axis + 2) % 3] = b;
                        rays.push(Ray::new(Vec3::from_array(o), Vec3::from_array(d)));
                    }
                }
            };
            // Every vertex (boundary included), every edge midpoint, every cell centre, all
            // computed in f32 exactly as the mesh's vertices were.
            for j in 0..=n {
                for i in 0..=n {
                    let (a, b) = (org[0] + i as f32 * cell, org[1] + j as f32 * cell);
                    push(a, b);
                    if i < n {
                        push(org[0] + (i as f32 + 0.5) * cell, b);
                    }
                    if j < n {
                        push(a, org[1] + (j as f32 + 0.5) * cell);
                    }
                    if i < n && j < n {
                        push(
                            org[0] + (i as f32 + 0.5) * cell,
                            org[1] + (j as f32 + 0.5) * cell,
                        );
                        push(
                            org[0] + (i as f32 + 0.3) * cell,
                            org[1] + (j as f32 + 0.6) * cell,
                        );
                    }
                }
            }
            let bvh = check_all(&mesh, &rays);
            for r in &rays {
                let hit = must_hit(
                    &mesh,
                    &bvh,
                    r,
                    &format!("axis-parallel ray at a grid (axis {axis})"),
                );
                assert!(t_close(hit.t, 3.0), "t = {} for {r:?}", hit.t);
            }
            // Beside the grid (just outside its extent): misses.
            let mut o = [0.0f32; 3];
            o[axis] = h + 1.0;
            o[(axis + 1) % 3] = org[0] - 0.01;
            o[(axis + 2) % 3] = org[1] + 0.5 * cell;
            let mut d = [0.0f32; 3];
            d[axis] = -1.0;
            let miss = Ray::new(Vec3::from_array(o), Vec3::from_array(d));
            check_all(&mesh, &[miss]);
            assert_eq!(bvh.intersect(&miss), None);
        }
    }
}

#[test]
fn axis_parallel_rays_inside_a_flat_box_plane_miss() {
    // Rays in the grid's plane (origin on the plane, direction parallel to it, signed zeros):
    // the slab test has `0 · inf = NaN` terms here; no panic, a miss, same as brute force.
    let mesh = grid(4, 0.5, 2, 0.0, [0.0, 0.0]);
    let mut rays = Vec::new();
    for d in [
        v(1.0, 0.0, 0.0),
        v(1.0, 0.0, -0.0),
        v(-1.0, -0.0, 0.0),
        v(0.0, 1.0, -0.0),
    ] {
        rays.push(Ray::new(v(-1.0, 0.75, 0.0), d));
        rays.push(Ray::new(v(0.75, -1.0, -0.0), d));
        rays.push(Ray::new(v(0.5, 0.5, 0.0), d));
    }
    let bvh = check_all(&mesh, &rays);
    for r in &rays {
        assert_eq!(bvh.intersect(r), None, "{r:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Origins on surfaces, ranges

#[test]
fn ray_starting_on_an_axis_aligned_surface_hits_at_t_zero() {
    // Documented behaviour: with tmin = 0 a ray starting exactly on a triangle hits it at t = 0
    // (the interval is closed), whichever way it points; with tmin > 0 it does not.
    let mesh = grid(4, 0.25, 2, 0.5, [0.0, 0.0]);
    let mut rays = Vec::new();
    for d in [
        v(0.0, 0.0, 1.0),
        v(0.0, 0.0, -1.0),
        v(0.3, -0.2, 1.0),
        v(-0.1, 0.4, -0.7),
    ] {
        for o in [
            v(0.3, 0.6, 0.5),
            v(0.25, 0.25, 0.5),
            v(0.0, 0.0, 0.5),
            v(1.0, 0.5, 0.5),
        ] {
            rays.push(Ray::new(o, d));
        }
    }
    let bvh = check_all(&mesh, &rays);
    for r in &rays {
        let h = must_hit(&mesh, &bvh, r, "ray from the surface");
        assert_eq!(h.t, 0.0, "{r:?}");
        let shifted = Ray::segment(r.origin, r.dir, 1e-4, f32::INFINITY);
        assert_eq!(
            bvh.intersect(&shifted),
            None,
            "tmin > 0 must skip the surface: {shifted:?}"
        );
        check_all(&mesh, &[shifted]);
    }
}

#[test]
fn ray_starting_on_a_tilted_surface_is_consistent() {
    // On a tilted triangle the origin is only within rounding of the plane, so the computed t
    // is a tiny value of either sign: with tmin = 0 the ray may or may not hit at t ≈ 0. We
    // require only agreement with brute force, a tiny t when it does, and (from a vertex, where
    // the plane distance is exactly 0) a hit at exactly t = 0.
    let tri = [v(0.1, 0.2, 0.3), v(1.3, 0.1, 0.7), v(0.2, 1.1, -0.4)];
    let mesh =
        TriangleMesh::new(tri.iter().map(|p| p.to_array()).collect(), vec![[0, 1, 2]]).unwrap();
    let mut rng = Pcg32::new(3);
    let mut rays = Vec::new();
    for _ in 0..500 {
        let (a, b) = (rng.next_f32() * 0.5, rng.next_f32() * 0.5);
        let o = bary_point(&tri, a, b);
        rays.push(Ray::new(o, rng.unit_vector()));
    }
    let bvh = check_all(&mesh, &rays);
    let mut hits = 0;
    for r in &rays {
        if let Some(h) = bvh.intersect(r) {
            hits += 1;
            assert!(h.t.abs() < 1e-5, "{h:?} for {r:?}");
        }
    }
    eprintln!(
        "tilted surface: {hits} of {} rays starting on it hit it at t ≈ 0",
        rays.len()
    );
    let from_v0: Vec<Ray> = (0..100)
        .map(|_| {
            let mut d = rng.unit_vector();
            if d.z.abs() < 0.2 {
                d.z = 1.0;
            }
            Ray::new(tri[0], d)
        })
        .collect();
    for r in &from_v0 {
        if let Some(h) = bvh.intersect(r) {
            assert_eq!(h.t, 0.0, "{r:?}");
        }
    }
    check_all(&mesh, &from_v0);
}

#[test]
fn ranges_are_closed_and_empty_ranges_miss() {
    let mesh = one_triangle();
    let o = v(0.25, 0.25, 1.0);
    let d = v(0.0, 0.0, -1.0);
    let rays = [
        Ray::segment(o, d, 1.0, 1.0),   // exactly the hit: closed interval
        Ray::segment(o, d, 0.0, 1.0),   // hit at tmax
        Ray::segment(o, d, 1.0, 2.0),   // hit at tmin
        Ray::segment(o, d, 2.0, 1.0),   // tmin > tmax
        Ray::segment(o, d, 1.5, 0.5),   // tmin > tmax around the hit
        Ray::segment(o, d, 0.0, 0.999), // short of it
        Ray::segment(o, d, 1.001, f32::INFINITY), // past it
        Ray::segment(o, d, f32::INFINITY, f32::INFINITY),
        Ray::segment(o, d, f32::NEG_INFINITY, f32::NEG_INFINITY),
    ];
    let bvh = check_all(&mesh, &rays);
    let expect = [true, true, true, false, false, false, false, false, false];
    for (r, &e) in rays.iter().zip(&expect) {
        assert_eq!(bvh.intersect(r).is_some(), e, "{r:?}");
        assert_eq!(bvh.occluded(r), e, "{r:?}");
    }
}

#[test]
fn negative_tmin_finds_hits_behind_the_origin() {
    // `Ray` accepts any tmin ≤ tmax, so [-inf, inf] is a line and hits behind the origin count.
    // The brute-force oracle finds them; the BVH must too.
    let axis_aligned = one_triangle();
    let tilted = TriangleMesh::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.2], [0.0, 1.0, 0.1]],
        vec![[0, 1, 2]],
    )
    .unwrap();
    for mesh in [&axis_aligned, &tilted] {
        let brute = BruteForce::new(mesh);
        let bvh = TriangleBvh::build(mesh, &BuildOptions::default());
        for (tmin, tmax) in [
            (f32::NEG_INFINITY, f32::INFINITY),
            (-10.0, 10.0),
            (-10.0, -0.5),
        ] {
            // Origin above the triangle, pointing away: the hit is at t ≈ -1.
            let r = Ray::segment(v(0.25, 0.25, 1.0), v(0.0, 0.0, 1.0), tmin, tmax);
            let want = brute.intersect(&r);
            assert!(
                want.is_some_and(|h| (h.t + 1.0).abs() < 0.1),
                "oracle: {want:?}"
            );
            assert_eq!(
                bvh.intersect(&r),
                want,
                "BVH misses the hit behind the origin: {r:?}"
            );
            assert!(bvh.occluded(&r), "{r:?}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Invalid input

#[test]
fn nan_and_infinite_rays_miss_without_panicking() {
    let mesh = envoy::procedural::sphere(8, 12);
    let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
    let (nan, inf) = (f32::NAN, f32::INFINITY);
    let o = v(0.0, 0.0, -3.0);
    let d = v(0.0, 0.0, 1.0);
    let good = Ray::new(o, d);
    assert!(bvh.intersect(&good).is_some());
    let mut rays = Vec::new();
    for bad in [nan, inf, -inf] {
        for k in 0..3 {
            let mut oo = o.to_array();
            oo[k] = bad;
            rays.push(Ray::new(Vec3::from_array(oo), d));
            let mut dd = d.to_array();
            dd[k] = bad;
            rays.push(Ray::new(o, Vec3::from_array(dd)));
        }
    }
    rays.push(Ray::segment(o, d, nan, inf));
    rays.push(Ray::segment(o, d, 0.0, nan));
    rays.push(Ray::segment(o, d, nan, nan));
    rays.push(Ray::segment(o, d, inf, 0.0));
    rays.push(Ray::segment(o, d, inf, -inf));
    rays.push(Ray::new(o, Vec3::ZERO));
    rays.push(Ray::new(o, v(-0.0, 0.0, -0.0)));
    rays.push(Ray::new(Vec3::splat(nan), Vec3::splat(nan)));
    let brute = BruteForce::new(&mesh);
    let mut stats = RayStats::default();
    for r in &rays {
        assert!(!r.is_valid(), "{r:?}");
        assert_eq!(bvh.intersect(r), None, "{r:?}");
        assert_eq!(bvh.intersect_any(r), None, "{r:?}");
        assert!(!bvh.occluded(r), "{r:?}");
        assert_eq!(bvh.intersect_counted(r, &mut stats), None);
        assert_eq!(bvh.intersect_any_counted(r, &mut stats), None);
        assert_eq!(brute.intersect(r), None, "{r:?}");
        assert!(!brute.occluded(r));
    }
    // Invalid rays are counted as rays but do no work.
    assert_eq!(stats.rays, 2 * rays.len() as u64);
    assert_eq!((stats.nodes_visited, stats.primitives_tested), (0, 0));
    let mut hits = vec![Hit::MISS; rays.len()];
    let s = bvh.intersect_batch_counted(&rays, &mut hits);
    assert!(hits.iter().all(|h| *h == Hit::MISS));
    assert_eq!(s.rays, rays.len() as u64);
    bvh.intersect_any_batch(&rays, &mut hits);
    assert!(hits.iter().all(|h| *h == Hit::MISS));
}

#[test]
fn tiny_directions_are_valid_and_agree_with_brute_force() {
    // Subnormal and tiny (but non-zero, finite) directions are valid rays: 1/d is ±inf or huge.
    let mesh = one_triangle();
    let o = v(0.25, 0.25, 1.0);
    let rays: Vec<Ray> = [1e-45f32, 1e-40, 1e-30, 1e-20, 1e-10]
        .iter()
        .flat_map(|&s| {
            [
                Ray::new(o, v(0.0, 0.0, -s)),
                Ray::new(o, v(s * 0.01, -0.0, -s)),
                Ray::new(o, v(0.0, 0.0, s)),
            ]
        })
        .collect();
    let bvh = check_all(&mesh, &rays);
    // At 1e-10 the products are still normal floats: the hit is found, t = 1 / 1e-10.
    let h = bvh.intersect(&rays[12]).expect("dir (0, 0, -1e-10) hits");
    assert!((h.t * 1e-10 - 1.0).abs() < 1e-5, "{h:?}");
}

// ---------------------------------------------------------------------------------------------
// Degenerate geometry

#[test]
fn degenerate_triangles_are_never_hit() {
    let positions = vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.25, 0.25, 0.25],
        [1.0, 1.0, 1.0],
    ];
    let indices = vec![
        [0, 1, 2], // collinear along x
        [0, 0, 1], // repeated vertex
        [1, 1, 1], // a point
        [3, 4, 5], // collinear along the diagonal
        [0, 2, 0],
    ];
    let mesh = TriangleMesh::new(positions, indices).unwrap();
    assert_eq!(mesh.summary().zero_area_triangles, 5);
    let mut rng = Pcg32::new(9);
    let mut rays = Vec::new();
    for _ in 0..2000 {
        // Aimed at points of the segments, from random places and along the lines themselves.
        let target = match rng.next_u32() % 3 {
            0 => v(2.0 * rng.next_f32(), 0.0, 0.0),
            1 => Vec3::splat(0.25 + 0.75 * rng.next_f32()),
            _ => v(1.0, 0.0, 0.0),
        };
        let o = target + rng.unit_vector() * 2.0;
        rays.push(Ray::new(o, target - o));
    }
    rays.push(Ray::new(v(-1.0, 0.0, 0.0), v(1.0, 0.0, 0.0)));
    rays.push(Ray::new(v(0.0, 0.0, 0.0), v(1.0, 1.0, 1.0)));
    rays.push(Ray::new(v(1.0, 0.0, 1.0), v(0.0, 0.0, -1.0)));
    let bvh = check_all(&mesh, &rays);
    for r in &rays {
        assert_eq!(
            bvh.intersect(r),
            None,
            "a zero-area triangle was hit by {r:?}"
        );
        assert!(!bvh.occluded(r));
    }
}

#[test]
fn nan_and_infinite_vertex_triangles_are_left_out_and_never_hit() {
    let (nan, inf) = (f32::NAN, f32::INFINITY);
    let positions = vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [nan, 0.5, 0.0],
        [0.5, nan, nan],
        [inf, 0.0, 0.0],
        [0.0, -inf, 0.0],
        [1.0, 1.0, 0.0],
    ];
    let indices = vec![
        [0, 1, 2], // the only good one
        [3, 1, 2], // NaN in the first vertex (box arithmetic would drop it)
        [0, 3, 2],
        [0, 1, 4],
        [4, 4, 4],
        [5, 1, 2],
        [0, 6, 7],
        [1, 7, 3],
    ];
    let mesh = TriangleMesh::new(positions, indices).unwrap();
    assert_eq!(mesh.summary().non_finite_triangles, 7);
    let mut rng = Pcg32::new(4);
    let mut rays = Vec::new();
    for _ in 0..1000 {
        let target = v(rng.next_f32() * 1.2 - 0.1, rng.next_f32() * 1.2 - 0.1, 0.0);
        let o = target + v(0.0, 0.0, 1.0) + rng.unit_vector() * 0.5;
        rays.push(Ray::new(o, target - o));
    }
    let bvh = check_all(&mesh, &rays);
    assert_eq!(
        bvh.triangle_count(),
        1,
        "only the finite triangle is in the tree"
    );
    assert_eq!(bvh.bvh().prim_indices, vec![0]);
    assert!(bvh.bounds().is_finite());
    for r in &rays {
        if let Some(h) = bvh.intersect(r) {
            assert_eq!(h.prim, 0, "{r:?}");
        }
        if let Some(h) = bvh.intersect_any(r) {
            assert_eq!(h.prim, 0, "{r:?}");
        }
    }
    // All triangles non-finite: an empty tree.
    let bad =
        TriangleMesh::new(vec![[nan; 3], [0.0; 3], [1.0, 0.0, 0.0]], vec![[0, 1, 2]]).unwrap();
    let bvh = TriangleBvh::build(&bad, &BuildOptions::default());
    assert!(bvh.bvh().is_empty());
    assert_eq!(bvh.triangle_count(), 0);
    bvh.bvh().validate(Some(&tri_boxes(&bad))).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Small and special meshes

#[test]
fn empty_mesh_gives_an_empty_tree_and_misses() {
    let mesh = TriangleMesh::empty();
    let rays = envoy::rays::generate_rays(
        envoy::rays::RayKind::Incoherent,
        &envoy::Aabb::new(Vec3::splat(-1.0), Vec3::splat(1.0)),
        300,
        1,
    );
    check_all(&mesh, &rays);
    for opts in option_variants() {
        let bvh = TriangleBvh::build(&mesh, &opts);
        let tree = bvh.bvh();
        assert!(tree.is_empty() && tree.prim_indices.is_empty());
        tree.validate(None).unwrap();
        tree.validate(Some(&[][..])).unwrap();
        assert_eq!(bvh.triangle_count(), 0);
        assert!(bvh.bounds().is_empty());
        assert_eq!(tree.depth(), 0);
        let s = bvh.stats();
        assert_eq!(
            (s.nodes, s.leaves, s.internal_nodes, s.primitives, s.depth),
            (0, 0, 0, 0, 0)
        );
        assert_eq!(s.sah_cost, 0.0);
        assert_eq!(s.memory_bytes, 0);
        assert_eq!(s.mean_leaf_size(), 0.0);
        let mut hits = vec![
            Hit {
                t: 1.0,
                prim: 7,
                u: 0.5,
                v: 0.5
            };
            rays.len()
        ];
        let st = bvh.intersect_batch_counted(&rays, &mut hits);
        assert!(hits.iter().all(|h| *h == Hit::MISS));
        assert_eq!(
            st,
            RayStats {
                rays: rays.len() as u64,
                nodes_visited: 0,
                primitives_tested: 0
            }
        );
        assert_eq!(st.nodes_per_ray(), 0.0);
        let st = bvh.intersect_any_batch_counted(&rays, &mut hits);
        assert_eq!(st.rays, rays.len() as u64);
        assert!(hits.iter().all(|h| *h == Hit::MISS));
        // Empty batches are fine too.
        assert_eq!(
            bvh.intersect_batch_counted(&[], &mut []),
            RayStats::default()
        );
        bvh.intersect_any_batch(&[], &mut []);
    }
    // Indices but no vertices is refused; vertices but no triangles is an empty mesh.
    assert!(TriangleMesh::new(vec![], vec![[0, 0, 0]]).is_err());
    let unused = TriangleMesh::new(vec![[0.0; 3]; 5], vec![]).unwrap();
    assert!(
        TriangleBvh::build(&unused, &BuildOptions::default())
            .bvh()
            .is_empty()
    );
}

#[test]
fn one_triangle_mesh() {
    let mesh = one_triangle();
    let mut rng = Pcg32::new(8);
    let mut rays = Vec::new();
    for _ in 0..2000 {
        rays.push(Ray::new(
            v(rng.next_f32() * 1.4 - 0.2, rng.next_f32() * 1.4 - 0.2, 1.0),
            v(rng.next_f32() * 0.2 - 0.1, rng.next_f32() * 0.2 - 0.1, -1.0),
        ));
    }
    let bvh = check_all(&mesh, &rays);
    let s = bvh.stats();
    assert_eq!((s.nodes, s.leaves, s.primitives, s.depth), (1, 1, 1, 1));
    let r = Ray::new(v(0.2, 0.3, 2.0), v(0.0, 0.0, -2.0));
    let h = bvh.intersect(&r).unwrap();
    assert_eq!((h.prim, h.t), (0, 1.0));
    assert!(
        (h.u - 0.2).abs() < 1e-6 && (h.v - 0.3).abs() < 1e-6,
        "{h:?}"
    );
    let mut st = RayStats::default();
    bvh.intersect_counted(&r, &mut st);
    // The binary tree is one leaf; a wide tree is a root node holding that leaf in one slot.
    let nodes_visited = if bvh.layout() == Layout::Bvh2 { 1 } else { 2 };
    assert_eq!(
        st,
        RayStats {
            rays: 1,
            nodes_visited,
            primitives_tested: 1
        }
    );
    // Borrowed and owned meshes give the same tree.
    let p = mesh.positions().to_vec();
    let i = mesh.indices().to_vec();
    let borrowed = TriangleMesh::from_slices(&p, &i).unwrap();
    let b2 = TriangleBvh::build(&borrowed, &BuildOptions::default());
    assert_eq!(b2.bvh().nodes, bvh.bvh().nodes);
}

#[test]
fn hundred_identical_triangles() {
    let positions = vec![[0.1, 0.2, 0.3], [1.1, 0.25, 0.2], [0.3, 1.0, 0.5]];
    let mesh = TriangleMesh::new(positions, vec![[0, 1, 2]; 100]).unwrap();
    let tri = mesh.triangle(0);
    let mut rng = Pcg32::new(2);
    let mut rays = Vec::new();
    for _ in 0..300 {
        let (a, b) = (rng.next_f32() * 0.5, rng.next_f32() * 0.5);
        let target = bary_point(&tri, a, b);
        let o = target + rng.unit_vector() * 2.0;
        rays.push(Ray::new(o, target - o));
    }
    let bvh = check_all(&mesh, &rays);
    for r in &rays {
        let h = must_hit(&mesh, &bvh, r, "ray at one of 100 identical triangles");
        assert!(h.prim < 100);
        let want = BruteForce::new(&mesh).intersect(r).unwrap();
        assert_eq!(h.t, want.t);
        assert_eq!(want.prim, 0, "brute force breaks ties by lowest index");
    }
    // The identical boxes are split by count into a balanced tree.
    let s = bvh.stats();
    assert_eq!(s.primitives, 100);
    assert!(s.depth <= 6, "depth {} for 100 identical boxes", s.depth);
}

#[test]
fn depth_limit_one_is_a_single_leaf() {
    let mesh = envoy::procedural::sphere(6, 8);
    let opts = BuildOptions {
        max_depth: 1,
        ..BuildOptions::default()
    };
    let bvh = TriangleBvh::build(&mesh, &opts);
    let s = bvh.stats();
    assert_eq!(
        (s.nodes, s.leaves, s.depth, s.primitives),
        (1, 1, 1, mesh.triangle_count())
    );
    let rays = envoy::rays::generate_rays(envoy::rays::RayKind::Center, &bvh.bounds(), 200, 3);
    for r in &rays {
        assert!(bvh.intersect(r).is_some());
    }
}

// ---------------------------------------------------------------------------------------------
// Scales

/// A triangle of size `s` in the plane z = s, a ray from height 2s aimed at its centroid.
fn scaled_case(s: f32) -> (TriangleMesh<'static>, Ray, f32) {
    let mesh = TriangleMesh::new(
        vec![[0.0, 0.0, s], [s, 0.0, s], [0.0, s, s]],
        vec![[0, 1, 2]],
    )
    .unwrap();
    let target = v(s / 3.0, s / 3.0, s);
    let o = v(s * 0.25, s * 0.3, 2.0 * s);
    let d = (target - o).normalize();
    let expected_t = (target - o).length();
    (mesh, Ray::new(o, d), expected_t)
}

#[test]
fn huge_and_tiny_coordinates_do_not_panic_and_agree_with_brute_force() {
    // At 1e30 (and 1e-30) the kernel's products overflow (underflow) f32: nothing can be hit,
    // and that is what happens — documented, not a requirement. Required: no panic, valid trees,
    // and agreement with the oracle at every scale.
    for k in -38..=38 {
        let s = 10f32.powi(k);
        let (mesh, ray, _) = scaled_case(s);
        let axis = Ray::new(v(s * 0.25, s * 0.25, 2.0 * s), v(0.0, -0.0, -1.0));
        check_all(&mesh, &[ray, axis]);
    }
    for s in [1e30f32, 1e-30] {
        let (mesh, ray, _) = scaled_case(s);
        let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
        eprintln!("scale {s:e}: {:?}", bvh.intersect(&ray));
    }
    // A mesh that mixes huge and ordinary triangles: ordinary rays still work.
    let mut positions = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    positions.extend([[1e30, 1e30, 1e30], [-1e30, 1e30, 0.0], [0.0, -1e30, 1e30]]);
    positions.extend([[1e-30, 0.0, 5.0], [0.0, 1e-30, 5.0], [0.0, 0.0, 5.0]]);
    let mesh = TriangleMesh::new(positions, vec![[0, 1, 2], [3, 4, 5], [6, 7, 8]]).unwrap();
    let r = Ray::new(v(0.25, 0.25, -1.0), v(0.0, 0.0, 1.0));
    let bvh = check_all(&mesh, &[r]);
    assert_eq!(bvh.intersect(&r).map(|h| (h.prim, h.t)), Some((0, 1.0)));
}

#[test]
fn moderate_scales_hit_accurately() {
    // Sizes (and distances from the origin) from 1e-12 to 1e12 keep the kernel's products
    // (∝ s³) in the normal f32 range: hits must be found with accurate t and barycentrics.
    for k in -12..=12 {
        let s = 10f32.powi(k);
        let (mesh, ray, t) = scaled_case(s);
        let bvh = check_all(&mesh, &[ray]);
        let h = bvh
            .intersect(&ray)
            .unwrap_or_else(|| panic!("scale 1e{k}: miss"));
        assert!(
            (h.t - t).abs() <= 1e-4 * t,
            "scale 1e{k}: t = {} expected {t}",
            h.t
        );
        assert!(
            (h.u - 1.0 / 3.0).abs() < 1e-4 && (h.v - 1.0 / 3.0).abs() < 1e-4,
            "1e{k}: {h:?}"
        );
    }
}

#[test]
fn large_scales_never_report_a_hit_at_infinite_t() {
    // From about 1e13 the plane-distance numerator v0·n (∝ s³) overflows to inf and the kernel
    // reports a "hit" at t = +inf (accepted because tmax = +inf): a hit record whose t equals the
    // miss record's and whose point ray.at(t) is not on the triangle. A miss would be honest.
    for k in 13..=19 {
        let s = 10f32.powi(k);
        let (mesh, ray, _) = scaled_case(s);
        let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
        for h in [bvh.intersect(&ray), BruteForce::new(&mesh).intersect(&ray)]
            .into_iter()
            .flatten()
        {
            assert!(h.t.is_finite(), "scale 1e{k}: hit with t = {} ({h:?})", h.t);
        }
    }
}

#[test]
#[ignore = "known f32 limitation: at sizes below ~1e-13 the kernel's t (∝ s³ / s²) is subnormal \
            or zero and inaccurate (e.g. 1e-15: t off by 40%, 1e-20: t = 0, u = v = 1)"]
fn tiny_scales_never_report_an_inaccurate_hit() {
    for k in -30..=-13 {
        let s = 10f32.powi(k);
        let (mesh, ray, t) = scaled_case(s);
        if let Some(h) = intersect_watertight(&ray, &mesh.triangle(0)) {
            assert!(
                (h.t - t).abs() <= 1e-3 * t,
                "scale 1e{k}: t = {} expected {t} ({h:?})",
                h.t
            );
        }
    }
}
