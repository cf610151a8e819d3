//! Helpers shared by the integration suites: the BVH-vs-brute-force comparison and tree checks.
//!
//! Each test file is its own crate and uses only part of this module.
#![allow(dead_code)]

use envoy::bvh::Bvh2;
use envoy::intersect::{BruteForce, intersect_watertight};
use envoy::{
    Aabb, BuildOptions, Builder, ClusterSize, Hit, Layout, Partition, Ray, TriangleBvh,
    TriangleMesh, Vec3,
};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Relative tolerance on `t` between the BVH and the oracle.
pub const T_REL: f32 = 1e-5;

/// `a ≈ b` within `T_REL` relative (exact equality also covers infinities).
pub fn t_close(a: f32, b: f32) -> bool {
    a == b || (a - b).abs() <= T_REL * a.abs().max(b.abs()) + f32::MIN_POSITIVE
}

/// Per-triangle boxes, as `validate` wants them.
pub fn tri_boxes(mesh: &TriangleMesh<'_>) -> Vec<Aabb> {
    (0..mesh.triangle_count())
        .map(|i| mesh.triangle_bounds(i))
        .collect()
}

/// Checks `hit` is a genuine hit of `ray` on triangle `hit.prim`: `t` in range, and the kernel
/// run on that triangle alone agrees on `t`.
pub fn check_real_hit(
    mesh: &TriangleMesh<'_>,
    ray: &Ray,
    hit: &Hit,
    what: &str,
) -> Result<(), String> {
    let prim = hit.prim as usize;
    if prim >= mesh.triangle_count() {
        return Err(format!(
            "{what}: prim {prim} out of range in {hit:?} for {ray:?}"
        ));
    }
    if !(hit.t >= ray.tmin && hit.t <= ray.tmax) {
        return Err(format!(
            "{what}: t outside [tmin, tmax]: {hit:?} for {ray:?}"
        ));
    }
    let tri = mesh.triangle(prim);
    match intersect_watertight(ray, &tri) {
        Some(h) if t_close(h.t, hit.t) => Ok(()),
        other => Err(format!(
            "{what}: triangle {prim} {tri:?} is not hit at t={} by {ray:?} (kernel: {other:?})",
            hit.t
        )),
    }
}

/// How many closest-hit disagreements were excused because the oracle's hit lies outside its
/// triangle's box (see [`compare_closest`]).
pub static OUTSIDE_BOX_EXCUSED: AtomicUsize = AtomicUsize::new(0);

/// True when distance `t` along `ray` lies inside the slab interval of triangle `tri`'s
/// bounding box, computed in f64 (no slack). The BVH only reaches a triangle through boxes that
/// hold it, so it cannot be asked to find a kernel hit whose `t` is outside the box: that happens
/// (a) for rays almost in the triangle's plane, where the kernel's `t` (plane distance over a
/// tiny, cancelled `n·d`) can be far off while the edge tests still pass, and (b) where the
/// kernel's edge tolerance accepts a point an ulp or so outside the triangle and so outside its
/// box.
pub fn t_in_triangle_box(ray: &Ray, tri: &[Vec3; 3], t: f32) -> bool {
    let b = Aabb::from_points(tri.iter().copied());
    let (mut near, mut far) = (f64::NEG_INFINITY, f64::INFINITY);
    for axis in 0..3 {
        let (o, d) = (ray.origin[axis] as f64, ray.dir[axis] as f64);
        let (lo, hi) = (b.min[axis] as f64, b.max[axis] as f64);
        if d == 0.0 {
            if o < lo || o > hi {
                return false;
            }
        } else {
            let (t0, t1) = ((lo - o) / d, (hi - o) / d);
            near = near.max(t0.min(t1));
            far = far.min(t0.max(t1));
        }
    }
    let t = t as f64;
    near <= t && t <= far
}

