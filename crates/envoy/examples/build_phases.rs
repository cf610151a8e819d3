//! Times the LBVH phases on the 1M-triangle sphere, warm (reused memory), and prints medians:
//! `cargo run --release -p envoy --example build_phases -- THREADS [REPS] [cold|bits63|karras]`.
//!
//! "lbvh" is the tree build from triangle boxes (`build_lbvh_timed`: validity check, Morton
//! keys, sort, radix tree, bottom-up pass, emission); "rebuild" is the whole
//! `TriangleBvh::rebuild` from the mesh (triangle boxes and the leaf-ordered triangle copy
//! included; with the binary layout, so that it does not include collapsing to a wide tree).
//! With `cold`, every LBVH build also gets fresh buffers; with `bits63`, 63-bit Morton codes;
//! with `karras`, Karras's radix tree and bottom-up pass instead of the top-down pass.
use envoy::build::{BuildOptions, BuildScratch, Builder, LbvhTree, MortonBits, build_lbvh_timed};
use envoy::bvh::{Bvh2, Layout};
use envoy::{Aabb, TriangleBvh};
use std::time::Instant;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut args = std::env::args().skip(1);
    let threads: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(1);
    let reps: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(7);
    let mode = args.next().unwrap_or_default();
    let cold = mode == "cold";
    let rings: u32 = std::env::var("RINGS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(500);
    let mesh = envoy::procedural::sphere(rings + 1, 2 * rings);
    let n = mesh.triangle_count() as f64;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let opts = BuildOptions {
        layout: Layout::Bvh2,
        morton_bits: if mode == "bits63" {
            MortonBits::Bits63
        } else {
            MortonBits::Bits30
        },
        lbvh_tree: if mode == "karras" {
            LbvhTree::Karras
        } else {
            LbvhTree::TopDown
        },
        ..BuildOptions::with_builder(Builder::Lbvh)
    };
    pool.install(|| {
        let boxes: Vec<Aabb> = (0..mesh.triangle_count())
            .map(|i| mesh.triangle_bounds(i))
            .collect();
        let mut scratch = BuildScratch::default();
        let mut out = Bvh2::empty();
        let mut full = TriangleBvh::build(&mesh, &opts);
        build_lbvh_timed(&boxes, &opts, &mut scratch, &mut out);
        let mut cols: [Vec<f64>; 7] = Default::default();
        for _ in 0..reps {
            if cold {
                scratch = BuildScratch::default();
                out = Bvh2::empty();
            }
            let t = Instant::now();
            let p = build_lbvh_timed(&boxes, &opts, &mut scratch, &mut out);
            let total = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            full.rebuild(&mesh);
            let full_ms = t.elapsed().as_secs_f64() * 1e3;
            let row = [
                total,
                p.morton_ms,
                p.sort_ms,
                p.tree_ms,
                p.bounds_ms,
                p.collapse_ms,
                full_ms,
            ];
            for (c, v) in cols.iter_mut().zip(row) {
                c.push(v);
            }
        }
        let m: Vec<f64> = cols.iter_mut().map(|c| median(c)).collect();
        println!(
            "{threads} thr{}{}: lbvh {:.1} ms ({:.1} Mprims/s) = morton {:.1} sort {:.1} tree {:.1} bounds {:.1} emit {:.1} | rebuild {:.1} ms ({:.1} Mprims/s) | {} nodes, SAH {:.3} [medians of {reps}]",
            if cold { " cold" } else { "" },
            if mode == "bits63" { " 63-bit" } else { "" },
            m[0],
            n / m[0] / 1e3,
            m[1],
            m[2],
            m[3],
            m[4],
            m[5],
            m[6],
            n / m[6] / 1e3,
            out.nodes.len(),
            out.sah_cost(opts.sah),
        );
        assert_eq!(out.nodes, full.bvh().nodes);
    });
}
