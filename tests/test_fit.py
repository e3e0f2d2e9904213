"""`ponymitsuba fit` (first version): a synthetic clip of a known animal is fitted through the mask losses."""

import json

import numpy as np
import pytest
from PIL import Image

from ponymitsuba.dataset.video import VideoConfig, run_video
from ponymitsuba.errors import InputError
from ponymitsuba.mesh.io import load_mesh
from ponymitsuba.train.fit import FitConfig, fit_clip


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    run_video(VideoConfig(gait="walk", frames=3, resolution=96, spp=4, seed=2), root / "clip")
    mesh = json.loads((root / "clip" / "ground_truth.json").read_text())["source"]["mesh"]
    cfg = FitConfig(resolution=64, coarse_resolution=48, hypotheses=4, hypothesis_steps=15, candidates=1, candidate_steps=15, pose_library=False, coarse_candidates=1, coarse_steps=40, fine_steps=25, polish_steps=10)
    metrics = fit_clip(root / "clip", mesh, root / "out", cfg, show_progress=False)
    return root, mesh, metrics


def test_fit_reaches_the_masks(fitted):
    _, _, metrics = fitted
    # The short CI schedule at 64 px reached 0.57 (the default schedule at 128 px: 0.79 on a
    # 4-frame clip); the starting pose scores 0.15.
    assert metrics["mask_iou"] > 0.5, metrics


def test_poses_project_the_written_meshes_onto_the_full_frame_masks(fitted):
    root, mesh, _ = fitted
    poses = json.loads((root / "out" / "poses.json").read_text())
    assert len(poses["frames"]) == 3
    for record in poses["frames"]:
        frame = record["frame"]
        posed = load_mesh(root / "out" / "meshes" / f"{frame:07d}.ply")
        assert posed.num_vertices > 1000  # the input mesh, every vertex
        homo = np.concatenate([posed.vertices, np.ones((posed.num_vertices, 1))], 1) @ np.array(record["projection"]).T
        uv = homo[:, :2] / homo[:, 2:3]
        mask = np.asarray(Image.open(root / "clip" / f"{frame:07d}_mask.png")) >= 128
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 96) & (uv[:, 1] >= 0) & (uv[:, 1] < 96)
        assert inside.mean() > 0.95
        px = uv[inside].astype(int)
        assert mask[px[:, 1], px[:, 0]].mean() > 0.7  # the posed vertices land on the animal in the original frame
    metrics = json.loads((root / "out" / "metrics.json").read_text())
    assert len(metrics["mask_iou_per_frame"]) == 3
    phases = metrics["search"]["seconds"]  # where the time went
    assert {"headings", "candidates", "coarse", "fine", "bone_search", "polish"} <= phases.keys()
    assert len(metrics["search"]["bone_search"]) == 3  # halfway and at the end of the coarse stage, after the fine stage
    assert 0 < sum(phases.values()) <= metrics["seconds"] + 0.05 * len(phases)
    assert len(list((root / "out" / "overlays").glob("*.png"))) == 3
    elevations = metrics["search"]["camera_elevation_deg"]  # where the fit put the camera, per frame
    assert len(elevations) == 3 and all(-90.0 <= e <= 90.0 for e in elevations)


@pytest.mark.parametrize("finish", [False, True])
def test_two_finalists_go_through_the_coarse_stage_and_the_lower_loss_goes_on(fitted, tmp_path, monkeypatch, finish):
    """Both finalists get the coarse stage; the fine stage runs on the lower-loss one, or with
    `finish_finalists` on both before the choice."""
    root, mesh, _ = fitted
    runs = _record_optimiser_runs(monkeypatch)
    cfg = _tiny_schedule(fine_steps=3, finish_finalists=finish)
    log = fit_clip(root / "clip", mesh, tmp_path / "two", cfg, show_progress=False)["search"]
    assert [f["candidate_rank"] for f in log["finalists"]] == [0, 1]  # the best two candidates, in order
    losses = [f["loss"] for f in log["finalists"]]
    assert log["finalist"] == int(np.argmin(losses))
    assert [r[:2] for r in runs].count((3, 48)) == (2 if finish else 1)  # fine stages (the only runs of 3 steps at 48 px)


def test_each_finalist_is_logged_with_its_candidate_the_lowest_losses_first(fitted, tmp_path):
    root, mesh, _ = fitted
    cfg = _tiny_schedule(fine_steps=1, candidates=2)  # 2 headings and their twins: 4 candidates, 2 finalists
    log = fit_clip(root / "clip", mesh, tmp_path / "candidates", cfg, show_progress=False)["search"]
    candidates = log["candidates"]
    assert len(candidates) == 4 and {c["depth_flipped"] for c in candidates} == {False, True}
    order = sorted(range(4), key=lambda i: (candidates[i]["loss"], i))
    assert [f["candidate"] for f in log["finalists"]] == order[:2]


def _tiny_schedule(**settings) -> FitConfig:
    """A schedule of a few steps a stage (two headings, their twins, two finalists) with the
    discrete searches off, for the tests of the schedule's wiring; `settings` override it."""
    base = dict(resolution=48, coarse_resolution=32, hypotheses=2, hypothesis_steps=2, candidates=1, candidate_steps=2, pose_library=False,
                coarse_steps=4, coarse_candidates=2, bone_search=False, leg_swaps=False, tail_root_search=False, propagate_reach=0)
    return FitConfig(**{**base, **settings})


def _record_optimiser_runs(monkeypatch) -> list:
    """Every `Optimiser.run` of the fits made after this: (steps, the targets' resolution, id of the
    Adam it went on with or None for a new one, id of the model)."""
    import torch

    from ponymitsuba.train.fit import Optimiser

    runs, run = [], Optimiser.run

    def recording(self, model, params, steps, targets, *args, **kwargs):
        runs.append((steps, targets.resolution, id(params) if isinstance(params, torch.optim.Optimizer) else None, id(model)))
        return run(self, model, params, steps, targets, *args, **kwargs)

    monkeypatch.setattr(Optimiser, "run", recording)
    return runs


def test_the_fine_race_finishes_only_the_finalist_with_the_lowest_loss_after_it(fitted, tmp_path, monkeypatch):
    """`fine_race_steps`: every finalist gets that many fine steps and is scored; only the lowest
    loss goes on with its own Adam (its moments kept) for the rest of the fine stage. With
    `fine_score_every` each finalist's scores along the way are logged."""

    from ponymitsuba.train.fit import run_length

    root, mesh, _ = fitted
    runs = _record_optimiser_runs(monkeypatch)
    cfg = _tiny_schedule(fine_steps=5, fine_race_steps=2, fine_score_every=1)
    log = fit_clip(root / "clip", mesh, tmp_path / "race", cfg, show_progress=False)["search"]
    fine = [r for r in runs if r[1] == 48]
    assert [r[0] for r in fine] == [1, 1, 1, 1, 1, 1, 1]  # scored after each step: 2 finalists x 2, then the winner's 3
    assert len({r[2] for r in fine[:2]}) == 1 and len({r[2] for r in fine[2:4]}) == 1 and fine[0][2] != fine[2][2]
    losses = [f["loss"] for f in log["finalists"]]
    assert log["finalist"] == int(np.argmin(losses)) and [f["fine_steps"] for f in log["finalists"]] == [2, 2]
    winner = log["finalist"]
    assert fine[4][2] == fine[2 * winner][2]  # the winner's own Adam goes on
    assert [s["steps"] for s in log["fine_scores"][winner]] == [1, 2, 3, 4, 5] and [s["steps"] for s in log["fine_scores"][1 - winner]] == [1, 2]
    assert log["fine_scores"][winner][1]["loss"] == pytest.approx(losses[winner])  # the race's score is the one logged at its end
    assert run_length(cfg) == 2 * 2 + 2 * 2 + 2 * 4 + 2 * 2 + 3  # headings, candidates, coarse, the race, the winner's rest
    assert sum(r[0] for r in runs) == run_length(cfg)


def test_the_candidates_brief_fits_step_the_bones_at_their_own_rate(fitted, tmp_path, monkeypatch):
    """`candidate_articulation_lr_scale`: the candidates' articulated steps take the articulation's Adam group
    at `lr` times it, the coarse stage's at `lr` times `articulation_lr_scale`; None: both the latter."""
    from ponymitsuba.train.fit import Optimiser

    root, mesh, _ = fitted
    rates, run = [], Optimiser.run

    def recording(self, model, params, steps, targets, articulate, *args, **kwargs):
        if articulate and isinstance(params, list):  # a new Adam of an articulated stage: its articulation group's rate
            rates.append(next(g["lr"] for g in params if any(p is model.articulation for p in g["params"])))
        return run(self, model, params, steps, targets, articulate, *args, **kwargs)

    monkeypatch.setattr(Optimiser, "run", recording)
    for scale, candidate_rate in ((3.0, 0.03 * 3.0), (None, 0.03 * 10.0)):
        rates.clear()
        fit_clip(root / "clip", mesh, tmp_path / f"rate{scale}", _tiny_schedule(candidate_articulation_lr_scale=scale), show_progress=False)
        assert rates[:2] == pytest.approx([candidate_rate] * 2)  # the best heading as seen and depth-flipped
        assert rates[2:] == pytest.approx([0.03 * 10.0] * (len(rates) - 2)) and len(rates) > 2  # the finalists' coarse halves


def test_a_deterministic_fit_is_bit_identical_to_the_next_run_of_its_seed(fitted, tmp_path):
    """`deterministic`: two fits of one seed write the same poses and losses to the last bit (with
    drjit's threads a step's atomic sums part them from the second step on, in the 7th digit),
    and the kernels' thread count is restored after the fit."""
    import drjit as dr

    root, mesh, _ = fitted
    threads = dr.thread_count()
    cfg = _tiny_schedule(deterministic=True)  # without it these two fits part (poses.json differs)
    runs = [fit_clip(root / "clip", mesh, tmp_path / name, cfg, show_progress=False) for name in ("a", "b")]
    assert dr.thread_count() == threads
    assert (tmp_path / "a" / "poses.json").read_bytes() == (tmp_path / "b" / "poses.json").read_bytes()
    losses = [[h["loss"] for h in run["search"]["headings"]] + [f["loss"] for f in run["search"]["finalists"]] for run in runs]
    assert losses[0] == losses[1] and runs[0]["mask_iou"] == runs[1]["mask_iou"]


