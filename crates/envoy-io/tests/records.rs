//! Record file tests.

use std::path::PathBuf;

use envoy_io::{IoError, read_records, write_records};

fn tmp(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("envoy-io-records");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
struct Ray {
    origin: [f32; 3],
    tmin: f32,
    dir: [f32; 3],
    tmax: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
struct Hit {
    t: f32,
    u: f32,
    v: f32,
    prim: u32,
}

#[test]
fn round_trip_rays_and_hits() {
    assert_eq!(size_of::<Ray>(), 32);
    assert_eq!(size_of::<Hit>(), 16);
    let rays: Vec<Ray> = (0..1000)
        .map(|i| {
            let f = i as f32;
            Ray {
                origin: [f, -f, 0.5 * f],
                tmin: 0.0,
                dir: [1.0, 0.0, f.sin()],
                tmax: f32::INFINITY,
            }
        })
        .collect();
    let p = tmp("rays.bin");
    write_records(&p, &rays).unwrap();
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 32_000);
    assert_eq!(read_records::<Ray>(&p).unwrap(), rays);

    let hits = vec![
        Hit {
            t: 1.0,
            u: 0.25,
            v: 0.5,
            prim: 7,
        },
        Hit {
            t: f32::INFINITY,
            u: 0.0,
            v: 0.0,
            prim: u32::MAX,
        },
    ];
    let p = tmp("hits.bin");
    write_records(&p, &hits).unwrap();
    assert_eq!(read_records::<Hit>(&p).unwrap(), hits);
    // Little-endian on disk.
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[..4], &1.0f32.to_le_bytes());
    assert_eq!(&bytes[12..16], &7u32.to_le_bytes());
}

#[test]
fn empty_file_is_zero_records() {
    let p = tmp("empty.bin");
    write_records::<Hit>(&p, &[]).unwrap();
    assert!(read_records::<Hit>(&p).unwrap().is_empty());
}

#[test]
fn length_not_a_multiple_is_an_error() {
    let p = tmp("rays_bad.bin");
    std::fs::write(&p, [0u8; 100]).unwrap();
    let e = read_records::<Ray>(&p).unwrap_err();
    assert!(matches!(
        e,
        IoError::RecordLength {
            len: 100,
            record_size: 32,
            ..
        }
    ));
    let msg = e.to_string();
    assert!(
        msg.ends_with("rays_bad.bin: length 100 is not a multiple of the 32-byte record size"),
        "{msg}"
    );
}

#[test]
fn missing_file_names_the_path() {
    let p = tmp("does_not_exist.bin");
    let msg = read_records::<Hit>(&p).unwrap_err().to_string();
    assert!(msg.contains("does_not_exist.bin"), "{msg}");
}

#[test]
fn zero_sized_record_type_is_an_error() {
    let p = tmp("zst.bin");
    assert!(matches!(
        write_records::<()>(&p, &[(), ()]),
        Err(IoError::UnsupportedRecord { .. })
    ));
    std::fs::write(&p, [0u8; 4]).unwrap();
    assert!(matches!(
        read_records::<()>(&p),
        Err(IoError::UnsupportedRecord { .. })
    ));
}
