//! A stable-Rust mutation fuzzer for the PLY and OBJ loaders (for machines without nightly /
//! cargo-fuzz; the libFuzzer targets live in `fuzz/`).
//!
//! `cargo run --release -p envoy-io --example fuzz_loaders -- [ITERATIONS] [SEED]`
//!
//! Starts from generated meshes (every PLY format and several layouts), the files in
//! `fuzz/seeds/` and `crates/envoy-io/tests/regressions/`, and mutates them with a fixed-seed PRNG
//! (bit flips, interesting bytes, truncations, deletions, duplications, dictionary insertions,
//! number replacements, splices). Each input goes to both loaders; a panic or an inconsistent
//! result (an index out of range) saves the input as `fuzz-crash-N.bin` and exits with status 1.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::time::Instant;

use envoy_io::{MeshData, PlyFormat, load_obj_bytes, load_ply_bytes, write_ply_to};

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const DICT: &[&[u8]] = &[
    b"ply\n",
    b"format ascii 1.0\n",
    b"format binary_little_endian 1.0\n",
    b"format binary_big_endian 1.0\n",
    b"element vertex ",
    b"element face ",
    b"element ",
    b"property float x\n",
    b"property float y\n",
    b"property float z\n",
    b"property ",
    b"list ",
    b"vertex_indices",
    b"vertex_index",
    b"end_header\n",
    b"comment ",
    b"obj_info ",
    b"char ",
    b"uchar ",
    b"short ",
    b"ushort ",
    b"int ",
    b"uint ",
    b"float ",
    b"double ",
    b"int8 ",
    b"uint32 ",
    b"float64 ",
    b"\r\n",
    b"\n",
    b" ",
    b"\xff\xff\xff\xff",
    b"\x03",
    b"\x80\x00\x00\x00",
    b"v ",
    b"f ",
    b"vt ",
    b"vn ",
    b"/",
    b"//",
    b"-1",
    b"0",
    b"nan",
    b"inf",
    b"-",
    b"1e39",
    b"4294967295",
    b"18446744073709551615",
    b"2147483648",
    b"#",
    b"o ",
    b"g ",
];

const NUMBERS: &[&[u8]] = &[
    b"0",
    b"1",
    b"2",
    b"3",
    b"4",
    b"-1",
    b"255",
    b"256",
    b"65535",
    b"65536",
    b"2147483647",
    b"2147483648",
    b"4294967295",
    b"4294967296",
    b"9223372036854775807",
    b"18446744073709551615",
    b"99999999999999999999",
    b"-9223372036854775808",
    b"1.5",
    b"nan",
];

fn seeds() -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let positions: Vec<[f32; 3]> = (0..7)
        .map(|i| [i as f32, (i * i) as f32 * 0.5, -(i as f32)])
        .collect();
    let tris = vec![[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 0, 3]];
    for f in [
        PlyFormat::Ascii,
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
    ] {
        let mut v = Vec::new();
        write_ply_to(&mut v, &positions, &tris, f).expect("write");
        out.push(v);
    }
    let mut obj = String::from("o a\n");
    for p in &positions {
        obj.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
    }
    obj.push_str("vt 0 0\nvn 0 0 1\nf 1 2 3\nf 1/1 2/1 3/1 4/1\nf 1/1/1 2/1/1 3/1/1\nf 1//1 3//1 4//1\nf -4 -3 -2\n");
    out.push(obj.into_bytes());
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for dir in [
        "../../fuzz/seeds/ply",
        "../../fuzz/seeds/obj",
        "tests/regressions",
    ] {
        if let Ok(entries) = std::fs::read_dir(root.join(dir)) {
            for e in entries.flatten() {
                if let Ok(b) = std::fs::read(e.path())
                    && b.len() <= 1 << 16
                {
                    out.push(b);
                }
            }
        }
    }
    out
}

