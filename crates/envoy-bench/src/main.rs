//! `envoy-bench`: Envoy side by side with Embree and other Rust BVH crates (obvhs, bvh,
//! parry3d) on the same meshes and the same rays.
//!
//! ```sh
//! cargo run --release -p envoy-bench --features embree -- \
//!     --mesh builtin:sphere --mesh ../shared/meshes/dragon.ply \
//!     --rays primary,incoherent,center,shadow,bounce --threads 1,2 --count 1000000 --reps 5 \
//!     --out bench/results
//! ```
//!
//! For every mesh and thread count, each peer (every Envoy builder; Embree LOW / MEDIUM / HIGH
//! with the `embree` feature; obvhs, bvh and parry3d with features `obvhs`, `bvh-crate`,
//! `parry`, or all of them with `all-peers`) is built and traced `--warmup + --reps` times, peers interleaved
//! within a repetition; medians of the timed repetitions are reported. The last repetition's
//! hits are checked against a reference peer (Embree MEDIUM, or Envoy SAH without Embree).
//! The report is printed as Markdown and, with `--out DIR`, written to
//! `DIR/<date>-<machine>.md` with a CSV, the build tables' CSV (`-tables.csv`: the seed's
//! Tables 2 and 3, see [`report::tables_csv`]) and SVG plots ([`plots`]) beside it.
//! `--rays none` builds only (the build tables, no tracing).

mod peers;
mod plots;
mod report;
mod rust_peers;
mod scene;
mod targets;

#[cfg(feature = "embree")]
mod embree;

use anyhow::{Context as _, Result, bail};
use clap::Parser;
use envoy::build::{BuildScratch, build_lbvh_timed};
use envoy::bvh::Bvh2;
use envoy::rays::RayKind;
use envoy::{Aabb, BuildOptions, Builder, Hit, Layout, Ray, TriangleMesh};
use peers::{Built, Context, Peer, Prepared};
use report::{Agreement, Row, RunInfo, SetResult, Work};
use scene::RaySet;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

/// Command-line arguments.
#[derive(Parser, Debug)]
#[command(
    name = "envoy-bench",
    about = "Benchmark Envoy's builders and traversal side by side with Embree (feature `embree`) \
             and the obvhs, bvh and parry3d crates (features `obvhs`, `bvh-crate`, `parry`)"
)]
struct Args {
    /// Mesh file (.ply/.obj, optionally .gz/.zst) or builtin:sphere | builtin:sphere-small |
    /// builtin:soup. Repeat for several meshes.
    #[arg(long, required = true)]
    mesh: Vec<String>,
    /// Ray sets, comma-separated: primary, incoherent, center, shadow, bounce (shadow and
    /// bounce rays start at the primary rays' hits); `none` builds only (the build tables).
    #[arg(
        long,
        default_value = "primary,incoherent,center,shadow,bounce",
        value_delimiter = ',',
        value_parser = parse_ray_set
    )]
    rays: Vec<Option<RaySet>>,
    /// Thread counts, comma-separated (default: 1 and all cores).
    #[arg(long, value_delimiter = ',')]
    threads: Vec<usize>,
    /// Rays per standard set (shadow and bounce rays: one per primary hit).
    #[arg(long, default_value_t = 1_000_000)]
    count: usize,
    /// Timed repetitions (medians are reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Untimed warm-up repetitions before the timed ones.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Seed of the ray sets.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Peers, comma-separated (default: every Envoy builder and, with the `embree` feature,
    /// embree-low, embree-medium, embree-high; also embree-{low,medium,high}-{p8,p16}; with the
    /// crate features `obvhs-{bvh2,cwbvh}-<preset>`, `bvh-sah`, `parry-{binned,ploc}`; or `all`).
    #[arg(long)]
    peers: Option<String>,
    /// Folder for `<date>-<machine>.md`, `.csv` and `-<mesh>-<plot>.svg` (created if missing);
    /// stdout only without.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Machine description for the report and file name (default: CPU model and core count).
    #[arg(long)]
    machine: Option<String>,
    /// Appended to the report's file names, `<date>-<machine>-<suffix>.md` (for several
    /// reports from one day and machine, e.g. `clusters`, `build`).
    #[arg(long)]
    suffix: Option<String>,
    /// The peer whose hits the others are checked against (default: embree-medium with the
    /// `embree` feature, else envoy-sah).
    #[arg(long)]
    reference: Option<String>,
    /// Fail (exit status 1) if any peer agrees with the reference on fewer than this fraction
    /// of the rays of any set (closest-hit or any-hit), e.g. 0.999.
    #[arg(long)]
    min_agreement: Option<f64>,
    /// Fail unless Embree is compiled in and among the peers (so a check cannot pass by
    /// comparing Envoy with itself).
    #[arg(long)]
    require_embree: bool,
    /// Extra Embree device configuration, appended to `threads=N,set_affinity=0` (e.g.
    /// `verbose=1` to print the ISA Embree selected).
    #[arg(long, default_value = "")]
    embree_config: String,
    /// Skip the work counters (nodes and triangles per ray; Envoy and the Rust crates).
    #[arg(long)]
    no_counters: bool,
    /// Print up to N disagreeing rays per (peer, ray set) to stderr: the ray, the reference's
    /// hit and the peer's closest and any-hit results.
    #[arg(long, default_value_t = 0)]
    show_disagreements: usize,
}

