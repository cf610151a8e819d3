//! Every node layout on every instruction set of this machine (and the forced-scalar path)
//! against the brute-force oracle, through single-ray queries and through batches of every
//! standard ray set, with invalid rays mixed in, and through packets, which must give the
//! batches' hits ray by ray. These scenes are small, so their batches walk one ray at a time;
//! the interleaved walk of large trees is checked against brute force on the shared dragon
//! (`shared_meshes.rs`).

mod common;

use common::*;
use envoy::intersect::BruteForce;
use envoy::procedural::{MeshBuilder, sphere};
use envoy::rays::{Pcg32, RayKind, generate_rays};
use envoy::{
    AvailableIsa, BuildOptions, Builder, Hit, Layout, Ray, TriangleBvh, TriangleMesh, Vec3,
};

/// A closed sphere, a torus and a ground plane: shared edges, nested shapes, thin slivers.
fn scene() -> TriangleMesh<'static> {
    let mut b = MeshBuilder::new();
    b.sphere(Vec3::new(0.0, 1.0, 0.0), 1.0, 24, 40);
    b.torus(Vec3::new(2.5, 0.6, 0.0), 0.8, 0.25, 30, 12);
    b.ground(0.0, 8.0, 16);
    b.build()
}

/// The standard ray sets plus hand-made invalid and clipped rays, interleaved so that every
/// batch chunk holds some of them.
fn rays(mesh: &TriangleMesh<'_>, n: usize) -> Vec<Ray> {
    let bvh = TriangleBvh::build(mesh, &BuildOptions::default());
    let mut rays = Vec::new();
    for kind in RayKind::ALL {
        rays.extend(generate_rays(kind, &bvh.bounds(), n, 3));
    }
    let mut rng = Pcg32::new(9);
    let o = Vec3::new(0.3, 3.0, 0.2);
    for i in (0..rays.len()).step_by(37) {
        let bad = match (i / 37) % 5 {
            0 => Ray::new(o, Vec3::ZERO),
            1 => Ray::new(o, Vec3::new(f32::NAN, -1.0, 0.0)),
            2 => Ray::segment(o, Vec3::new(0.0, -1.0, 0.0), 2.0, 1.0),
            3 => Ray::segment(o, Vec3::new(0.0, -1.0, 0.0), 0.0, 1.5),
            _ => Ray::new(o, rng.unit_vector()),
        };
        rays[i] = bad;
    }
    rays
}

fn check_layouts(mesh: &TriangleMesh<'_>, rays: &[Ray], builders: &[Builder]) {
    let brute = BruteForce::new(mesh);
    let want: Vec<Option<Hit>> = rays.iter().map(|r| oracle(&brute, r).unwrap()).collect();
    for &builder in builders {
        for &layout in Layout::ALL {
            let opts = BuildOptions {
                layout,
                ..BuildOptions::with_builder(builder)
            };
            let mut bvh = TriangleBvh::build(mesh, &opts);
            assert_eq!(bvh.layout(), layout);
            check_tree(mesh, &bvh, &opts).unwrap();
            if let Some(s) = bvh.wide_stats() {
                if builder.splits_primitives() {
                    // A split triangle is packed once in each leaf that holds a part of it.
                    assert!(s.primitives >= bvh.triangle_count(), "{s:?}");
                } else {
                    assert_eq!(s.primitives, bvh.triangle_count(), "{s:?}");
                }
            }
            let isas: Vec<AvailableIsa> = AvailableIsa::all().collect();
            assert!(isas.contains(&AvailableIsa::scalar()));
            let mut reference: Option<Vec<Hit>> = None;
            for isa in isas {
                bvh.set_isa(isa);
                let what = format!("{builder}/{layout}/{}", isa.get().name());
                let hits = check_rays_and_batch(mesh, &bvh, rays, &want, &what);
                let mut any = vec![Hit::MISS; rays.len()];
                bvh.intersect_any_batch(rays, &mut any);
                for (ray, (a, c)) in rays.iter().zip(any.iter().zip(&hits)) {
                    assert_eq!(a.is_hit(), c.is_hit(), "{what}: any-hit batch, {ray:?}");
                    assert_eq!(
                        a.to_option(),
                        bvh.intersect_any(ray),
                        "{what}: any batch vs single"
                    );
                }
                check_packets(&bvh, rays, &hits, &any, &what);
                // Every ISA gives the same answers, bit for bit.
                match &reference {
                    None => reference = Some(hits),
                    Some(r) => assert!(r == &hits, "{what}: differs from the first ISA"),
                }
            }
        }
    }
}

/// A hit's fields as bits, for exact comparisons.
fn hit_bits(h: &Hit) -> [u32; 4] {
    [h.t.to_bits(), h.prim, h.u.to_bits(), h.v.to_bits()]
}

