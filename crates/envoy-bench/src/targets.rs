//! The open issues' targets, checked against the rows of one run.
//!
//! Each target compares two figures measured side by side in the same run (or one figure with a
//! fixed bar) and states whether the run meets it. A target is checked only for the meshes and
//! thread counts where the run has every peer it needs, so a report over a few peers lists only
//! what those peers can show. Trace targets are stated per (mesh, threads) by their worst ray
//! set, with every set's ratio beside it: a target is met where it holds on every set.

use crate::peers::Peer;
use crate::report::{Row, SetResult, mesh_list, thread_counts};
use envoy::Builder;
use std::fmt::Write as _;

/// How a measured ratio is held against its bar.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Bar {
    /// Met when the ratio is at least this.
    AtLeast(f64),
    /// Met when the ratio is at most this.
    AtMost(f64),
}

impl Bar {
    fn met(self, x: f64) -> bool {
        match self {
            Bar::AtLeast(b) => x >= b,
            Bar::AtMost(b) => x <= b,
        }
    }

    fn show(self) -> String {
        match self {
            Bar::AtLeast(b) => format!("≥ {b}"),
            Bar::AtMost(b) => format!("≤ {b}"),
        }
    }
}

/// One checked target.
#[derive(Clone, Debug, PartialEq)]
pub struct Check {
    /// The issue that sets it.
    pub issue: u32,
    /// What is compared, in words.
    pub what: String,
    /// Mesh name.
    pub mesh: String,
    /// Thread count ("1→2" style for speed-ups).
    pub threads: String,
    /// The ratio (or figure) held against the bar.
    pub value: f64,
    /// The bar, e.g. "≥ 2".
    pub bar: String,
    /// Whether the run meets it.
    pub met: bool,
    /// The figures behind the value.
    pub detail: String,
}

impl Check {
    /// A check of `value` against `bar`.
    fn new(
        issue: u32,
        what: impl Into<String>,
        (mesh, threads): (&str, impl ToString),
        value: f64,
        bar: Bar,
        detail: String,
    ) -> Self {
        Check {
            issue,
            what: what.into(),
            mesh: mesh.to_string(),
            threads: threads.to_string(),
            value,
            bar: bar.show(),
            met: bar.met(value),
            detail,
        }
    }
}

/// The row of `peer` for `mesh` at `threads`.
fn find<'a>(rows: &'a [Row], mesh: &str, threads: usize, peer: &str) -> Option<&'a Row> {
    rows.iter()
        .find(|r| r.mesh == mesh && r.threads == threads && r.peer == peer)
}

/// Meshes (in report order) and their thread counts (ascending).
fn cases(rows: &[Row]) -> Vec<(&str, usize)> {
    let mut out = Vec::new();
    for (mesh, _) in mesh_list(rows) {
        let of_mesh: Vec<&Row> = rows.iter().filter(|r| r.mesh == mesh).collect();
        out.extend(thread_counts(&of_mesh).into_iter().map(|t| (mesh, t)));
    }
    out
}

fn set<'a>(row: &'a Row, name: &str) -> Option<&'a SetResult> {
    row.sets
        .iter()
        .find(|s| s.set == name && !s.closest_ms.is_empty())
}

/// Per ray set of `ours`, the ratio of `rate(ours)` to the best `rate` of `theirs` (sets that
/// every row traced); `None` when no set is shared.
fn set_ratios(
    ours: &[&Row],
    theirs: &[&Row],
    sets: Option<&[&str]>,
    rate: fn(&SetResult) -> f64,
) -> Option<Vec<(String, f64)>> {
    let first = ours.first()?;
    let mut out = Vec::new();
    for s in &first.sets {
        if sets.is_some_and(|only| !only.contains(&s.set.as_str())) {
            continue;
        }
        let best = |rows: &[&Row]| {
            rows.iter()
                .map(|r| set(r, &s.set).map(rate))
                .collect::<Option<Vec<f64>>>()
                .map(|v| v.into_iter().fold(f64::NEG_INFINITY, f64::max))
        };
        if let (Some(a), Some(b)) = (best(ours), best(theirs))
            && b > 0.0
        {
            out.push((s.set.clone(), a / b));
        }
    }
    (!out.is_empty()).then_some(out)
}

/// A trace target: the worst set's ratio, with every set's in the detail.
fn trace_check(
    issue: u32,
    what: &str,
    (mesh, threads): (&str, usize),
    ratios: Vec<(String, f64)>,
    bar: Bar,
) -> Check {
    let (worst_set, worst) =
        ratios
            .iter()
            .cloned()
            .fold((String::new(), f64::INFINITY), |acc, (s, x)| {
                if x < acc.1 { (s, x) } else { acc }
            });
    let all = ratios
        .iter()
        .map(|(s, x)| format!("{s} {x:.2}×"))
        .collect::<Vec<_>>()
        .join(", ");
    // The worst set meets an `AtLeast` bar exactly when every set does.
    Check::new(
        issue,
        what,
        (mesh, threads),
        worst,
        bar,
        format!("worst: {worst_set}; {all}"),
    )
}

