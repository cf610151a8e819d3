//! `envoy rays --mesh MESH --kind primary|incoherent|center --count N --seed S --out FILE`.

use crate::common::load_mesh;
use anyhow::Result;
use envoy::rays::{RayKind, generate_rays};
use std::path::PathBuf;

/// Arguments of `envoy rays`.
#[derive(clap::Args)]
pub struct Args {
    /// Mesh whose bounds place the rays (file or builtin:NAME).
    #[arg(long)]
    pub mesh: String,
    /// Which standard set: primary, incoherent or center.
    #[arg(long, value_parser = |s: &str| s.parse::<RayKind>())]
    pub kind: RayKind,
    /// Number of rays.
    #[arg(long, default_value_t = 1_000_000)]
    pub count: usize,
    /// Random seed (the same seed gives the same rays).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output ray file: 32-byte little-endian records (ox oy oz dx dy dz tmin tmax), no header.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `envoy rays`.
pub fn run(a: &Args) -> Result<()> {
    let mesh = load_mesh(&a.mesh)?;
    let rays = generate_rays(a.kind, &mesh.summary().bounds, a.count, a.seed);
    envoy_io::write_records(&a.out, &rays)?;
    eprintln!(
        "wrote {} {} rays to {}",
        rays.len(),
        a.kind,
        a.out.display()
    );
    Ok(())
}
