//! Loads each mesh file given on the command line and prints how long it took.
//!
//! `cargo run --release -p envoy-io --example load_time -- FILE [FILE...] [--repeat N]`

use std::path::Path;
use std::time::Instant;

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut repeat = 1usize;
    if let Some(i) = args.iter().position(|a| a == "--repeat") {
        repeat = args.get(i + 1).and_then(|n| n.parse().ok()).unwrap_or(1);
        args.drain(i..(i + 2).min(args.len()));
    }
    if args.is_empty() {
        eprintln!("usage: load_time FILE [FILE...] [--repeat N]");
        std::process::exit(2);
    }
    let mut failed = false;
    for file in &args {
        let mut best = f64::INFINITY;
        for _ in 0..repeat.max(1) {
            let t = Instant::now();
            match envoy_io::load_mesh(Path::new(file)) {
                Ok(mesh) => {
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    best = best.min(ms);
                    if repeat <= 1 || ms <= best {
                        println!(
                            "{file}: {ms:.1} ms, {} vertices, {} triangles, {} non-finite, warnings: {:?}",
                            mesh.positions.len(),
                            mesh.indices.len(),
                            mesh.non_finite_vertices,
                            mesh.warnings
                        );
                    }
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    failed = true;
                    break;
                }
            }
        }
        if repeat > 1 {
            println!("{file}: best of {repeat}: {best:.1} ms");
        }
    }
    if failed {
        std::process::exit(1);
    }
}