/// A build-speed target: `ours`' Mprims/s over `theirs'`.
fn build_check(issue: u32, what: &str, ours: &Row, theirs: &Row, bar: Bar) -> Check {
    let detail = format!(
        "{} {:.2} vs {} {:.2} Mprims/s",
        ours.peer,
        ours.mprims_per_s(),
        theirs.peer,
        theirs.mprims_per_s()
    );
    let x = ours.mprims_per_s() / theirs.mprims_per_s();
    Check::new(
        issue,
        what,
        (ours.mesh.as_str(), ours.threads),
        x,
        bar,
        detail,
    )
}

/// A one-thread build-rate target: `row`'s Mprims/s against a fixed bar.
fn rate_check(issue: u32, what: String, row: &Row, bar: f64) -> Check {
    let detail = format!("{:.1} ms", row.build_ms());
    let case = (row.mesh.as_str(), row.threads);
    Check::new(
        issue,
        what,
        case,
        row.mprims_per_s(),
        Bar::AtLeast(bar),
        detail,
    )
}

/// The peer a row's name stands for (the benchmark's own parser of peer names).
fn peer(r: &Row) -> Option<Peer> {
    Peer::parse_list(&r.peer).ok()?.into_iter().next()
}

/// Envoy traced one ray at a time: every layout, reinsertion and clusters; not packets.
fn is_envoy_single(r: &Row) -> bool {
    matches!(
        peer(r),
        Some(Peer::Envoy(..) | Peer::EnvoyReinsert(_) | Peer::EnvoyClustered(..))
    )
}

/// A tree over clusters built by the LBVH (`envoy-lbvh-<partition><K>`).
fn is_clustered_lbvh(r: &Row) -> bool {
    matches!(peer(r), Some(Peer::EnvoyClustered(Builder::Lbvh, ..)))
}

fn is_envoy_packets(r: &Row) -> bool {
    matches!(peer(r), Some(Peer::EnvoyPackets(_)))
}

