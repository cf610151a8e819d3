//! Times the LBVH phases on the 1M-triangle sphere: `cargo run --release -p envoy --example build_phases -- THREADS`.
use envoy::build::{BuildOptions, BuildScratch, Builder, build_lbvh_timed};
use envoy::bvh::Bvh2;
use envoy::{Aabb, TriangleBvh};
use std::time::Instant;

fn main() {
    let threads: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let mesh = envoy::procedural::sphere(501, 1000);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let opts = BuildOptions::with_builder(Builder::Lbvh);
    pool.install(|| {
        let mut scratch = BuildScratch::default();
        let mut out = Bvh2::empty();
        let mut full = TriangleBvh::build(&mesh, &opts);
        for _ in 0..5 {
            let t = Instant::now();
            let boxes: Vec<Aabb> = (0..mesh.triangle_count()).map(|i| mesh.triangle_bounds(i)).collect();
            let boxes_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let p = build_lbvh_timed(&boxes, &opts, &mut scratch, &mut out);
            let total = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            full.rebuild(&mesh);
            let full_ms = t.elapsed().as_secs_f64() * 1e3;
            println!(
                "boxes {boxes_ms:.1} | lbvh {total:.1} = morton {:.1} sort {:.1} tree {:.1} bounds {:.1} emit {:.1} | TriangleBvh::rebuild {full_ms:.1} ms ({} nodes)",
                p.morton_ms, p.sort_ms, p.tree_ms, p.bounds_ms, p.collapse_ms, out.nodes.len().max(full.bvh().nodes.len())
            );
        }
    });
}