/// Packets give, ray by ray, the closest hits `closest` bit for bit (same `t`, triangle and
/// barycentrics) and the any-hit outcome of `any`.
fn check_packets(bvh: &TriangleBvh, rays: &[Ray], closest: &[Hit], any: &[Hit], what: &str) {
    let mut got = vec![Hit::MISS; rays.len()];
    bvh.intersect_packets(rays, &mut got);
    for (i, (g, w)) in got.iter().zip(closest).enumerate() {
        assert_eq!(
            hit_bits(g),
            hit_bits(w),
            "{what}: packet vs single, ray {i} {:?}",
            rays[i]
        );
    }
    let counted = bvh.intersect_packets_counted(rays, &mut got);
    assert_eq!(counted.rays, rays.len() as u64);
    assert!(
        got.iter()
            .zip(closest)
            .all(|(g, w)| hit_bits(g) == hit_bits(w))
    );
    bvh.intersect_any_packets(rays, &mut got);
    for (i, (g, w)) in got.iter().zip(any).enumerate() {
        assert_eq!(
            g.is_hit(),
            w.is_hit(),
            "{what}: any-hit packet, ray {i} {:?}",
            rays[i]
        );
    }
}

#[test]
fn packets_with_invalid_lone_and_diverging_lanes_match_single_rays() {
    let mesh = scene();
    let bounds = TriangleBvh::build(&mesh, &BuildOptions::default()).bounds();
    let primary = generate_rays(RayKind::Primary, &bounds, 64 * 64, 5);
    let o = Vec3::new(0.3, 3.0, 0.2);
    let invalid = [
        Ray::new(o, Vec3::ZERO),
        Ray::new(o, Vec3::new(f32::NAN, -1.0, 0.0)),
        Ray::segment(o, Vec3::new(0.0, -1.0, 0.0), 2.0, 1.0),
        Ray::new(Vec3::new(f32::NAN, 0.0, 0.0), Vec3::new(0.0, -1.0, 0.0)),
    ];
    let mut rays = Vec::new();
    for (p, chunk) in primary.chunks(16).enumerate() {
        let mut c = chunk.to_vec();
        match p % 6 {
            // Only lane `p % 16` active.
            0 => {
                for (i, r) in c.iter_mut().enumerate() {
                    if i != p % 16 {
                        *r = invalid[i % invalid.len()];
                    }
                }
            }
            // Invalid rays in a few lanes.
            1 => {
                for i in (p % 3..16).step_by(5) {
                    c[i] = invalid[i % invalid.len()];
                }
            }
            // Lanes that start behind their origin, and clipped lanes.
            2 => {
                for i in (0..16).step_by(3) {
                    c[i].tmin = -0.5;
                    c[i].origin = c[i].at(2.0);
                }
                c[7].tmax = c[7].tmax.min(3.0);
            }
            // Every direction octant in one packet.
            3 => {
                for (i, r) in c.iter_mut().enumerate() {
                    let s = |b: usize| if i >> b & 1 == 1 { -1.0 } else { 1.0 };
                    r.dir = Vec3::new(r.dir.x * s(0), r.dir.y * s(1), r.dir.z * s(2));
                }
            }
            // Axis-parallel lanes (zero direction components) among coherent ones.
            4 => {
                c[3].dir = Vec3::new(0.0, -1.0, 0.0);
                c[4].dir = Vec3::new(0.0, 0.0, 1.0);
                c[5].dir = Vec3::new(-0.0, -1.0, 0.0);
            }
            _ => {}
        }
        rays.extend(c);
    }
    // A last, partial packet.
    rays.extend_from_slice(&primary[..5]);
    let brute = BruteForce::new(&mesh);
    for layout in [Layout::Bvh8, Layout::Bvh4] {
        let mut bvh = TriangleBvh::build(
            &mesh,
            &BuildOptions {
                layout,
                ..BuildOptions::default()
            },
        );
        for isa in AvailableIsa::all() {
            bvh.set_isa(isa);
            let what = format!("{layout}/{}", isa.get().name());
            let mut closest = vec![Hit::MISS; rays.len()];
            let mut any = vec![Hit::MISS; rays.len()];
            bvh.intersect_batch(&rays, &mut closest);
            bvh.intersect_any_batch(&rays, &mut any);
            for (r, h) in rays.iter().zip(&closest) {
                let want = oracle(&brute, r).unwrap();
                assert_eq!(want.is_some(), h.is_hit(), "{what}: {r:?}");
            }
            check_packets(&bvh, &rays, &closest, &any, &what);
        }
    }
}

