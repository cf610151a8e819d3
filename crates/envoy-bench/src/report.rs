//! Results: what is measured per (mesh, peer, threads), and the Markdown and CSV reports.

use envoy::build::LbvhTimings;
use envoy::{Builder, Hit, Layout, RayStats};
use std::fmt::Write as _;

/// Relative tolerance on `t` when checking closest hits against the reference.
pub const T_TOLERANCE: f32 = 1e-4;

/// The absolute tolerance on `t`, in ulps of the scene's largest coordinate (see [`t_floor`]).
pub const T_FLOOR_ULPS: f32 = 8.0;

/// The absolute tolerance on `t` for a scene whose coordinates reach `max_abs_coordinate`:
/// [`T_FLOOR_ULPS`] ulps of it.
///
/// Two kernels that round differently agree on `t` only to within a few ulps of the
/// coordinates they subtract, whatever `t` is. So a hit a few thousandths from the ray's
/// origin (a ray that starts next to a surface) can differ by more than [`T_TOLERANCE`]
/// relative and still be the same hit. Seen on sponza (coordinates up to about 17): Envoy's
/// watertight kernel against Embree's, `t` = 6.68e-5 against 6.676e-5, 9.767e-3 against
/// 9.766e-3 — differences of 8e-8 to 5e-6, one ulp of 17 being 1.9e-6.
pub fn t_floor(max_abs_coordinate: f32) -> f32 {
    T_FLOOR_ULPS * f32::EPSILON * max_abs_coordinate.abs()
}

/// How one peer's hits compare with the reference's, for one ray set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Agreement {
    /// Rays compared.
    pub rays: usize,
    /// Closest-hit disagreements: hit versus miss, or `t` beyond both [`T_TOLERANCE`]
    /// (relative) and the scene's [`t_floor`] (absolute).
    pub closest: usize,
    /// Any-hit disagreements: occluded versus not.
    pub any: usize,
}

impl Agreement {
    /// Compares closest hits `closest` and any-hit results `any` with the reference's closest
    /// hits (a ray is occluded exactly when it has a closest hit); `t_floor` is the absolute
    /// tolerance on `t` ([`t_floor`]).
    pub fn check(reference: &[Hit], closest: &[Hit], any: &[Hit], t_floor: f32) -> Self {
        let closest_bad = reference
            .iter()
            .zip(closest)
            .filter(|(r, h)| !same_closest(r, h, t_floor))
            .count();
        let any_bad = reference
            .iter()
            .zip(any)
            .filter(|(r, h)| r.is_hit() != h.is_hit())
            .count();
        Self {
            rays: reference.len(),
            closest: closest_bad,
            any: any_bad,
        }
    }

    /// Fraction of rays whose closest hit agrees.
    pub fn closest_fraction(&self) -> f64 {
        fraction(self.rays, self.closest)
    }

    /// Fraction of rays whose any-hit result agrees.
    pub fn any_fraction(&self) -> f64 {
        fraction(self.rays, self.any)
    }

    /// The smaller of the two fractions.
    pub fn worst_fraction(&self) -> f64 {
        self.closest_fraction().min(self.any_fraction())
    }
}

fn fraction(rays: usize, bad: usize) -> f64 {
    if rays == 0 {
        1.0
    } else {
        1.0 - bad as f64 / rays as f64
    }
}

/// True when two closest-hit records agree: both miss, or both hit at the same `t` within
/// [`T_TOLERANCE`] relative or `t_floor` absolute (a different triangle at the same `t` is a
/// tie, not a disagreement).
pub fn same_closest(reference: &Hit, h: &Hit, t_floor: f32) -> bool {
    match (reference.is_hit(), h.is_hit()) {
        (false, false) => true,
        (true, true) => {
            (reference.t - h.t).abs() <= (T_TOLERANCE * reference.t.abs()).max(t_floor.max(1e-30))
        }
        _ => false,
    }
}

/// Work counters over one ray set: nodes visited (where the peer's traversal lets them be
/// seen) and triangle tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Work {
    /// Rays traced.
    pub rays: u64,
    /// Nodes visited (Envoy: entered; parry: box tested), `None` where the peer hides them.
    pub nodes: Option<u64>,
    /// Triangle tests.
    pub tris: u64,
}

impl Work {
    /// Nodes per ray, where known.
    pub fn nodes_per_ray(&self) -> Option<f64> {
        self.nodes.map(|n| per_ray(n, self.rays))
    }

    /// Triangle tests per ray.
    pub fn tris_per_ray(&self) -> f64 {
        per_ray(self.tris, self.rays)
    }
}

impl From<RayStats> for Work {
    fn from(s: RayStats) -> Self {
        Work {
            rays: s.rays,
            nodes: Some(s.nodes_visited),
            tris: s.primitives_tested,
        }
    }
}