/// Compares one closest-hit result of the BVH with the oracle's, per the suite's rules: same
/// hit/miss, same `t` within `T_REL`, same `prim` unless tied (then both triangles really are hit
/// at that `t`).
///
/// One exception, counted in [`OUTSIDE_BOX_EXCUSED`]: when they differ because the oracle's hit is
/// outside its triangle's box (see [`t_in_triangle_box`]), the BVH's answer is accepted if it is
/// a real kernel hit (or a miss) and no hit *inside its box* lies closer.
pub fn compare_closest(
    mesh: &TriangleMesh<'_>,
    ray: &Ray,
    got: Option<Hit>,
    want: Option<Hit>,
) -> Result<(), String> {
    let strict = compare_closest_strict(mesh, ray, got, want);
    if strict.is_ok() {
        return strict;
    }
    let Some(w) = want else { return strict };
    if t_in_triangle_box(ray, &mesh.triangle(w.prim as usize), w.t) {
        return strict;
    }
    // The oracle's hit lies outside its triangle's box: find the closest one that does not.
    let mut best_good: Option<f32> = None;
    for i in 0..mesh.triangle_count() {
        let tri = mesh.triangle(i);
        if !tri.iter().all(|p| p.is_finite()) {
            continue;
        }
        if let Some(h) = intersect_watertight(ray, &tri)
            && t_in_triangle_box(ray, &tri, h.t)
            && best_good.is_none_or(|b| h.t < b)
        {
            best_good = Some(h.t);
        }
    }
    let ok = match (got, best_good) {
        (None, None) => true,
        (None, Some(_)) => false,
        (Some(g), good) => {
            check_real_hit(mesh, ray, &g, "BVH (hit outside box case)").is_ok()
                && good.is_none_or(|b| g.t <= b || t_close(g.t, b))
        }
    };
    if ok {
        OUTSIDE_BOX_EXCUSED.fetch_add(1, Ordering::Relaxed);
        if std::env::var_os("ENVOY_TEST_VERBOSE").is_some() {
            eprintln!("excused: BVH {got:?}, brute {want:?} outside its box; ray {ray:?}");
        }
        Ok(())
    } else {
        strict.map_err(|e| format!("{e} (closest hit inside its box: t = {best_good:?})"))
    }
}

fn compare_closest_strict(
    mesh: &TriangleMesh<'_>,
    ray: &Ray,
    got: Option<Hit>,
    want: Option<Hit>,
) -> Result<(), String> {
    match (got, want) {
        (None, None) => Ok(()),
        (Some(g), None) => Err(format!(
            "BVH hit {g:?} (triangle {:?}), brute force missed; ray {ray:?}",
            mesh.triangle(g.prim as usize)
        )),
        (None, Some(w)) => Err(format!(
            "BVH missed, brute force hit {w:?} (triangle {:?}); ray {ray:?}",
            mesh.triangle(w.prim as usize)
        )),
        (Some(g), Some(w)) => {
            if !t_close(g.t, w.t) {
                return Err(format!(
                    "t differs: BVH {g:?} (triangle {:?}) vs brute {w:?} (triangle {:?}); ray {ray:?}",
                    mesh.triangle(g.prim as usize),
                    mesh.triangle(w.prim as usize)
                ));
            }
            if g.prim != w.prim {
                check_real_hit(mesh, ray, &g, "tie (BVH side)")?;
                check_real_hit(mesh, ray, &w, "tie (brute side)")?;
            } else if g != w {
                return Err(format!(
                    "same prim, different record: {g:?} vs {w:?}; ray {ray:?}"
                ));
            }
            Ok(())
        }
    }
}

/// Every check on one ray: closest hit vs the oracle, any-hit / occluded consistency, counted
/// variants equal to the plain ones and counting work for hits.
pub fn check_ray(
    mesh: &TriangleMesh<'_>,
    bvh: &TriangleBvh,
    brute: &BruteForce,
    ray: &Ray,
) -> Result<(), String> {
    let want = oracle(brute, ray)?;
    check_ray_with(mesh, bvh, ray, want)
}

