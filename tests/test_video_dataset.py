"""`render video` / `render dataset`: layout, ground truth, sharding, bad input."""

import json

import numpy as np
import pytest
from PIL import Image

from ponymitsuba.dataset.jobs import Shard
from ponymitsuba.dataset.video import DatasetConfig, VideoConfig, run_dataset, run_video
from ponymitsuba.errors import InputError
from ponymitsuba.mesh.normalise import normalise
from ponymitsuba.mesh.types import TriMesh


def _project(w2c, K, points):
    cam = (np.asarray(points) @ np.asarray(w2c)[:3, :3].T + np.asarray(w2c)[:3, 3]) @ np.asarray(K).T
    return cam[:, :2] / cam[:, 2:3]


def test_gait_clip_layout_and_ground_truth(tmp_path):
    out = tmp_path / "clip"
    run_video(VideoConfig(gait="trot", frames=4, resolution=64, spp=4, seed=3), out)
    for t in range(4):
        rgb = np.asarray(Image.open(out / f"{t:07d}_rgb.png"))
        mask = np.asarray(Image.open(out / f"{t:07d}_mask.png"))
        assert rgb.shape == (64, 64, 3) and mask.shape == (64, 64)
        fields = (out / f"{t:07d}_box.txt").read_text().split()
        assert len(fields) == 8 and int(fields[0]) == t and fields[5:7] == ["64", "64"]
        x0, y0, w, h = map(int, fields[1:5])
        ys, xs = np.nonzero(mask >= 128)
        assert (x0, y0, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    truth = json.loads((out / "ground_truth.json").read_text())
    assert truth["source"]["gait"] == "trot" and np.array(truth["bone_rotations_euler_xyz"]).shape == (4, 20, 3)
    K = truth["camera"]["K"]
    for t in range(4):
        w2c = truth["camera"]["world_to_camera_opencv"][t]
        uv = _project(w2c, K, truth["joints_3d"][t])
        assert np.abs(uv - np.array(truth["keypoints_2d"][t])[:, :2]).max() < 1e-3
        landmarks = np.array(truth["landmarks"]["keypoints_2d"][t])
        assert np.abs(_project(w2c, K, truth["landmarks"]["points_3d"][t]) - landmarks[:, :2]).max() < 1e-3
        assert landmarks[:, 2].sum() >= 5  # several landmarks are visible


def test_horse_gallop_sequence_masks_follow_the_mesh(tmp_path, data_dir):
    sequence = data_dir / "horse_gallop" / "horse_gallop.npz"
    out = tmp_path / "gallop"
    run_video(VideoConfig(source="mesh_sequence", sequence=str(sequence), frames=8, resolution=160, spp=16, seed=1, azimuth_range=[90.0, 90.0], elevation_range=[10.0, 10.0], distance_range=[10.0, 10.0]), out)
    truth = json.loads((out / "ground_truth.json").read_text())
    assert truth["bone_rotations_euler_xyz"] is None and truth["joints_3d"] is None  # bone-free ground truth
    data = np.load(sequence)
    rest, similarity = normalise(TriMesh(data["rest_vertices"], data["faces"]))
    for t in range(8):
        mask = np.asarray(Image.open(out / f"{t:07d}_mask.png")) > 127
        assert 0.02 < mask.mean() < 0.6  # neither empty nor full
        # The landmarks' 3D points are the sequence's vertices, normalised like the rest mesh.
        points = similarity.apply(data["vertices"][t][truth["landmarks"]["vertex_ids"]])
        assert np.allclose(points, truth["landmarks"]["points_3d"][t], atol=1e-6)
        uv = np.array(truth["landmarks"]["keypoints_2d"][t])
        inside = uv[:, 2] > 0
        px = np.clip(uv[inside, :2].astype(int), 0, 159)
        padded = np.pad(mask, 1)
        near_mask = np.zeros_like(mask)
        for dy in range(3):
            for dx in range(3):
                near_mask |= padded[dy : dy + 160, dx : dx + 160]
        assert inside.sum() >= 5 and near_mask[px[:, 1], px[:, 0]].all()  # visible landmarks land on (the edge of) the mask
        # And the mask is the mesh's: the torch reference rasteriser of the same
        # vertices with the ground-truth camera draws the same silhouette.
        import torch

        from ponymitsuba.render.reference import soft_silhouette

        verts = torch.tensor(similarity.apply(data["vertices"][t]), dtype=torch.float32)[None]
        w2c = torch.tensor(truth["camera"]["world_to_camera_opencv"][t], dtype=torch.float32)[None]
        reference = soft_silhouette(verts, torch.tensor(data["faces"].astype(np.int64)), w2c, 160, 160)[0].numpy() > 0.5
        assert (mask & reference).sum() / (mask | reference).sum() > 0.95


def test_dataset_shards_equal_one_run(tmp_path):
    cfg = DatasetConfig(clips=4, frames=2, resolution=32, spp=2, seed=5)
    run_dataset(cfg, tmp_path / "whole", show_progress=False)
    for i in range(2):
        run_dataset(cfg, tmp_path / "sharded", Shard(i, 2), show_progress=False)

    def tree(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    whole, sharded = tree(tmp_path / "whole"), tree(tmp_path / "sharded")
    assert len(whole) == 4 * (2 * 4 + 1) + 1
    assert whole.keys() == sharded.keys()
    assert [k for k in whole if whole[k] != sharded[k]] == []
    summary = run_dataset(cfg, tmp_path / "whole", show_progress=False)  # complete: nothing to do
    assert summary == {"rendered": 0, "skipped": 4, "seconds": summary["seconds"]}


def test_dataset_of_one_animal_keeps_its_proportions(tmp_path):
    from ponymitsuba.dataset.video import _Clip
    from ponymitsuba.instance import prepare_instance

    def rest(cfg, i):
        return _Clip(cfg.clip_config(i), np.random.default_rng(i)).rest

    drawn, fixed = DatasetConfig(clips=2), DatasetConfig(clips=2, mesh="builtin:0")
    assert np.abs(rest(drawn, 0) - rest(drawn, 1)).max() > 1e-2  # proportions drawn per clip
    builtin0 = prepare_instance("builtin:0", skinning="public").mesh.vertices
    for i in range(2):
        assert np.array_equal(rest(fixed, i), builtin0)
    for bad in ("builtin:x", str(tmp_path / "nope.ply")):
        with pytest.raises(InputError, match="not found"):
            run_dataset(DatasetConfig(clips=1, mesh=bad), tmp_path / "bad", show_progress=False)


def test_video_shards_assemble_the_same_clip(tmp_path):
    cfg = dict(gait="walk", frames=4, resolution=32, spp=2, seed=9)
    run_video(VideoConfig(**cfg), tmp_path / "whole")
    first = run_video(VideoConfig(**cfg), tmp_path / "sharded", Shard(0, 2))
    assert first["rendered"] == 2 and not (tmp_path / "sharded" / "ground_truth.json").exists()
    run_video(VideoConfig(**cfg), tmp_path / "sharded", Shard(1, 2))

    def tree(root):
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    whole, sharded = tree(tmp_path / "whole"), tree(tmp_path / "sharded")
    assert whole.keys() == sharded.keys() and [k for k in whole if whole[k] != sharded[k]] == []
    assert run_video(VideoConfig(**cfg), tmp_path / "whole")["rendered"] == 0  # resumes: nothing left


def test_bad_video_input(tmp_path):
    from ponymitsuba.data.gaits import GaitParams, generate_motion, save_motion

    with pytest.raises(InputError, match="resolution"):
        run_video(VideoConfig(resolution=0), tmp_path / "a")
    with pytest.raises(InputError, match="missing.npz.*not found"):
        run_video(VideoConfig(source="mesh_sequence", sequence=str(tmp_path / "missing.npz")), tmp_path / "b")
    motion_path = tmp_path / "motion.json"
    save_motion(motion_path, generate_motion(GaitParams.sample("walk", 0), 4))
    doc = json.loads(motion_path.read_text())
    bad = tmp_path / "bad_motion.json"
    broken = json.loads(json.dumps(doc))
    for key, value in broken.items():
        if isinstance(value, list) and value and isinstance(value[0], list) and len(value[0]) == 20:
            broken[key] = [frame[:19] for frame in value]  # 19 bones
    bad.write_text(json.dumps(broken))
    with pytest.raises(InputError, match="bad_motion.json"):
        run_video(VideoConfig(source="motion", motion=str(bad), frames=2, resolution=32, spp=1), tmp_path / "c")
    from ponymitsuba.dataset.turntable import TurntableConfig, run_turntable

    with pytest.raises(InputError, match="bad_motion.json"):
        run_turntable(TurntableConfig(pose=str(bad), azimuth_steps=1, resolution=16, spp=1), tmp_path / "d", show_progress=False)
