//! Single-thread trace rate on a mesh: `cargo run --release -p envoy --example trace_rate -- [sah|lbvh] [REPS]`.
//! Prints the best and median of REPS runs per ray set (a quick check between changes; the
//! benchmark crate is the real measurement).
use envoy::rays::{RayKind, generate_rays};
use envoy::{BuildOptions, Hit, TriangleBvh};
use std::time::Instant;

fn main() {
    let builder = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "sah".into())
        .parse()
        .unwrap();
    let reps: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let mesh = envoy::procedural::sphere(501, 1000);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| {
        let bvh = TriangleBvh::build(&mesh, &BuildOptions::with_builder(builder));
        for kind in RayKind::ALL {
            let rays = generate_rays(kind, &bvh.bounds(), 1_000_000, 7);
            let mut hits = vec![Hit::MISS; rays.len()];
            let mut ms: Vec<f64> = (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    bvh.intersect_batch(&rays, &mut hits);
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            ms.sort_by(f64::total_cmp);
            println!(
                "{kind:<11} best {:.2} Mrays/s, median {:.2} Mrays/s",
                1e3 / ms[0],
                1e3 / ms[reps / 2]
            );
        }
    });
}