/// The oracle's closest hit, after checking its `occluded` agrees with it.
pub fn oracle(brute: &BruteForce, ray: &Ray) -> Result<Option<Hit>, String> {
    let want = brute.intersect(ray);
    if brute.occluded(ray) != want.is_some() {
        return Err(format!(
            "brute occluded disagrees with brute intersect; {ray:?}"
        ));
    }
    Ok(want)
}

/// [`check_ray`] with the oracle's answer `want` already computed.
pub fn check_ray_with(
    mesh: &TriangleMesh<'_>,
    bvh: &TriangleBvh,
    ray: &Ray,
    want: Option<Hit>,
) -> Result<(), String> {
    let got = bvh.intersect(ray);
    compare_closest(mesh, ray, got, want)?;
    let any = bvh.intersect_any(ray);
    if any.is_some() != got.is_some() {
        return Err(format!("any-hit {any:?} vs closest {got:?}; ray {ray:?}"));
    }
    if bvh.occluded(ray) != any.is_some() {
        return Err(format!("occluded disagrees with intersect_any; {ray:?}"));
    }
    if let Some(a) = any {
        check_real_hit(mesh, ray, &a, "any-hit")?;
        if let Some(g) = got
            && a.t < g.t
            && !t_close(a.t, g.t)
        {
            // Excused as in `compare_closest` (and counted with it): a kernel hit outside its
            // triangle's box may be culled by the closest-hit walk's box tests, behind a hit
            // that the walk does reach.
            if t_in_triangle_box(ray, &mesh.triangle(a.prim as usize), a.t) {
                return Err(format!(
                    "any-hit {a:?} closer than closest {g:?}; ray {ray:?}"
                ));
            }
            OUTSIDE_BOX_EXCUSED.fetch_add(1, Ordering::Relaxed);
            if std::env::var_os("ENVOY_TEST_VERBOSE").is_some() {
                eprintln!("excused: any-hit {a:?} outside its box, closest {g:?}; ray {ray:?}");
            }
        }
    }
    if let Some(g) = got {
        check_real_hit(mesh, ray, &g, "closest")?;
    }
    let mut s = envoy::RayStats::default();
    let counted = bvh.intersect_counted(ray, &mut s);
    if counted != got {
        return Err(format!(
            "intersect_counted {counted:?} != intersect {got:?}; {ray:?}"
        ));
    }
    let mut sa = envoy::RayStats::default();
    let counted_any = bvh.intersect_any_counted(ray, &mut sa);
    if counted_any != any {
        return Err(format!(
            "intersect_any_counted {counted_any:?} != {any:?}; {ray:?}"
        ));
    }
    if s.rays != 1 || sa.rays != 1 {
        return Err(format!("counted one ray, stats say {s:?} / {sa:?}"));
    }
    if got.is_some() && (s.nodes_visited == 0 || s.primitives_tested == 0) {
        return Err(format!("hit but stats {s:?}; ray {ray:?}"));
    }
    if any.is_some() && (sa.nodes_visited == 0 || sa.primitives_tested == 0) {
        return Err(format!("any-hit but stats {sa:?}; ray {ray:?}"));
    }
    Ok(())
}

/// Every ray of `rays` through [`check_ray_with`] against the oracle's answers `want`, then
/// the closest-hit batch against the per-ray answers; returns the batch's hits. Panics naming
/// `what` (the configuration) on the first disagreement.
pub fn check_rays_and_batch(
    mesh: &TriangleMesh<'_>,
    bvh: &TriangleBvh,
    rays: &[Ray],
    want: &[Option<Hit>],
    what: &str,
) -> Vec<Hit> {
    for (ray, &w) in rays.iter().zip(want) {
        if let Err(e) = check_ray_with(mesh, bvh, ray, w) {
            panic!("{what}: {e}");
        }
    }
    let mut hits = vec![Hit::MISS; rays.len()];
    bvh.intersect_batch(rays, &mut hits);
    for (ray, h) in rays.iter().zip(&hits) {
        assert_eq!(
            h.to_option(),
            bvh.intersect(ray),
            "{what}: batch vs single, {ray:?}"
        );
    }
    hits
}

