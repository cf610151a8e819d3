//! `envoy info MESH [--json]`.

use crate::common::load_mesh;
use crate::common::outln;
use anyhow::Result;

/// Arguments of `envoy info`.
#[derive(clap::Args)]
pub struct Args {
    /// Mesh file (.ply, .obj, optionally .gz/.zst) or builtin:NAME.
    pub mesh: String,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs `envoy info`.
pub fn run(a: &Args) -> Result<()> {
    let mesh = load_mesh(&a.mesh)?;
    let s = mesh.summary();
    let (min, max) = if s.bounds.is_valid() {
        (s.bounds.min.to_array(), s.bounds.max.to_array())
    } else {
        ([0.0; 3], [0.0; 3])
    };
    if a.json {
        let v = serde_json::json!({
            "mesh": a.mesh,
            "triangles": s.triangles,
            "vertices": s.vertices,
            "bounds_min": min,
            "bounds_max": max,
            "zero_area_triangles": s.zero_area_triangles,
            "non_finite_triangles": s.non_finite_triangles,
            "unreferenced_vertices": s.unreferenced_vertices,
        });
        outln!("{v}");
    } else {
        outln!("mesh                   {}", a.mesh);
        outln!("triangles              {}", s.triangles);
        outln!("vertices               {}", s.vertices);
        outln!("bounds min             {:?}", min);
        outln!("bounds max             {:?}", max);
        outln!("zero-area triangles    {}", s.zero_area_triangles);
        outln!("non-finite triangles   {}", s.non_finite_triangles);
        outln!("unreferenced vertices  {}", s.unreferenced_vertices);
    }
    Ok(())
}