def test_a_finalist_rerun_starts_where_the_first_finalist_started_and_takes_its_own_path(fitted, tmp_path, monkeypatch):
    """`finalist_reruns=1`: a third finalist begins its coarse stage from the first finalist's state
    as it was before that finalist's own coarse stage, its Adam steps take other samples (the
    losses after the coarse stage differ), it races like the others and is logged as a rerun."""
    import torch

    from ponymitsuba.train.fit import Optimiser, run_length

    root, mesh, _ = fitted
    starts, ends = [], []
    run = Optimiser.run

    def recording(self, model, params, steps, targets, *args, **kwargs):
        if steps == 2 and targets.resolution == 32 and not isinstance(params, torch.optim.Optimizer) and len(params) > 2:  # a coarse half
            starts.append(model.articulation.detach().clone())
        loss = run(self, model, params, steps, targets, *args, **kwargs)
        ends.append((steps, targets.resolution, loss))
        return loss

    monkeypatch.setattr(Optimiser, "run", recording)
    cfg = _tiny_schedule(fine_steps=3, fine_race_steps=1, finalist_reruns=1)
    log = fit_clip(root / "clip", mesh, tmp_path / "rerun", cfg, show_progress=False)["search"]
    assert [(f["candidate_rank"], f["rerun"]) for f in log["finalists"]] == [(0, False), (1, False), (0, True)]
    assert [f["fine_steps"] for f in log["finalists"]] == [1, 1, 1]  # the race
    # the 2 candidates' brief fits, then each finalist's coarse stage in two halves (2 steps at 32 px each)
    assert len(starts) == 2 + 6
    starts = starts[2:]
    assert torch.equal(starts[0], starts[4]) and not torch.equal(starts[0], starts[2])
    coarse = [loss for steps, resolution, loss in ends if (steps, resolution) == (2, 32)][-6:]
    assert coarse[1] != coarse[5]  # the same start, other samples: another path
    assert run_length(cfg) == 2 * 2 + 2 * 2 + 3 * 4 + 3 * 1 + 2
    assert log["finalist"] == int(np.argmin([f["loss"] for f in log["finalists"]]))

def test_each_start_tries_its_best_library_motions_as_candidates(fitted, tmp_path):
    root, mesh, _ = fitted
    cfg = FitConfig(resolution=48, coarse_resolution=32, hypotheses=1, hypothesis_steps=2, candidates=1, candidate_steps=2, library_motions=2, coarse_candidates=1,
                    coarse_steps=2, fine_steps=1, bone_search=False, leg_swaps=False, tail_root_search=False)
    log = fit_clip(root / "clip", mesh, tmp_path / "motions", cfg, show_progress=False)["search"]
    assert [(c["depth_flipped"], c["motion"]) for c in log["candidates"]] == [(False, 0), (False, 1), (True, 2), (True, 3)]
    for first, second in (log["library_poses"][:2], log["library_poses"][2:]):  # per start: its two best, best first
        assert first["adopted"] and second["adopted"] and first["loss"] <= second["loss"]
        assert (first["gait"], first["lead"], first["phase0"], first["phase_step"]) != (second["gait"], second["lead"], second["phase0"], second["phase_step"])


def test_restarts_write_the_run_with_the_lowest_loss(fitted, tmp_path, monkeypatch):
    from ponymitsuba.train.fit import schedule

    root, mesh, _ = fitted
    runs = []
    fit_once = schedule.fit_once

    def recording(ctx, bar):
        model, log = fit_once(ctx, bar)
        runs.append((ctx.cfg.seed, model.root_rotation.detach().clone()))
        return model, log

    monkeypatch.setattr(schedule, "fit_once", recording)
    cfg = FitConfig(resolution=48, coarse_resolution=32, hypotheses=2, hypothesis_steps=2, candidates=1, candidate_steps=2, pose_library=False, coarse_candidates=1,
                    coarse_steps=4, fine_steps=2, bone_search=False, leg_swaps=False, tail_root_search=False, restarts=3, seed=5)
    log = fit_clip(root / "clip", mesh, tmp_path / "restarts", cfg, show_progress=False)["search"]
    assert [r["seed"] for r in log["restarts"]] == [5, 6, 7] == [seed for seed, _ in runs]
    chosen = int(np.argmin([r["loss"] for r in log["restarts"]]))
    assert log["restart"] == chosen
    written = json.loads((tmp_path / "restarts" / "poses.json").read_text())
    assert written["config"]["seed"] == 5 and written["config"]["restarts"] == 3  # the user's config
    np.testing.assert_allclose([f["root_pose"]["axis_angle"] for f in written["frames"]], runs[chosen][1].numpy(), atol=1e-6)
    for bad in ({"restarts": 0}, {"library_motions": 0}, {"propagate_reach": -1}, {"library_phases": 1}, {"library_max_step": 0.6},
                {"heading_elevation_deg": 91.0}, {"articulation_lr_scale": 0.0}, {"candidate_articulation_lr_scale": float("nan")}):
        with pytest.raises(InputError, match=next(iter(bad))):
            fit_clip(root / "clip", mesh, tmp_path / "bad", FitConfig(**bad), show_progress=False)


@pytest.mark.parametrize("elevation", [0.0, 15.0, -30.0])
def test_a_heading_root_is_its_yaw_seen_from_its_elevation_and_its_depth_twin_from_as_far_below(elevation):
    """`heading_root`: a level camera looks down on the animal by the asked elevation (`camera_elevation_deg`),
    for any yaw, and a camera pitched down by 25 degrees by 25 more: the yaw's pose turned about the
    camera's right axis; elevation 0 is the plain yaw. The depth-flipped twin (`depth_flipped_root`) is
    seen from as far below."""
    import math

    import torch
    from scipy.spatial.transform import Rotation

    from ponymitsuba.model.heads import viewpoint_rotation
    from ponymitsuba.scenes.camera import Camera
    from ponymitsuba.train.fit.model import camera_elevation_deg, depth_flipped_root
    from ponymitsuba.train.fit.schedule import heading_root

    level = Camera().world_to_camera  # the fit's default camera
    def turned(degrees: list[float]):
        camera = level.copy()
        pitch, yaw = (Rotation.from_euler(axis, angle, degrees=True).as_matrix() for axis, angle in zip("xy", degrees))
        camera[:3, :3] = pitch @ yaw @ level[:3, :3]  # turned about the vertical, then pitched about its own right axis
        return camera

    for camera, pitch in ((level, 0.0), (turned([0.0, 40.0]), 0.0), (turned([25.0, 40.0]), 25.0)):
        for yaw in (0.0, 1.0, 4.0):
            root = heading_root(yaw, elevation, camera)[None]
            assert camera_elevation_deg(root, camera) == pytest.approx([elevation + pitch], abs=1e-4)
            assert camera_elevation_deg(depth_flipped_root(root, camera), camera) == pytest.approx([-elevation - pitch], abs=1e-4)
    for yaw in (0.0, 1.0, 4.0):  # the yaw's pose, then turned about the camera's right axis (world x) alone
        tilt = Rotation.from_rotvec(heading_root(yaw, elevation, level).numpy()) * Rotation.from_rotvec([0.0, yaw, 0.0]).inv()
        assert tilt.as_rotvec() == pytest.approx([math.radians(elevation), 0.0, 0.0], abs=1e-6)
        stage1 = viewpoint_rotation(torch.tensor(-yaw, dtype=torch.float64), torch.tensor(math.radians(elevation), dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64))
        assert Rotation.from_rotvec(heading_root(yaw, elevation, level).numpy()).as_matrix() == pytest.approx(stage1.numpy(), abs=1e-6)  # stage 1's viewpoint
    assert all(torch.equal(heading_root(yaw, 0.0, level), torch.tensor([0.0, yaw, 0.0])) for yaw in (1.0, 4.0))  # the parameters before, past pi too


