//! Property tests: the BVH answers every query exactly as the brute-force oracle does.
//!
//! Meshes are random triangle soups, shared-vertex meshes and (jittered) grids, with duplicated
//! and zero-area triangles mixed in, at several scales and offsets. Rays start inside or outside,
//! on vertices or triangles, point anywhere (axis-parallel with ±0.0 components included) or at
//! vertices / points of triangles, with various `[tmin, tmax]`, including empty ones.

mod common;

use common::*;
use envoy::intersect::BruteForce;
use envoy::rays::Pcg32;
use envoy::{BuildOptions, Hit, Ray, RayStats, TriangleBvh, TriangleMesh, Vec3};
use proptest::array::uniform3;
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::Index;

/// A mesh in local coordinates (roughly `[-1, 1]³`) and the transform that places it.
#[derive(Clone, Debug)]
struct SceneSpec {
    positions: Vec<[f32; 3]>,
    indices: Vec<[u32; 3]>,
    scale: f32,
    offset: [f32; 3],
}

impl SceneSpec {
    fn place(&self, p: [f32; 3]) -> Vec3 {
        Vec3::from_array(p) * self.scale + Vec3::from_array(self.offset)
    }

    fn mesh(&self) -> TriangleMesh<'static> {
        let positions = self
            .positions
            .iter()
            .map(|&p| self.place(p).to_array())
            .collect();
        TriangleMesh::new(positions, self.indices.clone()).expect("indices are in range")
    }
}

#[derive(Clone, Debug)]
enum OriginSpec {
    /// A point in local coordinates (inside or near the mesh).
    Local([f32; 3]),
    /// Far outside: on a sphere of radius 4 (local units) in the given direction.
    Outside([f32; 3]),
    /// Exactly at a vertex.
    Vertex(Index),
    /// A point of a triangle (barycentrics).
    OnTriangle(Index, f32, f32),
}

#[derive(Clone, Debug)]
enum DirSpec {
    Random([f32; 3]),
    /// Along one axis; the other two components are +0.0 or -0.0.
    Axis {
        axis: usize,
        negative: bool,
        zero_signs: [bool; 2],
    },
    /// Towards a point of a triangle.
    TowardTriangle(Index, f32, f32),
    /// Exactly towards a vertex.
    TowardVertex(Index),
    /// Towards the midpoint (in f32) of a triangle's edge.
    TowardEdge(Index, usize),
}

#[derive(Clone, Debug)]
enum RangeSpec {
    Full,
    /// `[a, b]` in local lengths; may be empty (a > b) or a single point.
    Segment(f32, f32),
    /// `[a, +inf)`.
    From(f32),
    /// `(-inf, b]`.
    UpTo(f32),
}

#[derive(Clone, Debug)]
struct RaySpec {
    origin: OriginSpec,
    dir: DirSpec,
    dir_scale: f32,
    range: RangeSpec,
}

fn coord() -> impl Strategy<Value = f32> + Clone {
    prop_oneof![
        4 => -1.0f32..1.0,
        // Snapped to a coarse grid: exact ties, shared planes and axis-aligned triangles.
        2 => (-4i32..=4).prop_map(|i| i as f32 * 0.25),
    ]
}

fn point() -> impl Strategy<Value = [f32; 3]> + Clone {
    uniform3(coord())
}

/// Random triangles, each with its own three vertices: large ones spanning the box or small
/// ones around a centre.
fn soup() -> impl Strategy<Value = (Vec<[f32; 3]>, Vec<[u32; 3]>)> {
    let tri = prop_oneof![
        uniform3(point()),
        (point(), 0.001f32..0.3, uniform3(uniform3(-1.0f32..1.0))).prop_map(|(c, s, d)| {
            d.map(|o| [c[0] + o[0] * s, c[1] + o[1] * s, c[2] + o[2] * s])
        }),
    ];
    vec(tri, 1..300).prop_map(|tris| {
        let positions: Vec<[f32; 3]> = tris.iter().flatten().copied().collect();
        let indices = (0..tris.len() as u32)
            .map(|i| [3 * i, 3 * i + 1, 3 * i + 2])
            .collect();
        (positions, indices)
    })
}