#[test]
fn every_layout_and_isa_matches_brute_force() {
    let mesh = scene();
    let rays = rays(&mesh, 3000);
    check_layouts(&mesh, &rays, Builder::ALL);
}

#[test]
fn dense_sphere_with_rays_through_vertices_and_edges() {
    // Rays from inside a closed sphere aimed exactly at its vertices and edge midpoints must
    // hit (watertightness), in every layout.
    let mesh = sphere(30, 50);
    let mut rays = Vec::new();
    for i in 0..mesh.triangle_count() {
        let [a, b, _] = mesh.triangle(i);
        for target in [a, (a + b) * 0.5] {
            rays.push(Ray::new(
                Vec3::new(0.01, -0.02, 0.03),
                target - Vec3::new(0.01, -0.02, 0.03),
            ));
        }
    }
    for &layout in Layout::ALL {
        let bvh = TriangleBvh::build(
            &mesh,
            &BuildOptions {
                layout,
                ..BuildOptions::default()
            },
        );
        let mut hits = vec![Hit::MISS; rays.len()];
        bvh.intersect_batch(&rays, &mut hits);
        let missed = hits.iter().filter(|h| !h.is_hit()).count();
        assert_eq!(
            missed, 0,
            "{layout}: {missed} rays passed between triangles"
        );
    }
    check_layouts(&mesh, &rays[..4000], &[Builder::Binned]);
}

#[test]
fn batches_with_one_valid_ray_or_none() {
    let mesh = sphere(10, 16);
    let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
    let good = Ray::new(Vec3::new(0.0, 0.0, -5.0), Vec3::new(0.0, 0.0, 1.0));
    let bad = Ray::new(Vec3::ZERO, Vec3::ZERO);
    for n in [1, 2, 7, 8, 9, 17, 300] {
        for valid_at in [None, Some(0), Some(n / 2), Some(n - 1)] {
            let mut rays = vec![bad; n];
            if let Some(i) = valid_at {
                rays[i] = good;
            }
            let mut hits = vec![Hit::MISS; n];
            let stats = bvh.intersect_batch_counted(&rays, &mut hits);
            assert_eq!(stats.rays, n as u64);
            for (i, h) in hits.iter().enumerate() {
                assert_eq!(
                    h.is_hit(),
                    valid_at == Some(i),
                    "n={n} valid={valid_at:?} i={i}"
                );
            }
        }
    }
}

/// Asserts that the stackless BVH2 kernel returns exactly the stack kernel's answers on `rays`
/// — closest and any hits bit for bit, and the same nodes and triangles tested (it visits the
/// same nodes in the same order) — for trees built with `opts` over `mesh`.
fn assert_stackless_matches_stack(mesh: &TriangleMesh<'_>, rays: &[Ray], opts: BuildOptions) {
    let builder = opts.builder;
    let build = |layout| {
        let bvh = TriangleBvh::build(mesh, &BuildOptions { layout, ..opts });
        assert_eq!(bvh.layout(), layout);
        bvh
    };
    let (stack, stackless) = (build(Layout::Bvh2), build(Layout::Bvh2Stackless));
    assert_eq!(stack.bvh().nodes, stackless.bvh().nodes, "{builder}");
    assert!(stackless.stats().memory_bytes > stack.stats().memory_bytes);
    let run = |bvh: &TriangleBvh, any: bool| {
        let mut hits = vec![Hit::MISS; rays.len()];
        let stats = if any {
            bvh.intersect_any_batch_counted(rays, &mut hits)
        } else {
            bvh.intersect_batch_counted(rays, &mut hits)
        };
        (hits, stats)
    };
    for any in [false, true] {
        let (want, want_stats) = run(&stack, any);
        let (got, got_stats) = run(&stackless, any);
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(g, w, "{builder} any={any}: ray {i} {:?}", rays[i]);
        }
        assert_eq!(got_stats, want_stats, "{builder} any={any}");
    }
}

#[test]
fn stackless_bvh2_matches_the_stack_kernel_exactly() {
    let mesh = scene();
    let rays = rays(&mesh, 3000);
    for &builder in Builder::ALL {
        assert_stackless_matches_stack(&mesh, &rays, BuildOptions::with_builder(builder));
    }
    // One leaf a triangle: the deepest trees, the most backtracking.
    let mesh = sphere(40, 60);
    let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
    let mut rays = Vec::new();
    for kind in RayKind::ALL {
        rays.extend(generate_rays(kind, &bvh.bounds(), 4000, 5));
    }
    for &builder in Builder::ALL {
        let opts = BuildOptions {
            max_leaf_size: 1,
            ..BuildOptions::with_builder(builder)
        };
        assert_stackless_matches_stack(&mesh, &rays, opts);
    }
}