def test_mirrored_legs_pose_the_mirror_image():
    """Exchanging and mirroring the legs' rotations poses the mirror image (x -> -x) of a symmetric animal."""
    import torch

    from ponymitsuba.mesh.procedural import make_quadruped
    from ponymitsuba.rig.rotations import constrain_articulation
    from ponymitsuba.rig.skeleton import build_skeleton
    from ponymitsuba.rig.skinning import posed_joints
    from ponymitsuba.train.fit import mirrored_legs

    vertices = make_quadruped().vertices
    symmetric = np.concatenate([vertices, vertices * [-1.0, 1.0, 1.0]])
    skeleton = build_skeleton(symmetric)
    joints = skeleton.joints
    mirror = torch.tensor([-1.0, 1.0, 1.0])
    # Joint j's mirror partner: legs FL <-> FR and BL <-> BR (3 joints each from joint 9), spine joints themselves.
    partner = list(range(9)) + [9 + 3 * {0: 3, 1: 2, 2: 1, 3: 0}[j // 3] + j % 3 for j in range(12)]
    assert torch.allclose(joints * mirror, joints[partner], atol=1e-5)  # the rest skeleton is symmetric
    raw = torch.zeros(20, 3)
    raw[8:] = torch.randn(12, 3, generator=torch.Generator().manual_seed(0)) * 8.0
    posed = posed_joints(joints, skeleton, constrain_articulation(raw))
    posed_mirrored = posed_joints(joints, skeleton, constrain_articulation(mirrored_legs(raw, ("front", "back"))))
    assert (posed - joints).abs().max() > 0.1  # the legs did move
    assert torch.allclose(posed_mirrored, (posed * mirror)[partner], atol=1e-4)
    only_front = posed_joints(joints, skeleton, constrain_articulation(mirrored_legs(raw, ("front",))))
    back = list(range(12, 18))  # joints of the back legs (BL, BR)
    assert torch.allclose(only_front[back], posed[back], atol=1e-6) and not torch.allclose(only_front, posed)


def test_mirrored_pose_mirrors_every_posed_joint_of_a_symmetric_skeleton():
    """`mirrored_pose`: the whole pose (spine bones turned to the side and twisted, legs moved) mirrored
    through the animal's left-right plane poses every joint at its partner's mirror image; twice, the pose."""
    import torch

    from ponymitsuba.mesh.procedural import make_quadruped
    from ponymitsuba.rig.rotations import constrain_articulation
    from ponymitsuba.rig.skeleton import build_skeleton
    from ponymitsuba.rig.skinning import posed_joints
    from ponymitsuba.train.fit import mirrored_pose

    vertices = make_quadruped().vertices
    skeleton = build_skeleton(np.concatenate([vertices, vertices * [-1.0, 1.0, 1.0]]))
    joints = skeleton.joints
    mirror = torch.tensor([-1.0, 1.0, 1.0])
    partner = list(range(9)) + [9 + 3 * {0: 3, 1: 2, 2: 1, 3: 0}[j // 3] + j % 3 for j in range(12)]
    raw = torch.randn(20, 3, generator=torch.Generator().manual_seed(1)) * 4.0
    posed = posed_joints(joints, skeleton, constrain_articulation(raw))
    assert (posed[:9] * mirror - posed[:9]).abs().max() > 0.05  # the spine left its midline
    torch.testing.assert_close(posed_joints(joints, skeleton, constrain_articulation(mirrored_pose(raw))), (posed * mirror)[partner], atol=1e-4, rtol=0)
    torch.testing.assert_close(mirrored_pose(mirrored_pose(raw)), raw)


def _three_quarter_view(cfg, fov=25.0, translation=0.0, resolution=64, frames=2):
    """`_crossing_legs_view` at three quarters, moved `translation` towards the camera (at 10), the model
    posed as the truth; returns (ctx, the posed model, targets rendered from it)."""
    import math

    import torch

    ctx, model, truth, targets = _crossing_legs_view(cfg, frames, resolution, yaw=math.pi / 4, translation=translation, fov=fov)
    with torch.no_grad():
        model.articulation.copy_(truth)
    return ctx, model, targets


def test_the_depth_twin_casts_the_silhouette_up_to_perspective_with_the_other_side_shown():
    """`make_depth_twin`: the posed animal mirrored through the plane facing the camera. From 80 away
    (nearly orthographic) its silhouette is the fit's own; from the fit's 10, perspective sets them
    apart; its root is turned to the mirrored heading, its legs' sides exchanged."""
    import copy

    import torch
    from scipy.spatial.transform import Rotation

    from ponymitsuba.rig.skeleton import FRONT_LEFT, FRONT_RIGHT, mid_bone
    from ponymitsuba.train.fit import make_depth_twin, render_clip

    ious = {}
    for distance, fov, translation in (("far", 3.2, -70.0), ("near", 25.0, 0.0)):
        ctx, model, _ = _three_quarter_view(FitConfig(rgb_weight=0.0), fov, translation)
        twin = copy.deepcopy(model)
        make_depth_twin(ctx, model, twin)
        with torch.no_grad():
            own_alpha, twin_alpha = (render_clip(ctx, m, m.vertices(ctx.rest), 64, False, seed=1)[..., 3] > 0.5 for m in (model, twin))
        ious[distance] = float((own_alpha & twin_alpha).sum() / (own_alpha | twin_alpha).sum())
    assert ious["far"] >= 0.95 and ious["near"] < ious["far"] - 0.1, ious
    forward = Rotation.from_rotvec(twin.root_rotation.detach().double().numpy()).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(forward, [[np.sin(np.pi / 4), 0.0, -np.cos(np.pi / 4)]] * 2, atol=1e-5)  # the heading's depth mirrored
    own, mirrored = model.to_angles(model.articulation.detach()), twin.to_angles(twin.articulation.detach())
    torch.testing.assert_close(mirrored[:, mid_bone(FRONT_LEFT), 0], own[:, mid_bone(FRONT_RIGHT), 0])


def test_a_fit_on_the_depth_twin_of_the_truth_takes_the_twin_of_its_twin_once_both_settle():
    """`keep_depth_side`: a fit that ended on the truth's depth twin, and the twin of that fit (the
    truth) settled as many steps beside it: the twin's loss is lower and the fit takes it; a fit on
    the truth keeps its side."""
    import copy

    from ponymitsuba.train.fit import Optimiser, keep_depth_side, make_depth_twin, score, stage_params

    class Bar:
        def update(self, steps):
            pass

    cfg = FitConfig(rgb_weight=0.0, fine_lr=0.003)
    ctx, truth, targets = _three_quarter_view(cfg)
    ctx.fine = targets
    wrong = copy.deepcopy(truth)
    make_depth_twin(ctx, truth, wrong)
    assert score(ctx, wrong, 0) > score(ctx, truth, 0)
    for start, expected in ((wrong, True), (truth, False)):
        model, twin = copy.deepcopy(start), copy.deepcopy(start)
        make_depth_twin(ctx, model, twin)
        steps = Optimiser(ctx, Bar())
        for side in (model, twin):
            steps.run(side, stage_params(side, True, False, cfg, lr=cfg.fine_lr), 6, targets, True, False)
        entry = keep_depth_side(ctx, model, twin, seed=4)
        assert entry["adopted"] is expected and (entry["twin_loss"] < entry["loss"]) is expected, entry
        assert score(ctx, model, 0) < score(ctx, wrong, 0)  # the side kept is the truth's


def test_the_depth_twin_test_settles_the_twin_beside_the_finished_fit_and_logs_its_choice(fitted, tmp_path, monkeypatch):
    """`depth_twin_steps`: on the finished fit, its depth twin and the fit itself make that many fine
    steps each (the fit on with its fine stage's Adam); the choice is logged with both losses, the time
    under `depth_twin`, and the progress bar counts the steps. A negative count is named."""
    from ponymitsuba.train.fit import run_length

    root, mesh, _ = fitted
    runs = _record_optimiser_runs(monkeypatch)
    cfg = _tiny_schedule(hypotheses=1, coarse_candidates=1, fine_steps=4, depth_twin_steps=3)
    metrics = fit_clip(root / "clip", mesh, tmp_path / "twin", cfg, show_progress=False)
    entry, = metrics["search"]["depth_twin"]
    assert entry["steps"] == 3 and entry["adopted"] == (entry["twin_loss"] < entry["loss"]), entry
    assert "depth_twin" in metrics["search"]["seconds"]
    fine_stage, twin_steps, own_steps = runs[-3:]
    assert twin_steps[0] == own_steps[0] == 3 and twin_steps[3] != own_steps[3]  # two models, as many steps each
    assert fine_stage[2] is not None and own_steps[2] == fine_stage[2] and twin_steps[2] is None  # the fit on with its fine Adam, the twin a new one
    assert sum(r[0] for r in runs) == run_length(cfg) == run_length(_tiny_schedule(hypotheses=1, coarse_candidates=1, fine_steps=4)) + 6
    with pytest.raises(InputError, match="depth_twin_steps"):
        fit_clip(root / "clip", mesh, tmp_path / "bad", FitConfig(depth_twin_steps=-1), show_progress=False)


def _mask_targets(alpha):
    """Fit targets [T, R, R] from rendered alpha: the thresholded masks, both distance transforms
    (as `clip_targets` reads them from a clip), no colour."""
    import torch

    from ponymitsuba.losses import exterior_distance_transform, interior_distance_transform
    from ponymitsuba.train.fit import Targets

    masks = (alpha > 0.5).float()
    dts = torch.stack([exterior_distance_transform(masks), interior_distance_transform(masks)], 1)  # [T, 2, R, R]
    return Targets(masks, dts, torch.zeros(*masks.shape, 3), masks.shape[-1])


def _side_view(cfg, resolution, frames, fov=25.0):
    """The built-in animal in a fit context (crop camera at `resolution`) and a model of `frames`
    frames seen from the side (its legs apart in the image)."""
    import math

    import torch

    from ponymitsuba.instance import builtin_instance
    from ponymitsuba.scenes.camera import Camera
    from ponymitsuba.train.fit import ClipModel, FitContext

    instance = builtin_instance(0, skinning="public")
    ctx = FitContext(cfg, instance, fov, world_to_camera=Camera(width=resolution, height=resolution).world_to_camera)
    model = ClipModel(instance, frames, refine=False, proportions=False, max_angle_deg=cfg.max_angle_deg)
    with torch.no_grad():
        model.root_rotation[:, 1] = math.pi / 2
    return ctx, model


def _target_alpha(ctx, model, truth, resolution):
    """Alpha [T, R, R] of `model` posed with the Euler angles `truth` (a mask render, seed 1)."""
    import torch

    from ponymitsuba.train.fit import render_clip

    with torch.no_grad():
        return render_clip(ctx, model, model.vertices(ctx.rest, rotations=truth), resolution, False, seed=1)[..., 3]


def test_bone_search_finds_a_leg_pose_the_masks_give_no_gradient_towards():
    """A front leg swung forward in the target, straight in the fit: the per-frame grid search
    (`_search_bones`) puts it back where the target has it, scored by the mask losses alone."""
    import math

    import torch

    from ponymitsuba.rig.skeleton import FRONT_LEFT, mid_bone, top_bone
    from ponymitsuba.train.fit import search_bones

    resolution, frames = 64, 2
    hip, knee = top_bone(FRONT_LEFT), mid_bone(FRONT_LEFT)
    ctx, model = _side_view(FitConfig(rgb_weight=0.0), resolution, frames)
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, hip, 0] = math.radians(-35.0)  # front left hip, a value on the search grid
        truth[:, knee, 0] = math.radians(25.0)  # its knee
    targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))

    changed = search_bones(ctx, model, targets, seed=3)

    found = model.to_angles(model.articulation.detach())
    assert changed["front_left"] == frames, changed
    np.testing.assert_allclose(np.degrees(found[:, hip, 0].numpy()), -35.0, atol=0.5)
    np.testing.assert_allclose(np.degrees(found[:, knee, 0].numpy()), 25.0, atol=0.5)


def test_the_mid_foot_leg_grid_finds_a_foreleg_bent_at_its_two_lower_joints():
    """`leg_grid="mid_foot"`: the target's front left leg is bent at its middle and foot bones (values on
    that grid, the top bone straight), the fit's leg straight: the search puts both back and leaves
    the top bone alone; the groups name those two bones for every leg ("both": after the top and middle bones' groups)."""
    import math

    import torch

    from ponymitsuba.rig.skeleton import FRONT_LEFT, LEG_NAMES, foot_bone, mid_bone, top_bone
    from ponymitsuba.train.fit import bone_search_groups, search_bones

    with pytest.raises(InputError, match="leg_grid must be one of"):
        FitConfig(leg_grid="hips").validate()
    groups = dict(bone_search_groups(True, 90.0, "mid_foot"))
    both = dict(bone_search_groups(True, 90.0, "both"))
    for leg, name in enumerate(LEG_NAMES):
        assert [(bone, axis) for bone, axis, _ in groups[name]] == [(mid_bone(leg), 0), (foot_bone(leg), 0)]
        assert both[name] == dict(bone_search_groups(True, 90.0, "top_mid"))[name] and both[f"{name}_lower"] == groups[name]
    resolution, frames = 64, 2
    mid, foot, top = mid_bone(FRONT_LEFT), foot_bone(FRONT_LEFT), top_bone(FRONT_LEFT)
    ctx, model = _side_view(FitConfig(rgb_weight=0.0, leg_grid="mid_foot"), resolution, frames)
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, mid, 0] = math.radians(-35.0)
        truth[:, foot, 0] = math.radians(50.0)
    targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))

    changed = search_bones(ctx, model, targets, seed=3)

    found = np.degrees(model.to_angles(model.articulation.detach()).numpy())
    assert changed["front_left"] == frames, changed
    np.testing.assert_allclose(found[:, mid, 0], -35.0, atol=0.5)
    np.testing.assert_allclose(found[:, foot, 0], 50.0, atol=0.5)
    np.testing.assert_allclose(found[:, top, 0], 0.0, atol=1e-3)