/// A `--rays` entry: a ray set, or `None` for `none`.
fn parse_ray_set(s: &str) -> Result<Option<RaySet>, String> {
    if s.eq_ignore_ascii_case("none") {
        Ok(None)
    } else {
        s.parse().map(Some)
    }
}

impl Args {
    /// The ray sets named (none for `--rays none`).
    fn ray_sets(&self) -> Vec<RaySet> {
        self.rays.iter().flatten().copied().collect()
    }
}

fn main() {
    if let Err(e) = run(&Args::parse()) {
        eprintln!("envoy-bench: error: {e:#}");
        std::process::exit(1);
    }
}

/// One mesh's ray sets and the reference's closest hits for each.
struct Workload {
    sets: Vec<(RaySet, Vec<Ray>)>,
    reference: Vec<Vec<Hit>>,
    /// The absolute tolerance on `t` for this mesh ([`report::t_floor`]).
    t_floor: f32,
}

fn run(a: &Args) -> Result<()> {
    let peers = match &a.peers {
        Some(list) => Peer::parse_list(list)?,
        None => Peer::defaults(),
    };
    if a.require_embree && !peers.iter().any(|p| p.is_embree()) {
        bail!(
            "--require-embree: no Embree peer{}",
            if cfg!(feature = "embree") {
                " among --peers"
            } else {
                " (this binary was built without the `embree` feature: add --features embree)"
            }
        );
    }
    if a.rays.is_empty() {
        bail!("no ray sets named");
    }
    if a.rays.contains(&None) && a.rays.len() > 1 {
        bail!("--rays: `none` (build only) goes alone");
    }
    let mut threads = a.threads.clone();
    if threads.is_empty() {
        threads = vec![
            1,
            std::thread::available_parallelism().map_or(1, |n| n.get()),
        ];
    }
    threads.dedup();
    if threads.contains(&0) {
        bail!("--threads: every count must be at least 1");
    }
    let reps = a.reps.max(1);
    let reference = match &a.reference {
        Some(name) => {
            let p = Peer::parse_list(name)?;
            if p.len() != 1 {
                bail!("--reference: name exactly one peer");
            }
            p[0]
        }
        None => Peer::reference(),
    };
    if a.require_embree && !reference.is_embree() {
        bail!("--require-embree: the reference must be an Embree peer");
    }
    let mut info = RunInfo {
        date: report::today(),
        machine: a
            .machine
            .clone()
            .unwrap_or_else(report::machine_description),
        command: command_line(),
        reps,
        warmup: a.warmup,
        count: a.count,
        seed: a.seed,
        reference: reference.name(),
        notes: vec![format!(
            "Envoy {} (builders: {}); thread counts: {threads:?}.",
            env!("CARGO_PKG_VERSION"),
            Builder::ALL
                .iter()
                .map(|b| b.name())
                .collect::<Vec<_>>()
                .join(", ")
        )],
    };
    if let Some(rev) = git_revision() {
        info.notes.push(format!("Source: {rev}."));
    }
    #[cfg(feature = "embree")]
    if peers.iter().any(|p| p.is_embree()) {
        let d = embree::Device::new(1, "")?;
        info.notes.push(format!(
            "{}; device config `threads=N,set_affinity=0{}`; LOW = Morton builder (scene and \
             geometry quality LOW), MEDIUM = binned SAH (Embree's default), HIGH = SAH with \
             spatial splits; `-robust` = `RTC_SCENE_FLAG_ROBUST` (watertight mode), `-p8` / `-p16` = \
             8- / 16-ray packets. Memory = Embree's net allocation for the scene after commit \
             (shared vertex/index buffers not counted).",
            d.describe(),
            if a.embree_config.is_empty() {
                String::new()
            } else {
                format!(",{}", a.embree_config)
            }
        ));
    }
    info.notes.extend(peers::crate_notes(&peers));
    info.notes.push(
        "Envoy memory = nodes + primitive indices + leaf-ordered triangle copy (what queries \
         read); held = everything the structure keeps: also the binary tree a wide layout was \
         collapsed from, the wide leaves' ids and the builder's working buffers kept for \
         `rebuild` (Embree's held = its memory, its whole net allocation). SAH cost uses \
         Envoy's formula (C_trav = C_isect = 1); Embree's tree is not visible (n/a)."
            .to_string(),
    );

    let load_before = load_average();
    let mut rows = Vec::new();
    for spec in &a.mesh {
        let mesh = scene::load_mesh(spec)?;
        let name = scene::mesh_name(spec);
        eprintln!(
            "== {name}: {} triangles, {} vertices",
            mesh.triangle_count(),
            mesh.vertex_count()
        );
        let max_threads = *threads.iter().max().expect("at least one thread count");
        let work = workload(a, &mesh, reference, max_threads)?;
        rows.extend(bench_mesh(a, &name, &mesh, &peers, &threads, &work, reps)?);
    }

    info.notes.push(format!(
        "Load average (1/5/15 min) at start: {load_before}; at end: {}. The machine is shared: \
         other work running at the same time slows all peers of a repetition alike.",
        load_average()
    ));
    let md = report::markdown(&info, &rows);
    println!("{md}");
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut stem = format!("{}-{}", info.date, report::machine_slug(&info.machine));
        if let Some(suffix) = &a.suffix {
            stem = format!("{stem}-{}", report::slug(suffix));
        }
        let md_path = dir.join(format!("{stem}.md"));
        let csv_path = dir.join(format!("{stem}.csv"));
        std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
        std::fs::write(&csv_path, report::csv(&rows))
            .with_context(|| format!("writing {}", csv_path.display()))?;
        let tables_path = dir.join(format!("{stem}-tables.csv"));
        std::fs::write(&tables_path, report::tables_csv(&rows))
            .with_context(|| format!("writing {}", tables_path.display()))?;
        eprintln!(
            "wrote {}, {} and {}",
            md_path.display(),
            csv_path.display(),
            tables_path.display()
        );
        for p in plots::write_all(dir, &stem, &rows)? {
            eprintln!("wrote {}", p.display());
        }
    }

    if let Some(min) = a.min_agreement {
        let mut failed = Vec::new();
        for r in &rows {
            for x in &r.sets {
                let f = x.agreement.worst_fraction();
                if f < min {
                    failed.push(format!(
                        "{} {} {} threads {}: {:.4}% closest, {:.4}% any-hit",
                        r.mesh,
                        r.peer,
                        x.set,
                        r.threads,
                        100.0 * x.agreement.closest_fraction(),
                        100.0 * x.agreement.any_fraction()
                    ));
                }
            }
        }
        if !failed.is_empty() {
            bail!(
                "agreement with {} below {:.4}%:\n  {}",
                info.reference,
                100.0 * min,
                failed.join("\n  ")
            );
        }
        eprintln!(
            "agreement check passed: every peer agrees with {} on at least {:.4}% of rays",
            info.reference,
            100.0 * min
        );
    }
    Ok(())
}