fn per_ray(n: u64, rays: u64) -> f64 {
    if rays == 0 {
        0.0
    } else {
        n as f64 / rays as f64
    }
}

/// The median of some samples (0 for none).
pub fn median(samples: &[f64]) -> f64 {
    if samples.is_empty() {
        return 0.0;
    }
    let mut s = samples.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    }
}

/// Millions of items per second for `count` items in `ms` milliseconds.
pub fn millions_per_s(count: usize, ms: f64) -> f64 {
    if ms > 0.0 {
        count as f64 / ms / 1e3
    } else {
        0.0
    }
}

/// One ray set's figures for one (mesh, peer, threads).
#[derive(Clone, Debug, Default)]
pub struct SetResult {
    /// Ray set name.
    pub set: String,
    /// Rays in the set.
    pub rays: usize,
    /// Closest-hit trace time of each timed repetition (ms).
    pub closest_ms: Vec<f64>,
    /// Any-hit trace time of each timed repetition (ms).
    pub any_ms: Vec<f64>,
    /// Rays with a closest hit (last repetition).
    pub hits: usize,
    /// Closest-hit work counters (Envoy, and the crates that expose them).
    pub closest_work: Option<Work>,
    /// Any-hit work counters.
    pub any_work: Option<Work>,
    /// Agreement with the reference (last repetition).
    pub agreement: Agreement,
}

/// Everything measured for one (mesh, peer, threads).
#[derive(Clone, Debug, Default)]
pub struct Row {
    /// Mesh name.
    pub mesh: String,
    /// Triangles in the mesh.
    pub triangles: usize,
    /// Peer name.
    pub peer: String,
    /// Threads used to build and trace.
    pub threads: usize,
    /// Build time of each timed repetition (ms).
    pub build_ms: Vec<f64>,
    /// SAH cost with Envoy's constants, where the tree is visible.
    pub sah_cost: Option<f64>,
    /// Bytes held by the structure, where known.
    pub memory_bytes: Option<usize>,
    /// Bytes of everything the structure keeps, where known: for Envoy,
    /// `TriangleBvh::held_bytes` (the binary tree and the working buffers too); for Embree, its
    /// net allocation (the same as `memory_bytes`).
    pub held_bytes: Option<usize>,
    /// Per ray set.
    pub sets: Vec<SetResult>,
    /// For an Envoy peer, its builder and layout.
    pub envoy: Option<(Builder, Layout)>,
    /// For an Envoy LBVH peer, the phase times of one instrumented build
    /// (`build::build_lbvh_timed` on the same boxes and pool) per timed repetition.
    pub lbvh_phases: Vec<LbvhTimings>,
}

impl Row {
    /// Median build time (ms).
    pub fn build_ms(&self) -> f64 {
        median(&self.build_ms)
    }

    /// Triangles built per second, in millions, at the median build time.
    pub fn mprims_per_s(&self) -> f64 {
        millions_per_s(self.triangles, self.build_ms())
    }

    /// Median of each LBVH phase (ms) in [`PHASES`] order, when measured.
    pub fn lbvh_phase_ms(&self) -> Option<[f64; 5]> {
        if self.lbvh_phases.is_empty() {
            return None;
        }
        let of = |f: fn(&LbvhTimings) -> f64| {
            median(&self.lbvh_phases.iter().map(f).collect::<Vec<_>>())
        };
        Some([
            of(|t| t.morton_ms),
            of(|t| t.sort_ms),
            of(|t| t.tree_ms),
            of(|t| t.bounds_ms),
            of(|t| t.collapse_ms),
        ])
    }
}

/// The LBVH phases, in [`Row::lbvh_phase_ms`] order (see [`LbvhTimings`]).
pub const PHASES: [&str; 5] = ["morton", "sort", "tree", "bounds", "collapse"];

impl SetResult {
    /// Median closest-hit Mrays/s.
    pub fn closest_mrays(&self) -> f64 {
        millions_per_s(self.rays, median(&self.closest_ms))
    }

    /// Median any-hit Mrays/s.
    pub fn any_mrays(&self) -> f64 {
        millions_per_s(self.rays, median(&self.any_ms))
    }
}

/// What the report's header states about the run.
#[derive(Clone, Debug, Default)]
pub struct RunInfo {
    /// `YYYY-MM-DD` (UTC).
    pub date: String,
    /// CPU model and core count.
    pub machine: String,
    /// The command line, as typed.
    pub command: String,
    /// Timed repetitions.
    pub reps: usize,
    /// Untimed warm-up repetitions before them.
    pub warmup: usize,
    /// Rays per standard set.
    pub count: usize,
    /// Ray seed.
    pub seed: u64,
    /// The reference peer.
    pub reference: String,
    /// Library versions and settings worth recording.
    pub notes: Vec<String>,
}