/// A pool of vertices and triangles indexing into it (shared edges, repeated vertices).
fn shared() -> impl Strategy<Value = (Vec<[f32; 3]>, Vec<[u32; 3]>)> {
    (3usize..120).prop_flat_map(|nv| (vec(point(), nv), vec(uniform3(0..nv as u32), 1..300)))
}

/// A grid of `nx × ny` cells in a plane normal to `axis`, flat or with jittered heights.
fn grid() -> impl Strategy<Value = (Vec<[f32; 3]>, Vec<[u32; 3]>)> {
    (1usize..12, 1usize..12, 0usize..3, coord(), any::<bool>()).prop_flat_map(
        |(nx, ny, axis, h, flat)| {
            let n = (nx + 1) * (ny + 1);
            vec(prop_oneof![3 => Just(0.0f32), 1 => -0.2f32..0.2], n).prop_map(move |jit| {
                let mut positions = Vec::with_capacity(n);
                for j in 0..=ny {
                    for i in 0..=nx {
                        let a = -1.0 + 2.0 * i as f32 / nx as f32;
                        let b = -1.0 + 2.0 * j as f32 / ny as f32;
                        let c = if flat { h } else { h + jit[j * (nx + 1) + i] };
                        let mut p = [0.0; 3];
                        p[axis] = c;
                        p[(axis + 1) % 3] = a;
                        p[(axis + 2) % 3] = b;
                        positions.push(p);
                    }
                }
                let at = |i: usize, j: usize| (j * (nx + 1) + i) as u32;
                let mut indices = Vec::new();
                for j in 0..ny {
                    for i in 0..nx {
                        indices.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
                        indices.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
                    }
                }
                (positions, indices)
            })
        },
    )
}

fn scene() -> impl Strategy<Value = SceneSpec> {
    let base = prop_oneof![3 => soup(), 2 => shared(), 1 => grid()];
    let dups = vec(any::<Index>(), 0..20);
    let degenerate = vec((any::<Index>(), any::<Index>(), 0u8..4), 0..10);
    let scale = prop_oneof![
        6 => Just(1.0f32),
        2 => 0.1f32..10.0,
        1 => Just(1e-4f32),
        1 => Just(1e4f32),
        1 => Just(1e-6f32),
        1 => Just(1e6f32),
    ];
    let offset = prop_oneof![3 => Just([0.0f32; 3]), 1 => uniform3(-10.0f32..10.0)];
    (base, dups, degenerate, scale, offset).prop_map(
        |((mut positions, mut indices), dups, degenerate, scale, offset)| {
            let n = indices.len();
            for d in dups {
                indices.push(indices[d.index(n)]);
            }
            for (a, b, kind) in degenerate {
                let a = a.index(positions.len()) as u32;
                let b = b.index(positions.len()) as u32;
                match kind {
                    0 => indices.push([a, a, b]),
                    1 => indices.push([a, b, a]),
                    2 => indices.push([a, a, a]),
                    _ => {
                        // Three exactly collinear new vertices along an axis.
                        let p = positions[a as usize];
                        let base = positions.len() as u32;
                        for k in 0..3 {
                            positions.push([p[0] + 0.125 * k as f32, p[1], p[2]]);
                        }
                        indices.push([base, base + 1, base + 2]);
                    }
                }
            }
            SceneSpec {
                positions,
                indices,
                scale,
                offset: offset.map(|o| o * scale),
            }
        },
    )
}

fn origin_spec() -> impl Strategy<Value = OriginSpec> {
    prop_oneof![
        3 => uniform3(prop_oneof![3 => coord(), 1 => -2.0f32..2.0]).prop_map(OriginSpec::Local),
        3 => uniform3(-1.0f32..1.0).prop_map(OriginSpec::Outside),
        1 => any::<Index>().prop_map(OriginSpec::Vertex),
        1 => (any::<Index>(), 0.0f32..1.0, 0.0f32..1.0)
            .prop_map(|(i, a, b)| OriginSpec::OnTriangle(i, a, b)),
    ]
}

