"""Mesh I/O and cleaning: broken meshes come out clean by pymeshlab's own
measures, and the vertex maps lead back to the user's vertices exactly."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from ponymitsuba.errors import MeshError
from ponymitsuba.mesh import io as mesh_io
from ponymitsuba.mesh.clean import CleanOptions, CleanResult, clean_mesh, closest_points_on_mesh, topology
from ponymitsuba.mesh.io import load_mesh, save_mesh
from ponymitsuba.mesh.types import TriMesh
from ponymitsuba.shared_data import shared_data_dir

DATA = shared_data_dir()


# ------------------------------------------------------------------ builders


def sphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions)
    return np.array(s.vertices), np.array(s.faces, dtype=np.int64)


def split_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every face gets its own three vertex copies (as in a triangle soup / STL)."""
    return v[f.reshape(-1)].copy(), np.arange(f.size).reshape(-1, 3)


def add_fin(v: np.ndarray, f: np.ndarray, face: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A large triangle sticking out of an edge: a non-manifold edge with 3 faces."""
    a, b = f[face, 0], f[face, 1]
    tip = 0.8 * (v[a] + v[b])
    return np.vstack([v, tip]), np.vstack([f, [[a, b, len(v)]]])


def broken(kind: str) -> tuple[np.ndarray, np.ndarray]:
    v, f = sphere()
    if kind == "duplicated":
        return split_vertices(v, f)
    if kind == "flipped":
        f = f.copy()
        f[::3] = f[::3, ::-1]
        return v, f
    if kind == "inside_out":
        return v, f[:, ::-1].copy()
    if kind == "hole":
        return v, np.delete(f, [5, 6, 7, 100], axis=0)
    if kind == "fin":
        return add_fin(v, f)
    if kind == "zero_area":
        a, b = f[3, 0], f[3, 1]
        v2 = np.vstack([v, v[a]])  # a second vertex at a's position
        return v2, np.vstack([f, [[a, a, b], [a, len(v), b]]])
    if kind == "combo":
        v, f = split_vertices(v, f)
        f = np.delete(f, [5, 6, 7], axis=0)
        f[10:60] = f[10:60, ::-1]
        v, f = add_fin(v, f, face=100)
        return v, np.vstack([f, [[f[200, 0], f[200, 0], f[200, 1]]], f[150:153]])  # zero-area + duplicates
    raise ValueError(kind)


def as_file(tmp_path: Path, v: np.ndarray, f: np.ndarray, name: str) -> TriMesh:
    """Round-trip through a PLY so that the cleaner sees what a user's file gives."""
    return load_mesh(save_mesh(tmp_path / f"{name}.ply", TriMesh(v, f, name)))


# ------------------------------------------------------------------ checks


def assert_clean(mesh: TriMesh, components: int = 1) -> None:
    t = topology(mesh)  # pymeshlab's own measures
    assert t["non_two_manifold_edges"] == 0
    assert t["non_two_manifold_vertices"] == 0
    assert t["boundary_edges"] == 0
    assert t["is_mesh_two_manifold"] is True
    assert t["connected_components_number"] == components
    assert t["unreferenced_vertices"] == 0
    f, v = mesh.faces, mesh.vertices
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed), "winding not coherent"
    assert trimesh.Trimesh(v, f, process=False).volume > 0, "not outward"
    area = trimesh.triangles.area(v[f])
    assert area.min() > 1e-12
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f), "duplicate faces"


def assert_vertex_map(res: CleanResult, v_in: np.ndarray, off_surface: tuple[int, ...] = ()) -> None:
    c2i = res.cleaned_to_input
    assert c2i.dtype == np.int64 and c2i.shape == (res.mesh.num_vertices,)
    kept = c2i >= 0
    np.testing.assert_array_equal(res.mesh.vertices[kept], v_in[c2i[kept]])
    back = res.transfer_to_input(res.mesh.vertices)
    assert back.shape == v_in.shape
    err = np.linalg.norm(back - v_in, axis=1)
    on = np.setdiff1d(np.arange(len(v_in)), off_surface)
    assert err[on].max() <= 1e-9
    np.testing.assert_allclose(res.input_to_cleaned.distance, err, atol=1e-12)
    for i in off_surface:  # removed vertices land on the surface, not on themselves
        assert err[i] > 1e-3


# ------------------------------------------------------------------ cleaning