/// The checked-out commit when run inside a git work tree, noting uncommitted changes and
/// whether the binary is older than that commit (then it may have been built from other code).
fn git_revision() -> Option<String> {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let rev = git(&["rev-parse", "--short", "HEAD"])?;
    let mut out = format!("git HEAD {rev} at run time");
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    if dirty {
        out.push_str(", with uncommitted changes");
    }
    let built = std::env::current_exe()
        .and_then(std::fs::metadata)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_secs());
    let committed = git(&["log", "-1", "--format=%ct"]).and_then(|s| s.parse::<u64>().ok());
    if let Some(b) = built {
        out.push_str(&format!("; binary built {}", report::utc_time(b)));
        if committed.is_some_and(|c| c > b) {
            out.push_str(" (before HEAD was committed: it may not match HEAD)");
        }
    }
    Some(out)
}

/// `/proc/loadavg`'s first three fields, or `unknown`.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|| "unknown".to_string())
}

/// The command line as typed, with the program name shortened.
fn command_line() -> String {
    let mut args = std::env::args();
    args.next();
    let rest: Vec<String> = args
        .map(|s| {
            if s.is_empty() || s.contains([' ', '"', '\'']) {
                format!("'{s}'")
            } else {
                s
            }
        })
        .collect();
    let on: Vec<&str> = [
        ("embree", cfg!(feature = "embree")),
        ("obvhs", cfg!(feature = "obvhs")),
        ("bvh-crate", cfg!(feature = "bvh-crate")),
        ("parry", cfg!(feature = "parry")),
    ]
    .iter()
    .filter(|(_, enabled)| *enabled)
    .map(|(name, _)| *name)
    .collect();
    let features = if on.is_empty() {
        String::new()
    } else {
        format!(" --features {}", on.join(","))
    };
    format!(
        "cargo run --release -p envoy-bench{features} -- {}",
        rest.join(" ")
    )
}