fn dir_spec() -> impl Strategy<Value = DirSpec> {
    prop_oneof![
        3 => uniform3(-1.0f32..1.0).prop_map(DirSpec::Random),
        2 => (0usize..3, any::<bool>(), any::<[bool; 2]>())
            .prop_map(|(axis, negative, zero_signs)| DirSpec::Axis { axis, negative, zero_signs }),
        3 => (any::<Index>(), 0.0f32..1.0, 0.0f32..1.0)
            .prop_map(|(i, a, b)| DirSpec::TowardTriangle(i, a, b)),
        1 => any::<Index>().prop_map(DirSpec::TowardVertex),
        1 => (any::<Index>(), 0usize..3).prop_map(|(i, e)| DirSpec::TowardEdge(i, e)),
    ]
}

/// Ranges with `tmin ≥ 0` (or empty): the usual case.
fn range_spec() -> impl Strategy<Value = RangeSpec> {
    let t = prop_oneof![4 => 0.0f32..6.0, 1 => Just(0.0f32), 1 => Just(1.0f32)];
    prop_oneof![
        4 => Just(RangeSpec::Full),
        3 => (t.clone(), t.clone()).prop_map(|(a, b)| RangeSpec::Segment(a, b)),
        1 => t.clone().prop_map(|a| RangeSpec::Segment(a, a)),
        1 => t.prop_map(RangeSpec::From),
    ]
}

/// Ranges that reach behind the origin (`tmin < 0`).
fn negative_range_spec() -> impl Strategy<Value = RangeSpec> {
    prop_oneof![
        (-6.0f32..0.0, -6.0f32..6.0).prop_map(|(a, b)| RangeSpec::Segment(a, b)),
        (-6.0f32..0.0).prop_map(RangeSpec::From),
        (-6.0f32..6.0).prop_map(RangeSpec::UpTo),
        Just(RangeSpec::From(f32::NEG_INFINITY)),
    ]
}

fn ray_spec(range: impl Strategy<Value = RangeSpec>) -> impl Strategy<Value = RaySpec> {
    let dir_scale = prop_oneof![3 => Just(1.0f32), 1 => 1e-3f32..1e3, 1 => Just(1e-3f32)];
    (origin_spec(), dir_spec(), dir_scale, range).prop_map(|(origin, dir, dir_scale, range)| {
        RaySpec {
            origin,
            dir,
            dir_scale,
            range,
        }
    })
}

fn tri_point(mesh: &TriangleMesh<'_>, i: &Index, a: f32, b: f32) -> Vec3 {
    let tri = mesh.triangle(i.index(mesh.triangle_count()));
    let (u, v) = if a + b > 1.0 {
        (1.0 - a, 1.0 - b)
    } else {
        (a, b)
    };
    bary_point(&tri, u, v)
}