@pytest.mark.parametrize("kind", ["duplicated", "flipped", "inside_out", "hole", "fin", "zero_area", "combo"])
def test_broken_sphere_comes_out_clean(tmp_path: Path, kind: str) -> None:
    v, f = broken(kind)
    mesh = as_file(tmp_path, v, f, kind)
    before = topology(mesh)
    res = clean_mesh(mesh)
    assert_clean(res.mesh)
    off = (len(v) - 1,) if kind in ("fin", "combo") else ()  # the fin's tip is gone
    assert_vertex_map(res, mesh.vertices, off_surface=off)
    assert res.mesh.num_vertices == 162  # the icosphere's, nothing invented
    assert (res.cleaned_to_input >= 0).all()
    if kind == "hole":
        assert before["boundary_edges"] > 0
    if kind == "fin":
        assert before["non_two_manifold_edges"] >= 1  # pymeshlab's count of them is not stable


def test_report_is_readable_and_serialisable() -> None:
    v, f = broken("combo")
    rep = clean_mesh(TriMesh(v, f, "combo")).report
    assert rep.before.boundary_edges > 0 and rep.after.boundary_edges == 0
    assert rep.before.duplicate_faces >= 3 and rep.after.duplicate_faces == 0
    assert rep.after.is_watertight and rep.after.is_oriented and not rep.before.is_oriented
    text = rep.to_text()
    for word in ("close holes", "drop dangling fins", "boundary_edges", "is_watertight"):
        assert word in text
    d = json.loads(json.dumps(rep.to_dict()))
    fin = [s for s in d["steps"] if s["step"] == "drop dangling fins"][0]
    assert fin["faces_removed"] == 1
    assert d["after"]["faces"] == 320


def test_clean_input_is_left_as_is() -> None:
    v, f = sphere()
    res = clean_mesh(TriMesh(v, f))
    np.testing.assert_array_equal(res.mesh.vertices, v)
    np.testing.assert_array_equal(res.mesh.faces, f)
    np.testing.assert_array_equal(res.cleaned_to_input, np.arange(len(v)))
    assert res.input_to_cleaned.exact.all()


def test_near_duplicates_snap_to_their_survivor() -> None:
    v, f = split_vertices(*sphere())
    v = v + np.random.default_rng(0).normal(scale=1e-10, size=v.shape)
    res = clean_mesh(TriMesh(v, f))
    assert_clean(res.mesh)
    assert res.mesh.num_vertices == 162
    assert res.input_to_cleaned.exact.all()
    assert np.abs(res.transfer_to_input(res.mesh.vertices) - v).max() < 1e-8


def test_large_hole_needs_a_larger_limit() -> None:
    v, f = sphere(3)
    f = f[v[f].mean(1)[:, 2] < 0.8]  # a cap of 36 boundary edges
    opened = clean_mesh(TriMesh(v, f))
    assert opened.report.after.boundary_edges == 36  # over the default 30: left for a human
    closed = clean_mesh(TriMesh(v, f), CleanOptions(close_holes_max_edges=200))
    assert_clean(closed.mesh)
    c2i = closed.cleaned_to_input  # the cap's vertices were unreferenced and are gone
    assert (c2i >= 0).all() and (np.diff(c2i) > 0).all()  # filling adds no vertices; order kept
    np.testing.assert_array_equal(closed.mesh.vertices, v[c2i])


def test_without_repair_later_steps_are_skipped_not_fatal() -> None:
    v, f = broken("fin")
    rep = clean_mesh(TriMesh(v, f), CleanOptions(repair_nonmanifold=False)).report
    notes = {s.step: s.note for s in rep.steps}
    assert notes["close holes"].startswith("skipped") and "manifold" in notes["close holes"]
    assert rep.after.non_manifold_edges == 1


def test_fin_counted_as_non_manifold_edge() -> None:
    v, f = broken("fin")
    rep = clean_mesh(TriMesh(v, f)).report
    assert rep.before.non_manifold_edges == 1 and rep.after.non_manifold_edges == 0
    assert rep.before.boundary_edges == 2 and rep.after.boundary_edges == 0


def test_non_manifold_vertex_is_split_and_largest_kept() -> None:
    v1, f1 = sphere()
    v2 = 0.5 * v1 + 1.5 * v1[0]  # half-size sphere touching the big one at v1[0] (icospheres are symmetric)
    v, f = np.vstack([v1, v2]), np.vstack([f1, f1 + len(v1)])
    assert np.allclose(v2[np.argmin(np.linalg.norm(v2 - v1[0], axis=1))], v1[0])
    mesh = TriMesh(v, f)
    assert topology(clean_mesh(mesh, CleanOptions(repair_nonmanifold=False)).mesh)["non_two_manifold_vertices"] == 1
    res = clean_mesh(mesh)
    assert_clean(res.mesh, components=2)
    assert_vertex_map(res, v)
    ids, counts = np.unique(res.cleaned_to_input, return_counts=True)
    assert (counts == 2).sum() == 1  # the pinch vertex, split in two, both copies map back
    big = clean_mesh(mesh, CleanOptions(keep_largest_component=True))
    assert_clean(big.mesh)
    assert big.mesh.num_faces == len(f1)