fn fmt_opt<T>(v: Option<T>, f: impl Fn(T) -> String) -> String {
    v.map_or_else(|| "n/a".to_string(), f)
}

fn mib(bytes: usize) -> String {
    format!("{:.1}", bytes as f64 / (1024.0 * 1024.0))
}

/// The Markdown report: a header, then per mesh the build, trace, work and agreement tables.
pub fn markdown(info: &RunInfo, rows: &[Row]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Envoy vs peers — {} — {}\n", info.date, info.machine);
    let _ = writeln!(s, "Command:\n\n```sh\n{}\n```\n", info.command);
    let _ = writeln!(
        s,
        "{} timed repetitions after {} warm-up; medians reported. Peers are interleaved within \
         each repetition (the starting peer rotates). Rays per standard set: {} (seed {}); \
         shadow rays: one per primary hit of Envoy's SAH tree, toward a point light, origin \
         offset 1e-4 × diagonal along the geometric normal; bounce rays: from the same hits, \
         cosine-distributed about the normal (a diffuse bounce), same offset. Build = a fresh structure over \
         the mesh (Envoy: `TriangleBvh::build`; Embree: new scene + shared buffers + commit). \
         Trace = the whole batch on a rayon pool of the same thread count (Embree: one \
         `rtcIntersect1`/`rtcOccluded1` call per ray, or 8- / 16-ray packets for `-p8` / `-p16`; the other \
         Rust crates: one query per ray, 256 rays per rayon task). SVG plots of the same rows \
         are written beside the report with `--out`.",
        info.reps, info.warmup, info.count, info.seed
    );
    for n in &info.notes {
        let _ = writeln!(s, "\n- {n}");
    }
    for (mesh, tris) in mesh_list(rows) {
        let rows: Vec<&Row> = rows.iter().filter(|r| r.mesh == mesh).collect();
        let sets: Vec<(String, usize)> = rows[0]
            .sets
            .iter()
            .map(|x| (x.set.clone(), x.rays))
            .collect();
        let _ = writeln!(s, "\n## {mesh} ({tris} triangles)\n");
        let _ = writeln!(
            s,
            "Build, and trace in Mrays/s as closest-hit / any-hit per ray set:\n"
        );
        let mut head =
            "| peer | threads | build ms | Mprims/s | SAH cost | memory MiB | held MiB |"
                .to_string();
        let mut rule = "|---|---:|---:|---:|---:|---:|---:|".to_string();
        for (set, n) in &sets {
            let _ = write!(head, " {set} ({n}) |");
            rule.push_str("---:|");
        }
        let _ = writeln!(s, "{head}\n{rule}");
        for r in &rows {
            let _ = write!(
                s,
                "| {} | {} | {:.1} | {:.2} | {} | {} | {} |",
                r.peer,
                r.threads,
                r.build_ms(),
                r.mprims_per_s(),
                fmt_opt(r.sah_cost, |c| format!("{c:.2}")),
                fmt_opt(r.memory_bytes, mib),
                fmt_opt(r.held_bytes, mib),
            );
            for x in &r.sets {
                let _ = write!(s, " {:.2} / {:.2} |", x.closest_mrays(), x.any_mrays());
            }
            s.push('\n');
        }

        let work: Vec<&&Row> = rows
            .iter()
            .filter(|r| r.sets.iter().any(|x| x.closest_work.is_some()))
            .collect();
        if !work.is_empty() {
            let _ = writeln!(
                s,
                "\nWork per ray: nodes visited / triangles tested, closest-hit; then any-hit (nodes \
                 n/a where the crate's traversal does not expose them; parry counts box tests, \
                 Envoy nodes entered):\n"
            );
            let mut head = "| peer |".to_string();
            let mut rule = "|---|".to_string();
            for (set, _) in &sets {
                let _ = write!(head, " {set} closest | {set} any |");
                rule.push_str("---:|---:|");
            }
            let _ = writeln!(s, "{head}\n{rule}");
            let mut done = Vec::new();
            for r in work {
                if done.contains(&&r.peer) {
                    continue;
                }
                done.push(&r.peer);
                let _ = write!(s, "| {} |", r.peer);
                for x in &r.sets {
                    for w in [x.closest_work, x.any_work] {
                        let _ = write!(
                            s,
                            " {} |",
                            fmt_opt(w, |w| format!(
                                "{} / {:.1}",
                                fmt_opt(w.nodes_per_ray(), |n| format!("{n:.1}")),
                                w.tris_per_ray()
                            ))
                        );
                    }
                }
                s.push('\n');
            }
        }

        if sets.is_empty() {
            continue;
        }
        s.push_str(&cluster_table(&rows));

        let _ = writeln!(
            s,
            "\nAgreement with {} (closest-hit: hit/miss and t within {:e} relative or {} ulps of \
             the mesh's largest coordinate absolute; any-hit: hit/miss), worst over thread counts, \
             with the number of disagreeing rays:\n",
            info.reference, T_TOLERANCE, T_FLOOR_ULPS
        );
        let mut head = "| peer |".to_string();
        let mut rule = "|---|".to_string();
        for (set, _) in &sets {
            let _ = write!(head, " {set} |");
            rule.push_str("---:|");
        }
        let _ = writeln!(s, "{head}\n{rule}");
        let mut peers: Vec<&str> = Vec::new();
        for r in &rows {
            if !peers.contains(&r.peer.as_str()) {
                peers.push(&r.peer);
            }
        }
        for p in peers {
            let _ = write!(s, "| {p} |");
            for (i, _) in sets.iter().enumerate() {
                let worst = rows
                    .iter()
                    .filter(|r| r.peer == p)
                    .map(|r| r.sets[i].agreement)
                    .max_by_key(|a| a.closest.max(a.any))
                    .unwrap_or_default();
                let _ = write!(
                    s,
                    " {:.4}% / {:.4}% ({} / {}) |",
                    100.0 * worst.closest_fraction(),
                    100.0 * worst.any_fraction(),
                    worst.closest,
                    worst.any
                );
            }
            s.push('\n');
        }
    }
    s.push_str(&build_tables_markdown(rows));
    s.push_str(&crate::targets::markdown(rows));
    s
}