@pytest.mark.parametrize("search_faces", [None, 2500])
def test_split_tail_search_finds_a_tail_pose_in_fewer_renders(search_faces):
    """The target's tail is raised (base flexion), its tip bent the other way and the base
    turned sideways by 15 degrees, all on the search grids: the split search (the two flexions on one grid,
    then the side angle) finds all three, scoring 53 poses a frame instead of the joint grid's 240; also
    on a 2,500-face search mesh (the target rendered on the whole fit mesh; at 1,500 faces the tip was
    lost: docs/experiments/2026-12-21-fit-search-mesh-race.md)."""
    import math

    import torch

    from ponymitsuba.rig.skeleton import TAIL_BASE, TAIL_TIP
    from ponymitsuba.train.fit import BONE_SEARCH_GROUPS, SPLIT_TAIL_BONE_SEARCH_GROUPS, search_bones

    def poses(groups, names):
        return sum(math.prod(len(grid) for _, _, grid in entries) for name, entries in groups if name in names)

    assert poses(SPLIT_TAIL_BONE_SEARCH_GROUPS, ("tail", "tail_side")) == 53 and poses(BONE_SEARCH_GROUPS, ("tail",)) == 240
    resolution, frames = 64, 2
    ctx, model = _side_view(FitConfig(rgb_weight=0.0, split_tail_search=True, search_faces=search_faces), resolution, frames)
    assert (ctx.search_faces is None) == (search_faces is None)
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, TAIL_BASE, 0] = math.radians(-30.0)
        truth[:, TAIL_TIP, 0] = math.radians(35.0)
        truth[:, TAIL_BASE, 1] = math.radians(15.0)
    targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))

    changed = search_bones(ctx, model, targets, seed=3)

    found = np.degrees(model.to_angles(model.articulation.detach()).numpy())
    assert changed["tail"] == frames and changed["tail_side"] == frames, changed
    np.testing.assert_allclose(found[:, TAIL_BASE, 0], -30.0, atol=0.5)
    np.testing.assert_allclose(found[:, TAIL_TIP, 0], 35.0, atol=0.5)
    np.testing.assert_allclose(np.abs(found[:, TAIL_BASE, 1]), 15.0, atol=0.5)  # towards or away from this side camera: barely told apart


def test_propagation_carries_a_part_from_the_frames_that_found_it_into_one_that_did_not():
    """Every target frame has the front left leg in one pose off every search grid (twist
    included); the fit has it in all frames but one, where the leg is straight:
    `_propagate_parts` copies the leg's angles into that frame from a neighbour, exactly, and
    leaves the other parts and frames alone."""
    import math

    import torch

    from ponymitsuba.rig.skeleton import FRONT_LEFT, foot_bone, leg_bones, mid_bone, top_bone
    from ponymitsuba.train.fit import propagate_parts

    resolution, frames, fov, astray = 64, 4, 12.0, 2
    leg = slice(foot_bone(FRONT_LEFT), top_bone(FRONT_LEFT) + 1)
    assert list(range(20))[leg] == list(leg_bones(FRONT_LEFT))
    ctx, model = _side_view(FitConfig(rgb_weight=0.0, propagate_reach=2), resolution, frames, fov)
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, top_bone(FRONT_LEFT)] = torch.tensor([math.radians(-40.0), math.radians(7.0), math.radians(-9.0)])  # hip, with side and twist
        truth[:, mid_bone(FRONT_LEFT), 0] = math.radians(62.0)
        truth[:, foot_bone(FRONT_LEFT), 0] = math.radians(-71.0)
        target = _target_alpha(ctx, model, truth, resolution)
        posed = model.to_raw(truth)
        posed[astray, leg] = 0.0  # the leg straight in one frame
        model.articulation.copy_(posed)
    targets = _mask_targets(target)

    changed = propagate_parts(ctx, model, targets, seed=3)

    assert changed["front_left"] >= 1, changed
    found = model.articulation.detach()
    expected = model.to_raw(truth)
    torch.testing.assert_close(found[astray, leg], expected[astray, leg])
    keep = [t for t in range(frames) if t != astray]
    torch.testing.assert_close(found[keep], expected[keep])  # the frames that had it keep it (copies of it at most)
    torch.testing.assert_close(found[:, : leg.start], expected[:, : leg.start])
    torch.testing.assert_close(found[:, leg.stop :], expected[:, leg.stop :])


@pytest.mark.parametrize("split_tail", [False, True])
def test_tail_root_search_finds_the_pivot_the_target_was_posed_with(split_tail):
    """The target's tail bone pivots 0.3 above and 0.1 behind the heuristic joint, flexed 35
    degrees: `search_tail_root` moves the fit's pivot there and finds the flexion (with its side
    angle on the grid too, or, `split_tail_search`, the flexion alone)."""
    import math

    import torch

    from ponymitsuba.train.fit import TAIL_BONE, search_tail_root

    resolution, frames, offset = 96, 2, (0.0, 0.3, -0.1)
    ctx, model = _side_view(FitConfig(rgb_weight=0.0, split_tail_search=split_tail), resolution, frames)
    joint = int(ctx.instance.skeleton.bones[TAIL_BONE][0])
    heuristic = model.rig.base_joints[joint].clone()
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, TAIL_BONE, 0] = math.radians(35.0)  # on the search grid
        model.rig.base_joints[joint] += torch.tensor(offset)
        target = _target_alpha(ctx, model, truth, resolution)
        model.rig.base_joints[joint] = heuristic
    targets = _mask_targets(target)

    found = search_tail_root(ctx, model, targets, seed=3)

    assert found["offset"] == offset and found["loss"] < found["kept_loss"], found
    np.testing.assert_allclose(model.rig.base_joints[joint].numpy(), (heuristic + torch.tensor(offset)).numpy(), atol=1e-6)
    np.testing.assert_allclose(np.degrees(model.to_angles(model.articulation.detach())[:, TAIL_BONE, 0].numpy()), 35.0, atol=0.5)
    assert not found["hanging_tail"]  # the built-in animal's tail sticks out


def test_a_hanging_tail_always_leaves_the_heuristic_pivot():
    """With the tail taken for a hanging one, the heuristic pivot does not compete, even where
    the target was posed with it; from a moved pivot the search may go back to it (the tail's
    three angles on one grid, as this test was built: it fails with `split_tail_search` at 48 px)."""
    import math

    import torch

    from ponymitsuba.train.fit import TAIL_BONE, TAIL_ROOT_OFFSETS, Targets, search_tail_root

    resolution, frames = 48, 1
    ctx, model = _side_view(FitConfig(rgb_weight=0.0, split_tail_search=False), resolution, frames)
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, TAIL_BONE, 0] = math.radians(35.0)  # on the search grid
    masks = (_target_alpha(ctx, model, truth, resolution) > 0.5).float()
    targets = Targets(masks, torch.zeros(frames, 2, resolution, resolution), torch.zeros(frames, resolution, resolution, 3), resolution)
    moved = search_tail_root(ctx, model, targets, seed=3, hanging_drop=-10.0)  # every tail hangs
    assert moved["hanging_tail"] and moved["offset"] in TAIL_ROOT_OFFSETS, moved
    back = search_tail_root(ctx, model, targets, seed=3)
    assert back["offset"] == (0.0, 0.0, 0.0), back  # the target's own pivot wins once it may compete


def test_with_a_tail_strand_the_tail_search_keeps_the_attachment_and_finds_the_flexion():
    """A strand bound to the tail bone (its vertices those the tail bone skins a fifth or more, attached at
    the heuristic pivot), the target's tail flexed 35 degrees about that pivot: the search keeps
    the pivot (a moved pivot would turn the strand about a point off its root) and finds the
    flexion there."""
    import math

    import torch

    from ponymitsuba.rig.tail import TailStrand
    from ponymitsuba.train.fit import TAIL_BONE, ClipModel, search_tail_root

    resolution, frames = 96, 2
    ctx, plain = _side_view(FitConfig(rgb_weight=0.0, split_tail_search=True), resolution, frames)
    joint = int(ctx.instance.skeleton.bones[TAIL_BONE][0])
    owned = plain.weights(ctx.rest)[:, TAIL_BONE] > 0.2
    strand = TailStrand(np.flatnonzero(owned.numpy()), plain.rig.base_joints[joint].numpy().copy())
    model = ClipModel(ctx.instance, frames, refine=False, proportions=False, max_angle_deg=ctx.cfg.max_angle_deg, tail_strand=strand)
    with torch.no_grad():
        model.root_rotation.copy_(plain.root_rotation)
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, TAIL_BONE, 0] = math.radians(35.0)  # on the search grid
    targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))
    pivot = model.rig.base_joints[joint].clone()

    found = search_tail_root(ctx, model, targets, seed=3)

    assert int(owned.sum()) > 0 and found["strand"] and found["angles_moved"], found
    assert found["offset"] is None and found["loss"] < found["kept_loss"], found
    torch.testing.assert_close(model.rig.base_joints[joint], pivot)
    flexion = np.degrees(model.to_angles(model.articulation.detach())[:, TAIL_BONE].numpy())
    np.testing.assert_allclose(flexion[:, 0], 35.0, atol=0.5, err_msg=str(flexion))


