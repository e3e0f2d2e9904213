"""Read and write triangle meshes, failing with a `MeshError` that names the file.

Vertex order matters here: the rig transfers weights and poses back to the
user's own mesh by vertex index, so a loader must not reorder or split
vertices. trimesh does that for OBJ (it splits at UV seams even with
``process=False``), so OBJ is parsed here directly; PLY, OFF, GLB and glTF keep
their order through trimesh. STL has no shared vertices at all; exact copies
are merged in order of first use.

PLY, OFF and OBJ are written here at full float64 precision (trimesh writes PLY
as float32); STL and GLB are float32 formats and go through trimesh.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import numpy as np

from ponymitsuba.errors import MeshError
from ponymitsuba.mesh.types import TriMesh

READ_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
WRITE_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".glb")


def validate_mesh(mesh: TriMesh) -> TriMesh:
    """Raise `MeshError` (naming ``mesh.name``) unless the arrays form a usable
    triangle mesh: some vertices, some faces, finite coordinates, indices in
    range. Returns the mesh so that it can be used inline."""
    v, f, src = mesh.vertices, mesh.faces, mesh.name
    if v.shape[0] == 0:
        raise MeshError("no vertices: not a mesh, or an empty one", src)
    if f.shape[0] == 0:
        raise MeshError(f"{v.shape[0]} vertices but no faces (a point cloud?); a triangle mesh is needed", src)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise MeshError(
            f"{int(bad.sum())} vertex(es) have NaN or Inf coordinates (first at vertex {int(np.argmax(bad))})", src
        )
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= v.shape[0]:
        raise MeshError(f"face indices span [{lo}, {hi}] but there are only {v.shape[0]} vertices", src)
    return mesh


def load_mesh(path: str | os.PathLike) -> TriMesh:
    """Load a triangle mesh (OBJ, PLY, OFF, STL, GLB, glTF), keeping the file's
    vertex order. Any problem is a `MeshError` whose message starts with the path."""
    p = Path(path)
    ext = p.suffix.lower()
    if not p.exists():
        raise MeshError("file not found", p)
    if not p.is_file():
        raise MeshError("not a regular file", p)
    if ext not in READ_EXTENSIONS:
        raise MeshError(f"unknown mesh extension {ext or '(none)'!r}; use one of {', '.join(READ_EXTENSIONS)}", p)
    if p.stat().st_size == 0:
        raise MeshError("file is empty", p)
    if ext == ".obj":
        vertices, faces = _read_obj(p)
    else:
        vertices, faces = _read_with_trimesh(p, ext)
    return validate_mesh(TriMesh(vertices, faces, name=str(p)))


def save_mesh(path: str | os.PathLike, mesh: TriMesh) -> Path:
    """Write `mesh` in the format named by the extension, atomically: the file
    appears complete or not at all, so a crash never leaves a half mesh that a
    later run would load. Parent directories are created. Returns the path."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in WRITE_EXTENSIONS:
        raise MeshError(f"cannot write extension {ext or '(none)'!r}; use one of {', '.join(WRITE_EXTENSIONS)}", p)
    data = _encode(mesh, ext)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


# --------------------------------------------------------------------- reading