/// For a tree whose builder splits primitives: every point of every triangle lies in the box of
/// some leaf that references it. Sampled at the 45 points of the barycentric grid of step 1/8
/// (corners and edges included), computed in f64 and compared with a slack of 10⁻¹² of the
/// coordinates' magnitude (far below an f32 ulp, so a box that lost a sliver of its part to
/// rounding still fails).
pub fn check_parts_cover_triangles(mesh: &TriangleMesh<'_>, tree: &Bvh2) -> Result<(), String> {
    let mut leaves_of: Vec<Vec<u32>> = vec![Vec::new(); mesh.triangle_count()];
    for (i, n) in tree.nodes.iter().enumerate() {
        if n.is_leaf() {
            for &p in &tree.prim_indices[n.first as usize..(n.first + n.count) as usize] {
                leaves_of[p as usize].push(i as u32);
            }
        }
    }
    let inside = |b: &Aabb, p: [f64; 3]| {
        (0..3).all(|a| {
            let slack = 1e-12 * p[a].abs();
            b.min[a] as f64 <= p[a] + slack && p[a] - slack <= b.max[a] as f64
        })
    };
    for (t, leaves) in leaves_of.iter().enumerate() {
        if leaves.is_empty() {
            continue; // whether it should be in the tree is checked by the caller
        }
        let tri = mesh.triangle(t);
        for i in 0..=8u32 {
            for j in 0..=8 - i {
                let (u, v) = (i as f64 / 8.0, j as f64 / 8.0);
                let w = 1.0 - u - v;
                let p = [0, 1, 2]
                    .map(|a| tri[0][a] as f64 * w + tri[1][a] as f64 * u + tri[2][a] as f64 * v);
                if !leaves
                    .iter()
                    .any(|&l| inside(&tree.nodes[l as usize].bounds, p))
                {
                    return Err(format!(
                        "point {p:?} (u = {u}, v = {v}) of triangle {t} {tri:?} is in none of \
                         the boxes of its {} leaves",
                        leaves.len()
                    ));
                }
            }
        }
    }
    Ok(())
}