fn make_ray(spec: &SceneSpec, mesh: &TriangleMesh<'_>, r: &RaySpec) -> Ray {
    let vertex = |i: &Index| Vec3::from_array(mesh.positions()[i.index(mesh.vertex_count())]);
    let origin = match &r.origin {
        OriginSpec::Local(p) => spec.place(*p),
        OriginSpec::Outside(d) => {
            let d = Vec3::from_array(*d);
            let d = if d.length() > 1e-3 {
                d.normalize()
            } else {
                Vec3::new(0.0, 0.0, 1.0)
            };
            spec.place((d * 4.0).to_array())
        }
        OriginSpec::Vertex(i) => vertex(i),
        OriginSpec::OnTriangle(i, a, b) => tri_point(mesh, i, *a, *b),
    };
    let toward = |p: Vec3| {
        let d = p - origin;
        if d == Vec3::ZERO {
            Vec3::new(0.3, -0.5, 0.8)
        } else {
            d
        }
    };
    let dir = match &r.dir {
        DirSpec::Random(d) => {
            let d = Vec3::from_array(*d);
            if d == Vec3::ZERO {
                Vec3::new(1.0, 0.0, 0.0)
            } else {
                d
            }
        }
        DirSpec::Axis {
            axis,
            negative,
            zero_signs,
        } => {
            let mut c = [0.0f32; 3];
            c[*axis] = if *negative { -1.0 } else { 1.0 };
            c[(axis + 1) % 3] = if zero_signs[0] { -0.0 } else { 0.0 };
            c[(axis + 2) % 3] = if zero_signs[1] { -0.0 } else { 0.0 };
            Vec3::from_array(c)
        }
        DirSpec::TowardTriangle(i, a, b) => toward(tri_point(mesh, i, *a, *b)),
        DirSpec::TowardVertex(i) => toward(vertex(i)),
        DirSpec::TowardEdge(i, e) => {
            let tri = mesh.triangle(i.index(mesh.triangle_count()));
            toward((tri[*e] + tri[(e + 1) % 3]) * 0.5)
        }
    };
    let dir = dir * r.dir_scale;
    // Range values are in local lengths: convert to units of `dir`.
    let unit = spec.scale / dir.length();
    let (tmin, tmax) = match r.range {
        RangeSpec::Full => (0.0, f32::INFINITY),
        RangeSpec::Segment(a, b) => (a * unit, b * unit),
        RangeSpec::From(a) => (a * unit, f32::INFINITY),
        RangeSpec::UpTo(b) => (f32::NEG_INFINITY, b * unit),
    };
    Ray::segment(origin, dir, tmin, tmax)
}

/// Builds the scene with every option set, checks each tree, and checks every ray on each
/// (per ray, and through the batch APIs).
fn check_scene(spec: &SceneSpec, rays: &[RaySpec]) -> Result<(), TestCaseError> {
    let mesh = spec.mesh();
    let brute = BruteForce::new(&mesh);
    let rays: Vec<Ray> = rays.iter().map(|r| make_ray(spec, &mesh, r)).collect();
    let mut want = Vec::with_capacity(rays.len());
    for r in &rays {
        want.push(oracle(&brute, r).map_err(TestCaseError::fail)?);
    }
    for opts in option_variants() {
        let bvh = TriangleBvh::build(&mesh, &opts);
        check_tree(&mesh, &bvh, &opts).map_err(TestCaseError::fail)?;
        for (ray, &w) in rays.iter().zip(&want) {
            check_ray_with(&mesh, &bvh, ray, w)
                .map_err(|e| TestCaseError::fail(format!("{e}\n  options {opts:?}")))?;
        }
        check_batches(&bvh, &rays).map_err(TestCaseError::fail)?;
    }
    Ok(())
}

