//! Pre-partitioned clusters: every partition covers every hittable triangle exactly once within
//! the size limit (METIS included, on non-manifold edges, isolated triangles and soups), trees
//! over clusters answer like brute force, and builds are the same on one thread and two.
//! (The property tests in `brute_force.rs` and `edge_cases.rs` also run every cluster variant:
//! see `common::cluster_variants`.)

mod common;

use common::*;
use envoy::cluster::{Partitioning, partition_triangles};
use envoy::intersect::BruteForce;
use envoy::procedural::sphere;
use envoy::rays::{Pcg32, RayKind, generate_rays};
use envoy::{
    Aabb, BuildOptions, Builder, ClusterSize, Hit, Partition, Ray, TriangleBvh, TriangleMesh,
};

fn boxes(mesh: &TriangleMesh<'_>) -> Vec<Aabb> {
    (0..mesh.triangle_count())
        .map(|i| mesh.hittable_bounds(i))
        .collect()
}

/// Separate triangles at random places: no shared edge anywhere.
fn soup(n: usize, seed: u64) -> TriangleMesh<'static> {
    let mut rng = Pcg32::new(seed);
    let mut positions = Vec::new();
    for _ in 0..n {
        let c = [rng.next_f32(), rng.next_f32(), rng.next_f32()].map(|x| x * 10.0);
        for _ in 0..3 {
            positions.push([0, 1, 2].map(|a| c[a] + rng.next_f32() * 0.3));
        }
    }
    let indices = (0..n as u32)
        .map(|t| [3 * t, 3 * t + 1, 3 * t + 2])
        .collect();
    TriangleMesh::new(positions, indices).unwrap()
}

/// A sphere with extras: a fan of 12 triangles on one non-manifold edge, isolated triangles,
/// a zero-area and a NaN triangle (which are not hittable and must be left out).
fn awkward() -> TriangleMesh<'static> {
    let s = sphere(10, 16);
    let mut positions = s.positions().to_vec();
    let mut indices = s.indices().to_vec();
    let base = positions.len() as u32;
    positions.push([3.0, 0.0, 0.0]);
    positions.push([4.0, 0.0, 0.0]);
    for i in 0..12 {
        let a = i as f32 * 0.5;
        positions.push([3.5, a.cos(), a.sin()]);
        indices.push([base, base + 1, base + 2 + i]);
    }
    for i in 0..5 {
        let b = positions.len() as u32;
        let x = -3.0 - i as f32;
        positions.extend([[x, 0.0, 0.0], [x, 0.5, 0.0], [x, 0.0, 0.5]]);
        indices.push([b, b + 1, b + 2]);
    }
    let b = positions.len() as u32;
    positions.extend([[0.0, 5.0, 0.0], [1.0, 5.0, 0.0], [2.0, 5.0, 0.0]]);
    indices.push([b, b + 1, b + 2]);
    positions.push([f32::NAN, 0.0, 0.0]);
    indices.push([0, 1, positions.len() as u32 - 1]);
    TriangleMesh::new(positions, indices).unwrap()
}

fn check_cover(mesh: &TriangleMesh<'_>, part: &Partitioning, k: usize, what: &str) {
    let mut got = part.order.clone();
    got.sort_unstable();
    let want: Vec<u32> = (0..mesh.triangle_count() as u32)
        .filter(|&i| mesh.is_hittable(i as usize))
        .collect();
    assert_eq!(
        got, want,
        "{what}: not every hittable triangle exactly once"
    );
    assert_eq!(
        *part.offsets.last().unwrap_or(&0) as usize,
        part.order.len()
    );
    for c in 0..part.len() {
        let n = part.cluster(c).len();
        assert!(
            (1..=k).contains(&n),
            "{what}: cluster {c} has {n} triangles"
        );
    }
}

#[test]
fn every_partition_covers_every_triangle_once_within_the_limit() {
    let meshes = [
        ("sphere", sphere(20, 30)),
        ("soup", soup(500, 3)),
        ("awkward", awkward()),
        ("empty", TriangleMesh::empty()),
    ];
    let opts = BuildOptions::default();
    for (name, mesh) in &meshes {
        let b = boxes(mesh);
        for &p in Partition::ALL {
            for k in [1, 2, 7, 64, 80, 1000] {
                let part = partition_triangles(mesh, &b, p, k, &opts);
                let k = if p == Partition::None { 1 } else { k };
                check_cover(mesh, &part, k, &format!("{name}, {p}, K={k}"));
            }
        }
    }
}

#[test]
fn partitions_are_more_compact_than_plain_runs_along_the_curve() {
    // On a closed surface, plain runs of K along the Z-curve (the seed's Z-curve clusters)
    // straddle the curve's jumps between cells; every partitioner's clusters have smaller
    // boxes than those runs.
    let mesh = sphere(60, 90);
    let b = boxes(&mesh);
    let opts = BuildOptions {
        cluster_size: ClusterSize::Triangles(64),
        ..BuildOptions::default()
    };
    let area = |p| {
        let bvh = TriangleBvh::build(
            &mesh,
            &BuildOptions {
                partition: p,
                ..opts
            },
        );
        bvh.cluster_stats().unwrap().box_area_sum
    };
    let ids: Vec<u32> = (0..mesh.triangle_count() as u32).collect();
    let runs = Partitioning::runs(
        envoy::cluster::by_morton::sort_by_morton(&b, ids, opts.morton_bits),
        64,
    );
    let triangle_area: f64 = b.iter().map(|x| x.half_area() as f64).sum();
    let runs_area = (0..runs.len())
        .map(|c| {
            let cluster = runs
                .cluster(c)
                .iter()
                .fold(Aabb::EMPTY, |x, &i| x.union(b[i as usize]));
            cluster.half_area() as f64
        })
        .sum::<f64>()
        / triangle_area;
    let (morton, tree) = (area(Partition::Morton), area(Partition::Bvh));
    assert!(
        tree > 0.0 && tree < runs_area,
        "bvh {tree} vs runs {runs_area}"
    );
    assert!(morton < runs_area, "morton {morton} vs runs {runs_area}");
    if Partition::Metis.available() {
        let metis = area(Partition::Metis);
        assert!(metis < runs_area, "metis {metis} vs runs {runs_area}");
    }
}