/// Structural checks on a built tree: `validate` with the triangle boxes, exactly the finite
/// triangles present once each, and the build limits respected. For a builder that splits
/// triangles, `validate_clipped`, every hittable triangle present at least once, its parts'
/// leaf boxes covering it, and the references within the duplication budget.
pub fn check_tree(
    mesh: &TriangleMesh<'_>,
    bvh: &TriangleBvh,
    opts: &BuildOptions,
) -> Result<(), String> {
    if opts.partition != Partition::None {
        return check_clustered_tree(mesh, bvh, opts);
    }
    let boxes = tri_boxes(mesh);
    let tree: &Bvh2 = bvh.bvh();
    let clipped = opts.builder.splits_primitives();
    if clipped {
        tree.validate_clipped(Some(&boxes))
            .map_err(|e| format!("validate_clipped failed with {opts:?}: {e}"))?;
        check_parts_cover_triangles(mesh, tree).map_err(|e| format!("{opts:?}: {e}"))?;
    } else {
        tree.validate(Some(&boxes))
            .map_err(|e| format!("validate failed with {opts:?}: {e}"))?;
    }
    let mut ids = tree.prim_indices.clone();
    ids.sort_unstable();
    if clipped {
        let budget = (opts.sbvh.max_duplication.max(1.0) as f64 * bvh.triangle_count() as f64)
            .floor() as usize;
        if ids.len() > budget.max(bvh.triangle_count()) {
            return Err(format!(
                "{} references for {} triangles: over the budget of {budget} ({opts:?})",
                ids.len(),
                bvh.triangle_count()
            ));
        }
        ids.dedup();
    }
    let finite: Vec<u32> = (0..mesh.triangle_count())
        .filter(|&i| mesh.is_hittable(i))
        .map(|i| i as u32)
        .collect();
    if ids != finite {
        return Err(format!(
            "tree holds {} primitives, expected the {} hittable triangles exactly once (opts {opts:?})",
            ids.len(),
            finite.len()
        ));
    }
    if bvh.triangle_count() != finite.len() {
        return Err(format!(
            "triangle_count() = {}, hittable triangles = {}",
            bvh.triangle_count(),
            finite.len()
        ));
    }
    if bvh.options() != opts {
        return Err("options() is not what the tree was built with".into());
    }
    let stats = bvh.stats();
    if stats.primitives != tree.prim_indices.len() || stats.nodes != tree.nodes.len() {
        return Err(format!("stats disagree with the tree: {stats:?}"));
    }
    if !finite.is_empty() {
        let b = finite
            .iter()
            .fold(Aabb::EMPTY, |b, &i| b.union(boxes[i as usize]));
        if !bvh.bounds().contains(&b) {
            return Err(format!(
                "bounds {:?} do not hold the triangles' {b:?}",
                bvh.bounds()
            ));
        }
    }
    if opts.builder != Builder::Sah {
        // Depth and leaf-size limits below are the top-down SAH builder's contract.
        return Ok(());
    }
    let max_depth = opts.max_depth.clamp(1, envoy::build::MAX_DEPTH) as usize;
    if tree.depth() > max_depth {
        return Err(format!("depth {} > max_depth {max_depth}", tree.depth()));
    }
    if bvh.bounds() != tri_union(&boxes, &finite) {
        return Err(format!("SAH root box {:?} is not tight", bvh.bounds()));
    }
    // Leaves above max_leaf_size only where the depth limit forced them.
    let max_leaf = opts.max_leaf_size.max(1);
    if !tree.is_empty() {
        let mut stack = vec![(0u32, 1usize)];
        while let Some((i, depth)) = stack.pop() {
            let n = &tree.nodes[i as usize];
            if n.is_leaf() {
                if n.count > max_leaf && depth < max_depth {
                    return Err(format!(
                        "leaf {i} at depth {depth} holds {} > max_leaf_size {max_leaf}",
                        n.count
                    ));
                }
            } else {
                stack.push((n.first, depth + 1));
                stack.push((n.first + 1, depth + 1));
            }
        }
    }
    Ok(())
}

/// [`check_tree`] for a tree over clusters: the tree over clusters is valid, the clusters hold
/// the hittable triangles (their exact cover is checked on the partitions themselves, in
/// `tests/clusters.rs`) and respect the size limit, and the bounds hold every triangle.
fn check_clustered_tree(
    mesh: &TriangleMesh<'_>,
    bvh: &TriangleBvh,
    opts: &BuildOptions,
) -> Result<(), String> {
    bvh.bvh()
        .validate(None)
        .map_err(|e| format!("validate failed with {opts:?}: {e}"))?;
    let boxes = tri_boxes(mesh);
    let finite: Vec<u32> = (0..mesh.triangle_count())
        .filter(|&i| mesh.is_hittable(i))
        .map(|i| i as u32)
        .collect();
    if bvh.triangle_count() != finite.len() {
        return Err(format!(
            "{opts:?}: triangle_count() = {}, hittable triangles = {}",
            bvh.triangle_count(),
            finite.len()
        ));
    }
    if bvh.options() != opts || bvh.layout() != Layout::Bvh8 {
        return Err("options() or layout() is not what the tree was built with".into());
    }
    let Some(cs) = bvh.cluster_stats() else {
        return Err(format!("{opts:?}: no cluster statistics"));
    };
    let k = opts.cluster_size.triangles();
    if cs.triangles != finite.len()
        || cs.max_triangles > k
        || cs.clusters != bvh.bvh().prim_indices.len()
    {
        return Err(format!("{opts:?}: cluster statistics {cs:?}"));
    }
    if !finite.is_empty() && !bvh.bounds().contains(&tri_union(&boxes, &finite)) {
        return Err(format!(
            "{opts:?}: bounds {:?} do not hold the triangles",
            bvh.bounds()
        ));
    }
    Ok(())
}

fn tri_union(boxes: &[Aabb], ids: &[u32]) -> Aabb {
    ids.iter()
        .fold(Aabb::EMPTY, |b, &i| b.union(boxes[i as usize]))
}