/// The batch queries give exactly the per-ray answers, and the counted batches add up the
/// per-ray counts.
fn check_batches(bvh: &TriangleBvh, rays: &[Ray]) -> Result<(), String> {
    let n = rays.len();
    let closest: Vec<Hit> = rays
        .iter()
        .map(|r| Hit::from_option(bvh.intersect(r)))
        .collect();
    let any: Vec<Hit> = rays
        .iter()
        .map(|r| Hit::from_option(bvh.intersect_any(r)))
        .collect();

    let mut hits = vec![Hit::MISS; n];
    bvh.intersect_batch(rays, &mut hits);
    if hits != closest {
        return Err("intersect_batch differs from per-ray intersect".into());
    }

    let mut hits = vec![Hit::MISS; n];
    let stats = bvh.intersect_batch_counted(rays, &mut hits);
    if hits != closest {
        return Err("intersect_batch_counted differs from per-ray intersect".into());
    }
    let mut per_ray = RayStats::default();
    for r in rays {
        bvh.intersect_counted(r, &mut per_ray);
    }
    if stats != per_ray {
        return Err(format!(
            "batch stats {stats:?} != summed per-ray stats {per_ray:?}"
        ));
    }
    if stats.rays != n as u64 {
        return Err(format!("batch stats count {} rays, {n} traced", stats.rays));
    }
    if closest.iter().any(|h| h.is_hit())
        && (stats.nodes_visited == 0 || stats.primitives_tested == 0)
    {
        return Err(format!("hits but no work counted: {stats:?}"));
    }

    let mut hits = vec![Hit::MISS; n];
    bvh.intersect_any_batch(rays, &mut hits);
    if hits != any {
        return Err("intersect_any_batch differs from per-ray intersect_any".into());
    }
    let mut hits = vec![Hit::MISS; n];
    let stats = bvh.intersect_any_batch_counted(rays, &mut hits);
    if hits != any || stats.rays != n as u64 {
        return Err(format!("intersect_any_batch_counted differs ({stats:?})"));
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::with_cases(256) })]

    /// Closest hit, any-hit, occlusion and batches agree with brute force, for every option set.
    #[test]
    fn bvh_matches_brute_force(
        spec in scene(),
        rays in vec(ray_spec(range_spec()), 1..48),
    ) {
        check_scene(&spec, &rays)?;
    }

    /// The same with ranges that reach behind the origin (`tmin < 0`, `tmin = -inf`): `Ray`
    /// allows any `tmin ≤ tmax`.
    #[test]
    fn bvh_matches_brute_force_with_negative_tmin(
        spec in scene(),
        rays in vec(ray_spec(negative_range_spec()), 1..48),
    ) {
        check_scene(&spec, &rays)?;
    }
}

/// Deterministic, larger batches (several rayon chunks of 256 rays, uneven tail) on a random
/// soup: the batch APIs agree with per-ray queries and with brute force.
#[test]
fn large_batches_match_per_ray_queries() {
    let mut rng = Pcg32::new(42);
    let mut positions = Vec::new();
    let mut indices = Vec::new();
    for i in 0..2000u32 {
        let c = Vec3::new(rng.next_f32(), rng.next_f32(), rng.next_f32()) * 10.0;
        for _ in 0..3 {
            positions.push((c + rng.unit_vector() * 0.4).to_array());
        }
        indices.push([3 * i, 3 * i + 1, 3 * i + 2]);
    }
    let mesh = TriangleMesh::new(positions, indices).unwrap();
    let brute = BruteForce::new(&mesh);
    let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
    check_tree(&mesh, &bvh, &BuildOptions::default()).unwrap();
    let mut rays = Vec::new();
    for kind in envoy::rays::RayKind::ALL {
        rays.extend(envoy::rays::generate_rays(kind, &bvh.bounds(), 1003, 7));
    }
    check_batches(&bvh, &rays).unwrap();
    let mut hits = vec![Hit::MISS; rays.len()];
    let stats = bvh.intersect_batch_counted(&rays, &mut hits);
    let mut hit_count = 0;
    for (ray, hit) in rays.iter().zip(&hits) {
        compare_closest(&mesh, ray, hit.to_option(), brute.intersect(ray)).unwrap();
        hit_count += hit.is_hit() as usize;
    }
    assert!(
        hit_count > rays.len() / 4,
        "only {hit_count} hits: the test is too weak"
    );
    assert!(
        stats.nodes_per_ray() >= 1.0 && stats.primitives_per_ray() > 0.0,
        "{stats:?}"
    );
    // The batches also run inside a one-thread pool (no parallelism) with the same answers.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut one = vec![Hit::MISS; rays.len()];
    let one_stats = pool.install(|| bvh.intersect_batch_counted(&rays, &mut one));
    assert_eq!(one, hits);
    assert_eq!(one_stats, stats);
}

/// `intersect_batch` refuses slices of different lengths.
#[test]
#[should_panic]
fn batch_length_mismatch_panics() {
    let mesh = envoy::procedural::sphere(4, 6);
    let bvh = TriangleBvh::build(&mesh, &BuildOptions::default());
    let rays = vec![Ray::new(Vec3::ZERO, Vec3::new(1.0, 0.0, 0.0)); 3];
    let mut hits = vec![Hit::MISS; 2];
    bvh.intersect_batch(&rays, &mut hits);
}