def test_the_tail_search_straightens_a_strand_curled_into_the_body():
    """The target's strand tail flexed 35 degrees, its bend turned 20 to the side; the fit's bend right in
    frame 1 and curled 85 degrees in frame 0: `tail_straight_search` puts frame 0's strand straight (closer
    than the curl at any pivot angle) and keeps frame 1's bend; off, frame 0's curl stays, and its loss."""
    import math
    from dataclasses import replace

    import torch

    from ponymitsuba.rig.tail import TailStrand
    from ponymitsuba.train.fit import TAIL_BONE, ClipModel, search_tail_root

    resolution, frames = 96, 2
    ctx, plain = _side_view(FitConfig(rgb_weight=0.0, split_tail_search=True, strand_tail_side=False), resolution, frames)
    joint = int(ctx.instance.skeleton.bones[TAIL_BONE][0])
    owned = plain.weights(ctx.rest)[:, TAIL_BONE] > 0.2
    attachment = plain.rig.base_joints[joint].numpy().copy()
    indices = np.flatnonzero(owned.numpy())
    reach = np.linalg.norm(ctx.rest.detach().numpy()[indices] - attachment, axis=1)
    strand = TailStrand(indices, attachment, along=reach / reach.max())  # straight from the pivot: distance is the way along
    found, bends = {}, {}
    for straighten in (False, True):
        model = ClipModel(ctx.instance, frames, refine=False, proportions=False, max_angle_deg=ctx.cfg.max_angle_deg, tail_strand=strand,
                          tail_bend_deg=90.0)
        with torch.no_grad():
            model.root_rotation.copy_(plain.root_rotation)
            truth = model.to_angles(model.articulation.detach()).clone()
            truth[:, TAIL_BONE, 0] = math.radians(35.0)
            model.tail_bend_raw[:, 1] = math.atanh(20.0 / 90.0)
            targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))
            model.tail_bend_raw[0] = torch.tensor([math.atanh(-85.0 / 90.0), 0.0])
        found[straighten] = search_tail_root(replace(ctx, cfg=replace(ctx.cfg, tail_straight_search=straighten)), model, targets, seed=3)
        bends[straighten] = np.degrees(model.tail_bend_angles().detach().numpy())
    assert found[True]["straightened"] == 1 and found[False]["straightened"] == 0, found
    np.testing.assert_allclose(bends[True], [[0.0, 0.0], [0.0, 20.0]], atol=1e-4)
    np.testing.assert_allclose(bends[False], [[-85.0, 0.0], [0.0, 20.0]], atol=1e-4)
    assert found[True]["loss"] < found[False]["loss"] < found[False]["kept_loss"], found


def test_strand_tail_side_searches_the_tail_side_with_its_flexion():
    """The target's strand tail flexed 35 degrees and turned 40 to the side, seen at three quarters: the
    tail-pivot search of the flexion alone cannot match it, with `strand_tail_side` (flexion x side) it
    gets closer, every frame's tail turned off the side the fit started from."""
    import math
    from dataclasses import replace

    import torch

    from ponymitsuba.rig.tail import TailStrand
    from ponymitsuba.train.fit import TAIL_BONE, ClipModel, search_tail_root

    resolution, frames = 96, 2
    ctx, plain = _side_view(FitConfig(rgb_weight=0.0, split_tail_search=True), resolution, frames)
    joint = int(ctx.instance.skeleton.bones[TAIL_BONE][0])
    owned = plain.weights(ctx.rest)[:, TAIL_BONE] > 0.2
    strand = TailStrand(np.flatnonzero(owned.numpy()), plain.rig.base_joints[joint].numpy().copy())
    found = {}
    for with_side in (False, True):
        model = ClipModel(ctx.instance, frames, refine=False, proportions=False, max_angle_deg=ctx.cfg.max_angle_deg, tail_strand=strand)
        with torch.no_grad():
            model.root_rotation.copy_(plain.root_rotation)
            model.root_rotation[:, 1] += math.pi / 4
            truth = model.to_angles(model.articulation.detach()).clone()
            truth[:, TAIL_BONE, 0], truth[:, TAIL_BONE, 1] = math.radians(35.0), math.radians(40.0)
        targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))
        found[with_side] = search_tail_root(replace(ctx, cfg=replace(ctx.cfg, strand_tail_side=with_side)), model, targets, seed=3)
        found[with_side]["side_deg"] = np.degrees(model.to_angles(model.articulation.detach())[:, TAIL_BONE, 1].numpy())
    assert np.all(found[False]["side_deg"] == 0.0) and np.all(np.abs(found[True]["side_deg"]) >= 15.0 - 1e-3), found
    assert found[True]["loss"] < found[False]["loss"], found


def test_smooth_choice_against_brute_force():
    import itertools

    import torch

    from ponymitsuba.train.fit import smooth_choice

    generator = torch.Generator().manual_seed(0)
    costs, values = torch.rand(4, 5, generator=generator), torch.rand(4, 5, 2, generator=generator)
    for weight in (0.0, 0.3, 3.0):
        def path_cost(path):
            jumps = sum(float(((values[path[t + 1], t + 1] - values[path[t], t]) ** 2).sum()) for t in range(4))
            return sum(float(costs[c, t]) for t, c in enumerate(path)) + weight * jumps
        best = min(itertools.product(range(4), repeat=5), key=path_cost)
        assert tuple(smooth_choice(costs, values, weight).tolist()) == best
    # A frame whose image cannot tell (equal costs) follows its neighbours.
    values = torch.tensor([[[0.0]] * 3, [[1.0]] * 3])
    assert smooth_choice(torch.tensor([[0.0, 0.5, 0.0], [1.0, 0.5, 1.0]]), values, 0.1).tolist() == [0, 0, 0]


def test_the_fine_stage_runs_at_its_own_learning_rate(fitted, tmp_path, monkeypatch):
    """The search's rate random-walks a fitted pose (see `FitConfig.fine_lr`): the fine stage and
    the polish after it must run at `fine_lr` (articulation at `fine_lr * articulation_lr_scale`)."""
    import torch

    from ponymitsuba.train.fit import Optimiser

    root, mesh, _ = fitted
    calls = []
    original = Optimiser.run

    def recording(self, model, params, steps, targets, articulate, shade):
        groups = params.param_groups if isinstance(params, torch.optim.Optimizer) else params  # the fine stage's own Adam goes on
        calls.append((steps, targets.resolution, sorted({g["lr"] for g in groups})))
        return original(self, model, params, steps, targets, articulate, shade)

    monkeypatch.setattr(Optimiser, "run", recording)
    cfg = FitConfig(resolution=48, coarse_resolution=32, hypotheses=1, hypothesis_steps=1, candidates=1, candidate_steps=1, pose_library=False, coarse_candidates=1,
                    coarse_steps=2, fine_steps=3, polish_steps=2, bone_search=False, leg_swaps=False, tail_root_search=False, lr=0.05, fine_lr=0.004)
    log = fit_clip(root / "clip", mesh, tmp_path / "lr", cfg, show_progress=False)["search"]
    *searching, fine, polish = calls
    assert (fine[:2], polish[:2]) == ((3, 48), (2, 48))
    assert fine[2] == polish[2] == pytest.approx([0.004, 0.004 * cfg.articulation_lr_scale])
    assert {"fine", "polish"} <= log["seconds"].keys()
    assert all(rates[0] == pytest.approx(0.05) for _, _, rates in searching)
    with pytest.raises(InputError, match="fine_lr"):
        fit_clip(root / "clip", mesh, tmp_path / "bad", FitConfig(fine_lr=0.0), show_progress=False)


def _ground_truth_start(clip, resolution: int):
    """A fit model posed exactly as a `render video` gait clip, in the fit's crop camera.

    The clip's own instance and rig pose it with its ground-truth angles; its vertices go
    through the clip's camera to full-frame pixels, into the crop, and back out along the fit
    camera's rays at their own depth (a linear map of camera space), and each frame's root pose
    is fitted to them by least squares. Returns the model, the fit's context (its config, the
    targets at `resolution`) and those vertices."""
    import torch
    from scipy.spatial.transform import Rotation

    import ponymitsuba.train.fit as fit_module
    from ponymitsuba.data.clips import ClipDataConfig, load_sequence
    from ponymitsuba.scenes.camera import Camera

    truth = json.loads((clip / "ground_truth.json").read_text())
    cfg = FitConfig(resolution=resolution)
    instance, _ = fit_module.prepare_fit_instance(truth["source"]["mesh"], cfg)
    sequence = load_sequence(clip, ClipDataConfig(resolution=resolution))
    frames = [sequence.frame(i) for i in range(len(sequence))]
    fov = fit_module.crop_fov(cfg.frame_fov_deg, frames)
    crop = Camera(width=resolution, height=resolution, fov_deg=fov)
    targets = fit_module.clip_targets(frames, resolution)
    ctx = fit_module.FitContext(cfg, instance, fov, fine=targets, coarse=targets, world_to_camera=Camera(width=resolution, height=resolution).world_to_camera)
    rest = instance.rest_vertices
    model = fit_module.ClipModel(instance, len(frames), True, False, cfg.max_angle_deg)
    with torch.no_grad():
        model.articulation.copy_(model.to_raw(torch.tensor(truth["bone_rotations_euler_xyz"], dtype=torch.float32)))
        for t, root in enumerate(truth["root_pose"]):
            model.root_rotation[t] = torch.tensor(root["axis_angle"])
            model.root_translation[t] = torch.tensor(root["translation"])
        world = model.vertices(rest).double().numpy()  # [T, V, 3] in the clip's world
    K, points = np.array(truth["camera"]["K"]), []
    camera_to_world = np.linalg.inv(crop.world_to_camera)
    for t, frame in enumerate(frames):
        w2c = np.array(truth["camera"]["world_to_camera_opencv"][t])
        in_camera = world[t] @ w2c[:3, :3].T + w2c[:3, 3]
        uv = in_camera @ K.T
        uv = frame.to_crop(uv[:, :2] / uv[:, 2:])
        rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(crop.intrinsics).T
        points.append((rays * in_camera[:, 2:]) @ camera_to_world[:3, :3].T + camera_to_world[:3, 3])
    points = torch.tensor(np.stack(points), dtype=torch.float32)
    with torch.no_grad():
        model.root_rotation.zero_()
        model.root_translation.zero_()
        posed = model.vertices(rest).numpy()
        for t in range(len(frames)):
            rotation, _ = Rotation.align_vectors(points[t].numpy() - points[t].numpy().mean(0), posed[t] - posed[t].mean(0))
            model.root_rotation[t] = torch.tensor(rotation.as_rotvec(), dtype=torch.float32)
        model.root_translation.copy_(points.mean(1) - model.vertices(rest).mean(1))
    return model, ctx, points


