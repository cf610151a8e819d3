//! Ray–triangle kernel throughput: triangle tests per second on one core, for every kernel ×
//! pack width × available ISA, plus the plain scalar loops they are compared with, and ray
//! packets (N rays × 1 triangle, `packet-pluecker`).
//!
//! Time is this thread's CPU time (`CLOCK_THREAD_CPUTIME_ID` where available, wall time
//! elsewhere), so other processes sharing the machine inflate it less than wall-clock time.
//!
//! Two data sets: `l1` (64 triangles, resident in L1, tested by 4096 rays) and `stream`
//! (1M triangles, ~36 MB of vertices, tested by 4 rays per iteration). Criterion's
//! "elem/s" is triangle tests per second.
//!
//! ```text
//! cargo bench -p envoy --bench triangle_kernels -- --warm-up-time 1 --measurement-time 3
//! ```

#![allow(missing_docs)]

use criterion::measurement::{Measurement, ValueFormatter};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use envoy::intersect::{
    MollerTrumbore, PackDispatch, PackKernel, PacketHits, Pluecker, RayPacket, TrianglePack,
    Watertight, WatertightRay, build_packs, intersect_moller_trumbore, intersect_packet_pluecker,
    intersect_packs, intersect_pluecker,
};
use envoy::{Ray, Vec3};
use envoy_math::{AvailableIsa, F32x8, Float};
use std::hint::black_box;

/// Thread CPU time in nanoseconds.
struct CpuTime;

fn now_ns() -> u64 {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable `timespec`; the clock id is a constant.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
        if rc == 0 {
            return ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64;
        }
    }
    use std::sync::OnceLock;
    static START: OnceLock<std::time::Instant> = OnceLock::new();
    START
        .get_or_init(std::time::Instant::now)
        .elapsed()
        .as_nanos() as u64
}

impl Measurement for CpuTime {
    type Intermediate = u64;
    type Value = u64;
    fn start(&self) -> u64 {
        now_ns()
    }
    fn end(&self, i: u64) -> u64 {
        now_ns() - i
    }
    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }
    fn zero(&self) -> u64 {
        0
    }
    fn to_f64(&self, v: &u64) -> f64 {
        *v as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &CpuTimeFormatter
    }
}

struct CpuTimeFormatter;

impl ValueFormatter for CpuTimeFormatter {
    fn scale_values(&self, typical: f64, values: &mut [f64]) -> &'static str {
        let (f, unit) = if typical < 1e3 {
            (1.0, "ns")
        } else if typical < 1e6 {
            (1e-3, "µs")
        } else if typical < 1e9 {
            (1e-6, "ms")
        } else {
            (1e-9, "s")
        };
        values.iter_mut().for_each(|v| *v *= f);
        unit
    }
    fn scale_throughputs(&self, _typical: f64, t: &Throughput, values: &mut [f64]) -> &'static str {
        let n = match t {
            Throughput::Elements(n) | Throughput::Bytes(n) | Throughput::BytesDecimal(n) => {
                *n as f64
            }
            _ => 1.0,
        };
        // Elements per CPU-second, in units of 10^9.
        values.iter_mut().for_each(|v| *v = n / *v);
        "G tests/s"
    }
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

/// A small xorshift generator: deterministic data without a dependency.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn vec(&mut self) -> Vec3 {
        Vec3::new(self.next_f32(), self.next_f32(), self.next_f32())
    }
}

/// Random triangles of edge ~0.2 in the unit cube.
fn triangles(n: usize, rng: &mut Rng) -> Vec<[Vec3; 3]> {
    (0..n)
        .map(|_| {
            let c = rng.vec();
            let off = |r: &mut Rng| (r.vec() - Vec3::splat(0.5)) * 0.2;
            [c + off(rng), c + off(rng), c + off(rng)]
        })
        .collect()
}

/// Rays from outside the cube towards random points inside it.
fn rays(n: usize, rng: &mut Rng) -> Vec<(Vec3, Vec3)> {
    (0..n)
        .map(|_| {
            let o = (rng.vec() - Vec3::splat(0.5)) * 4.0 + Vec3::splat(0.5);
            (o, rng.vec() - o)
        })
        .collect()
}

