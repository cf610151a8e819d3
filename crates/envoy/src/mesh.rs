//! [`TriangleMesh`]: indexed triangles, owned or borrowed from the caller without copying.

use envoy_math::{Aabb, Vec3};
use std::borrow::Cow;

/// Why a mesh was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MeshError {
    /// A triangle names a vertex that does not exist.
    #[error("triangle {triangle} has vertex index {index}, out of range ({vertices} vertices)")]
    IndexOutOfRange {
        /// The triangle's index.
        triangle: usize,
        /// The offending vertex index.
        index: u32,
        /// How many vertices the mesh has.
        vertices: usize,
    },
    /// More triangles than a `u32` primitive id can name.
    #[error("{triangles} triangles is more than the 2^32 - 1 that a primitive id can name")]
    TooManyTriangles {
        /// How many triangles were given.
        triangles: usize,
    },
}

/// An indexed triangle mesh: vertex positions and, per triangle, three vertex indices.
///
/// Both arrays are [`Cow`]s, so a mesh either owns its data ([`TriangleMesh::new`]) or borrows
/// the caller's slices with no copy ([`TriangleMesh::from_slices`]). Indices are checked once at
/// construction, so every later access is in range.
///
/// Vertices that are NaN or infinite are accepted here; triangles that use them have no finite
/// bounds, and the BVH builders leave them out (see [`MeshSummary::non_finite_triangles`]), so
/// rays never hit them. Zero-area triangles are kept; rays never hit them either.
#[derive(Clone, Debug)]
pub struct TriangleMesh<'a> {
    positions: Cow<'a, [[f32; 3]]>,
    indices: Cow<'a, [[u32; 3]]>,
}

/// What [`TriangleMesh::summary`] counts: the facts `envoy info` prints.
#[derive(Clone, Debug, PartialEq)]
pub struct MeshSummary {
    /// Number of triangles.
    pub triangles: usize,
    /// Number of vertices.
    pub vertices: usize,
    /// Bounds of the finite vertices that triangles use (empty for an empty mesh).
    pub bounds: Aabb,
    /// Triangles whose area is exactly zero (collinear or repeated vertices).
    pub zero_area_triangles: usize,
    /// Triangles with a NaN or infinite vertex (left out of every BVH).
    pub non_finite_triangles: usize,
    /// Vertices no triangle uses.
    pub unreferenced_vertices: usize,
}

impl TriangleMesh<'static> {
    /// A mesh that owns its arrays; fails if an index is out of range.
    pub fn new(positions: Vec<[f32; 3]>, indices: Vec<[u32; 3]>) -> Result<Self, MeshError> {
        Self::from_cows(Cow::Owned(positions), Cow::Owned(indices))
    }
}

impl<'a> TriangleMesh<'a> {
    /// A mesh over the caller's slices, without copying; fails if an index is out of range.
    pub fn from_slices(
        positions: &'a [[f32; 3]],
        indices: &'a [[u32; 3]],
    ) -> Result<Self, MeshError> {
        Self::from_cows(Cow::Borrowed(positions), Cow::Borrowed(indices))
    }

    fn from_cows(
        positions: Cow<'a, [[f32; 3]]>,
        indices: Cow<'a, [[u32; 3]]>,
    ) -> Result<Self, MeshError> {
        if indices.len() >= u32::MAX as usize {
            return Err(MeshError::TooManyTriangles {
                triangles: indices.len(),
            });
        }
        let vertices = positions.len();
        for (triangle, tri) in indices.iter().enumerate() {
            if let Some(&index) = tri.iter().find(|&&i| i as usize >= vertices) {
                return Err(MeshError::IndexOutOfRange {
                    triangle,
                    index,
                    vertices,
                });
            }
        }
        Ok(Self { positions, indices })
    }