def test_the_fine_stage_keeps_a_right_pose_where_the_search_rate_walks_away(tmp_path):
    """Started from a clip's exact pose, the fine stage at `fine_lr` stays near it and the
    search's rate (`lr`, the articulation at x10) walks away: measured 0.060-0.061 against
    0.205-0.308 mean vertex error (rest units, longest side 2; 0.004 at the start) after 60
    steps at 64 px (three runs, 2026-12-15); on 2026-12-16, on a loaded machine, 0.073-0.079
    against 0.130-0.152 (ratio 1.7-2.1, the landed code e7e0301 included: run-to-run noise of
    Mitsuba's threaded sums and of the walk), hence the factor 1.5."""
    import copy

    import torch

    from ponymitsuba.dataset.jobs import progress_bar
    from ponymitsuba.train.fit import Optimiser, initial_albedo, stage_params

    run_video(VideoConfig(gait="trot", frames=3, resolution=96, spp=4, seed=2), tmp_path / "clip")
    model, ctx, truth_vertices = _ground_truth_start(tmp_path / "clip", 64)
    cfg, targets, rest = ctx.cfg, ctx.fine, ctx.rest

    def error(m) -> float:
        with torch.no_grad():
            return float((m.vertices(rest) - truth_vertices).norm(dim=-1).mean())

    assert error(model) < 0.02  # the start is the clip's pose
    with progress_bar(1, "fit", disable=True) as bar:
        steps = Optimiser(ctx, bar)
        with torch.no_grad():
            model.albedo_raw.copy_(initial_albedo(targets))
        steps.run(model, [{"params": [model.light_direction, model.light_raw, model.albedo_raw]}], 20, targets, True, True)
        errors = {}
        for name, lr in (("fine", cfg.fine_lr), ("search", cfg.lr)):
            walked = copy.deepcopy(model)
            steps.run(walked, stage_params(walked, True, True, cfg, lr=lr), 60, targets, True, True)
            errors[name] = error(walked)
    print("mean vertex error after 60 steps:", errors)
    assert errors["fine"] < 0.12 and errors["search"] > 1.5 * errors["fine"], errors


def test_library_motions_rank_the_motion_a_clip_was_posed_with_first(tmp_path):
    """A clip posed with one of the gait library's motions (a gait, a lead, a phase at frame 0 and
    a phase step): `_library_motions` finds that motion first, then the next best ones, each
    beating the current (rest) articulation."""
    import torch

    from ponymitsuba.losses import exterior_distance_transform, interior_distance_transform
    from ponymitsuba.train.fit import Targets, library_motions, pose_library, render_clip

    run_video(VideoConfig(gait="trot", frames=3, resolution=96, spp=4, seed=2), tmp_path / "clip")
    model, ctx, _ = _ground_truth_start(tmp_path / "clip", 64)  # a root pose that sees the animal
    library = model.to_raw(pose_library(model.instance.skeleton))  # [G, L, P, 20, 3]
    gait, lead, phase0, step = 2, 1, 5, 1  # gallop, left lead
    t = torch.arange(3)
    with torch.no_grad():
        model.articulation.copy_(library[gait, lead, (phase0 + step * t) % library.shape[2]])
        image = render_clip(ctx, model, model.vertices(ctx.rest), 64, True, seed=3, spp=16)
        model.articulation.zero_()
    masks = (image[..., 3] > 0.5).float()
    dts = torch.stack([exterior_distance_transform(masks), interior_distance_transform(masks)], 1)  # [T, 2, R, R] as `clip_targets`
    targets = Targets(masks, dts, image[..., :3].contiguous(), 64)
    motions = library_motions(ctx, model, targets, seed=4, count=3)
    assert len(motions) == 3
    first = motions[0][1]
    assert (first["gait"], first["lead"], first["phase0"], first["phase_step"]) == ("gallop", "left", 5 / 24, 1 / 24), [m[1] for m in motions]
    assert torch.equal(motions[0][0], library[gait, lead, (phase0 + step * t) % library.shape[2]])
    losses = [info["loss"] for _, info in motions]
    assert losses == sorted(losses) and all(loss < info["rest_loss"] for loss, (_, info) in zip(losses, motions))
    assert len({(m["gait"], m["lead"], m["phase0"], m["phase_step"]) for _, m in motions}) == 3


def test_library_motions_offer_a_gait_whose_leads_pose_alike_once(tmp_path):
    """The walk and the trot pose alike in both leads: on a walk the best motions are distinct
    poses (the old search gave each walk motion twice, in its right and its left lead)."""
    import torch

    from ponymitsuba.train.fit import library_motions, pose_library

    run_video(VideoConfig(gait="walk", frames=3, resolution=96, spp=4, seed=3), tmp_path / "clip")
    model, ctx, _ = _ground_truth_start(tmp_path / "clip", 64)
    targets = ctx.fine
    library = pose_library(model.instance.skeleton)  # [G, L, P, 20, 3]
    assert torch.equal(library[0, 0], library[0, 1]) and not torch.equal(library[2, 0], library[2, 1])  # walk alike, gallop not
    with torch.no_grad():
        model.articulation.zero_()
    motions = library_motions(ctx, model, targets, seed=4, count=4)
    assert len(motions) == 4
    for i in range(len(motions)):
        for j in range(i):
            assert not torch.equal(motions[i][0], motions[j][0]), (motions[i][1], motions[j][1])
    assert all(info["lead"] == "right" for _, info in motions if info["gait"] in ("walk", "trot"))
    # a library of 12 phases run at up to a quarter cycle a frame: its motions' phases and steps on that grid
    from dataclasses import replace

    ctx.cfg = replace(ctx.cfg, library_phases=12, library_max_step=0.25)
    coarse = library_motions(ctx, model, targets, seed=4, count=20)
    assert len(coarse) == 20
    assert all(round(info["phase0"] * 12, 6) % 1 == 0 and abs(info["phase_step"]) <= 3 / 12 + 1e-9 for _, info in coarse)
    assert any(abs(info["phase_step"]) == 3 / 12 for _, info in coarse), [info for _, info in coarse]


def test_the_search_mesh_is_a_decimated_subset_of_the_fit_mesh():
    import torch

    from ponymitsuba.instance import builtin_instance
    from ponymitsuba.train.fit.context import search_mesh

    instance = builtin_instance(0, skinning="public")
    rest, faces = instance.rest_vertices, torch.as_tensor(instance.mesh.faces)
    index, search_faces = search_mesh(rest, faces, 1250)
    assert 1000 <= len(search_faces) <= 1300 < len(faces)
    assert int(search_faces.max()) == len(index) - 1 and len(torch.unique(index)) == len(index)
    # every face of the search mesh lies on the fit mesh's vertices: a posed copy is rest[index]
    assert index.min() >= 0 and index.max() < len(rest)
    assert search_mesh(rest, faces, None) == (None, None) and search_mesh(rest, faces, len(faces)) == (None, None)
    with pytest.raises(InputError, match="search_faces"):
        FitConfig(search_faces=10).validate()


def test_bone_search_on_the_search_mesh_finds_the_same_leg_pose():
    """The grid search of the front leg (the test above) scored on a 1,250-face search mesh finds the same angles."""
    import math

    import torch

    from ponymitsuba.rig.skeleton import FRONT_LEFT, mid_bone, top_bone
    from ponymitsuba.train.fit import search_bones

    resolution, frames = 64, 2
    hip, knee = top_bone(FRONT_LEFT), mid_bone(FRONT_LEFT)
    ctx, model = _side_view(FitConfig(rgb_weight=0.0, search_faces=1250), resolution, frames)
    assert ctx.search_faces is not None and len(ctx.search_faces) < len(ctx.faces)
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, hip, 0] = math.radians(-35.0)
        truth[:, knee, 0] = math.radians(25.0)
    targets = _mask_targets(_target_alpha(ctx, model, truth, resolution))  # rendered on the whole fit mesh

    search_bones(ctx, model, targets, seed=3)

    found = model.to_angles(model.articulation.detach())
    np.testing.assert_allclose(np.degrees(found[:, hip, 0].numpy()), -35.0, atol=0.5)
    np.testing.assert_allclose(np.degrees(found[:, knee, 0].numpy()), 25.0, atol=0.5)


def _crossing_legs(frames):
    """Euler angles [T, 20, 3]: each pair's legs swinging past each other (one forward, one back)."""
    import math

    import torch

    from ponymitsuba.rig.skeleton import BACK_LEFT, BACK_RIGHT, FRONT_LEFT, FRONT_RIGHT, mid_bone

    angles = torch.zeros(frames, 20, 3)
    for t in range(frames):
        swing = math.radians(-35.0 + 20.0 * t)
        angles[t, mid_bone(FRONT_LEFT), 0], angles[t, mid_bone(FRONT_RIGHT), 0] = swing, -swing
        angles[t, mid_bone(BACK_LEFT), 0], angles[t, mid_bone(BACK_RIGHT), 0] = -0.8 * swing, 0.8 * swing
    return angles


def _crossing_legs_view(cfg: FitConfig, frames: int, resolution: int = 96, yaw: float | None = None, translation: float = 0.0, fov: float = 25.0):
    """A side view (`_side_view`; `yaw` another heading, `translation` towards the camera) lit from the near
    side and above, and its targets: the model posed with `_crossing_legs`, rendered shaded (mask, distance
    transforms, colours). Returns (ctx, model, the raw articulation of the truth [T, 20, 3], targets)."""
    import torch

    from ponymitsuba.train.fit import Targets, render_clip

    ctx, model = _side_view(cfg, resolution, frames, fov=fov)
    with torch.no_grad():
        if yaw is not None:
            model.root_rotation[:, 1] = yaw
        model.root_translation[:, 2] = translation
        model.light_direction.copy_(torch.tensor([0.6, 0.5, 0.4]))
        truth = model.to_raw(_crossing_legs(frames))
        image = render_clip(ctx, model, model.vertices(ctx.rest, rotations=model.to_angles(truth)), resolution, True, seed=3, spp=32)
    alpha = image[..., 3]
    masks = _mask_targets(alpha)
    targets = Targets(masks.masks, masks.dts, image[..., :3] / alpha.clamp(min=1e-3)[..., None] * masks.masks[..., None], resolution)
    return ctx, model, truth, targets


