"""The built-in procedural quadruped: topology, SPEC frame, and the layout the
skeleton heuristic relies on (four hooves lowest, one per xz-quadrant)."""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np
import pymeshlab
import pytest
import trimesh

from ponymitsuba.mesh.procedural import QuadrupedParams, make_quadruped
from ponymitsuba.mesh.types import TriMesh

SEEDS = list(range(20))


@functools.cache
def _animal(seed: int) -> TriMesh:
    """Each seed is generated once per test session."""
    return make_quadruped(seed)


def _topology(mesh: TriMesh) -> dict:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces.astype(np.int32)))
    return ms.get_topological_measures()


def _quadrant_lowest(mesh: TriMesh) -> dict[tuple[int, int], np.ndarray]:
    """(sign x, sign z) -> the lowest vertex of that xz-quadrant (relative to the bbox centre)."""
    v = mesh.vertices
    centre = 0.5 * (v.min(0) + v.max(0))
    out = {}
    for sx, sz in itertools.product((-1, 1), (-1, 1)):
        sel = v[(sx * (v[:, 0] - centre[0]) > 0) & (sz * (v[:, 2] - centre[2]) > 0)]
        assert len(sel), f"quadrant x{sx:+d} z{sz:+d} is empty"
        out[(sx, sz)] = sel[np.argmin(sel[:, 1])]
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_watertight_manifold_one_piece(seed):
    mesh = _animal(seed)
    topo = _topology(mesh)
    assert topo["boundary_edges"] == 0
    assert topo["non_two_manifold_edges"] == 0
    assert topo["non_two_manifold_vertices"] == 0
    assert topo["connected_components_number"] == 1
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight
    assert tm.is_winding_consistent
    assert tm.volume > 0, "faces must point outward (positive signed volume)"
    # no degenerate triangles
    assert tm.area_faces.min() > 1e-10


@pytest.mark.parametrize("seed", SEEDS)
def test_face_count_and_arrays(seed):
    mesh = _animal(seed)
    assert 3000 <= mesh.num_faces <= 5250
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert np.isfinite(mesh.vertices).all()
    assert mesh.faces.min() == 0 and mesh.faces.max() == mesh.num_vertices - 1  # no unused vertices


@pytest.mark.parametrize("seed", SEEDS)
def test_spec_frame(seed):
    v = _animal(seed).vertices
    lo, hi = v.min(0), v.max(0)
    extent = hi - lo
    assert abs(extent.max() - 2.0) < 1e-6
    np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-9)
    # body along z: z is the longest side, then y (height), x (width) is the smallest
    assert extent[2] == extent.max()
    assert extent[0] < 0.6 * extent[1]


@pytest.mark.parametrize("seed", SEEDS)
def test_hooves_are_the_lowest_point_of_each_quadrant(seed):
    mesh = _animal(seed)
    v = mesh.vertices
    ymin, height = v[:, 1].min(), np.ptp(v[:, 1])
    feet = _quadrant_lowest(mesh)
    for (sx, sz), p in feet.items():
        assert p[1] - ymin < 0.05 * height, f"quadrant x{sx:+d} z{sz:+d}: lowest vertex {p} is off the ground"
        assert sx * p[0] > 0.03 and sz * p[2] > 0.1, f"quadrant x{sx:+d} z{sz:+d}: lowest vertex {p} hugs an axis"
    for a, b in itertools.combinations(feet.values(), 2):
        assert np.linalg.norm(a - b) > 0.2, "two quadrant-lowest vertices lie on the same leg"
    # Everything near the ground belongs to one of the four hooves: the tail
    # and the head stay well above it.
    low = v[v[:, 1] < ymin + 0.05 * height]
    feet_xz = np.array([p[[0, 2]] for p in feet.values()])
    nearest = np.linalg.norm(low[:, None, [0, 2]] - feet_xz[None], axis=2).min(1)
    assert nearest.max() < 0.15, "something other than a hoof comes down to the ground"