fn bench_set(c: &mut Criterion<CpuTime>, name: &str, tris: &[[Vec3; 3]], rays: &[(Vec3, Vec3)]) {
    let mut g = c.benchmark_group(name);
    g.throughput(Throughput::Elements((tris.len() * rays.len()) as u64));

    // Plain scalar loops over `[[Vec3; 3]]`, the baselines.
    g.bench_function("scalar-loop/moller-trumbore", |b| {
        b.iter(|| {
            let mut sum = 0.0f32;
            for &(o, d) in rays {
                let mut tmax = f32::INFINITY;
                for tri in tris {
                    if let Some(h) = intersect_moller_trumbore(o, d, 0.0, tmax, tri) {
                        tmax = h.t;
                    }
                }
                sum += tmax;
            }
            black_box(sum)
        })
    });
    g.bench_function("scalar-loop/pluecker", |b| {
        b.iter(|| {
            let mut sum = 0.0f32;
            for &(o, d) in rays {
                let mut tmax = f32::INFINITY;
                for tri in tris {
                    if let Some(h) = intersect_pluecker(o, d, 0.0, tmax, tri) {
                        tmax = h.t;
                    }
                }
                sum += tmax;
            }
            black_box(sum)
        })
    });
    g.bench_function("scalar-loop/watertight", |b| {
        b.iter(|| {
            let mut sum = 0.0f32;
            for &(o, d) in rays {
                let wr = WatertightRay::new(&Ray::new(o, d));
                let mut tmax = f32::INFINITY;
                for tri in tris {
                    if let Some(h) = wr.intersect(tri, 0.0, tmax) {
                        tmax = h.t;
                    }
                }
                sum += tmax;
            }
            black_box(sum)
        })
    });

    fn packs<K: PackKernel, const N: usize>(
        g: &mut criterion::BenchmarkGroup<'_, CpuTime>,
        tris: &[[Vec3; 3]],
        rays: &[(Vec3, Vec3)],
    ) where
        TrianglePack<N>: PackDispatch,
    {
        let packs: Vec<TrianglePack<N>> = build_packs(tris);
        for isa in AvailableIsa::all() {
            let id = BenchmarkId::new(format!("{}/x{N}", K::NAME), isa);
            g.bench_function(id, |b| {
                b.iter(|| {
                    let mut sum = 0.0f32;
                    for &(o, d) in rays {
                        let h = intersect_packs::<K, _>(isa, o, d, 0.0, f32::INFINITY, &packs);
                        sum += h.map_or(0.0, |h| h.t);
                    }
                    black_box(sum)
                })
            });
        }
    }
    packs::<Pluecker, 1>(&mut g, tris, rays);
    packs::<Pluecker, 4>(&mut g, tris, rays);
    packs::<Pluecker, 8>(&mut g, tris, rays);
    packs::<Pluecker, 16>(&mut g, tris, rays);
    packs::<MollerTrumbore, 1>(&mut g, tris, rays);
    packs::<MollerTrumbore, 4>(&mut g, tris, rays);
    packs::<MollerTrumbore, 8>(&mut g, tris, rays);
    packs::<MollerTrumbore, 16>(&mut g, tris, rays);
    packs::<Watertight, 1>(&mut g, tris, rays);
    packs::<Watertight, 4>(&mut g, tris, rays);
    packs::<Watertight, 8>(&mut g, tris, rays);
    packs::<Watertight, 16>(&mut g, tris, rays);
    packets(&mut g, tris, rays);
    g.finish();
}

/// N rays × 1 triangle: each ray packet tested against every triangle (Plücker), per ISA.
fn packets(
    g: &mut criterion::BenchmarkGroup<'_, CpuTime>,
    tris: &[[Vec3; 3]],
    rays: &[(Vec3, Vec3)],
) {
    let rays: Vec<Ray> = rays.iter().map(|&(o, d)| Ray::new(o, d)).collect();
    /// Closest hits of `rays` in packets of `C`, returning a checksum.
    #[inline(always)]
    fn run<C: Float>(rays: &[Ray], tris: &[[Vec3; 3]]) -> f32 {
        let lanes = C::WIDTH;
        let mut sum = 0.0;
        for chunk in rays.chunks(lanes) {
            let mut p = RayPacket::<C>::new(chunk);
            let mut h = PacketHits::<C>::default();
            for (k, tri) in tris.iter().enumerate() {
                intersect_packet_pluecker(&mut p, &mut h, tri, k as u32);
            }
            sum += p
                .tmax
                .to_array()
                .as_ref()
                .iter()
                .filter(|t| t.is_finite())
                .sum::<f32>();
        }
        sum
    }
    g.bench_function("packet-pluecker/x8/scalar", |b| {
        b.iter(|| black_box(run::<F32x8>(&rays, tris)))
    });
    #[cfg(target_arch = "x86_64")]
    {
        use envoy_math::x86::{F32x8Avx, F32x16Avx512, has_avx2, has_avx512};
        /// # Safety
        /// The CPU must support AVX2 and FMA.
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(rays: &[Ray], tris: &[[Vec3; 3]]) -> f32 {
            run::<F32x8Avx>(rays, tris)
        }
        /// # Safety
        /// The CPU must support AVX-512 F/BW/DQ/VL, AVX2 and FMA.
        #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
        unsafe fn avx512(rays: &[Ray], tris: &[[Vec3; 3]]) -> f32 {
            run::<F32x16Avx512>(rays, tris)
        }
        if has_avx2() {
            g.bench_function("packet-pluecker/x8/avx2", |b| {
                // SAFETY: AVX2 and FMA were detected just above.
                b.iter(|| black_box(unsafe { avx2(&rays, tris) }))
            });
        }
        if has_avx512() {
            g.bench_function("packet-pluecker/x16/avx512", |b| {
                // SAFETY: AVX-512 F/BW/DQ/VL, AVX2 and FMA were detected just above.
                b.iter(|| black_box(unsafe { avx512(&rays, tris) }))
            });
        }
    }
}

fn kernels(c: &mut Criterion<CpuTime>) {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let l1_tris = triangles(64, &mut rng);
    let l1_rays = rays(4096, &mut rng);
    bench_set(c, "l1", &l1_tris, &l1_rays);

    let stream_tris = triangles(1 << 20, &mut rng);
    let stream_rays = rays(4, &mut rng);
    bench_set(c, "stream", &stream_tris, &stream_rays);
}

criterion_group! {
    name = benches;
    config = Criterion::default().with_measurement(CpuTime);
    targets = kernels
}
criterion_main!(benches);