def test_decimation_hits_target_and_stays_clean() -> None:
    v, f = sphere(4)  # 5120 faces
    res = clean_mesh(TriMesh(v, f), CleanOptions(target_faces=600))
    assert abs(res.mesh.num_faces - 600) <= 0.05 * 600
    assert_clean(res.mesh)
    moved = res.cleaned_to_input < 0
    assert moved.any()  # optimal placement moves vertices: they are new
    assert res.input_to_cleaned.distance.max() < 0.02
    back = res.transfer_to_input(res.mesh.vertices)
    assert np.abs(np.linalg.norm(back, axis=1) - 1).max() < 0.02


def test_remeshing_runs_and_maps_back() -> None:
    v, f = broken("hole")
    res = clean_mesh(TriMesh(v, f), CleanOptions(remesh=True, target_faces=800))
    assert_clean(res.mesh)
    assert 400 < res.mesh.num_faces < 1600
    assert (res.cleaned_to_input < 0).any()
    assert res.input_to_cleaned.distance.max() < 0.05  # remeshing smooths a little
    assert not any(s.note.startswith("skipped") for s in res.report.steps)


def test_transfer_torch_and_sparse() -> None:
    torch = pytest.importorskip("torch")
    v, f = broken("fin")
    res = clean_mesh(TriMesh(v, f))
    vals = np.random.default_rng(0).normal(size=(res.mesh.num_vertices, 4, 2))
    out = res.transfer_to_input(vals)
    assert out.shape == (len(v), 4, 2)
    t = torch.tensor(vals, requires_grad=True)
    tout = res.transfer_to_input(t)
    np.testing.assert_allclose(tout.detach().numpy(), out, atol=1e-12)
    tout.sum().backward()
    assert t.grad is not None
    w = res.input_to_cleaned.to_sparse()
    assert w.shape == (len(v), res.mesh.num_vertices)
    np.testing.assert_allclose(w.sum(1).A1, 1.0)
    np.testing.assert_allclose(w @ vals[:, 0, 0], out[:, 0, 0], atol=1e-12)
    with pytest.raises(ValueError):
        res.transfer_to_input(vals[:-1])


def test_closest_points_match_brute_force() -> None:
    v, f = sphere(1)
    rng = np.random.default_rng(3)
    p = rng.normal(size=(60, 3)) * rng.uniform(0.2, 2.0, size=(60, 1))
    face, bary = closest_points_on_mesh(p, v, f)
    q = np.einsum("nk,nkd->nd", bary, v[f[face]])
    tri = v[f]
    brute = np.array([
        np.linalg.norm(trimesh.triangles.closest_point(tri, np.repeat(x[None], len(f), 0)) - x, axis=1).min()
        for x in p
    ])
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), brute, atol=1e-12)
    assert (bary >= 0).all() and np.allclose(bary.sum(1), 1)


def test_clean_rejects_non_mesh() -> None:
    with pytest.raises(MeshError, match="no faces"):
        clean_mesh(TriMesh(np.zeros((3, 3)), np.zeros((0, 3)), "cloud"))


@pytest.mark.skipif(not DATA.is_dir(), reason="shared data directory missing")
def test_horse_stays_watertight_with_exact_vertex_map() -> None:
    path = DATA / "horse_gallop" / "horse_gallop.npz"
    if not path.exists():
        pytest.skip(f"{path} missing")
    d = np.load(path)
    horse = TriMesh(d["rest_vertices"], d["faces"], "horse")
    res = clean_mesh(horse)
    assert_clean(res.mesh)
    assert res.report.after.is_watertight
    np.testing.assert_array_equal(res.cleaned_to_input, np.arange(horse.num_vertices))
    np.testing.assert_array_equal(res.mesh.vertices, horse.vertices)
    np.testing.assert_array_equal(res.mesh.faces[: horse.num_faces], horse.faces)  # holes filled after
    np.testing.assert_array_equal(res.transfer_to_input(res.mesh.vertices), horse.vertices)


# ------------------------------------------------------------------ I/O


def shuffled_sphere() -> TriMesh:
    """A sphere whose vertex order is not any loader's natural order."""
    v, f = sphere(1)
    perm = np.random.default_rng(0).permutation(len(v))
    return TriMesh(v[perm], np.argsort(perm)[f], "shuffled")


