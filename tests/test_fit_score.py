"""`fit_score` scores fit folders from their files: checked on exact answers and on hand-made cases."""

import json

import numpy as np
import pytest

from ponymitsuba.dataset.video import VideoConfig, run_video
from ponymitsuba.errors import InputError
from ponymitsuba.fit_score import project_points, rasterise_silhouette, score_fit
from ponymitsuba.mesh.io import save_mesh
from ponymitsuba.mesh.normalise import normalise
from ponymitsuba.mesh.types import TriMesh


def test_rasterised_square_covers_the_pixel_centres_inside_it():
    # A 4 x 3 pixel rectangle from (2, 1) to (6, 4) as two triangles: pixels whose centres are inside.
    uv = np.array([[2.0, 1.0], [6.0, 1.0], [6.0, 4.0], [2.0, 4.0]])
    mask = rasterise_silhouette(uv, np.array([[0, 1, 2], [0, 2, 3]]), width=8, height=6)
    expected = np.zeros((6, 8), bool)
    expected[1:4, 2:6] = True
    assert np.array_equal(mask, expected)


def test_projection_divides_by_depth_and_refuses_points_behind():
    P = np.array([[100.0, 0, 50, 0], [0, 100.0, 40, 0], [0, 0, 1, 0]])
    assert np.allclose(project_points(P, np.array([[0.5, -0.2, 2.0]])), [[75.0, 30.0]])
    with pytest.raises(InputError, match="behind the camera"):
        project_points(P, np.array([[0.0, 0.0, -1.0]]))


@pytest.fixture(scope="module")
def gallop_clip(tmp_path_factory, data_dir):
    out = tmp_path_factory.mktemp("gallop") / "clip"
    run_video(VideoConfig(source="mesh_sequence", sequence=str(data_dir / "horse_gallop" / "horse_gallop.npz"), frames=3, resolution=128, spp=4, seed=0), out)
    return out


def _write_truth_as_fit(clip, data_dir, out, shift=(0.0, 0.0)):
    """The ground-truth meshes and cameras written in the fit's format (an exact 'fit')."""
    truth = json.loads((clip / "ground_truth.json").read_text())
    data = np.load(data_dir / "horse_gallop" / "horse_gallop.npz")
    _, similarity = normalise(TriMesh(data["rest_vertices"], data["faces"]))
    K = np.array(truth["camera"]["K"])
    K[:2, 2] += shift
    frames = []
    for t in range(truth["frames"]):
        save_mesh(out / "meshes" / f"{t:07d}.ply", TriMesh(similarity.apply(data["vertices"][t]), data["faces"]))
        w2c = np.array(truth["camera"]["world_to_camera_opencv"][t])
        frames.append({"frame": t, "projection": (K @ w2c[:3]).tolist()})
    (out / "poses.json").write_text(json.dumps({"frames": frames}))


def test_the_true_meshes_score_full_marks(gallop_clip, data_dir, tmp_path):
    _write_truth_as_fit(gallop_clip, data_dir, tmp_path)
    scores = score_fit(tmp_path, gallop_clip)
    assert scores["frames"] == 3
    assert scores["pck@0.1"] == 1.0
    # The rendered mask is box-filtered (spp 4) and thresholded, ours is exact: they differ on edge
    # pixels, a large share of a small horse with thin legs (0.945 measured at 128 px).
    assert scores["mask_iou"] > 0.93


def test_a_shifted_projection_loses_iou_and_pck(gallop_clip, data_dir, tmp_path):
    _write_truth_as_fit(gallop_clip, data_dir, tmp_path, shift=(25.0, 0.0))
    scores = score_fit(tmp_path, gallop_clip)
    assert scores["mask_iou"] < 0.5 and scores["pck@0.1"] < 0.5


def test_a_folder_without_poses_is_refused(gallop_clip, tmp_path):
    with pytest.raises(InputError, match="poses.json"):
        score_fit(tmp_path, gallop_clip)


def test_overlay_of_a_crop_only_clip_is_the_crop(tmp_path):
    """The public code's layout stores crops: the overlay then pictures the crop, not a full frame."""
    from types import SimpleNamespace

    from PIL import Image

    from ponymitsuba.train.fit import full_frame_overlay

    Image.fromarray(np.zeros((40, 30, 3), np.uint8)).save(tmp_path / "crop.png")
    rendered = np.zeros((16, 16, 4), np.float32)
    rendered[4:8, 4:8] = 1.0  # a white, opaque square
    frame = SimpleNamespace(path=tmp_path / "crop.png", full_size=(640, 480), image=np.zeros((16, 16, 3), np.float32), crop_box=np.array([0.0, 0.0, 40.0]), mask_path=None)
    picture = full_frame_overlay(frame, rendered, 16)
    assert picture.shape == (16, 16, 3) and picture[5, 5].min() > 200 and picture[0, 0].max() == 0