def _read_obj(p: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse only ``v`` and ``f`` lines, so vertex i is the file's i-th ``v``.

    ``f`` entries may be ``a``, ``a/b``, ``a//c`` or ``a/b/c``; negative indices
    count back from the vertices defined so far; polygons are fan-triangulated.
    Vectorised (one numpy conversion per kind of line): a 300k-face file loads
    about as fast as trimesh loads it.
    """
    try:
        text = p.read_bytes().decode("utf-8", errors="replace")
    except OSError as e:
        raise MeshError(f"cannot read: {e}", p) from None
    lines = [ln.lstrip() for ln in text.splitlines()]
    kind = np.array([ln[:2] for ln in lines])
    is_v = (kind == "v ") | (kind == "v\t")
    is_f = (kind == "f ") | (kind == "f\t")
    if not is_v.any():
        raise MeshError("no 'v' lines: not an OBJ mesh", p)
    vertices = _parse_rows([lines[i][2:] for i in np.flatnonzero(is_v)], p)
    f_lines = np.flatnonzero(is_f)
    if f_lines.size == 0:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    rows = [re.sub(r"/\S*", "", lines[i][2:]) for i in f_lines]  # keep the vertex index of a/b/c
    ntok = np.array([len(r.split()) for r in rows])
    if (ntok < 3).any():
        raise MeshError(f"line {f_lines[np.argmax(ntok < 3)] + 1}: a face needs 3 or more vertices", p)
    try:
        idx = np.array(" ".join(rows).split(), dtype=np.int64)
    except ValueError:
        raise MeshError("an 'f' line has a non-integer vertex index", p) from None
    line_of = np.repeat(np.arange(f_lines.size), ntok)
    if (idx == 0).any():
        raise MeshError(f"line {f_lines[line_of[np.argmax(idx == 0)]] + 1}: OBJ indices start at 1, not 0", p)
    v_before = np.cumsum(is_v)[f_lines]  # vertices defined above each f line
    idx = np.where(idx > 0, idx - 1, idx + v_before[line_of])
    start = np.concatenate([[0], np.cumsum(ntok)[:-1]])
    ntri = ntok - 2
    tri_line = np.repeat(np.arange(f_lines.size), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1  # 1 .. n-2 in each polygon
    first = start[tri_line]
    return vertices, np.stack([idx[first], idx[first + k], idx[first + k + 1]], axis=1)


def _parse_rows(rows: list[str], p: Path) -> np.ndarray:
    """'x y z [w | r g b]' strings -> (N, 3) float64."""
    ntok = np.array([len(r.split()) for r in rows])
    if (ntok < 3).any():
        raise MeshError(f"vertex {int(np.argmax(ntok < 3)) + 1} has fewer than 3 coordinates", p)
    try:
        if (ntok == ntok[0]).all():
            return np.array(" ".join(rows).split(), dtype=np.float64).reshape(len(rows), -1)[:, :3].copy()
        return np.array([r.split()[:3] for r in rows], dtype=np.float64)
    except ValueError:
        raise MeshError("a 'v' line has non-numeric coordinates", p) from None


def _read_with_trimesh(p: Path, ext: str) -> tuple[np.ndarray, np.ndarray]:
    """trimesh for the binary/structured formats; its exceptions (any type:
    parsers raise ValueError, KeyError, struct.error, ...) become MeshError."""
    import trimesh

    try:
        loaded = trimesh.load(str(p), process=False)
        if isinstance(loaded, trimesh.Scene):  # glTF: concatenate, transforms applied
            geoms = loaded.dump()
            meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
            loaded = trimesh.util.concatenate(meshes) if meshes else (geoms[0] if geoms else None)
    except Exception as e:  # noqa: BLE001 - a broken file may raise anything
        raise MeshError(f"not a readable {ext[1:].upper()} mesh ({type(e).__name__}: {e})", p) from None
    # A PointCloud (PLY with vertices only) has vertices and no faces attribute.
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if ext == ".stl" and len(faces):
        vertices, faces = _merge_exact(vertices, faces)
    return vertices, faces


def _merge_exact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bit-identical vertices, keeping them in order of first appearance."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # unique rows sorted by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse.reshape(-1)][faces]


# --------------------------------------------------------------------- writing


def _encode(mesh: TriMesh, ext: str) -> bytes:
    v, f = mesh.vertices, mesh.faces
    if ext == ".obj":
        lines = ["# written by ponymitsuba"]
        lines += [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in v.tolist()]
        lines += [f"f {a} {b} {c}" for a, b, c in (f + 1).tolist()]
        return ("\n".join(lines) + "\n").encode()
    if ext == ".off":
        lines = ["OFF", f"{len(v)} {len(f)} 0"]
        lines += [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in v.tolist()]
        lines += [f"3 {a} {b} {c}" for a, b, c in f.tolist()]
        return ("\n".join(lines) + "\n").encode()
    if ext == ".ply":
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment written by ponymitsuba\n"
            f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
        ).encode()
        rec = np.zeros(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
        rec["n"], rec["idx"] = 3, f
        return header + v.astype("<f8").tobytes() + rec.tobytes()
    import trimesh  # STL, GLB: float32 formats

    data = trimesh.Trimesh(v, f, process=False).export(file_type=ext[1:])
    return data if isinstance(data, bytes) else data.encode()