fn mutate(rng: &mut Rng, input: &mut Vec<u8>, pool: &[Vec<u8>]) {
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        let len = input.len();
        match rng.below(10) {
            0 if len > 0 => {
                let i = rng.below(len);
                input[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                input[i] = [0u8, 0xff, 0x7f, 0x80, 3, 4, b'\n', b' ', b'-', b'9'][rng.below(10)];
            }
            2 => input.truncate(rng.below(len + 1)),
            3 if len > 0 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(16)).min(len);
                input.drain(a..b);
            }
            4 if len > 0 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(32)).min(len);
                let chunk: Vec<u8> = input[a..b].to_vec();
                let at = rng.below(input.len() + 1);
                input.splice(at..at, chunk);
            }
            5 => {
                let tok = DICT[rng.below(DICT.len())];
                let at = rng.below(len + 1);
                input.splice(at..at, tok.iter().copied());
            }
            6 => {
                // Replace a run of digits with another number.
                let starts: Vec<usize> = (0..len)
                    .filter(|&i| {
                        input[i].is_ascii_digit() && (i == 0 || !input[i - 1].is_ascii_digit())
                    })
                    .collect();
                if !starts.is_empty() {
                    let s = starts[rng.below(starts.len())];
                    let e = (s..len)
                        .find(|&i| !input[i].is_ascii_digit())
                        .unwrap_or(len);
                    let num = NUMBERS[rng.below(NUMBERS.len())];
                    input.splice(s..e, num.iter().copied());
                }
            }
            7 => {
                // Splice: our head with another seed's tail.
                let other = &pool[rng.below(pool.len())];
                let cut = rng.below(len + 1);
                let ocut = rng.below(other.len() + 1);
                input.truncate(cut);
                input.extend_from_slice(&other[ocut..]);
            }
            8 if len >= 4 => {
                // Overwrite a 4-byte word with an interesting value.
                let i = rng.below(len - 3);
                let w: u32 = [
                    0,
                    1,
                    3,
                    u32::MAX,
                    0x8000_0000,
                    0x7fff_ffff,
                    0x7fc0_0000,
                    1 << 24,
                ][rng.below(8)];
                let bytes = if rng.below(2) == 0 {
                    w.to_le_bytes()
                } else {
                    w.to_be_bytes()
                };
                input[i..i + 4].copy_from_slice(&bytes);
            }
            _ => {
                if len > 0 {
                    let i = rng.below(len);
                    input.insert(i, rng.next() as u8);
                }
            }
        }
    }
}

fn check(mesh: &MeshData) -> bool {
    let n = mesh.positions.len() as u64;
    mesh.indices.iter().flatten().all(|&i| u64::from(i) < n)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let iters: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let seed: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(0x5EED);
    let pool = seeds();
    let mut rng = Rng(seed);
    // Quiet panics: we report them ourselves.
    std::panic::set_hook(Box::new(|_| {}));
    let start = Instant::now();
    let (mut ply_ok, mut obj_ok) = (0u64, 0u64);
    for it in 0..iters {
        let mut input = pool[rng.below(pool.len())].clone();
        mutate(&mut rng, &mut input, &pool);
        let result = catch_unwind(AssertUnwindSafe(|| {
            let p = load_ply_bytes(&input);
            let o = load_obj_bytes(&input);
            let bad = p.as_ref().is_ok_and(|m| !check(m)) || o.as_ref().is_ok_and(|m| !check(m));
            (p.is_ok(), o.is_ok(), bad)
        }));
        match result {
            Ok((p, o, false)) => {
                ply_ok += u64::from(p);
                obj_ok += u64::from(o);
            }
            other => {
                let name = format!("fuzz-crash-{it}.bin");
                std::fs::write(&name, &input).expect("write crash input");
                let why = if other.is_err() {
                    "panic"
                } else {
                    "index out of range in loaded mesh"
                };
                eprintln!("iteration {it}: {why}; input saved to {name}");
                std::process::exit(1);
            }
        }
        if (it + 1) % 1_000_000 == 0 {
            eprintln!(
                "{} iterations, {:.0} s",
                it + 1,
                start.elapsed().as_secs_f64()
            );
        }
    }
    println!(
        "{iters} iterations in {:.1} s, no panics ({ply_ok} loaded as PLY, {obj_ok} as OBJ)",
        start.elapsed().as_secs_f64()
    );
}