/// The seed's Table 4 for one mesh's rows, when clustered Envoy peers ran: per partition ×
/// builder, triangle tests and nodes per ray, build time (partition + tree) and closest-hit
/// trace time, and the trace rate relative to the unclustered SAH tree (`envoy-sah`) at the same
/// thread count. Empty when no clustered peer ran.
fn cluster_table(rows: &[&Row]) -> String {
    use crate::peers::Peer;
    let peer_of = |r: &Row| {
        Peer::parse_list(&r.peer)
            .ok()
            .and_then(|p| p.first().copied())
    };
    let described: Vec<(&Row, String, String, String)> = rows
        .iter()
        .filter_map(|r| match peer_of(r)? {
            Peer::Envoy(b, l) if l == envoy::Layout::default() => {
                Some((*r, "none".into(), b.name().into(), "–".into()))
            }
            Peer::EnvoyClustered(b, p, k) => {
                Some((*r, p.name().into(), b.name().into(), k.to_string()))
            }
            _ => None,
        })
        .collect();
    let mut s = String::new();
    if !described.iter().any(|d| d.1 != "none") {
        return s;
    }
    let _ = writeln!(
        s,
        "\nClusters (the seed's Table 4): per set, closest-hit triangle tests / nodes visited per \
         ray / trace ms / Mrays/s as a percentage of `envoy-sah` (unclustered SAH, BVH8) at the same \
         thread count; build = partition + tree over clusters:\n"
    );
    let mut head = "| partition | builder | K | threads | build ms | Mprims/s |".to_string();
    let mut rule = "|---|---|---:|---:|---:|---:|".to_string();
    for x in &described[0].0.sets {
        let _ = write!(head, " {} |", x.set);
        rule.push_str("---:|");
    }
    let _ = writeln!(s, "{head}\n{rule}");
    for (r, partition, builder, k) in &described {
        let reference = rows
            .iter()
            .find(|o| o.peer == "envoy-sah" && o.threads == r.threads);
        let _ = write!(
            s,
            "| {partition} | {builder} | {k} | {} | {:.1} | {:.2} |",
            r.threads,
            r.build_ms(),
            r.mprims_per_s()
        );
        for (i, x) in r.sets.iter().enumerate() {
            let work = fmt_opt(x.closest_work, |w| {
                format!(
                    "{:.1} / {}",
                    w.tris_per_ray(),
                    fmt_opt(w.nodes_per_ray(), |n| format!("{n:.1}"))
                )
            });
            let pct = fmt_opt(reference.map(|o| o.sets[i].closest_mrays()), |m| {
                format!("{:.0}%", 100.0 * x.closest_mrays() / m)
            });
            let _ = write!(s, " {work} / {:.1} / {pct} |", median(&x.closest_ms));
        }
        s.push('\n');
    }
    s
}

