//! Envoy's parallel LSD radix sort against rayon's `par_sort_unstable` on (30-bit Morton code,
//! id) pairs, interleaved, medians of 7: `cargo run --release -p envoy --example sort_compare -- THREADS [N]`.
use envoy::build::radix_sort::radix_sort_pairs_with;
use envoy::rays::Pcg32;
use rayon::prelude::*;
use std::time::Instant;

fn main() {
    let threads: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let n: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let mut rng = Pcg32::new(1);
    let keys: Vec<u64> = (0..n).map(|_| (rng.next_u32() >> 2) as u64).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let (mut radix, mut rayon_ms) = (Vec::new(), Vec::new());
    let (mut kt, mut vt) = (Vec::new(), Vec::new());
    pool.install(|| {
        for _ in 0..7 {
            let mut k = keys.clone();
            let mut v: Vec<u32> = (0..n as u32).collect();
            let t = Instant::now();
            radix_sort_pairs_with(&mut k, &mut v, 30, &mut kt, &mut vt);
            radix.push(t.elapsed().as_secs_f64() * 1e3);

            let mut pairs: Vec<(u64, u32)> = keys.iter().copied().zip(0..n as u32).collect();
            let t = Instant::now();
            pairs.par_sort_unstable_by_key(|p| p.0);
            rayon_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    });
    radix.sort_by(f64::total_cmp);
    rayon_ms.sort_by(f64::total_cmp);
    println!(
        "{n} pairs, {threads} threads: radix {:.2} ms, rayon par_sort_unstable {:.2} ms (medians of 7)",
        radix[3], rayon_ms[3]
    );
}