/// Every target the run's rows can check.
pub fn checks(rows: &[Row]) -> Vec<Check> {
    let mut out = Vec::new();
    let closest = |s: &SetResult| s.closest_mrays();
    let any = |s: &SetResult| s.any_mrays();
    for (mesh, t) in cases(rows) {
        let get = |peer: &str| find(rows, mesh, t, peer);
        let case = (mesh, t);
        // Issue 4: the LBVH (and the Morton builder, its fast variant) at twice the speed of
        // Embree's Morton builder, and at 25 / 40 Mprims/s on one / two threads.
        for (ours, name) in [("envoy-lbvh", "LBVH"), ("envoy-morton", "Morton builder")] {
            let Some(a) = get(ours) else { continue };
            if let Some(b) = get("embree-low") {
                let what = format!("{name} build vs Embree LOW");
                out.push(build_check(4, &what, a, b, Bar::AtLeast(2.0)));
            }
            let bar = match t {
                1 => Some(25.0),
                2 => Some(40.0),
                _ => None,
            };
            if let Some(bar) = bar {
                out.push(rate_check(4, format!("{ours} build, Mprims/s"), a, bar));
            }
        }
        // Issue 8: binned and sbvh builds and traces against Embree MEDIUM and HIGH.
        for (ours, theirs, bar) in [
            ("envoy-binned", "embree-medium", 2.0),
            ("envoy-sbvh", "embree-high", 1.5),
        ] {
            if let (Some(a), Some(b)) = (get(ours), get(theirs)) {
                let what = format!("{ours} build vs {theirs}");
                out.push(build_check(8, &what, a, b, Bar::AtLeast(bar)));
                if let Some(r) = set_ratios(&[a], &[b], None, closest) {
                    let what = format!("{ours} closest-hit trace vs {theirs}");
                    out.push(trace_check(8, &what, case, r, Bar::AtLeast(1.0)));
                }
            }
        }
        if let (Some(a), Some(b)) = (get("envoy-trbvh"), get("envoy-binned"))
            && let (Some(x), Some(y)) = (a.sah_cost, b.sah_cost)
        {
            let detail = format!("{x:.2} vs {y:.2}");
            let what = "trbvh SAH cost vs binned's";
            out.push(Check::new(8, what, case, x / y, Bar::AtMost(1.05), detail));
        }
        if t == 1
            && let Some(a) = get("envoy-trbvh")
        {
            out.push(rate_check(8, "trbvh build, Mprims/s".into(), a, 10.0));
        }
        // Issue 5: a clustered LBVH tracing within 10% of the unclustered reference SAH tree
        // while building at 20 Mprims/s or more on one thread.
        if let Some(sah) = get("envoy-sah") {
            for r in rows
                .iter()
                .filter(|r| r.mesh == mesh && r.threads == t && is_clustered_lbvh(r))
            {
                if let Some(x) = set_ratios(&[r], &[sah], None, closest) {
                    let what = format!("{} closest-hit trace vs envoy-sah", r.peer);
                    out.push(trace_check(5, &what, case, x, Bar::AtLeast(0.9)));
                }
                if t == 1 {
                    let what = format!("{} build, Mprims/s", r.peer);
                    out.push(rate_check(5, what, r, 20.0));
                }
            }
        }
        // Issue 7: Envoy's best against Embree's best, single rays and packets.
        let embree: Vec<&Row> = ["embree-medium", "embree-high"]
            .iter()
            .filter_map(|p| get(p))
            .collect();
        let embree_p16: Vec<&Row> = ["embree-medium-p16", "embree-high-p16"]
            .iter()
            .filter_map(|p| get(p))
            .collect();
        let here = |keep: fn(&Row) -> bool| -> Vec<&Row> {
            rows.iter()
                .filter(|r| r.mesh == mesh && r.threads == t && keep(r))
                .collect()
        };
        let (singles, packets) = (here(is_envoy_single), here(is_envoy_packets));
        if !singles.is_empty() && !embree.is_empty() {
            if let Some(r) = set_ratios(&singles, &embree, None, closest) {
                let what = "best Envoy closest-hit vs best of Embree MEDIUM / HIGH";
                out.push(trace_check(7, what, case, r, Bar::AtLeast(1.25)));
            }
            if let Some(r) = set_ratios(&singles, &embree, Some(&["shadow"]), any) {
                let what = "best Envoy any-hit vs best Embree rtcOccluded1, shadow rays";
                out.push(trace_check(7, what, case, r, Bar::AtLeast(1.25)));
            }
        }
        if !packets.is_empty()
            && !embree_p16.is_empty()
            && let Some(r) = set_ratios(&packets, &embree_p16, Some(&["primary"]), closest)
        {
            let what = "best Envoy packets vs best Embree rtcIntersect16, primary";
            out.push(trace_check(7, what, case, r, Bar::AtLeast(1.25)));
        }
    }
    // Issue 4: the LBVH's (and the Morton builder's) speed-up from one thread to two.
    for ((mesh, _), (ours, what)) in mesh_list(rows).into_iter().flat_map(|m| {
        [
            (m, ("envoy-lbvh", "LBVH build speed-up")),
            (m, ("envoy-morton", "Morton builder build speed-up")),
        ]
    }) {
        if let (Some(a), Some(b)) = (find(rows, mesh, 1, ours), find(rows, mesh, 2, ours)) {
            let x = a.build_ms() / b.build_ms();
            let detail = format!("{:.1} → {:.1} ms", a.build_ms(), b.build_ms());
            out.push(Check::new(
                4,
                what,
                (mesh, "1→2"),
                x,
                Bar::AtLeast(1.8),
                detail,
            ));
        }
    }
    out.sort_by_key(|c| c.issue);
    out
}