/// The CSV report: one line per (mesh, peer, threads, ray set), medians and then every
/// repetition's times; in a run without ray sets (`--rays none`), one line per (mesh, peer,
/// threads) with the ray-set fields empty.
pub fn csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "mesh,triangles,peer,threads,build_ms,mprims_per_s,sah_cost,memory_bytes,ray_set,rays,\
         closest_ms,closest_mrays_per_s,any_ms,any_mrays_per_s,hits,closest_nodes_per_ray,\
         closest_tris_per_ray,any_nodes_per_ray,any_tris_per_ray,closest_disagreements,\
         any_disagreements,closest_agreement,any_agreement,build_ms_reps,closest_ms_reps,\
         any_ms_reps,held_bytes\n",
    );
    let opt = |v: Option<f64>| v.map_or_else(String::new, |v| format!("{v:.4}"));
    for r in rows {
        let held = r.held_bytes.map_or_else(String::new, |b| b.to_string());
        if r.sets.is_empty() {
            let _ = writeln!(
                s,
                "{},{},{},{},{:.3},{:.4},{},{},,,,,,,,,,,,,,,,{},,,{}",
                r.mesh,
                r.triangles,
                r.peer,
                r.threads,
                r.build_ms(),
                r.mprims_per_s(),
                opt(r.sah_cost),
                r.memory_bytes.map_or_else(String::new, |b| b.to_string()),
                list(&r.build_ms),
                held,
            );
        }
        for x in &r.sets {
            let _ = writeln!(
                s,
                "{},{},{},{},{:.3},{:.4},{},{},{},{},{:.3},{:.4},{:.3},{:.4},{},{},{},{},{},{},{},{:.6},{:.6},{},{},{},{}",
                r.mesh,
                r.triangles,
                r.peer,
                r.threads,
                r.build_ms(),
                r.mprims_per_s(),
                opt(r.sah_cost),
                r.memory_bytes.map_or_else(String::new, |b| b.to_string()),
                x.set,
                x.rays,
                median(&x.closest_ms),
                x.closest_mrays(),
                median(&x.any_ms),
                x.any_mrays(),
                x.hits,
                opt(x.closest_work.and_then(|w| w.nodes_per_ray())),
                opt(x.closest_work.map(|w| w.tris_per_ray())),
                opt(x.any_work.and_then(|w| w.nodes_per_ray())),
                opt(x.any_work.map(|w| w.tris_per_ray())),
                x.agreement.closest,
                x.agreement.any,
                x.agreement.closest_fraction(),
                x.agreement.any_fraction(),
                list(&r.build_ms),
                list(&x.closest_ms),
                list(&x.any_ms),
                held,
            );
        }
    }
    s
}

/// Thread counts of `rows`, ascending.
pub(crate) fn thread_counts(rows: &[&Row]) -> Vec<usize> {
    let mut t: Vec<usize> = rows.iter().map(|r| r.threads).collect();
    t.sort_unstable();
    t.dedup();
    t
}

/// Meshes in report order, with their triangle counts.
pub(crate) fn mesh_list(rows: &[Row]) -> Vec<(&str, usize)> {
    let mut meshes: Vec<(&str, usize)> = Vec::new();
    for r in rows {
        if !meshes.iter().any(|(m, _)| *m == r.mesh) {
            meshes.push((&r.mesh, r.triangles));
        }
    }
    meshes
}

/// One line of Table 2: mesh, peer, and its rows by thread count (ascending).
type Table2Line<'a> = (&'a str, &'a str, Vec<(usize, &'a Row)>);

/// Table 2 of the seed: per mesh and peer, build Mprims/s at each thread count, and the speed-up
/// from the fewest threads to the most.
fn table2(rows: &[Row]) -> Vec<Table2Line<'_>> {
    let mut out: Vec<Table2Line<'_>> = Vec::new();
    for r in rows {
        match out
            .iter_mut()
            .find(|(m, p, _)| *m == r.mesh && *p == r.peer)
        {
            Some((_, _, v)) => v.push((r.threads, r)),
            None => out.push((&r.mesh, &r.peer, vec![(r.threads, r)])),
        }
    }
    for (_, _, v) in &mut out {
        v.sort_by_key(|(t, _)| *t);
    }
    out
}

/// Speed-up of a peer's build from its fewest to its most threads (`None` with one count).
fn build_speedup(by_threads: &[(usize, &Row)]) -> Option<(usize, usize, f64)> {
    let (&(t0, r0), &(t1, r1)) = (by_threads.first()?, by_threads.last()?);
    (t1 > t0 && r1.build_ms() > 0.0).then(|| (t0, t1, r0.build_ms() / r1.build_ms()))
}

/// Table 3 of the seed, per mesh and thread count: the serial reference SAH build against the
/// parallel LBVH, from the Envoy rows of those builders (the binary layout where both layouts
/// ran, so the wide collapse is not counted).
fn table3(rows: &[Row]) -> Vec<(&Row, &Row)> {
    let pick = |mesh: &str, threads: usize, builder: Builder| {
        let of = |r: &&Row| {
            r.mesh == mesh && r.threads == threads && r.envoy.is_some_and(|(b, _)| b == builder)
        };
        rows.iter()
            .filter(of)
            .find(|r| r.envoy.is_some_and(|(_, l)| l == Layout::Bvh2))
            .or_else(|| rows.iter().find(of))
    };
    let mut out = Vec::new();
    for (mesh, _) in mesh_list(rows) {
        let all: Vec<&Row> = rows.iter().filter(|r| r.mesh == mesh).collect();
        for t in thread_counts(&all) {
            if let (Some(sah), Some(lbvh)) =
                (pick(mesh, t, Builder::Sah), pick(mesh, t, Builder::Lbvh))
            {
                out.push((sah, lbvh));
            }
        }
    }
    out
}

