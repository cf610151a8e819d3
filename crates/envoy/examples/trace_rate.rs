//! Single-thread trace rate on a mesh:
//! `cargo run --release -p envoy --example trace_rate -- [BUILDER] [REPS] [single|packets|any|any-packets] [RAY KIND]`.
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
    let mode = std::env::args().nth(3).unwrap_or_else(|| "single".into());
    let only = std::env::args().nth(4);
    let mesh = envoy::procedural::sphere(501, 1000);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| {
        let bvh = TriangleBvh::build(&mesh, &BuildOptions::with_builder(builder));
        for kind in RayKind::ALL {
            if only.as_ref().is_some_and(|o| *o != kind.to_string()) {
                continue;
            }
            let rays = generate_rays(kind, &bvh.bounds(), 1_000_000, 7);
            let mut hits = vec![Hit::MISS; rays.len()];
            let mut ms: Vec<f64> = (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    match mode.as_str() {
                        "packets" => bvh.intersect_packets(&rays, &mut hits),
                        "any" => bvh.intersect_any_batch(&rays, &mut hits),
                        "any-packets" => bvh.intersect_any_packets(&rays, &mut hits),
                        _ => bvh.intersect_batch(&rays, &mut hits),
                    }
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