/// The Markdown section listing [`checks`] (empty when the run checks none).
pub fn markdown(rows: &[Row]) -> String {
    let checks = checks(rows);
    if checks.is_empty() {
        return String::new();
    }
    let mut s = String::new();
    let met = checks.iter().filter(|c| c.met).count();
    let _ = writeln!(
        s,
        "\n## Issue targets\n\nThe open issues' targets that this run's peers can check \
         ({met} of {} met). Ratios are Envoy's figure over the peer's, both medians of this \
         run; trace targets give their worst ray set, and are met only where every set \
         meets them.\n",
        checks.len()
    );
    let _ = writeln!(
        s,
        "| issue | target | mesh | threads | value | bar | met | figures |\n|---:|---|---|---:|---:|---|---|---|"
    );
    for c in &checks {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.2} | {} | {} | {} |",
            c.issue,
            c.what,
            c.mesh,
            c.threads,
            c.value,
            c.bar,
            if c.met { "yes" } else { "no" },
            c.detail
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(peer: &str, threads: usize, build_ms: f64, sets: &[(&str, f64, f64)]) -> Row {
        Row {
            mesh: "m".into(),
            triangles: 1_000_000,
            peer: peer.into(),
            threads,
            build_ms: vec![build_ms],
            sets: sets
                .iter()
                .map(|&(name, closest_ms, any_ms)| SetResult {
                    set: name.into(),
                    rays: 1_000_000,
                    closest_ms: vec![closest_ms],
                    any_ms: vec![any_ms],
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        }
    }

    #[test]
    fn targets_compare_the_right_peers() {
        let sets = |c: f64, s: f64| [("primary", c, c), ("shadow", s, s)];
        let rows = vec![
            row("envoy-lbvh", 1, 40.0, &sets(100.0, 100.0)),
            row("embree-low", 1, 100.0, &sets(100.0, 100.0)),
            row("envoy-lbvh", 2, 25.0, &sets(50.0, 50.0)),
            row("envoy-binned", 1, 200.0, &sets(80.0, 120.0)),
            row("embree-medium", 1, 300.0, &sets(100.0, 100.0)),
            row("embree-high", 1, 900.0, &sets(90.0, 110.0)),
            row("envoy-binned-p16", 1, 200.0, &sets(50.0, 50.0)),
            row("embree-medium-p16", 1, 300.0, &sets(60.0, 60.0)),
            row("envoy-sah", 1, 1000.0, &sets(90.0, 100.0)),
            row("envoy-lbvh-morton64", 1, 200.0, &sets(95.0, 120.0)),
            row("envoy-morton", 1, 20.0, &sets(120.0, 120.0)),
        ];
        let c = checks(&rows);
        let get = |issue: u32, what: &str| {
            c.iter()
                .find(|c| c.issue == issue && c.what.starts_with(what))
                .unwrap_or_else(|| panic!("no {what} in {c:?}"))
        };
        // 25 vs 10 Mprims/s.
        let lbvh = get(4, "LBVH build vs");
        assert!((lbvh.value - 2.5).abs() < 1e-9 && lbvh.met);
        // 25 Mprims/s on one thread: just the bar; the Morton builder's 50, 5× Embree LOW.
        let rate = get(4, "envoy-lbvh build, Mprims/s");
        assert!((rate.value - 25.0).abs() < 1e-9 && rate.met);
        let morton = get(4, "Morton builder build vs");
        assert!((morton.value - 5.0).abs() < 1e-9 && morton.met);
        let rate = get(4, "envoy-morton build, Mprims/s");
        assert!((rate.value - 50.0).abs() < 1e-9 && rate.met);
        // 40 → 25 ms: 1.6×, below 1.8.
        let up = get(4, "LBVH build speed-up");
        assert!((up.value - 1.6).abs() < 1e-9 && !up.met && up.threads == "1→2");
        // 300 / 200 ms: 1.5× Embree MEDIUM's speed, short of 2.
        let binned = get(8, "envoy-binned build");
        assert!((binned.value - 1.5).abs() < 1e-9 && !binned.met);
        // Trace against MEDIUM: primary 100/80 = 1.25, shadow 100/120 = 0.83 (the worst).
        let trace = get(8, "envoy-binned closest-hit");
        assert!((trace.value - 100.0 / 120.0).abs() < 1e-9 && !trace.met);
        assert!(
            trace.detail.starts_with("worst: shadow"),
            "{}",
            trace.detail
        );
        // Best Envoy single ray (lbvh 100 ms, binned 80 ms on primary) against the better of
        // MEDIUM (100) and HIGH (90): 90/80. The packet rows are not single rays.
        let best = get(7, "best Envoy closest-hit");
        let primary = 90.0 / 80.0;
        assert!(
            best.detail.contains(&format!("primary {primary:.2}×")),
            "{}",
            best.detail
        );
        // Shadow any-hit: best Envoy 100 ms against HIGH's 110... MEDIUM's 100 is faster.
        let shadow = get(7, "best Envoy any-hit");
        assert!((shadow.value - 1.0).abs() < 1e-9 && !shadow.met);
        // Packets on primary rays only: 60 / 50 = 1.2.
        let p = get(7, "best Envoy packets");
        assert!((p.value - 1.2).abs() < 1e-9 && !p.met);
        assert!(!p.detail.contains("shadow"));
        // Clusters: 90/95 and 100/120 of the SAH tree's rate (0.83, below 0.9); 5 Mprims/s.
        let trace = get(5, "envoy-lbvh-morton64 closest-hit");
        assert!((trace.value - 100.0 / 120.0).abs() < 1e-9 && !trace.met);
        let build = get(5, "envoy-lbvh-morton64 build");
        assert!((build.value - 5.0).abs() < 1e-9 && !build.met);
        // No sbvh or trbvh rows: no such targets.
        assert!(
            c.iter()
                .all(|c| !c.what.contains("sbvh") && !c.what.contains("trbvh"))
        );
        let md = markdown(&rows);
        assert!(
            md.contains("## Issue targets")
                && md.contains("| 4 | LBVH build vs Embree LOW | m | 1 | 2.50 | ≥ 2 | yes |"),
            "{md}"
        );
        assert!(markdown(&rows[1..2]).is_empty());
    }
}