/// Generates the ray sets and the reference's closest hits (untimed). Shadow rays come from
/// Envoy SAH's primary hits, so they are the same whichever peers run.
fn workload(
    a: &Args,
    mesh: &TriangleMesh<'static>,
    reference: Peer,
    threads: usize,
) -> Result<Workload> {
    let t0 = Instant::now();
    let named = a.ray_sets();
    let mut sets: Vec<(RaySet, Vec<Ray>)> = Vec::new();
    if named.is_empty() {
        // Build only: no rays, no reference to compare with.
        return Ok(Workload {
            sets,
            reference: Vec::new(),
            t_floor: 0.0,
        });
    }
    for &set in &named {
        if let RaySet::Standard(kind) = set {
            sets.push((set, scene::standard_rays(kind, mesh, a.count, a.seed)));
        }
    }
    if named.contains(&RaySet::Shadow) || named.contains(&RaySet::Bounce) {
        let sah = [Peer::Envoy(Builder::Sah, Layout::Bvh2)];
        let prep = Prepared::new(mesh, &sah);
        let ctx = Context::new(threads, &sah, "")?;
        let built = Built::build(sah[0], &prep, &ctx)?;
        let primary = sets
            .iter()
            .find(|(s, _)| *s == RaySet::Standard(RayKind::Primary))
            .map(|(_, r)| r.clone())
            .unwrap_or_else(|| scene::standard_rays(RayKind::Primary, mesh, a.count, a.seed));
        let mut hits = vec![Hit::MISS; primary.len()];
        built.intersect(&ctx.pool, &primary, &mut hits);
        if named.contains(&RaySet::Shadow) {
            sets.push((RaySet::Shadow, scene::shadow_rays(mesh, &primary, &hits)));
        }
        if named.contains(&RaySet::Bounce) {
            let bounce = scene::bounce_rays(mesh, &primary, &hits, a.seed);
            sets.push((RaySet::Bounce, bounce));
        }
    }
    // Keep the order the sets were named in.
    sets.sort_by_key(|(s, _)| named.iter().position(|x| x == s));

    let one = [reference];
    let prep = Prepared::new(mesh, &one);
    let ctx = Context::new(threads, &one, &a.embree_config)?;
    let built = Built::build(reference, &prep, &ctx)?;
    let reference_hits = sets
        .iter()
        .map(|(_, rays)| {
            let mut hits = vec![Hit::MISS; rays.len()];
            built.intersect(&ctx.pool, rays, &mut hits);
            hits
        })
        .collect();
    eprintln!(
        "   rays and reference hits ({}) in {:.1} s: {}",
        reference.name(),
        t0.elapsed().as_secs_f64(),
        sets.iter()
            .map(|(s, r)| format!("{s} {}", r.len()))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let max_abs_coordinate = mesh
        .positions()
        .iter()
        .flatten()
        .filter(|c| c.is_finite())
        .fold(0.0f32, |m, c| m.max(c.abs()));
    Ok(Workload {
        sets,
        reference: reference_hits,
        t_floor: report::t_floor(max_abs_coordinate),
    })
}

/// Runs every peer at every thread count on one mesh.
fn bench_mesh(
    a: &Args,
    name: &str,
    mesh: &TriangleMesh<'static>,
    peers: &[Peer],
    threads: &[usize],
    work: &Workload,
    reps: usize,
) -> Result<Vec<Row>> {
    let prep = Prepared::new(mesh, peers);
    // The triangle boxes for the instrumented LBVH builds (the phase breakdown).
    let lbvh_boxes: Vec<Aabb> = if peers
        .iter()
        .any(|p| matches!(p, Peer::Envoy(Builder::Lbvh, _)))
    {
        (0..mesh.triangle_count())
            .map(|i| mesh.hittable_bounds(i))
            .collect()
    } else {
        Vec::new()
    };
    let mut counters: HashMap<Peer, Vec<(Work, Work)>> = HashMap::new();
    let mut closest: Vec<Vec<Hit>> = work
        .sets
        .iter()
        .map(|(_, r)| vec![Hit::MISS; r.len()])
        .collect();
    let mut any = closest.clone();
    let mut rows = Vec::new();
    for &t in threads {
        // One Embree device at a time (its TBB thread limit is process-wide).
        let ctx = Context::new(t, peers, &a.embree_config)?;
        let mut by_peer: Vec<Row> = peers
            .iter()
            .map(|p| Row {
                mesh: name.to_string(),
                triangles: mesh.triangle_count(),
                peer: p.name(),
                threads: t,
                sets: work
                    .sets
                    .iter()
                    .map(|(s, r)| SetResult {
                        set: s.name().to_string(),
                        rays: r.len(),
                        ..Default::default()
                    })
                    .collect(),
                envoy: match *p {
                    Peer::Envoy(b, l) => Some((b, l)),
                    #[allow(unreachable_patterns)]
                    _ => None,
                },
                ..Default::default()
            })
            .collect();
        let total = a.warmup + reps;
        for rep in 0..total {
            let timed = rep >= a.warmup;
            let last = rep + 1 == total;
            let start = Instant::now();
            for k in 0..peers.len() {
                let i = (k + rep) % peers.len();
                let peer = peers[i];
                let row = &mut by_peer[i];
                let t0 = Instant::now();
                let built = Built::build(peer, &prep, &ctx)?;
                let build_ms = ms_since(t0);
                if timed {
                    row.build_ms.push(build_ms);
                    if let Peer::Envoy(Builder::Lbvh, _) = peer {
                        let options = BuildOptions::with_builder(Builder::Lbvh);
                        row.lbvh_phases.push(ctx.pool.install(|| {
                            let mut out = Bvh2::empty();
                            let mut scratch = BuildScratch::default();
                            build_lbvh_timed(&lbvh_boxes, &options, &mut scratch, &mut out)
                        }));
                    }
                }
                for (j, (_, rays)) in work.sets.iter().enumerate() {
                    let t0 = Instant::now();
                    built.intersect(&ctx.pool, rays, &mut closest[j]);
                    let c_ms = ms_since(t0);
                    let t0 = Instant::now();
                    built.occluded(&ctx.pool, rays, &mut any[j]);
                    let a_ms = ms_since(t0);
                    let x = &mut row.sets[j];
                    if timed {
                        x.closest_ms.push(c_ms);
                        x.any_ms.push(a_ms);
                    }
                    if last {
                        x.hits = closest[j].iter().filter(|h| h.is_hit()).count();
                        x.agreement = Agreement::check(
                            &work.reference[j],
                            &closest[j],
                            &any[j],
                            work.t_floor,
                        );
                        if a.show_disagreements > 0 && t == threads[0] {
                            show_disagreements(
                                a.show_disagreements,
                                &format!("{name} {} {}", peer.name(), work.sets[j].0),
                                rays,
                                &work.reference[j],
                                &closest[j],
                                &any[j],
                                work.t_floor,
                            );
                        }
                    }
                }
                if last {
                    // Held bytes first: the SAH cost of a wide tree built with no binary
                    // tree (the Morton builder) makes its binary form, which the build did
                    // not hold.
                    row.held_bytes = built.held_bytes();
                    row.sah_cost = built.sah_cost();
                    row.memory_bytes = built.memory_bytes();
                    if !a.no_counters && !counters.contains_key(&peer) {
                        let c: Option<Vec<_>> = work
                            .sets
                            .iter()
                            .map(|(_, rays)| built.counters(&ctx.pool, rays))
                            .collect();
                        if let Some(c) = c {
                            counters.insert(peer, c);
                        }
                    }
                }
            }
            eprintln!(
                "   {name} threads {t} rep {}/{total}{} done in {:.1} s",
                rep + 1,
                if timed { "" } else { " (warm-up)" },
                start.elapsed().as_secs_f64()
            );
        }
        for (row, peer) in by_peer.iter_mut().zip(peers) {
            if let Some(c) = counters.get(peer) {
                for (x, (cw, aw)) in row.sets.iter_mut().zip(c) {
                    x.closest_work = Some(*cw);
                    x.any_work = Some(*aw);
                }
            }
        }
        rows.extend(by_peer);
    }
    Ok(rows)
}

/// Prints up to `limit` rays whose results differ from the reference's.
fn show_disagreements(
    limit: usize,
    what: &str,
    rays: &[Ray],
    reference: &[Hit],
    closest: &[Hit],
    any: &[Hit],
    t_floor: f32,
) {
    let bad = (0..rays.len())
        .filter(|&i| {
            !report::same_closest(&reference[i], &closest[i], t_floor)
                || reference[i].is_hit() != any[i].is_hit()
        })
        .take(limit);
    for i in bad {
        eprintln!(
            "   {what} ray {i}: {:?}\n      reference {:?}\n      closest   {:?}\n      any-hit   {:?}",
            rays[i], reference[i], closest[i], any[i]
        );
    }
}

fn ms_since(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}