    /// The empty mesh.
    pub fn empty() -> TriangleMesh<'static> {
        TriangleMesh {
            positions: Cow::Owned(Vec::new()),
            indices: Cow::Owned(Vec::new()),
        }
    }

    /// Number of triangles.
    #[inline]
    pub fn triangle_count(&self) -> usize {
        self.indices.len()
    }

    /// Number of vertices.
    #[inline]
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// True when the mesh has no triangles.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// The vertex positions.
    #[inline]
    pub fn positions(&self) -> &[[f32; 3]] {
        &self.positions
    }

    /// The triangles' vertex indices.
    #[inline]
    pub fn indices(&self) -> &[[u32; 3]] {
        &self.indices
    }

    /// The three corners of triangle `i`. Panics if `i >= triangle_count()`.
    #[inline(always)]
    pub fn triangle(&self, i: usize) -> [Vec3; 3] {
        let [a, b, c] = self.indices[i];
        // Indices were range-checked at construction.
        [
            Vec3::from_array(self.positions[a as usize]),
            Vec3::from_array(self.positions[b as usize]),
            Vec3::from_array(self.positions[c as usize]),
        ]
    }

    /// Iterates over every triangle's corners, in index order.
    pub fn triangles(&self) -> impl ExactSizeIterator<Item = [Vec3; 3]> + '_ {
        (0..self.triangle_count()).map(move |i| self.triangle(i))
    }

    /// The bounding box of triangle `i`; [`Aabb::EMPTY`] when a vertex is NaN or infinite (box
    /// arithmetic would silently drop a NaN coordinate), so builders leave the triangle out.
    #[inline]
    pub fn triangle_bounds(&self, i: usize) -> Aabb {
        let [a, b, c] = self.triangle(i);
        if a.is_finite() && b.is_finite() && c.is_finite() {
            Aabb::from_point(a).grow_point(b).grow_point(c)
        } else {
            Aabb::EMPTY
        }
    }

    /// True when triangle `i` can be hit: all corners finite and a non-zero area (computed from
    /// the stored corners, exactly as [`MeshSummary::zero_area_triangles`] counts). Builders and
    /// the brute-force oracle leave the others out, so collinear corners are never reported as a
    /// hit through rounding.
    #[inline]
    pub fn is_hittable(&self, i: usize) -> bool {
        let [a, b, c] = self.triangle(i);
        a.is_finite() && b.is_finite() && c.is_finite() && (b - a).cross(c - a) != Vec3::ZERO
    }

    /// The bounding box of triangle `i` when it can be hit ([`TriangleMesh::is_hittable`]),
    /// else [`Aabb::EMPTY`]: what builders are given. The same as testing `is_hittable` and
    /// taking [`TriangleMesh::triangle_bounds`] (equal boxes), from one load of the corners
    /// (measured 1.5× as fast on the 1M-triangle sphere: the two calls each gathered them).
    #[inline]
    pub fn hittable_bounds(&self, i: usize) -> Aabb {
        let [a, b, c] = self.triangle(i);
        if a.is_finite() && b.is_finite() && c.is_finite() && (b - a).cross(c - a) != Vec3::ZERO {
            // Finite corners: plain compare-and-select min/max (measured ~10% faster).
            Aabb::from_point(a)
                .grow_point_finite(b)
                .grow_point_finite(c)
        } else {
            Aabb::EMPTY
        }
    }

    /// The mesh with its data copied into owned arrays.
    pub fn into_owned(self) -> TriangleMesh<'static> {
        TriangleMesh {
            positions: Cow::Owned(self.positions.into_owned()),
            indices: Cow::Owned(self.indices.into_owned()),
        }
    }

    /// Counts triangles, vertices, bounds, zero-area, non-finite and unreferenced entries.
    pub fn summary(&self) -> MeshSummary {
        let mut used = vec![false; self.vertex_count()];
        let mut bounds = Aabb::EMPTY;
        let mut zero_area = 0;
        let mut non_finite = 0;
        for (tri, corners) in self.indices.iter().zip(self.triangles()) {
            for &i in tri {
                used[i as usize] = true;
            }
            if !corners.iter().all(|p| p.is_finite()) {
                non_finite += 1;
                continue;
            }
            for &p in &corners {
                bounds = bounds.grow_point(p);
            }
            let [a, b, c] = corners;
            if (b - a).cross(c - a) == Vec3::ZERO {
                zero_area += 1;
            }
        }
        MeshSummary {
            triangles: self.triangle_count(),
            vertices: self.vertex_count(),
            bounds,
            zero_area_triangles: zero_area,
            non_finite_triangles: non_finite,
            unreferenced_vertices: used.iter().filter(|&&u| !u).count(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_index_is_refused() {
        let err = TriangleMesh::new(vec![[0.0; 3]; 3], vec![[0, 1, 3]]).unwrap_err();
        assert_eq!(
            err,
            MeshError::IndexOutOfRange {
                triangle: 0,
                index: 3,
                vertices: 3
            }
        );
        assert!(err.to_string().contains("out of range"));
    }

    #[test]
    fn hittable_bounds_is_is_hittable_then_triangle_bounds() {
        let nan = f32::NAN;
        let p = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [2.0, 0.0, 0.0],
            [nan, 0.0, 0.0],
            [f32::INFINITY, 0.0, 0.0],
        ];
        let i = [[0, 1, 2], [0, 1, 3], [0, 1, 4], [0, 2, 5], [2, 1, 0]];
        let mesh = TriangleMesh::from_slices(&p, &i).unwrap();
        for t in 0..mesh.triangle_count() {
            let expected = if mesh.is_hittable(t) {
                mesh.triangle_bounds(t)
            } else {
                Aabb::EMPTY
            };
            assert_eq!(mesh.hittable_bounds(t), expected, "triangle {t}");
        }
    }

    #[test]
    fn borrowed_mesh_does_not_copy() {
        let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [9.0; 3]];
        let i = [[0, 1, 2], [0, 0, 1]];
        let mesh = TriangleMesh::from_slices(&p, &i).unwrap();
        assert!(core::ptr::eq(mesh.positions().as_ptr(), p.as_ptr()));
        let s = mesh.summary();
        assert_eq!(s.triangles, 2);
        assert_eq!(s.zero_area_triangles, 1);
        assert_eq!(s.unreferenced_vertices, 1);
        assert_eq!(s.bounds.max, Vec3::new(1.0, 1.0, 0.0));
    }

    #[test]
    fn non_finite_triangles_are_counted() {
        let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [f32::NAN, 1.0, 0.0]];
        let mesh = TriangleMesh::from_slices(&p, &[[0, 1, 2]]).unwrap();
        assert_eq!(mesh.summary().non_finite_triangles, 1);
    }
}