def test_the_shading_tells_a_leg_pair_from_its_exchange_and_choose_leg_sides_takes_the_right_side():
    """In a side view the legs of a pair exchanged cast nearly the same silhouette; where they
    cross, the shading differs. `choose_leg_sides` keeps, per frame, the side whose shading is
    closer: a model with both pairs on the wrong side takes each pair's six bones from the copy
    with that pair exchanged back, and nothing else."""
    import copy

    import torch

    from ponymitsuba.rig.skeleton import leg_bones
    from ponymitsuba.train.fit import choose_leg_sides, mirrored_legs, shading_costs
    from ponymitsuba.train.fit.searches import LEG_PAIRS

    frames = 4
    ctx, model, truth, targets = _crossing_legs_view(FitConfig(), frames)
    right, wrong = copy.deepcopy(model), copy.deepcopy(model)
    with torch.no_grad():
        right.articulation.copy_(truth)
        wrong.articulation.copy_(mirrored_legs(truth, ("front", "back")))
        for kind in ("ssim", "l1"):
            ctx.cfg.leg_side_kind = kind
            right_cost, wrong_cost = shading_costs(ctx, right, targets, 5), shading_costs(ctx, wrong, targets, 5)
            assert (right_cost * 1.5 < wrong_cost).all(), (kind, right_cost, wrong_cost)
    ctx.cfg.leg_side_kind = "ssim"
    exchanged = {}
    for pair in LEG_PAIRS:
        exchanged[pair] = copy.deepcopy(wrong)
        with torch.no_grad():
            exchanged[pair].articulation.copy_(mirrored_legs(wrong.articulation.detach(), (pair,)))
    before = wrong.articulation.detach().clone()
    chosen = choose_leg_sides(ctx, wrong, targets, 5, exchanged=exchanged)
    assert {pair: entry["choice"] for pair, entry in chosen.items()} == {"front": [1] * frames, "back": [1] * frames}
    assert all(torch.tensor(entry["exchanged"]).lt(torch.tensor(entry["own"])).all() for entry in chosen.values())
    torch.testing.assert_close(wrong.articulation.detach(), truth)
    legs = [bone for pair in LEG_PAIRS.values() for leg in pair for bone in leg_bones(leg)]
    others = [bone for bone in range(20) if bone not in legs]
    torch.testing.assert_close(wrong.articulation.detach()[:, others], before[:, others])


def test_choose_leg_sides_changes_side_only_where_the_shading_pays_for_the_switch(monkeypatch):
    """With `leg_side_switch_cost` a frame whose shading prefers the other side by less than the
    cost of two changes keeps its neighbours' side; with cost 0 every frame chooses alone. Only the
    chosen frames' bones of that pair are taken, and only when their gain beats the render's noise
    (`leg_side_significance`)."""
    import torch

    from ponymitsuba.rig.skeleton import leg_bones
    from ponymitsuba.train.fit import choose_leg_sides, searches
    from ponymitsuba.train.fit.searches import LEG_PAIRS

    frames = 5
    ctx, model = _side_view(FitConfig(leg_side_switch_cost=0.1), 32, frames)
    other = _side_view(FitConfig(), 32, frames)[1]
    with torch.no_grad():
        model.articulation.copy_(torch.randn(frames, 20, 3, generator=torch.Generator().manual_seed(0)))
        other.articulation.copy_(torch.randn(frames, 20, 3, generator=torch.Generator().manual_seed(1)))
    own = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5])
    exchanged_cost = torch.tensor([0.6, 0.45, 0.6, 0.2, 0.2])  # frame 1 prefers the exchange by 0.05, frames 3-4 by 0.3
    monkeypatch.setattr(searches, "shading_costs", lambda ctx, m, targets, seed: own if m is model else exchanged_cost)
    before = model.articulation.detach().clone()
    assert choose_leg_sides(ctx, model, None, 0, exchanged={"back": other})["back"]["choice"] == [0, 0, 0, 1, 1]
    bones = [bone for leg in LEG_PAIRS["back"] for bone in leg_bones(leg)]
    after = model.articulation.detach()
    torch.testing.assert_close(after[3:, bones], other.articulation.detach()[3:, bones])
    rest = [bone for bone in range(20) if bone not in bones]
    torch.testing.assert_close(after[:, rest], before[:, rest])
    torch.testing.assert_close(after[:3], before[:3])
    ctx.cfg.leg_side_switch_cost = 0.0
    assert choose_leg_sides(ctx, model, None, 0, exchanged={"back": other})["back"]["choice"] == [0, 1, 0, 1, 1]
    # The render's noise: the fit at another seed 0.1 off in every frame. Three frames' gain of 0.65
    # beats 3 x 0.1 x sqrt(3) = 0.52, not 5 x 0.1 x sqrt(3) = 0.87.
    monkeypatch.setattr(searches, "shading_costs", lambda ctx, m, targets, seed: (own if seed == 0 else own + 0.1) if m is model else exchanged_cost)
    for significance, choice in ((3.0, [0, 1, 0, 1, 1]), (5.0, [0, 0, 0, 0, 0])):
        ctx.cfg.leg_side_significance = significance
        entry = choose_leg_sides(ctx, model, None, 0, exchanged={"back": other})["back"]
        assert entry["choice"] == choice and entry["gain"] == pytest.approx(0.65) and entry["needed"] == pytest.approx(significance * 0.1 * 3 ** 0.5)


def test_the_leg_side_test_fits_a_copy_per_pair_beside_the_winner_and_logs_its_choice(fitted, tmp_path, monkeypatch):
    """`leg_side_steps`: on the finished fit, a copy of the winner per leg pair (front, back), that
    pair exchanged, makes that many fine steps with its own Adam while the winner makes as many more
    with its fine stage's Adam, and as many again after the choice; the choice per pair and frame is
    logged, the time under `leg_sides`, and the progress bar counts every step. Bad settings are named."""

    from ponymitsuba.train.fit import run_length

    root, mesh, _ = fitted
    runs = _record_optimiser_runs(monkeypatch)
    cfg = _tiny_schedule(hypotheses=1, coarse_steps=2, coarse_candidates=1, fine_steps=6, fine_race_steps=2, leg_side_steps=3)
    log = fit_clip(root / "clip", mesh, tmp_path / "sides", cfg, show_progress=False)["search"]
    fine = [r for r in runs if r[1] == 48]
    assert [r[0] for r in fine] == [2, 4, 3, 3, 3, 3]  # the race, the winner's rest, the two copies, the winner's 3 beside them and 3 after
    winner = fine[0][3]
    assert fine[2][3] != winner and fine[3][3] != winner and fine[2][3] != fine[3][3]
    assert fine[1][3] == fine[4][3] == fine[5][3] == winner
    assert fine[0][2] == fine[1][2] == fine[4][2] == fine[5][2]  # the winner's own Adam throughout
    assert fine[2][2] is None and fine[3][2] is None  # each copy: a new Adam
    frames = len(json.loads((tmp_path / "sides" / "poses.json").read_text())["frames"])
    assert [sorted(entry) for entry in log["leg_sides"]] == [["back", "front"]]
    assert all(len(entry["choice"]) == frames and set(entry["choice"]) <= {0, 1} and len(entry["own"]) == len(entry["exchanged"]) == frames
               for entry in log["leg_sides"][0].values())
    assert log["seconds"]["leg_sides"] > 0
    assert sum(r[0] for r in runs) == run_length(cfg)
    FitConfig(leg_side_steps=3, fine_race_steps=0).validate()  # also after a race of the whole fine stage
    for bad in ({"leg_side_steps": -1}, {"leg_side_kind": "l3"}, {"leg_side_switch_cost": -0.1}, {"leg_side_significance": -1.0}):
        with pytest.raises(InputError, match=next(iter(bad))):
            fit_clip(root / "clip", mesh, tmp_path / "bad", FitConfig(**bad), show_progress=False)


def test_leg_side_kind_cost_is_the_frames_search_cost_and_prefers_the_right_side():
    """`leg_side_kind="cost"`: `shading_costs` is each frame's `frame_costs` (mask, distance transform,
    RGB, tips) by the same render, and on a side view with crossing legs a pair exchanged costs more
    than the right pose in the frames whose legs are apart."""
    import copy

    import torch

    from ponymitsuba.train.fit import frame_costs, mirrored_legs, shading_costs

    frames = 4
    ctx, model, truth, targets = _crossing_legs_view(FitConfig(leg_side_kind="cost"), frames)
    right, wrong = copy.deepcopy(model), copy.deepcopy(model)
    with torch.no_grad():
        right.articulation.copy_(truth)
        wrong.articulation.copy_(mirrored_legs(truth, ("front", "back")))
        right_cost, wrong_cost = shading_costs(ctx, right, targets, 5), shading_costs(ctx, wrong, targets, 5)
        torch.testing.assert_close(right_cost, frame_costs(ctx, right, targets, 5, truth[None], spp=16)[0])
    apart = [0, 1, 3]  # frame 2: the legs' swing 5 degrees apart, the two sides within the render's noise
    assert (right_cost[apart] < wrong_cost[apart]).all(), (right_cost, wrong_cost)


def test_leg_side_settle_pair_moves_the_exchanged_pair_alone(fitted, tmp_path, monkeypatch):
    """`leg_side_settle="pair"`: each exchanged copy of the leg-side test fits its pair's six bones and
    nothing else (the other bones, the root, the rig and the light stay the winner's, so both copies
    agree on them), and its pair moves from where the exchange put it; with "all" every parameter
    of a copy moves. A bad value is named."""
    import torch

    from ponymitsuba.rig.skeleton import NUM_BONES
    from ponymitsuba.train.fit import mirrored_legs, searches
    from ponymitsuba.train.fit.searches import pair_bones

    root, mesh, _ = fitted
    seen = {}
    chosen = searches.choose_leg_sides

    def keep(ctx, model, targets, seed, exchanged):
        seen[ctx.cfg.leg_side_settle] = {pair: {k: v.detach().clone() for k, v in m.state_dict().items()} for pair, m in exchanged.items()}
        return chosen(ctx, model, targets, seed, exchanged)

    monkeypatch.setattr(searches, "choose_leg_sides", keep)
    for settle in ("pair", "all"):
        cfg = _tiny_schedule(hypotheses=1, coarse_steps=2, coarse_candidates=1, fine_steps=4, fine_race_steps=2, leg_side_steps=3, leg_side_settle=settle)
        fit_clip(root / "clip", mesh, tmp_path / settle, cfg, show_progress=False)
    front, back = seen["pair"]["front"], seen["pair"]["back"]
    legs = pair_bones("front") + pair_bones("back")
    others = [bone for bone in range(NUM_BONES) if bone not in legs]
    torch.testing.assert_close(front["articulation"][:, others], back["articulation"][:, others])
    for name in front:
        if name != "articulation":
            torch.testing.assert_close(front[name], back[name], msg=name)
    start = mirrored_legs(back["articulation"], ("front",))[:, pair_bones("front")]  # the front copy's start: the winner's front pair exchanged
    assert not torch.allclose(front["articulation"][:, pair_bones("front")], start)
    front_all, back_all = seen["all"]["front"], seen["all"]["back"]
    assert not torch.allclose(front_all["root_translation"], back_all["root_translation"])
    with pytest.raises(InputError, match="leg_side_settle"):
        FitConfig(leg_side_settle="legs").validate()