/// The Markdown sections of the seed's Tables 2 and 3 (build throughput against threads; serial
/// SAH against parallel LBVH with the LBVH's phases), over every mesh of the run.
pub fn build_tables_markdown(rows: &[Row]) -> String {
    let mut s = String::new();
    let all: Vec<&Row> = rows.iter().collect();
    let threads = thread_counts(&all);
    let _ = writeln!(
        s,
        "\n## Build throughput against threads (the seed's Table 2)\n\nMprims/s at the median \
         build time (a fresh structure over the mesh, as in the per-mesh tables), and the \
         speed-up from the fewest to the most threads:\n"
    );
    let mut head = "| mesh | peer |".to_string();
    let mut rule = "|---|---|".to_string();
    for t in &threads {
        let _ = write!(head, " {t} thr. |");
        rule.push_str("---:|");
    }
    let _ = writeln!(s, "{head} speed-up |\n{rule}---:|");
    for (mesh, peer, by) in table2(rows) {
        let _ = write!(s, "| {mesh} | {peer} |");
        for t in &threads {
            match by.iter().find(|(x, _)| x == t) {
                Some((_, r)) => {
                    let _ = write!(s, " {:.2} |", r.mprims_per_s());
                }
                None => s.push_str(" n/a |"),
            }
        }
        match build_speedup(&by) {
            Some((t0, t1, x)) => {
                let _ = writeln!(s, " {x:.2}× ({t0}→{t1}) |");
            }
            None => s.push_str(" n/a |\n"),
        }
    }

    let _ = writeln!(
        s,
        "\n## Serial SAH against parallel LBVH (the seed's Table 3)\n\nEnvoy's reference \
         top-down SAH builder (full sweep, serial) against the LBVH (Karras 2012), each a \
         whole `TriangleBvh::build` (median); speed-up = SAH ms / LBVH ms. The LBVH phases \
         come from one extra instrumented build per repetition (`build::build_lbvh_timed` on \
         the same triangle boxes and pool; medians): Morton = box check, centre bounds and \
         codes, sort = radix sort, tree = binary radix tree, bounds = bottom-up boxes, SAH and \
         leaf collapse, collapse = emission of the flat nodes. With the default top-down \
         radix tree (`LbvhTree::TopDown`) one pass makes the tree, the bounds and the \
         collapse, all counted as tree (bounds = 0), and collapse is the copy of the other \
         threads' parts into place (0 on one thread). Their sum leaves out what \
         `TriangleBvh::build` adds (triangle boxes, the leaf-ordered triangle copy, a wide \
         collapse in a wide layout).\n"
    );
    let t3 = table3(rows);
    if t3.is_empty() {
        let _ = writeln!(
            s,
            "(not measured: the run needs an `envoy-sah*` and an `envoy-lbvh*` peer)"
        );
        return s;
    }
    let _ = writeln!(
        s,
        "| mesh | triangles | threads | SAH peer | SAH ms | SAH Mprims/s | LBVH peer | LBVH ms | \
         LBVH Mprims/s | speed-up | SAH cost SAH / LBVH | LBVH Morton / sort / tree / bounds / \
         collapse ms | Σ phases ms |\n|---|---:|---:|---|---:|---:|---|---:|---:|---:|---:|---:|---:|"
    );
    for (sah, lbvh) in t3 {
        let phases = lbvh.lbvh_phase_ms();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.1} | {:.2} | {} | {:.1} | {:.2} | {:.2}× | {} / {} | {} | {} |",
            sah.mesh,
            sah.triangles,
            sah.threads,
            sah.peer,
            sah.build_ms(),
            sah.mprims_per_s(),
            lbvh.peer,
            lbvh.build_ms(),
            lbvh.mprims_per_s(),
            sah.build_ms() / lbvh.build_ms().max(1e-9),
            fmt_opt(sah.sah_cost, |c| format!("{c:.2}")),
            fmt_opt(lbvh.sah_cost, |c| format!("{c:.2}")),
            fmt_opt(phases, |p| p
                .iter()
                .map(|x| format!("{x:.1}"))
                .collect::<Vec<_>>()
                .join(" / ")),
            fmt_opt(phases, |p| format!("{:.1}", p.iter().sum::<f64>())),
        );
    }
    s
}