/// The option sets every mesh is built with: for every builder, the defaults and a few
/// extreme leaf sizes, depth limits and SAH constants.
pub fn option_variants() -> Vec<BuildOptions> {
    let mut all: Vec<BuildOptions> = Builder::ALL
        .iter()
        .flat_map(|&b| option_variants_for(b))
        .chain(cluster_variants())
        .collect();
    // Reinsertion after a top-down and a bottom-up builder, with small leaves.
    for (builder, max_leaf_size) in [(Builder::Binned, 8), (Builder::Ploc, 2)] {
        all.push(BuildOptions {
            max_leaf_size,
            optimize: Some(envoy::optimize::Reinsertion::default()),
            ..BuildOptions::with_builder(builder)
        });
    }
    all
}

/// Trees over clusters: every builder with every partition, the cluster sizes spread over them
/// in turn (one triangle, a few, the default, a page).
pub fn cluster_variants() -> Vec<BuildOptions> {
    let sizes = [
        ClusterSize::Triangles(3),
        ClusterSize::default(),
        ClusterSize::Page,
        ClusterSize::Triangles(1),
    ];
    let mut all = Vec::new();
    for &builder in Builder::ALL {
        for partition in [Partition::Bvh, Partition::Morton, Partition::Metis] {
            all.push(BuildOptions {
                partition,
                cluster_size: sizes[all.len() % sizes.len()],
                ..BuildOptions::with_builder(builder)
            });
        }
    }
    all
}

/// The option sets of [`option_variants`] for one builder: the defaults in every layout, and
/// limit and cost variants spread over the layouts in turn.
pub fn option_variants_for(builder: Builder) -> Vec<BuildOptions> {
    let d = BuildOptions::with_builder(builder);
    let mut all: Vec<BuildOptions> = Layout::ALL
        .iter()
        .map(|&layout| BuildOptions { layout, ..d })
        .collect();
    if builder.splits_primitives() {
        // Spatial splits tried at every node, with twice the references allowed, and none.
        for (i, (alpha, max_duplication)) in [(0.0, 2.0), (0.0, 1.0)].into_iter().enumerate() {
            all.push(BuildOptions {
                sbvh: envoy::build::SbvhOptions {
                    alpha,
                    max_duplication,
                    min_refs: 0,
                    node_overlap: 0.0,
                },
                layout: Layout::ALL[i % Layout::ALL.len()],
                max_leaf_size: if i == 0 { 2 } else { 8 },
                ..d
            });
        }
    }
    for (i, o) in limit_variants(d).into_iter().enumerate() {
        all.push(BuildOptions {
            layout: Layout::ALL[i % Layout::ALL.len()],
            ..o
        });
    }
    all
}

fn limit_variants(d: BuildOptions) -> Vec<BuildOptions> {
    let mut cheap_trav = d;
    cheap_trav.sah.traversal = 0.0;
    let mut dear_trav = d;
    dear_trav.sah.traversal = 20.0;
    vec![
        BuildOptions {
            max_leaf_size: 1,
            ..d
        },
        BuildOptions {
            max_leaf_size: 2,
            ..d
        },
        BuildOptions {
            max_leaf_size: 16,
            ..d
        },
        BuildOptions { max_depth: 3, ..d },
        BuildOptions { max_depth: 1, ..d },
        BuildOptions {
            max_leaf_size: 1,
            max_depth: 3,
            ..d
        },
        // Out-of-range values are clamped by the builder (0 → 1, > MAX_DEPTH → MAX_DEPTH).
        BuildOptions {
            max_leaf_size: 0,
            max_depth: 0,
            ..d
        },
        BuildOptions {
            max_depth: 1000,
            ..d
        },
        cheap_trav,
        dear_trav,
    ]
}

/// A point on triangle `tri` from barycentrics (as `Hit` defines them).
pub fn bary_point(tri: &[Vec3; 3], u: f32, v: f32) -> Vec3 {
    tri[0] * (1.0 - u - v) + tri[1] * u + tri[2] * v
}