def test_search_rgb_weight_weighs_the_shading_in_the_discrete_choices_alone():
    """`search_rgb_weight` scales the RGB term of `frame_costs` (and of `score`) and nothing else: the
    costs are linear in it by the same render, the gradient steps' `clip_loss` keeps `rgb_weight`,
    and at a heavy weight the frames with a leg pair exchanged cost more than the right pose in
    every frame whose legs are apart (frame 2's swing 5 degrees apart: the exchange is within the
    render's noise), by more than at weight 0 (the silhouettes alone)."""
    import copy

    import torch

    from ponymitsuba.train.fit import clip_loss, frame_costs, mirrored_legs, score

    frames = 4
    ctx, model, truth, targets = _crossing_legs_view(FitConfig(), frames)
    candidates = torch.stack([truth, mirrored_legs(truth, ("front",)), mirrored_legs(truth, ("back",))])  # [3, T, 20, 3]
    costs = {}
    with torch.no_grad():
        for weight in (0.0, 1.0, 10.0):
            ctx.cfg.search_rgb_weight = weight
            costs[weight] = frame_costs(ctx, model, targets, 5, candidates)  # [3, T]
        torch.testing.assert_close(costs[10.0] - costs[0.0], 10.0 * (costs[1.0] - costs[0.0]), rtol=1e-4, atol=1e-6)
        ctx.cfg.search_rgb_weight = None
        torch.testing.assert_close(frame_costs(ctx, model, targets, 5, candidates), costs[1.0])  # None: rgb_weight (1)
    apart = [0, 1, 3]
    margin = {weight: (c[1:] - c[0])[:, apart] for weight, c in costs.items()}  # [2, 3]: exchanged minus right
    assert (margin[10.0] > 0).all(), costs[10.0]
    assert (margin[10.0] > margin[0.0]).all(), (margin[10.0], margin[0.0])
    posed = copy.deepcopy(model)
    with torch.no_grad():
        posed.articulation.copy_(candidates[1])
    ctx.fine = targets
    default_loss, _ = clip_loss(ctx, posed, targets, True, True, 7)
    default_score = score(ctx, posed, 7)
    ctx.cfg.search_rgb_weight = 10.0
    with torch.no_grad():
        torch.testing.assert_close(clip_loss(ctx, posed, targets, True, True, 7)[0], default_loss)  # gradient steps: rgb_weight
    assert score(ctx, posed, 7) > default_score  # the finalists' score weighs the shading as the searches do


def test_the_rgb_weight_is_calibrated_to_the_clips_colour_residual():
    """`rgb_level`: the weight is `rgb_level` / residual within [`rgb_weight`, `rgb_max_weight`] (hand-computed
    cases), None or a mask-only fit keep `rgb_weight`."""
    cfg = FitConfig(rgb_level=0.1, rgb_weight=1.0, rgb_max_weight=10.0)
    assert cfg.calibrated_rgb_weight(0.02) == pytest.approx(5.0)
    assert cfg.calibrated_rgb_weight(0.2) == 1.0  # a residual the model cannot explain: never below rgb_weight
    assert cfg.calibrated_rgb_weight(0.001) == 10.0 and cfg.calibrated_rgb_weight(0.0) == 10.0
    assert FitConfig(rgb_level=None, rgb_weight=2.0).calibrated_rgb_weight(0.001) == 2.0
    assert FitConfig(rgb_weight=0.0).calibrated_rgb_weight(0.001) == 0.0  # a mask-only fit stays one
    assert FitConfig(rgb_weight=12.0).calibrated_rgb_weight(0.001) == 12.0  # a weight set above the cap is kept
    for bad, message in (({"rgb_level": 0.0}, "rgb_level"), ({"rgb_level": float("nan")}, "rgb_level"), ({"rgb_max_weight": -1.0}, "rgb_max_weight")):
        with pytest.raises(InputError, match=message):
            FitConfig(**bad).validate()


def test_the_calibrated_rgb_weight_drives_every_loss_after_the_candidates(fitted, tmp_path, monkeypatch):
    """The headings and candidates run at `rgb_weight`; the calibration then measures the best candidate's RGB
    distance (`objective.rgb_distance`, logged) and every later step, search and score weighs the RGB term by
    the calibrated weight."""
    from ponymitsuba.train.fit import objective, schedule

    root, mesh, _ = fitted
    weights, measured = [], []
    clip_loss, distance = objective.clip_loss, objective.rgb_distance

    def recording_loss(ctx, model, targets, articulate, shade, seed, rgb_weight=None):
        weights.append((shade, ctx.cfg.rgb_weight if rgb_weight is None else rgb_weight))
        return clip_loss(ctx, model, targets, articulate, shade, seed, rgb_weight)

    def recording_distance(ctx, model, seed, spp=8):
        measured.append(distance(ctx, model, seed, spp))
        return measured[-1]

    monkeypatch.setattr(schedule, "clip_loss", recording_loss)
    monkeypatch.setattr(objective, "clip_loss", recording_loss)
    monkeypatch.setattr(schedule, "rgb_distance", recording_distance)
    cfg = _tiny_schedule(fine_steps=2, rgb_level=1.0, rgb_max_weight=1e6)  # a level far above the residual: the weight is 1 / residual
    log = fit_clip(root / "clip", mesh, tmp_path / "calibrated", cfg, show_progress=False)["search"]
    assert len(measured) == 1 and 0 < measured[0] < 1
    assert log["rgb_weight"] == {"residual": measured[0], "weight": pytest.approx(1.0 / measured[0])}
    before = 2 * 2 + 2 * 2  # the headings' steps (no shading) and the candidates' (rgb_weight 1)
    assert [w for shade, w in weights[:before] if shade] == [1.0] * 4
    # the finalists' coarse and fine steps and scores, then the restarts' score and the written render at rgb_weight
    assert all(w == pytest.approx(1.0 / measured[0]) for _, w in weights[before:-2]) and len(weights) > before + 2 * 4
    assert [w for _, w in weights[-2:]] == [1.0, 1.0]


def test_the_camera_floor_prices_a_camera_below_the_floor_by_its_squared_shortfall():
    """`objective.camera_floor_term`: a heading seen from 12 degrees below costs (12 + floor) degrees squared
    in radians, one seen from above the floor nothing; its gradient in the root rotation matches central
    finite differences and raises the camera; a negative weight or a floor past 90 degrees is refused."""
    import math
    from types import SimpleNamespace

    import torch

    from ponymitsuba.scenes.camera import Camera
    from ponymitsuba.train.fit.objective import camera_floor_term
    from ponymitsuba.train.fit.schedule import heading_root

    camera = Camera().world_to_camera  # the fit's default camera
    root = torch.stack([heading_root(1.0, elevation, camera) for elevation in (-12.0, 5.0, 30.0)]).double()
    for floor in (0.0, 10.0):
        ctx = SimpleNamespace(cfg=FitConfig(camera_floor_deg=floor, camera_floor_weight=1.0), world_to_camera=camera)
        model = SimpleNamespace(root_rotation=root.clone().requires_grad_(True))
        term = camera_floor_term(ctx, model)
        expected = [math.radians(max(floor - e, 0.0)) ** 2 for e in (-12.0, 5.0, 30.0)]
        assert term.detach().numpy() == pytest.approx(expected, abs=1e-7)  # heading_root is float32
        term.sum().backward()
        gradient = model.root_rotation.grad.clone()
        numeric = torch.zeros_like(root)
        for index in np.ndindex(*root.shape):
            step = torch.zeros_like(root)
            step[index] = 1e-6
            plus = camera_floor_term(ctx, SimpleNamespace(root_rotation=root + step)).sum()
            minus = camera_floor_term(ctx, SimpleNamespace(root_rotation=root - step)).sum()
            numeric[index] = (plus - minus) / 2e-6
        np.testing.assert_allclose(gradient.numpy(), numeric.numpy(), atol=1e-7)
        assert gradient[0].abs().sum() > 0 and gradient[2].abs().sum() == 0
        raised = camera_floor_term(ctx, SimpleNamespace(root_rotation=root - 1e-2 * gradient))
        assert float(raised[0]) < float(term[0])  # a step down the gradient lifts the camera
    for bad in ({"camera_floor_weight": -1.0}, {"camera_floor_deg": 91.0}, {"camera_floor_weight": float("nan")}):
        with pytest.raises(InputError, match=next(iter(bad))):
            FitConfig(**bad).validate()


@pytest.mark.parametrize("settings, message", [({"search_rgb_weight": float("nan")}, "search_rgb_weight"), ({"search_rgb_weight": -1.0}, "search_rgb_weight"),
                                               ({"rgb_weight": 0.0, "search_rgb_weight": 3.0}, "needs rgb_weight"), ({"rgb_weight": float("inf")}, "rgb_weight")])
def test_bad_rgb_weights_are_refused(settings, message):
    with pytest.raises(InputError, match=message):
        FitConfig(**settings).validate()
    assert FitConfig(search_rgb_weight=4.0).choice_rgb_weight == 4.0 and FitConfig(rgb_weight=2.0).choice_rgb_weight == 2.0


def test_a_recorded_config_reads_back_as_the_fit_that_wrote_it():
    """`FitConfig.from_record` (the export's reading of poses.json): recorded fields kept, a field added since at the
    value that behaves as the fit did before it (a fit from before the tail strand had none), unknown fields and
    the render options' `pbr` group left out."""
    from dataclasses import asdict

    from ponymitsuba.train.fit.config import BEHAVIOUR_BEFORE_THE_FIELD

    now = asdict(FitConfig(seed=3, tail_bend_deg=45.0))
    assert FitConfig.from_record(now) == FitConfig(seed=3, tail_bend_deg=45.0)
    old = {k: v for k, v in now.items() if k not in ("tail_strand", "tail_bend_deg", "pbr")}
    old["a_field_since_removed"] = 1
    read = FitConfig.from_record(old)
    assert read.seed == 3 and read.tail_strand is False and read.tail_bend_deg == 0.0
    assert all(getattr(FitConfig.from_record({}), k) == v for k, v in BEHAVIOUR_BEFORE_THE_FIELD.items())