/// The CSV of the seed's Tables 2 and 3, one value a line:
/// `table,mesh,triangles,peer,threads,quantity,value`. Table 2: `build_ms` and `mprims_per_s`
/// per (peer, threads), and `speedup` (at the most threads, against the fewest). Table 3, per
/// thread count: the SAH and LBVH peers' `build_ms`, `mprims_per_s`, `sah_cost`, the LBVH's
/// `<phase>_ms` (morton, sort, tree, bounds, collapse), and `speedup` (SAH ms / LBVH ms, on
/// the LBVH peer's line).
pub fn tables_csv(rows: &[Row]) -> String {
    let mut s = String::from("table,mesh,triangles,peer,threads,quantity,value\n");
    let mut line = |table: &str, r: &Row, quantity: &str, value: f64| {
        let _ = writeln!(
            s,
            "{table},{},{},{},{},{quantity},{value:.4}",
            r.mesh, r.triangles, r.peer, r.threads
        );
    };
    for (_, _, by) in table2(rows) {
        for (_, r) in &by {
            line("table2", r, "build_ms", r.build_ms());
            line("table2", r, "mprims_per_s", r.mprims_per_s());
        }
        if let (Some((_, _, x)), Some((_, last))) = (build_speedup(&by), by.last()) {
            line("table2", last, "speedup", x);
        }
    }
    for (sah, lbvh) in table3(rows) {
        for r in [sah, lbvh] {
            line("table3", r, "build_ms", r.build_ms());
            line("table3", r, "mprims_per_s", r.mprims_per_s());
            if let Some(c) = r.sah_cost {
                line("table3", r, "sah_cost", c);
            }
        }
        if let Some(p) = lbvh.lbvh_phase_ms() {
            for (name, ms) in PHASES.iter().zip(p) {
                line("table3", lbvh, &format!("{name}_ms"), ms);
            }
        }
        line(
            "table3",
            lbvh,
            "speedup",
            sah.build_ms() / lbvh.build_ms().max(1e-9),
        );
    }
    s
}

/// Per-repetition times, `;`-separated, in the order they ran.
fn list(ms: &[f64]) -> String {
    ms.iter()
        .map(|m| format!("{m:.3}"))
        .collect::<Vec<_>>()
        .join(";")
}

/// Today's date (UTC) as `YYYY-MM-DD`.
pub fn today() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    format!("{y:04}-{m:02}-{d:02}")
}

/// `YYYY-MM-DD hh:mm UTC` for seconds since the Unix epoch.
pub fn utc_time(secs: u64) -> String {
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    let s = secs % 86_400;
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02} UTC",
        s / 3600,
        s / 60 % 60
    )
}

/// The proleptic Gregorian date of a day count since 1970-01-01 (Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// The CPU model (from `/proc/cpuinfo`) and the number of cores, e.g. `AMD EPYC, 2 cores`.
pub fn machine_description() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{model}, {cores} cores")
}

/// A machine description as a file-name part, without trademark signs, the words "CPU" and
/// "Processor" and the clock: `Intel(R) Xeon(R) Processor @ 2.60GHz, 2 cores` →
/// `intel-xeon-2-cores`.
pub fn machine_slug(machine: &str) -> String {
    let mut m = machine.to_string();
    for sign in ["(R)", "(r)", "(TM)", "(tm)"] {
        m = m.replace(sign, "");
    }
    let words: Vec<&str> = m
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|w| !w.is_empty())
        .collect();
    let mut kept = Vec::new();
    let mut i = 0;
    while i < words.len() {
        match words[i] {
            "CPU" | "Processor" => {}
            // "@ 2.60GHz": the clock says nothing that the model does not.
            "@" => i += 1,
            w if w.starts_with('@') => {}
            w => kept.push(w),
        }
        i += 1;
    }
    slug(&kept.join(" "))
}

