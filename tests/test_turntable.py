"""`render turntable`: file formats, cameras, depth, sharding, resume, bad input."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ponymitsuba.dataset.jobs import Shard
from ponymitsuba.dataset.turntable import TurntableConfig, run_turntable
from ponymitsuba.dataset.writers import write_view
from ponymitsuba.errors import InputError
from ponymitsuba.io.exr import read_exr
from ponymitsuba.io.images import linear_to_srgb8
from ponymitsuba.mesh.io import save_mesh
from ponymitsuba.mesh.types import TriMesh
from ponymitsuba.render.views import View

SMALL = dict(azimuth_steps=4, resolution=48, spp=8)


@pytest.fixture(scope="module")
def small_turntable(tmp_path_factory):
    out = tmp_path_factory.mktemp("tt")
    run_turntable(TurntableConfig(**SMALL), out, show_progress=False)
    return out


def test_exr_png_and_mask_agree(small_turntable):
    channels = read_exr(small_turntable / "exr" / "0001.exr")
    assert {"R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z"} <= set(channels)
    png = np.asarray(Image.open(small_turntable / "images" / "0001.png"))
    mask = np.asarray(Image.open(small_turntable / "masks" / "0001.png"))
    assert png.shape == (48, 48, 4) and mask.shape == (48, 48)
    full = channels["A"] > 0.999
    assert full.sum() > 50
    expected = linear_to_srgb8(np.stack([channels[c] for c in "RGB"], -1))[full]
    assert np.abs(png[..., :3][full].astype(int) - expected.astype(int)).max() <= 1
    assert np.abs(mask.astype(float) / 255.0 - channels["A"]).max() <= 0.5 / 255.0 + 1e-6
    normals = np.stack([channels[f"N.{a}"] for a in "XYZ"], -1)[full]
    assert np.allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-4)
    assert (channels["Z"][full] > 8.0).all() and (channels["Z"][channels["A"] == 0] == 0).all()


def test_png_is_srgb_encoded_hand_value(tmp_path):
    rgba = np.zeros((2, 2, 4), np.float32)
    rgba[...] = [0.2140, 0.2140, 0.2140, 1.0]
    write_view(View(rgba, np.ones((2, 2), np.float32), np.zeros((2, 2, 3), np.float32)), tmp_path / "a.exr", tmp_path / "a.png", tmp_path / "m.png")
    png = np.asarray(Image.open(tmp_path / "a.png"))
    assert abs(int(png[0, 0, 0]) - 128) <= 1
    assert abs(float(read_exr(tmp_path / "a.exr")["R"][0, 0]) - 0.2140) < 1e-7


def test_depth_matches_a_known_plane(tmp_path):
    """A flat grid (normalised to the square y = 0, |x|, |z| <= 1) seen from elevation 30 degrees."""
    n = 12
    xs, zs = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    vertices = np.stack([xs.ravel(), np.zeros(n * n), zs.ravel()], -1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, c, b], [b, c, d]]
    mesh_path = tmp_path / "plane.obj"
    save_mesh(mesh_path, TriMesh(vertices, np.array(faces)))
    cfg = TurntableConfig(mesh=str(mesh_path), azimuth_steps=1, elevations=[30.0], resolution=64, spp=4)
    out = tmp_path / "out"
    run_turntable(cfg, out, show_progress=False)
    depth = read_exr(out / "exr" / "0000.exr")["Z"]
    from ponymitsuba.scenes.camera import Camera

    cam = Camera.orbit(0.0, 30.0, 10.0, width=64, height=64)
    c2w = cam.camera_to_world
    ys, xs = np.mgrid[0:64, 0:64] + 0.5
    rays_cam = np.stack([(xs - 32) / cam.focal_px, (ys - 32) / cam.focal_px, np.ones_like(xs)], -1)
    rays_world = rays_cam @ c2w[:3, :3].T
    t = -c2w[1, 3] / rays_world[..., 1]  # hit y = 0; depth = t (the camera-z component of the ray is 1)
    hit = (np.abs(c2w[0, 3] + t * rays_world[..., 0]) < 0.95) & (np.abs(c2w[2, 3] + t * rays_world[..., 2]) < 0.95)
    assert hit.sum() > 300
    assert np.abs(depth[hit] - t[hit]).max() < 1e-3


def test_transforms_json_cameras_reproject_joints_onto_keypoints(small_turntable):
    transforms = json.loads((small_turntable / "transforms.json").read_text())
    truth = json.loads((small_turntable / "ground_truth.json").read_text())
    joints = np.array(truth["joints_3d"])
    assert joints.shape == (21, 3)
    K = np.array([[transforms["fl_x"], 0, transforms["cx"]], [0, transforms["fl_y"], transforms["cy"]], [0, 0, 1]])
    assert math.isclose(transforms["fl_x"], 0.5 * transforms["w"] / math.tan(transforms["camera_angle_x"] / 2))
    for frame, view in zip(transforms["frames"], truth["views"]):
        assert frame["file_path"] == view["image"] and (small_turntable / frame["file_path"]).is_file()
        c2w_gl = np.array(frame["transform_matrix"])
        w2c = np.linalg.inv(c2w_gl @ np.diag([1.0, -1.0, -1.0, 1.0]))  # OpenGL -> OpenCV axes
        cam = (joints @ w2c[:3, :3].T + w2c[:3, 3]) @ K.T
        uv = cam[:, :2] / cam[:, 2:3]
        assert np.abs(uv - np.array(view["keypoints_2d"])[:, :2]).max() < 0.5


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_two_shards_equal_one_run_byte_for_byte(tmp_path):
    cfg = dict(azimuth_steps=12, resolution=32, spp=4)
    run_turntable(TurntableConfig(**cfg), tmp_path / "whole", show_progress=False)
    for i in range(2):
        run_turntable(TurntableConfig(**cfg), tmp_path / "sharded", Shard(i, 2), show_progress=False)
    whole, sharded = _tree(tmp_path / "whole"), _tree(tmp_path / "sharded")
    assert len(whole) == 12 * 3 + 3
    assert whole.keys() == sharded.keys()
    differing = [k for k in whole if whole[k] != sharded[k]]
    assert not differing, differing


def test_killed_run_resumes_without_duplicates_or_truncated_files(tmp_path):
    out = tmp_path / "killed"
    args = [sys.executable, "-m", "ponymitsuba", "render", "turntable", "--out", str(out), "--views", "12", "--resolution", "64", "--spp", "64", "--quiet"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    # Count finished images only: a run's temporaries (".000.XXXX.tmp.png") match "*.png" too.
    while time.time() < deadline and len(list((out / "images").glob("[0-9]*.png"))) < 3:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list((out / "images").glob("[0-9]*.png")))
    assert 3 <= done_before < 12, done_before
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # The uninterrupted reference runs in a fresh process too, like the two runs above.
    reference_args = [a if a != str(out) else str(tmp_path / "reference") for a in args]
    subprocess.run(reference_args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    resumed, reference = _tree(out), _tree(tmp_path / "reference")
    assert resumed.keys() == reference.keys()  # no temporaries, no duplicates
    # And this long-lived test process, after everything the suite did before,
    # renders the same bytes (pymeshlab's carried-over filter state once broke this).
    run_turntable(TurntableConfig(azimuth_steps=12, resolution=64, spp=64), tmp_path / "in_process", show_progress=False)
    in_process = _tree(tmp_path / "in_process")
    assert [k for k in reference if in_process[k] != reference[k]] == []
    differing = [k for k in reference if resumed[k] != reference[k]]
    detail = []
    for k in differing[:2]:
        if k.endswith(".exr"):
            a, b = read_exr(out / k), read_exr(tmp_path / "reference" / k)
            detail.append({c: float(np.abs(a[c] - b[c]).max()) for c in a})
    assert not differing, (differing, detail)  # nothing truncated


def test_bad_input_is_refused(tmp_path):
    with pytest.raises(InputError, match="missing.obj.*not found"):
        run_turntable(TurntableConfig(mesh=str(tmp_path / "missing.obj")), tmp_path / "a", show_progress=False)
    bad = tmp_path / "sky.hdr"
    bad.write_text("not an image")
    with pytest.raises(InputError, match="sky.hdr.*cannot read"):
        run_turntable(TurntableConfig(integrator="path", envmap=str(bad)), tmp_path / "b", show_progress=False)
    with pytest.raises(InputError, match="resolution"):
        run_turntable(TurntableConfig(resolution=0), tmp_path / "c", show_progress=False)
    other = tmp_path / "other"
    run_turntable(TurntableConfig(azimuth_steps=1, resolution=16, spp=1), other, show_progress=False)
    with pytest.raises(InputError, match="another job"):
        run_turntable(TurntableConfig(azimuth_steps=2, resolution=16, spp=1), other, show_progress=False)
    run_turntable(TurntableConfig(azimuth_steps=2, resolution=16, spp=1), other, overwrite=True, show_progress=False)
    assert len(list((other / "images").glob("*.png"))) == 2
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not empty"):
        run_turntable(TurntableConfig(azimuth_steps=1, resolution=16, spp=1), foreign, show_progress=False)
