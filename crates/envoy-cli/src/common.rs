//! What every command shares: thread pools, mesh loading, timing, progress bars.

use anyhow::{Context, Result, bail};
use envoy::TriangleMesh;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::Path;
use std::time::Instant;

/// `println!` for command output that ends the process quietly when stdout is closed (as by
/// `envoy ... | head`) instead of panicking.
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::common::write_stdout_line(format_args!($($arg)*))
    };
}
pub(crate) use outln;

/// Writes one line to stdout; exits with status 0 on a closed pipe, 1 on another write error.
pub fn write_stdout_line(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    if let Err(e) = writeln!(std::io::stdout().lock(), "{args}") {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("envoy: error: cannot write to stdout: {e}");
        std::process::exit(1);
    }
}

/// A rayon pool of exactly `threads` threads (all cores when `None`).
pub fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let n = match threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .context("could not start the thread pool")
}

/// Loads a mesh file (PLY or OBJ, optionally .gz/.zst), or a built-in one:
/// `builtin:demo`, `builtin:sphere` (1M triangles) or `builtin:sphere-small` (10k).
/// Loader warnings go to stderr.
pub fn load_mesh(spec: &str) -> Result<TriangleMesh<'static>> {
    if let Some(name) = spec.strip_prefix("builtin:") {
        return match name {
            "demo" => Ok(envoy::procedural::demo_scene(
                crate::commands::demo::DEFAULT_DETAIL,
            )),
            "sphere" => Ok(envoy::procedural::sphere(501, 1000)),
            "sphere-small" => Ok(envoy::procedural::sphere(51, 100)),
            _ => bail!("unknown built-in mesh '{name}' (available: demo, sphere, sphere-small)"),
        };
    }
    let path = Path::new(spec);
    let data = envoy_io::load_mesh(path)?;
    for w in &data.warnings {
        eprintln!("warning: {}: {w}", path.display());
    }
    let mesh = TriangleMesh::new(data.positions, data.indices)
        .with_context(|| format!("{}: invalid mesh", path.display()))?;
    let non_finite = mesh.summary().non_finite_triangles;
    if non_finite > 0 {
        eprintln!(
            "warning: {}: {non_finite} triangles have NaN or infinite coordinates; they are skipped (left out of the BVH, never hit)",
            path.display()
        );
    }
    Ok(mesh)
}

/// Runs `f` and returns its result with the elapsed milliseconds.
pub fn timed<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let start = Instant::now();
    let out = f();
    (out, start.elapsed().as_secs_f64() * 1e3)
}

/// The median of some samples (0 for none).
pub fn median(samples: &mut [f64]) -> f64 {
    if samples.is_empty() {
        return 0.0;
    }
    samples.sort_by(f64::total_cmp);
    let m = samples.len() / 2;
    if samples.len() % 2 == 1 {
        samples[m]
    } else {
        0.5 * (samples[m - 1] + samples[m])
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({eta})")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// Millions of items per second for `count` items in `ms` milliseconds.
pub fn millions_per_s(count: usize, ms: f64) -> f64 {
    if ms > 0.0 {
        count as f64 / ms / 1e3
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
    }

    #[test]
    fn zero_threads_is_an_error() {
        assert!(thread_pool(Some(0)).is_err());
        assert_eq!(thread_pool(Some(2)).unwrap().current_num_threads(), 2);
    }
}
