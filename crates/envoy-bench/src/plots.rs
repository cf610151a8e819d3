//! SVG plots of a run, drawn from the same [`Row`]s as the Markdown and CSV reports.
//!
//! Per mesh, beside the report: `<stem>-<mesh>-build.svg` (build throughput against threads,
//! one line per peer), `-trace.svg` (closest-hit and any-hit Mrays/s per ray set and peer, one
//! row of panels per thread count), `-work.svg` (nodes and triangle tests per ray, where the
//! peer exposes them) and `-pareto.svg` (median build time against the geometric mean of the
//! closest-hit rates, one point per peer at the largest thread count, the Pareto front
//! joined).
//!
//! plotters is used with only its SVG backend and no font features: text is written as SVG
//! `<text>` and laid out by the viewer, so no system fonts or font libraries are needed.

use crate::report::{Row, SetResult, Work, median, slug};
use anyhow::{Context as _, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Size of every plot, in SVG pixels.
const SIZE: (u32, u32) = (1200, 800);

/// Writes every plot for `rows` into `dir`, named `<stem>-<mesh>-<kind>.svg`; returns the
/// paths written.
pub fn write_all(dir: &Path, stem: &str, rows: &[Row]) -> Result<Vec<PathBuf>> {
    let peers = peer_order(rows);
    let mut written = Vec::new();
    for mesh in meshes(rows) {
        let mesh_rows: Vec<&Row> = rows.iter().filter(|r| r.mesh == mesh).collect();
        let base = format!("{stem}-{}", slug(&mesh));
        let kinds: [(&str, PlotFn); 4] = [
            ("build", build_plot),
            ("trace", trace_plot),
            ("work", work_plot),
            ("pareto", pareto_plot),
        ];
        for (kind, plot) in kinds {
            let path = dir.join(format!("{base}-{kind}.svg"));
            let done = {
                let root = SVGBackend::new(&path, SIZE).into_drawing_area();
                root.fill(&WHITE).map_err(plot_error)?;
                let done = plot(&root, &mesh, &mesh_rows, &peers).map_err(plot_error)?;
                root.present()
                    .map_err(plot_error)
                    .with_context(|| format!("writing {}", path.display()))?;
                done
            };
            if done {
                written.push(path);
            } else {
                // Nothing to show (e.g. no peer exposes work counters): leave no empty file.
                let _ = std::fs::remove_file(&path);
            }
        }
    }
    Ok(written)
}

/// A plot: draws into the area; `Ok(false)` when there was nothing to draw.
type PlotFn = fn(&Area<'_>, &str, &[&Row], &[String]) -> DrawResult<bool>;
type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
type DrawResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn plot_error(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing a plot: {e}")
}

/// Meshes in report order.
fn meshes(rows: &[Row]) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for r in rows {
        if !v.contains(&r.mesh) {
            v.push(r.mesh.clone());
        }
    }
    v
}

/// Peers in report order over the whole run, so a peer has the same colour in every plot.
fn peer_order(rows: &[Row]) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for r in rows {
        if !v.contains(&r.peer) {
            v.push(r.peer.clone());
        }
    }
    v
}

fn colour(peers: &[String], peer: &str) -> RGBColor {
    let i = peers.iter().position(|p| p == peer).unwrap_or(0);
    let c = Palette99::pick(i).to_rgba();
    RGBColor(c.0, c.1, c.2)
}

fn style(size: u32) -> TextStyle<'static> {
    ("sans-serif", size).into_font().into()
}

/// Splits off a legend column on the right and draws the peers' colours there.
fn with_legend<'a>(root: &Area<'a>, peers: &[&str], all: &[String]) -> DrawResult<Area<'a>> {
    let (chart, legend) = root.split_horizontally(SIZE.0 - 230);
    for (i, p) in peers.iter().enumerate() {
        let y = 40 + 22 * i as i32;
        let c = colour(all, p);
        legend.draw(&Rectangle::new([(8, y - 7), (22, y + 7)], c.filled()))?;
        legend.draw(&Text::new(p.to_string(), (30, y - 8), style(14)))?;
    }
    Ok(chart)
}