@pytest.mark.parametrize("seed", SEEDS)
def test_z_extremes_are_nose_and_tail(seed):
    v = _animal(seed).vertices
    ymin, height = v[:, 1].min(), np.ptp(v[:, 1])
    nose = v[np.argmax(v[:, 2])]
    back = v[np.argmin(v[:, 2])]
    # nose: high up (head above the withers' half height), on the midline
    assert nose[1] - ymin > 0.5 * height, f"frontmost vertex {nose} is not the head"
    assert abs(nose[0]) < 0.1
    # rearmost: tail or rump, well above the hooves, on the midline
    assert back[1] - ymin > 0.4 * height, f"rearmost vertex {back} is too low for a tail or rump"
    assert abs(back[0]) < 0.15


def test_deterministic():
    a, b = make_quadruped(3), make_quadruped(3)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(_animal(3).vertices, a.vertices)
    assert QuadrupedParams.sample(7) == QuadrupedParams.sample(7)


def test_different_seeds_differ():
    params = [QuadrupedParams.sample(s) for s in SEEDS]
    assert len({dataclasses.astuple(p) for p in params}) == len(SEEDS)
    extents = np.array([np.ptp(_animal(s).vertices, axis=0) for s in SEEDS])
    for i, j in itertools.combinations(range(len(SEEDS)), 2):
        assert not np.allclose(extents[i], extents[j], atol=1e-4), f"seeds {i} and {j} gave the same shape"


def test_sample_within_ranges_and_explicit_params():
    for s in SEEDS:
        p = QuadrupedParams.sample(s)
        p.validate()
        assert 0.85 <= p.body_length <= 1.15 and 10 <= p.neck_angle <= 85
        assert p.resolution == 128 and p.target_faces == 5000
    mesh = make_quadruped(params=QuadrupedParams())
    assert mesh.num_faces >= 3000
    # params given: the seed does not change the shape
    other = make_quadruped(seed=99, params=QuadrupedParams())
    assert np.array_equal(mesh.vertices, other.vertices)


def test_target_faces_is_honoured():
    mesh = make_quadruped(params=dataclasses.replace(QuadrupedParams(), target_faces=3500, resolution=96))
    assert 3000 <= mesh.num_faces <= 3700
    assert _topology(mesh)["boundary_edges"] == 0


@pytest.mark.parametrize(
    "change, field",
    [
        ({"leg_length": -0.5}, "leg_length"),
        ({"body_girth": 0.0}, "body_girth"),
        ({"neck_angle": 120.0}, "neck_angle"),
        ({"head_size": float("nan")}, "head_size"),
        ({"resolution": 10}, "resolution"),
        ({"target_faces": 10}, "target_faces"),
        ({"tail_length": 3.0, "tail_droop": 150.0}, "tail"),
        ({"head_pitch": 80.0, "head_length": 1.5}, "head"),
    ],
)
def test_invalid_params_raise_value_error(change, field):
    params = dataclasses.replace(QuadrupedParams(), **change)
    with pytest.raises(ValueError, match=field):
        make_quadruped(params=params)


@pytest.mark.parametrize("seed", SEEDS)
def test_skeleton_heuristic_succeeds(seed):
    """The rig heuristic finds 20 bones with each foot on its own hoof."""
    from ponymitsuba.rig.skeleton import build_skeleton

    mesh = _animal(seed)
    skeleton = build_skeleton(mesh.vertices)
    assert skeleton.num_bones == 20
    feet = skeleton.joints.numpy()[skeleton.foot_joints]
    v = mesh.vertices
    height = np.ptp(v[:, 1])
    assert (feet[:, 1] - v[:, 1].min() < 0.05 * height).all()
    for a, b in itertools.combinations(feet, 2):
        assert np.linalg.norm(a - b) > 0.2
    # Front feet in front (+z), left feet on +x, in the documented leg order.
    signs = np.sign(feet[:, [0, 2]])
    assert signs.tolist() == [[1, 1], [1, -1], [-1, -1], [-1, 1]]


def test_same_seed_same_animal_after_unrelated_pymeshlab_work():
    """pymeshlab keeps filter state within a process; the generator must not depend on it."""
    from ponymitsuba.mesh.clean import CleanOptions, clean_mesh

    before = make_quadruped(0)
    sphere = trimesh.creation.icosphere(3)
    clean_mesh(TriMesh(sphere.vertices, sphere.faces), CleanOptions(target_faces=300))
    clean_mesh(TriMesh(sphere.vertices, sphere.faces), CleanOptions(remesh=True, target_faces=600))
    after = make_quadruped(0)
    assert np.array_equal(before.vertices, after.vertices) and np.array_equal(before.faces, after.faces)
