"""Smooth vertex normals for the training scenes, differentiable and finite on degenerate meshes.

The shading model interpolates smooth vertex normals, and the normals
depend on the vertex positions, so their derivative is part of every
shading gradient. Mitsuba recomputes them itself when the positions change
(`Mesh::recompute_vertex_normals`, Thuermer-Wuethrich angle weighting), but
its JIT version differentiates through unguarded normalisations. Measured
with Mitsuba 3.9.1 / drjit 1.5 on the built-in animal: moving a vertex
exactly onto another vertex of one of its faces (a zero-length edge) gave
one of the two a NaN position gradient through the normals in 14 of 72
such cases, while the normals came out finite (that vertex gets Mitsuba's
fallback normal (1, 0, 0)) and so did the image and the loss.

`smooth_vertex_normals` is the same weighting written in drjit with every
normalisation guarded on both sides of a `select` (the guarded branch never
divides by zero, so no NaN or Inf partial derivative exists to leak into the
backward pass). A face contributes to a vertex only where its normal and the
two edges at that corner have a nonzero length; on meshes without such
faces it computes Mitsuba's normals and derivatives. The scenes write the
result into `vertex_normals` together with the positions: Mitsuba keeps
normals that are written with the positions instead of recomputing them.
"""

from __future__ import annotations

from ponymitsuba.backend import mitsuba

#: Squared lengths at or below this count as zero (edge or normal of a collapsed face).
DEGENERATE_SQUARED_LENGTH = 1e-30
#: The normal of a vertex with no face of nonzero area around it (Mitsuba's fallback).
FALLBACK_NORMAL = (1.0, 0.0, 0.0)


def _guarded_normalize(v):
    """(v / |v|, |v|^2 > DEGENERATE_SQUARED_LENGTH), 0 where the length is zero; finite derivatives everywhere."""
    import drjit as dr

    length_sqr = dr.squared_norm(v)
    valid = length_sqr > DEGENERATE_SQUARED_LENGTH
    # The division sees 1 where the vector is degenerate: no Inf partial exists on the unselected side.
    inverse = dr.rsqrt(dr.select(valid, length_sqr, 1.0))
    return dr.select(valid, v * inverse, 0.0), valid


def smooth_vertex_normals(positions, faces, vertex_count: int):
    """Angle-weighted unit vertex normals as a flat (3 V) `mi.Float`, differentiable w.r.t. `positions`.

    positions: flat (3 V) `mi.Float` (x0, y0, z0, x1, ...), usually tracking gradients;
    faces: `mi.Vector3u` of F triangles. Each face's unit normal is added to its three
    vertices weighted by the face's angle there; a face or corner of zero extent adds
    nothing, and a vertex that gets nothing has the normal FALLBACK_NORMAL.
    """
    mi = mitsuba()
    import drjit as dr

    corners = [dr.gather(mi.Point3f, positions, faces[k]) for k in range(3)]
    face_normal, face_valid = _guarded_normalize(dr.cross(corners[1] - corners[0], corners[2] - corners[0]))
    sums = [dr.zeros(mi.Float, vertex_count) for _ in range(3)]
    for k in range(3):
        d0, valid0 = _guarded_normalize(corners[(k + 1) % 3] - corners[k])
        d1, valid1 = _guarded_normalize(corners[(k + 2) % 3] - corners[k])
        angle = dr.safe_acos(dr.dot(d0, d1))
        contribution = dr.select(face_valid & valid0 & valid1, face_normal * angle, 0.0)
        for c in range(3):
            dr.scatter_reduce(dr.ReduceOp.Add, sums[c], contribution[c], faces[k])
    normals, valid = _guarded_normalize(mi.Vector3f(*sums))
    normals = dr.select(valid, normals, mi.Vector3f(*FALLBACK_NORMAL))
    return dr.ravel(normals)