/// Peers of `rows` in report order.
fn peers_of<'a>(rows: &[&'a Row]) -> Vec<&'a str> {
    let mut v: Vec<&str> = Vec::new();
    for r in rows {
        if !v.contains(&r.peer.as_str()) {
            v.push(&r.peer);
        }
    }
    v
}

fn threads_of(rows: &[&Row]) -> Vec<usize> {
    let mut v: Vec<usize> = rows.iter().map(|r| r.threads).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Build Mprims/s against thread count, a line per peer.
fn build_plot(root: &Area<'_>, mesh: &str, rows: &[&Row], all: &[String]) -> DrawResult<bool> {
    let peers = peers_of(rows);
    let threads = threads_of(rows);
    let y_max = rows
        .iter()
        .map(|r| r.mprims_per_s())
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    if rows.is_empty() || y_max <= 0.0 {
        return Ok(false);
    }
    let area = with_legend(root, &peers, all)?;
    let t_min = *threads.first().unwrap_or(&1) as f64;
    let t_max = *threads.last().unwrap_or(&1) as f64;
    let mut chart = ChartBuilder::on(&area)
        .caption(format!("{mesh}: build throughput vs threads"), style(22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((t_min - 0.5)..(t_max + 0.5), 0.0..y_max * 1.1)?;
    chart
        .configure_mesh()
        .x_desc("threads")
        .y_desc("Mprims/s (median build)")
        .x_labels(threads.len().clamp(2, 16))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .label_style(style(14))
        .draw()?;
    for p in peers {
        let c = colour(all, p);
        let pts: Vec<(f64, f64)> = threads
            .iter()
            .filter_map(|&t| {
                rows.iter()
                    .find(|r| r.peer == p && r.threads == t)
                    .map(|r| (t as f64, r.mprims_per_s()))
            })
            .collect();
        chart.draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?;
        chart.draw_series(pts.iter().map(|&xy| Circle::new(xy, 4, c.filled())))?;
    }
    Ok(true)
}

/// Grouped bars: one group per ray set, one bar per peer; `value` picks the figure (`None`
/// draws no bar).
fn grouped_bars(
    area: &Area<'_>,
    title: &str,
    y_desc: &str,
    rows: &[&Row],
    all: &[String],
    value: &dyn Fn(&SetResult) -> Option<f64>,
) -> DrawResult<bool> {
    let Some(first) = rows.first() else {
        return Ok(false);
    };
    let sets: Vec<String> = first.sets.iter().map(|x| x.set.clone()).collect();
    let bars: Vec<(&Row, Vec<Option<f64>>)> = rows
        .iter()
        .map(|r| (*r, r.sets.iter().map(value).collect()))
        .filter(|(_, v): &(&Row, Vec<Option<f64>>)| v.iter().any(|x| x.is_some()))
        .collect();
    let y_max = bars
        .iter()
        .flat_map(|(_, v)| v.iter().flatten())
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    if bars.is_empty() || sets.is_empty() {
        return Ok(false);
    }
    let y_max = if y_max > 0.0 { y_max * 1.1 } else { 1.0 };
    let mut chart = ChartBuilder::on(area)
        .caption(title, style(18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(65)
        .build_cartesian_2d(0.0..sets.len() as f64, 0.0..y_max)?;
    let names = sets.clone();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(sets.len() * 2 + 1)
        .x_label_formatter(&move |x| {
            // Group i spans [i, i + 1): label its middle only.
            let i = x.floor();
            if (x - i - 0.5).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(y_desc)
        .label_style(style(13))
        .draw()?;
    let n = bars.len() as f64;
    let width = 0.8 / n;
    for (k, (row, values)) in bars.iter().enumerate() {
        let c = colour(all, &row.peer);
        for (i, v) in values.iter().enumerate() {
            if let Some(v) = v.filter(|v| v.is_finite()) {
                let x0 = i as f64 + 0.1 + k as f64 * width;
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x0, 0.0), (x0 + width * 0.9, v)],
                    c.filled(),
                )))?;
            }
        }
    }
    Ok(true)
}

/// Closest-hit and any-hit Mrays/s per ray set and peer; a row of two panels per thread count.
fn trace_plot(root: &Area<'_>, mesh: &str, rows: &[&Row], all: &[String]) -> DrawResult<bool> {
    let peers = peers_of(rows);
    let threads = threads_of(rows);
    if rows.is_empty() {
        return Ok(false);
    }
    let area = with_legend(root, &peers, all)?;
    let panels = area.split_evenly((threads.len(), 2));
    for (ti, &t) in threads.iter().enumerate() {
        let at: Vec<&Row> = rows.iter().copied().filter(|r| r.threads == t).collect();
        grouped_bars(
            &panels[2 * ti],
            &format!("{mesh}, {t} thread(s): closest-hit"),
            "Mrays/s",
            &at,
            all,
            &|x| Some(x.closest_mrays()),
        )?;
        grouped_bars(
            &panels[2 * ti + 1],
            &format!("{mesh}, {t} thread(s): any-hit"),
            "Mrays/s",
            &at,
            all,
            &|x| Some(x.any_mrays()),
        )?;
    }
    Ok(true)
}

/// Nodes and triangle tests per ray (first thread count: the counts do not depend on it).
fn work_plot(root: &Area<'_>, mesh: &str, rows: &[&Row], all: &[String]) -> DrawResult<bool> {
    let Some(&t) = threads_of(rows).first() else {
        return Ok(false);
    };
    let at: Vec<&Row> = rows
        .iter()
        .copied()
        .filter(|r| r.threads == t && r.sets.iter().any(|x| x.closest_work.is_some()))
        .collect();
    if at.is_empty() {
        return Ok(false);
    }
    let area = with_legend(root, &peers_of(&at), all)?;
    let panels = area.split_evenly((2, 2));
    let panel = |i: usize, what: &str, f: &dyn Fn(&SetResult) -> Option<Work>, nodes: bool| {
        grouped_bars(
            &panels[i],
            &format!("{mesh}: {what}"),
            "per ray",
            &at,
            all,
            &|x| {
                f(x).and_then(|w| {
                    if nodes {
                        w.nodes_per_ray()
                    } else {
                        Some(w.tris_per_ray())
                    }
                })
            },
        )
    };
    panel(0, "nodes, closest-hit", &|x| x.closest_work, true)?;
    panel(1, "nodes, any-hit", &|x| x.any_work, true)?;
    panel(2, "triangle tests, closest-hit", &|x| x.closest_work, false)?;
    panel(3, "triangle tests, any-hit", &|x| x.any_work, false)?;
    Ok(true)
}

/// The geometric mean of a row's closest-hit Mrays/s over its ray sets (0 if any is 0).
fn mean_closest_mrays(r: &Row) -> f64 {
    let v: Vec<f64> = r.sets.iter().map(|x| x.closest_mrays()).collect();
    if v.is_empty() || v.iter().any(|&x| x.is_nan() || x <= 0.0) {
        return 0.0;
    }
    (v.iter().map(|x| x.ln()).sum::<f64>() / v.len() as f64).exp()
}

/// Indices of the rows on the Pareto front of (low build time, high trace rate), by build time.
fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| {
        points[a]
            .0
            .total_cmp(&points[b].0)
            .then(points[b].1.total_cmp(&points[a].1))
    });
    let mut front = Vec::new();
    let mut best = f64::NEG_INFINITY;
    for i in order {
        if points[i].1 > best {
            best = points[i].1;
            front.push(i);
        }
    }
    front
}