fn check_against_brute(mesh: &TriangleMesh<'_>, opts: &BuildOptions, rays: &[Ray]) {
    let brute = BruteForce::new(mesh);
    let want: Vec<Option<Hit>> = rays.iter().map(|r| brute.intersect(r)).collect();
    let bvh = TriangleBvh::build(mesh, opts);
    check_tree(mesh, &bvh, opts).unwrap();
    let what = format!("{opts:?}");
    let hits = check_rays_and_batch(mesh, &bvh, rays, &want, &what);
    let mut counted = vec![Hit::MISS; rays.len()];
    let stats = bvh.intersect_batch_counted(rays, &mut counted);
    assert_eq!(hits, counted, "{what}: counted batch");
    if hits.iter().any(|h| h.is_hit()) {
        assert!(stats.nodes_visited > 0 && stats.primitives_tested > 0);
    }
}

#[test]
fn clustered_trees_match_brute_force_on_every_isa_and_ray_kind() {
    let mesh = awkward();
    let bounds = TriangleBvh::build(&mesh, &BuildOptions::default()).bounds();
    let rays: Vec<Ray> = RayKind::ALL
        .iter()
        .flat_map(|&kind| generate_rays(kind, &bounds, 300, 11 ^ kind as u64))
        .collect();
    for opts in cluster_variants() {
        check_against_brute(&mesh, &opts, &rays);
    }
    // Forced scalar lanes agree with the native ones.
    let opts = BuildOptions {
        partition: Partition::Morton,
        ..BuildOptions::default()
    };
    let native = TriangleBvh::build(&mesh, &opts);
    let mut scalar = native.clone();
    scalar.set_isa(envoy::AvailableIsa::scalar());
    for isa in envoy::AvailableIsa::all() {
        let mut b = native.clone();
        b.set_isa(isa);
        for r in &rays {
            assert_eq!(b.intersect(r), scalar.intersect(r), "{isa:?} {r:?}");
            assert_eq!(b.occluded(r), scalar.occluded(r), "{isa:?} {r:?}");
        }
    }
}

#[test]
fn clustered_builds_are_the_same_on_one_and_two_threads() {
    let mesh = sphere(50, 70);
    let bounds = mesh_bounds(&mesh);
    let rays = generate_rays(RayKind::Incoherent, &bounds, 2000, 5);
    for builder in [Builder::Sah, Builder::Lbvh, Builder::Binned] {
        for partition in [Partition::Bvh, Partition::Morton, Partition::Metis] {
            let opts = BuildOptions {
                partition,
                ..BuildOptions::with_builder(builder)
            };
            let run = |threads| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    let bvh = TriangleBvh::build(&mesh, &opts);
                    let mut hits = vec![Hit::MISS; rays.len()];
                    let stats = bvh.intersect_batch_counted(&rays, &mut hits);
                    (bvh.bvh().clone(), hits, stats)
                })
            };
            let (a, b) = (run(1), run(2));
            assert_eq!(a.0.nodes, b.0.nodes, "{builder} {partition}");
            assert_eq!(a.1, b.1, "{builder} {partition}");
            assert_eq!(a.2, b.2, "{builder} {partition}");
        }
    }
}

fn mesh_bounds(mesh: &TriangleMesh<'_>) -> Aabb {
    boxes(mesh).into_iter().fold(Aabb::EMPTY, Aabb::union)
}

/// Trees over clusters trace packets too (the spliced tree is a BVH8): packets give, ray by
/// ray, the single-ray hits bit for bit, closest and any-hit, on every instruction set.
#[test]
fn clustered_packets_match_single_rays() {
    let mesh = sphere(40, 60);
    let bounds = mesh_bounds(&mesh);
    let mut rays = generate_rays(RayKind::Primary, &bounds, 1500, 3);
    rays.extend(generate_rays(RayKind::Incoherent, &bounds, 500, 4));
    let bits = |h: &Hit| [h.t.to_bits(), h.u.to_bits(), h.v.to_bits(), h.prim];
    for partition in [Partition::Bvh, Partition::Morton, Partition::Metis] {
        let opts = BuildOptions {
            partition,
            ..BuildOptions::with_builder(Builder::Lbvh)
        };
        let mut bvh = TriangleBvh::build(&mesh, &opts);
        for isa in envoy::AvailableIsa::all() {
            bvh.set_isa(isa);
            let what = format!("{partition} {isa:?}");
            let mut single = vec![Hit::MISS; rays.len()];
            bvh.intersect_batch(&rays, &mut single);
            let mut packets = vec![Hit::MISS; rays.len()];
            bvh.intersect_packets(&rays, &mut packets);
            for (i, (p, s)) in packets.iter().zip(&single).enumerate() {
                assert_eq!(bits(p), bits(s), "{what}: ray {i}");
            }
            let mut any = vec![Hit::MISS; rays.len()];
            bvh.intersect_any_packets(&rays, &mut any);
            for (i, (a, s)) in any.iter().zip(&single).enumerate() {
                assert_eq!(a.is_hit(), s.is_hit(), "{what}: any-hit ray {i}");
            }
        }
    }
}
