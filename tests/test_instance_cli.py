"""The foundation pipeline end to end: CLI commands, user-mesh posing in the input's vertex order."""

import json
import math

import numpy as np
import pytest
import torch
import trimesh

from ponymitsuba.cli import main
from ponymitsuba.instance import prepare_instance
from ponymitsuba.mesh.io import load_mesh, save_mesh
from ponymitsuba.mesh.procedural import make_quadruped
from ponymitsuba.mesh.types import TriMesh


@pytest.fixture(scope="module")
def user_mesh_path(tmp_path_factory):
    """The built-in animal as a user would hand it over: z up, head along -x, scaled, offset,
    with every vertex duplicated per face (a 'triangle soup' export) and shuffled."""
    animal = make_quadruped(seed=3)
    # SPEC frame (y up, head +z) -> user frame (z up, head -x): x_u = -z, y_u = x, z_u = y.
    v = animal.vertices[:, [2, 0, 1]] * np.array([-1.0, 1.0, 1.0]) * 37.0 + np.array([5.0, -2.0, 11.0])
    soup = v[animal.faces.reshape(-1)]
    order = np.random.default_rng(0).permutation(len(soup))
    inverse = np.argsort(order)
    faces = inverse[np.arange(len(soup)).reshape(-1, 3)]
    path = tmp_path_factory.mktemp("user") / "animal.obj"
    save_mesh(path, TriMesh(soup[order], faces, "user"))
    return path


def test_user_mesh_is_normalised_cleaned_and_posed_in_its_own_vertex_order(user_mesh_path):
    instance = prepare_instance(user_mesh_path, up="+z", forward="-x", skinning="public")
    user = load_mesh(user_mesh_path)
    extent = instance.mesh.vertices.max(0) - instance.mesh.vertices.min(0)
    assert math.isclose(extent.max(), 2.0, rel_tol=1e-9) and extent.argmax() == 2  # body along z
    assert instance.clean.report.after.vertices < user.num_vertices / 3  # soup merged
    assert instance.mesh.num_faces >= 3000
    rest = instance.pose_input(torch.zeros(1, 20, 3, dtype=torch.float64))[0]
    assert rest.shape == (user.num_vertices, 3)
    # Rest pose of the user's mesh = the user's vertices in the SPEC frame, in their order.
    assert np.allclose(rest.numpy(), instance.similarity.apply(user.vertices), atol=1e-9)
    # Posing the user's mesh equals posing the cleaned mesh, vertex for vertex through the map.
    rotations = torch.zeros(1, 20, 3, dtype=torch.float64)
    rotations[0, 8:, 0] = 0.4
    posed_user = instance.pose_input(rotations)[0]
    posed_clean = instance.pose(rotations)[0]
    mapped = instance.clean.transfer_to_input(posed_clean)
    assert torch.allclose(posed_user, mapped, atol=1e-5)
    assert (posed_user - rest).norm(dim=-1).max() > 0.1  # and the legs did move


def test_cli_mesh_clean_prints_report(tmp_path, capsys):
    broken = trimesh.creation.icosphere(3)
    faces = broken.faces.copy()
    faces[:10] = faces[:10, ::-1]  # flipped
    faces = faces[5:]  # a hole
    src = tmp_path / "broken.ply"
    save_mesh(src, TriMesh(broken.vertices, faces))
    out = tmp_path / "clean.ply"
    assert main(["mesh", "clean", str(src), str(out)]) == 0
    text = capsys.readouterr().out
    assert "boundary" in text.lower() and str(out) in text
    cleaned = trimesh.load(out, process=False)
    assert cleaned.is_watertight and cleaned.is_winding_consistent


def test_cli_mesh_rig_writes_mesh_skeleton_weights_and_picture(tmp_path, capsys):
    out = tmp_path / "rig"
    assert main(["mesh", "rig", "builtin:1", str(out)]) == 0
    text = capsys.readouterr().out
    assert "20 bones" in text
    meta = json.loads((out / "skeleton.json").read_text())
    assert len(meta["bones"]) == 20 and len(meta["joints"]) == 21 and len(meta["names"]) == 20
    weights = np.load(out / "weights.npy")
    mesh = load_mesh(out / "mesh.ply")
    assert weights.shape == (mesh.num_vertices, 20)
    assert np.allclose(weights.sum(1), 1.0, atol=1e-5)
    from PIL import Image

    picture = np.asarray(Image.open(out / "rig.png").convert("RGB"))
    assert picture.shape[0] > 100 and picture.std() > 10  # not a blank image


def test_cli_errors_name_the_file(tmp_path, capsys):
    bad = tmp_path / "notamesh.ply"
    bad.write_text("hello, I am not a mesh\n")
    assert main(["mesh", "clean", str(bad), str(tmp_path / "out.ply")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "error" in err
    assert main(["mesh", "rig", str(tmp_path / "missing.obj"), str(tmp_path / "r")]) == 2
    assert "missing.obj" in capsys.readouterr().err


def test_demo_writes_a_rendered_frame(tmp_path):
    from PIL import Image

    from ponymitsuba.demo import run_demo

    paths = run_demo(tmp_path, seed=0, resolution=64, spp=4)
    frame = np.asarray(Image.open(tmp_path / "frame.png"))
    mask = np.asarray(Image.open(tmp_path / "mask.png"))[..., 0]
    assert frame.shape == (64, 64, 3)
    coverage = (mask > 127).mean()
    assert 0.05 < coverage < 0.6, coverage
    assert all(p.exists() for p in paths)