@pytest.mark.parametrize("ext", ["obj", "ply", "off", "glb"])
def test_round_trip_keeps_vertex_order(tmp_path: Path, ext: str) -> None:
    m = shuffled_sphere()
    out = load_mesh(save_mesh(tmp_path / "deep" / "dir" / f"m.{ext}", m))
    assert out.num_vertices == m.num_vertices
    np.testing.assert_array_equal(out.faces, m.faces)
    tol = 1e-6 if ext == "glb" else 0.0  # glTF stores float32
    np.testing.assert_allclose(out.vertices, m.vertices, atol=tol, rtol=0)
    assert out.name == str(tmp_path / "deep" / "dir" / f"m.{ext}")


def test_stl_round_trip_merges_to_first_use_order(tmp_path: Path) -> None:
    m = shuffled_sphere()
    out = load_mesh(save_mesh(tmp_path / "m.stl", m))
    assert out.num_vertices == m.num_vertices and out.num_faces == m.num_faces
    _, first = np.unique(m.faces.ravel(), return_index=True)
    order = m.faces.ravel()[np.sort(first)]  # vertices in order of first use
    np.testing.assert_allclose(out.vertices, m.vertices[order], atol=1e-6)
    np.testing.assert_allclose(out.vertices[out.faces], m.vertices[m.faces], atol=1e-6)


def test_obj_parser_keeps_v_lines_and_handles_index_forms(tmp_path: Path) -> None:
    text = """# a quad with UVs, a seam and every index form
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0 1.0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 0.5 0.5
vn 0 0 1
f 1/1/1 2/2/1 3/3/1 4/4/1
v 0 0 1
f -5//1 -4/5 -1
f\t2 3 5
l 1 2
"""
    p = tmp_path / "quad.obj"
    p.write_text(text)
    m = load_mesh(p)
    assert m.num_vertices == 5  # trimesh would split at the UV seam
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]])
    np.testing.assert_array_equal(m.vertices[3], [0, 1, 0])


def test_save_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    m = shuffled_sphere()
    target = save_mesh(tmp_path / "m.ply", m)
    before = target.read_bytes()
    save_mesh(target, m)  # overwrite in place
    assert target.read_bytes() == before

    def boom(*a: object, **k: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(mesh_io.os, "replace", boom)
    with pytest.raises(OSError):
        save_mesh(target, TriMesh(m.vertices * 2, m.faces))
    assert target.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.ply"]  # no temp file left behind


def _write(p: Path, content: bytes | str) -> Path:
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


def _pointcloud_ply() -> bytes:
    return trimesh.PointCloud(sphere(1)[0]).export(file_type="ply")


BAD_FILES = {
    "empty.obj": b"",
    "empty.ply": b"",
    "cloud.ply": _pointcloud_ply,
    "cloud.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
    "nan.obj": "v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n",
    "inf.obj": "v 0 0 0\nv 1 inf 0\nv 0 1 0\nf 1 2 3\n",
    "range.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
    "text.obj": "hello, this is not a mesh\njust words\n",
    "text.ply": "hello, this is not a mesh\njust words\n",
    "text.off": "hello, this is not a mesh\njust words\n",
    "random.glb": np.random.default_rng(0).bytes(4096),
    "random.ply": np.random.default_rng(1).bytes(4096),
    "random.stl": np.random.default_rng(2).bytes(4096),
    "random.obj": np.random.default_rng(3).bytes(4096),
    "mesh.xyz": "0 0 0\n",
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_files_raise_mesh_error_naming_the_file(tmp_path: Path, name: str) -> None:
    content = BAD_FILES[name]
    p = _write(tmp_path / name, content() if callable(content) else content)
    with pytest.raises(MeshError) as err:
        load_mesh(p)
    assert str(p) in str(err.value)
    assert err.value.path == str(p)


def test_specific_messages(tmp_path: Path) -> None:
    cases = {
        "cloud.ply": (_pointcloud_ply(), "no faces"),
        "empty.ply": (b"", "empty"),
        "nan.obj": ("v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n", "NaN"),
        "mesh.xyz": ("0 0 0\n", "unknown mesh extension"),
    }
    for name, (content, words) in cases.items():
        with pytest.raises(MeshError, match=words):
            load_mesh(_write(tmp_path / name, content))
    v, f = sphere(1)
    save_mesh(tmp_path / "nan.ply", TriMesh(np.where(np.arange(len(v))[:, None] == 7, np.nan, v), f))
    with pytest.raises(MeshError, match="NaN"):
        load_mesh(tmp_path / "nan.ply")
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "missing.ply")
    with pytest.raises(MeshError, match="cannot write"):
        save_mesh(tmp_path / "m.xyz", TriMesh(v, f))