/// Median build ms (log scale) against mean closest-hit Mrays/s, a point per peer, at the
/// run's largest thread count.
fn pareto_plot(root: &Area<'_>, mesh: &str, rows: &[&Row], all: &[String]) -> DrawResult<bool> {
    let Some(&t) = threads_of(rows).last() else {
        return Ok(false);
    };
    let pts: Vec<(&Row, (f64, f64))> = rows
        .iter()
        .filter(|r| r.threads == t)
        .map(|r| (*r, (median(&r.build_ms), mean_closest_mrays(r))))
        .filter(|(_, (b, m))| *b > 0.0 && b.is_finite() && m.is_finite())
        .collect();
    if pts.is_empty() {
        return Ok(false);
    }
    let area = with_legend(root, &peers_of(rows), all)?;
    let b_min = pts.iter().map(|p| p.1.0).fold(f64::INFINITY, f64::min);
    let b_max = pts.iter().map(|p| p.1.0).fold(0.0, f64::max);
    let m_max = pts.iter().map(|p| p.1.1).fold(0.0, f64::max);
    let m_max = if m_max > 0.0 { m_max * 1.15 } else { 1.0 };
    let mut chart = ChartBuilder::on(&area)
        .caption(
            format!("{mesh}, {t} thread(s): build time vs trace rate (up and left is better)"),
            style(22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((b_min / 1.5..b_max * 1.5).log_scale(), 0.0..m_max)?;
    chart
        .configure_mesh()
        .x_desc("median build time, ms (log scale)")
        .y_desc("closest-hit Mrays/s, geometric mean over ray sets")
        .light_line_style(TRANSPARENT)
        .label_style(style(14))
        .draw()?;
    let xy: Vec<(f64, f64)> = pts.iter().map(|p| p.1).collect();
    let front: Vec<(f64, f64)> = pareto_front(&xy).into_iter().map(|i| xy[i]).collect();
    chart.draw_series(LineSeries::new(front, BLACK.mix(0.4).stroke_width(1)))?;
    for (r, p) in &pts {
        let c = colour(all, &r.peer);
        chart.draw_series(std::iter::once(Circle::new(*p, 6, c.filled())))?;
        chart.draw_series(std::iter::once(Text::new(r.peer.clone(), *p, style(12))))?;
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(peer: &str, threads: usize, build_ms: f64, closest_ms: f64) -> Row {
        Row {
            mesh: "m".into(),
            triangles: 1000,
            peer: peer.into(),
            threads,
            build_ms: vec![build_ms],
            sets: ["primary", "shadow"]
                .iter()
                .map(|s| SetResult {
                    set: s.to_string(),
                    rays: 1000,
                    closest_ms: vec![closest_ms],
                    any_ms: vec![closest_ms / 2.0],
                    closest_work: Some(Work {
                        rays: 1000,
                        nodes: (peer != "b").then_some(20_000),
                        tris: 5000,
                    }),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        }
    }

    #[test]
    fn front_keeps_the_undominated_points() {
        let pts = [(1.0, 1.0), (2.0, 3.0), (3.0, 2.0), (0.5, 0.5), (4.0, 4.0)];
        assert_eq!(pareto_front(&pts), vec![3, 0, 1, 4]);
    }

    #[test]
    fn writes_svg_plots() {
        let rows = vec![
            row("a", 1, 10.0, 5.0),
            row("b", 1, 5.0, 8.0),
            row("a", 2, 6.0, 2.5),
            row("b", 2, 3.0, 4.0),
        ];
        let dir = std::env::temp_dir().join(format!("envoy-bench-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let written = write_all(&dir, "t", &rows).unwrap();
        assert_eq!(written.len(), 4);
        for p in &written {
            let s = std::fs::read_to_string(p).unwrap();
            assert!(
                s.starts_with("<svg") && s.contains("</svg>"),
                "{}",
                p.display()
            );
        }
        // The Pareto plot labels its points (plotters writes each text on its own line).
        let pareto = std::fs::read_to_string(&written[3]).unwrap();
        assert_eq!(pareto.lines().filter(|l| l.trim() == "b").count(), 2); // legend + point
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
