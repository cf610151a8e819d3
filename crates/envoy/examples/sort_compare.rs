//! Envoy's parallel LSD radix sort against rayon's `par_sort_unstable` on what the LBVH sorts:
//! packed `code << 32 | id` keys with random 30-bit codes, interleaved, medians of 7:
//! `cargo run --release -p envoy --example sort_compare -- THREADS [N]`.
//! (The keys are distinct, so the unstable sort gives the same order as the stable one.)
use envoy::build::radix_sort::radix_sort_keys;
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
    let keys: Vec<u64> = (0..n as u64)
        .map(|i| ((rng.next_u32() >> 2) as u64) << 32 | i)
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let (mut radix, mut rayon_ms) = (Vec::new(), Vec::new());
    let mut tmp = Vec::new();
    let mut k = keys.clone();
    pool.install(|| {
        for _ in 0..7 {
            k.copy_from_slice(&keys);
            let t = Instant::now();
            radix_sort_keys(&mut k, &mut tmp, 32, 62);
            radix.push(t.elapsed().as_secs_f64() * 1e3);
            let sorted = k.clone();

            k.copy_from_slice(&keys);
            let t = Instant::now();
            k.par_sort_unstable();
            rayon_ms.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(k, sorted);
        }
    });
    radix.sort_by(f64::total_cmp);
    rayon_ms.sort_by(f64::total_cmp);
    println!(
        "{n} keys, {threads} threads: radix {:.2} ms, rayon par_sort_unstable {:.2} ms (medians of 7)",
        radix[3], rayon_ms[3]
    );
}
