//! Meshes made in code: the built-in demo scene and the closed, tessellated spheres that tests
//! and benchmarks use (the seed's 1M-triangle sphere is `sphere(501, 1000)`).

use crate::TriangleMesh;
use envoy_math::Vec3;
use std::f32::consts::PI;

/// Accumulates positions and triangles from several shapes into one mesh.
#[derive(Clone, Debug, Default)]
pub struct MeshBuilder {
    /// Vertex positions so far.
    pub positions: Vec<[f32; 3]>,
    /// Triangles so far.
    pub indices: Vec<[u32; 3]>,
}

impl MeshBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends a vertex and returns its index.
    pub fn vertex(&mut self, p: Vec3) -> u32 {
        self.positions.push(p.to_array());
        (self.positions.len() - 1) as u32
    }

    /// Appends a triangle over existing vertices.
    pub fn triangle(&mut self, a: u32, b: u32, c: u32) {
        self.indices.push([a, b, c]);
    }

    /// Appends a grid of `(rows + 1) × (cols + 1)` vertices from `f(s, t)` (`s`, `t` in `[0, 1]`),
    /// two triangles per cell. With `wrap_cols` the last column reuses the first, so the surface
    /// closes around (a sphere's or torus's seam shares vertices: no cracks).
    fn grid(
        &mut self,
        rows: u32,
        cols: u32,
        wrap_cols: bool,
        wrap_rows: bool,
        f: impl Fn(f32, f32) -> Vec3,
    ) {
        let base = self.positions.len() as u32;
        let (vr, vc) = (
            if wrap_rows { rows } else { rows + 1 },
            if wrap_cols { cols } else { cols + 1 },
        );
        for r in 0..vr {
            for c in 0..vc {
                self.vertex(f(r as f32 / rows as f32, c as f32 / cols as f32));
            }
        }
        let at = |r: u32, c: u32| base + (r % vr) * vc + (c % vc);
        for r in 0..rows {
            for c in 0..cols {
                let (a, b, cc, d) = (at(r, c), at(r, c + 1), at(r + 1, c + 1), at(r + 1, c));
                self.triangle(a, b, cc);
                self.triangle(a, cc, d);
            }
        }
    }

    /// Appends a closed UV sphere with `rings` latitude bands (≥ 2) and `segments` longitude
    /// steps (≥ 3): `2·segments·(rings − 1)` triangles, one vertex at each pole.
    pub fn sphere(&mut self, center: Vec3, radius: f32, rings: u32, segments: u32) {
        let (rings, segments) = (rings.max(2), segments.max(3));
        let point = |ring: u32, seg: u32| {
            let theta = PI * ring as f32 / rings as f32;
            let phi = 2.0 * PI * (seg % segments) as f32 / segments as f32;
            center
                + Vec3::new(
                    theta.sin() * phi.cos(),
                    theta.cos(),
                    theta.sin() * phi.sin(),
                ) * radius
        };
        let north = self.vertex(point(0, 0));
        let base = self.positions.len() as u32;
        for ring in 1..rings {
            for seg in 0..segments {
                self.vertex(point(ring, seg));
            }
        }
        let south = self.vertex(point(rings, 0));
        let at = |ring: u32, seg: u32| base + (ring - 1) * segments + seg % segments;
        for seg in 0..segments {
            self.triangle(north, at(1, seg + 1), at(1, seg));
            self.triangle(south, at(rings - 1, seg), at(rings - 1, seg + 1));
        }
        for ring in 1..rings - 1 {
            for seg in 0..segments {
                let (a, b) = (at(ring, seg), at(ring, seg + 1));
                let (c, d) = (at(ring + 1, seg + 1), at(ring + 1, seg));
                self.triangle(a, b, c);
                self.triangle(a, c, d);
            }
        }
    }

    /// Appends a closed torus around the y axis: `2·major·minor` triangles.
    pub fn torus(
        &mut self,
        center: Vec3,
        major_radius: f32,
        minor_radius: f32,
        major: u32,
        minor: u32,
    ) {
        self.grid(major.max(3), minor.max(3), true, true, |s, t| {
            let (u, v) = (2.0 * PI * s, 2.0 * PI * t);
            let ring = major_radius + minor_radius * v.cos();
            center + Vec3::new(ring * u.cos(), minor_radius * v.sin(), ring * u.sin())
        });
    }

    /// Appends a gently rippled square ground of side `size` in the xz plane at height `y`,
    /// `2·cells²` triangles.
    pub fn ground(&mut self, y: f32, size: f32, cells: u32) {
        self.grid(cells.max(1), cells.max(1), false, false, |s, t| {
            let (x, z) = ((s - 0.5) * size, (t - 0.5) * size);
            let ripple = 0.02 * size * ((x * 6.0 / size).sin() * (z * 5.0 / size).cos());
            Vec3::new(x, y + ripple, z)
        });
    }

    /// The finished mesh.
    pub fn build(self) -> TriangleMesh<'static> {
        TriangleMesh::new(self.positions, self.indices)
            .expect("procedural shapes only index their own vertices")
    }
}

/// A closed UV sphere of radius 1 at the origin: `2·segments·(rings − 1)` triangles.
pub fn sphere(rings: u32, segments: u32) -> TriangleMesh<'static> {
    let mut b = MeshBuilder::new();
    b.sphere(Vec3::ZERO, 1.0, rings, segments);
    b.build()
}

/// The built-in demo scene: a rippled ground, a large sphere, a torus and a ring of small
/// spheres; about `10·detail²` triangles (`detail = 100` gives about 100k, 200 about 400k).
pub fn demo_scene(detail: u32) -> TriangleMesh<'static> {
    let d = detail.max(4);
    let mut b = MeshBuilder::new();
    b.ground(0.0, 10.0, d);
    b.sphere(Vec3::new(-1.2, 1.5, 0.0), 1.5, d, 2 * d);
    b.torus(Vec3::new(2.0, 0.6, 0.8), 1.2, 0.45, 2 * d, d / 2);
    for i in 0..8 {
        let a = i as f32 / 8.0 * 2.0 * PI;
        let c = Vec3::new(4.2 * a.cos(), 0.45, 4.2 * a.sin() - 0.5);
        b.sphere(c, 0.4, d / 4, d / 2);
    }
    b.build()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Closed: every undirected edge is used by exactly two triangles.
    fn assert_closed(m: &TriangleMesh<'_>) {
        let mut edges = std::collections::HashMap::new();
        for t in m.indices() {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
        }
        assert!(edges.values().all(|&c| c == 2));
    }

    #[test]
    fn sphere_counts_and_closure() {
        let m = sphere(501, 1000);
        assert_eq!(m.triangle_count(), 1_000_000);
        let m = sphere(8, 12);
        assert_eq!(m.triangle_count(), 2 * 12 * 7);
        assert_closed(&m);
        let s = m.summary();
        assert_eq!(s.zero_area_triangles, 0);
        assert_eq!(s.unreferenced_vertices, 0);
    }

    #[test]
    fn torus_is_closed() {
        let mut b = MeshBuilder::new();
        b.torus(Vec3::ZERO, 2.0, 0.5, 16, 8);
        let m = b.build();
        assert_eq!(m.triangle_count(), 2 * 16 * 8);
        assert_closed(&m);
    }

    #[test]
    fn demo_scene_is_valid() {
        let m = demo_scene(40);
        assert!(m.triangle_count() > 5000);
        assert_eq!(m.summary().non_finite_triangles, 0);
    }
}