/// A string as a file-name part: lower-case ASCII letters and digits, runs of anything else
/// turned into one `-`.
pub fn slug(s: &str) -> String {
    let mut out = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_matches('-').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn machine_slugs_drop_marks_and_clock() {
        assert_eq!(
            machine_slug("Intel(R) Xeon(R) Processor @ 2.60GHz, 2 cores"),
            "intel-xeon-2-cores"
        );
        assert_eq!(
            machine_slug("AMD EPYC 9R14 96-Core Processor, 2 cores"),
            "amd-epyc-9r14-96-core-2-cores"
        );
        assert_eq!(machine_slug("my laptop"), "my-laptop");
    }

    fn hit(t: f32) -> Hit {
        Hit {
            t,
            prim: 0,
            u: 0.0,
            v: 0.0,
        }
    }

    #[test]
    fn agreement_counts_misses_and_t() {
        let reference = [hit(1.0), Hit::MISS, hit(2.0), hit(3.0)];
        let closest = [hit(1.00001), Hit::MISS, hit(2.1), Hit::MISS];
        let any = [hit(f32::NAN), hit(5.0), hit(0.5), hit(1.0)];
        let a = Agreement::check(&reference, &closest, &any, 0.0);
        assert_eq!((a.rays, a.closest, a.any), (4, 2, 1));
        assert_eq!(a.closest_fraction(), 0.5);
        assert_eq!(a.worst_fraction(), 0.5);
    }

    #[test]
    fn hits_next_to_the_origin_agree_within_the_absolute_floor() {
        // Sponza's coordinates reach about 17; one of its rays that starts next to a surface.
        let floor = t_floor(17.0);
        assert!(floor > 1e-5 && floor < 2e-5, "{floor}");
        let (reference, envoy) = (hit(6.683547e-5), hit(6.675804e-5));
        assert!(!same_closest(&reference, &envoy, 0.0));
        assert!(same_closest(&reference, &envoy, floor));
        // Far from the origin the relative tolerance governs, and the floor adds nothing.
        assert!(!same_closest(&hit(10.0), &hit(10.01), floor));
        assert!(same_closest(&hit(10.0), &hit(10.0005), floor));
        // A miss against a hit disagrees whatever the tolerances.
        assert!(!same_closest(&hit(1e-6), &Hit::MISS, floor));
    }

    /// A build-only row of an Envoy peer.
    fn build_row(builder: Builder, layout: Layout, threads: usize, ms: f64) -> Row {
        Row {
            mesh: "m".into(),
            triangles: 1_000_000,
            peer: format!("envoy-{}-{}", builder.name(), layout.name()),
            threads,
            build_ms: vec![ms, ms + 2.0, ms - 1.0],
            sah_cost: Some(if builder == Builder::Sah { 50.0 } else { 60.0 }),
            envoy: Some((builder, layout)),
            lbvh_phases: if builder == Builder::Lbvh {
                vec![LbvhTimings {
                    morton_ms: 1.0,
                    sort_ms: 2.0,
                    tree_ms: 3.0,
                    bounds_ms: 4.0,
                    collapse_ms: 5.0,
                }]
            } else {
                Vec::new()
            },
            ..Default::default()
        }
    }

    #[test]
    fn build_tables_from_rows() {
        let rows = vec![
            build_row(Builder::Sah, Layout::Bvh8, 1, 900.0),
            build_row(Builder::Sah, Layout::Bvh2, 1, 800.0),
            build_row(Builder::Lbvh, Layout::Bvh2, 1, 40.0),
            build_row(Builder::Sah, Layout::Bvh2, 2, 800.0),
            build_row(Builder::Lbvh, Layout::Bvh2, 2, 20.0),
        ];
        // Table 2: Mprims/s at the median (1M triangles in 40 ms = 25), speed-up 40/20.
        let t2 = table2(&rows);
        assert_eq!(t2.len(), 3);
        let lbvh = t2.iter().find(|(_, p, _)| *p == "envoy-lbvh-bvh2").unwrap();
        assert!((lbvh.2[0].1.mprims_per_s() - 25.0).abs() < 1e-9);
        assert_eq!(build_speedup(&lbvh.2), Some((1, 2, 2.0)));
        // Table 3: the binary-layout SAH row is preferred; 800/40 and 800/20.
        let t3 = table3(&rows);
        let speedups: Vec<(usize, f64)> = t3
            .iter()
            .map(|(s, l)| {
                assert_eq!(s.envoy, Some((Builder::Sah, Layout::Bvh2)));
                (s.threads, s.build_ms() / l.build_ms())
            })
            .collect();
        assert_eq!(speedups, vec![(1, 20.0), (2, 40.0)]);
        let md = build_tables_markdown(&rows);
        assert!(md.contains("Table 2") && md.contains("Table 3"), "{md}");
        assert!(md.contains("| 20.00× | 50.00 / 60.00 | 1.0 / 2.0 / 3.0 / 4.0 / 5.0 | 15.0 |"));
        let csv = tables_csv(&rows);
        assert!(csv.contains("table3,m,1000000,envoy-lbvh-bvh2,2,speedup,40.0000"));
        assert!(csv.contains("table3,m,1000000,envoy-lbvh-bvh2,1,tree_ms,3.0000"));
        assert!(csv.contains("table2,m,1000000,envoy-lbvh-bvh2,2,speedup,2.0000"));
        // A build-only row still gets its CSV line, with every column.
        let main = super::csv(&rows);
        let lines: Vec<&str> = main.lines().collect();
        assert_eq!(lines.len(), 1 + rows.len());
        for l in &lines {
            assert_eq!(l.split(',').count(), 27, "{l}");
        }
    }

    #[test]
    fn dates_medians_slugs() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(utc_time(86_400 + 3_723), "1970-01-02 01:02 UTC");
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(slug("AMD EPYC, 2 cores"), "amd-epyc-2-cores");
    }
}
