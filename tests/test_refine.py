"""The renderer-free silhouette refinement of the per-frame model's chosen hypothesis (`ponymitsuba.model.refine`)."""

import math

import pytest
import torch

from ponymitsuba import losses as L
from ponymitsuba.errors import InputError
from ponymitsuba.metrics import mask_iou
from ponymitsuba.model.per_frame import select_hypothesis
from ponymitsuba.model.refine import SilhouetteRefineConfig, refine_chosen_hypothesis
from ponymitsuba.rig.rotations import axis_angle_to_matrix, constrain_articulation
from ponymitsuba.rig.skinning import forward_kinematics
from ponymitsuba.train.stage1 import Stage1Task

from test_stage1 import RES, small_config

FRAMES = 3


@pytest.fixture(scope="module")
def setup():
    """A small per-frame model, its output on blank frames, and target masks of a known, different pose."""
    cfg = small_config()
    task = Stage1Task(cfg)
    torch.manual_seed(0)
    model = task.build_model().eval()
    with torch.no_grad():
        out = model(torch.zeros(1, FRAMES, 3, RES, RES), torch.zeros(1, FRAMES, 1, RES, RES))
    chosen = out["predicted_loss"].argmin(1)

    def pick(key):
        return select_hypothesis(out[key], chosen)

    # the target: the chosen pose turned 10 degrees about the vertical, moved 0.06 sideways, a front leg bent 25 degrees
    turn = axis_angle_to_matrix(torch.tensor([0.0, math.radians(10.0), 0.0]))
    target_rotation = turn @ pick("rotation")
    target_translation = pick("translation") + torch.tensor([0.06, 0.0, 0.0])
    target_angles = pick("angles").clone()
    target_angles[:, 9, 0] += math.radians(25.0)  # leg_front_left_2 flexion
    transforms = forward_kinematics(out["rest_joints"][:, None], model.skeleton, target_angles[:, None])[..., :3, :]
    target = {"bone_transforms": transforms, "rotation": target_rotation[:, None], "translation": target_translation[:, None],
              "rest_vertices": out["rest_vertices"]}
    zero = torch.zeros(FRAMES, 1, dtype=torch.int64)
    masks = (task.render_masks(model, model.posed_vertices(target, zero)[:, 0]) >= 0.5).float()
    return task, model, out, chosen, masks, target_rotation


def _ious(task, model, posed, chosen, masks):
    rendered = task.render_masks(model, model.posed_vertices(posed, chosen[:, None])[:, 0])
    return [mask_iou(rendered[t], masks[t]) for t in range(FRAMES)]


def test_refinement_recovers_a_known_pose(setup):
    task, model, out, chosen, masks, target_rotation = setup
    before = _ious(task, model, out, chosen, masks)
    refined = refine_chosen_hypothesis(model, out, chosen, masks, L.exterior_distance_transform(masks),
                                       SilhouetteRefineConfig(steps=150, points=2502, targets=1024))
    after = _ious(task, model, refined, torch.zeros_like(chosen), masks)
    assert max(before) < 0.8 and min(after) > 0.88, (before, after)
    start_rotation = select_hypothesis(out["rotation"], chosen)

    def degrees(a, b):
        cos = ((a.transpose(-1, -2) @ b).diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
        return torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))

    start_error = degrees(start_rotation, target_rotation)  # 10 degrees
    # with the bones free, they absorb part of the turn (about 5.5 degrees left); the root alone takes it back
    assert (degrees(refined["rotation"][:, 0], target_rotation) < start_error - 2.0).all()
    root_only = refine_chosen_hypothesis(model, out, chosen, masks, L.exterior_distance_transform(masks),
                                         SilhouetteRefineConfig(steps=150, points=2502, targets=1024, articulation=False))
    assert (degrees(root_only["rotation"][:, 0], target_rotation) < start_error - 4.0).all()  # about 2.6 degrees left
    assert refined["rotation"].shape == (FRAMES, 1, 3, 3) and refined["bone_transforms"].shape[:2] == (FRAMES, 1)
    assert not any(value.requires_grad for value in refined.values())


def test_root_only_refinement_keeps_the_bone_angles_and_the_limits_hold(setup):
    task, model, out, chosen, masks, _ = setup
    dts = L.exterior_distance_transform(masks)
    root_only = refine_chosen_hypothesis(model, out, chosen, masks, dts, SilhouetteRefineConfig(steps=20, articulation=False))
    start_angles = select_hypothesis(out["angles"], chosen)
    assert torch.equal(root_only["angles"][:, 0], start_angles)
    limits = constrain_articulation(torch.full(start_angles.shape[1:], 1e4), max_angle_deg=model.articulation.max_angle_deg)
    wild = refine_chosen_hypothesis(model, out, chosen, masks, dts, SilhouetteRefineConfig(steps=20, lr=1.0))  # huge steps
    assert (wild["angles"].abs() <= limits + 1e-6).all()


def test_frames_with_an_empty_mask_keep_the_network_pose(setup):
    _, model, out, chosen, masks, _ = setup
    masks = masks.clone()
    masks[1] = 0.0
    refined = refine_chosen_hypothesis(model, out, chosen, masks, L.exterior_distance_transform(masks), SilhouetteRefineConfig(steps=10))
    start = select_hypothesis(out["rotation"], chosen)
    assert torch.allclose(refined["rotation"][1, 0], start[1]) and not torch.allclose(refined["rotation"][0, 0], start[0])
    assert all(torch.isfinite(value).all() for value in refined.values())


def test_bad_settings_and_shapes_are_refused(setup):
    _, model, out, chosen, masks, _ = setup
    with pytest.raises(InputError, match="steps"):
        refine_chosen_hypothesis(model, out, chosen, masks, masks, SilhouetteRefineConfig(steps=-1))
    with pytest.raises(InputError, match="masks and exterior_dt"):
        refine_chosen_hypothesis(model, out, chosen, masks[:2], masks[:2], SilhouetteRefineConfig(steps=1))


def test_evaluate_reports_the_refined_and_the_network_iou(setup):
    task, model, out, chosen, masks, _ = setup
    cfg = small_config()
    cfg.refine.steps = 60
    refining = Stage1Task(cfg)
    item = {"images": torch.zeros(FRAMES, 3, RES, RES), "masks": masks[:, None]}
    with_refinement = refining.evaluate(model, [item])
    without = task.evaluate(model, [item])
    assert set(with_refinement) == {"mask_iou", "mask_iou_network", "frames"} and set(without) == {"mask_iou", "frames"}
    assert with_refinement["mask_iou_network"] == pytest.approx(without["mask_iou"])
    assert with_refinement["mask_iou"] > without["mask_iou"] + 0.1


def test_per_clip_scale_recovers_longer_legs(setup):
    task, model, out, chosen, _, _ = setup
    stretch = torch.tensor([1.0, 1.2, 1.1])  # taller (longer legs and neck), longer body (depth can stand in for it)

    def pick(key):
        return select_hypothesis(out[key], chosen)[:, None]  # [F, 1, ...]

    joints, rest = out["rest_joints"] * stretch, out["rest_vertices"] * stretch
    target = {"bone_transforms": forward_kinematics(joints[:, None], model.skeleton, pick("angles"))[..., :3, :],
              "rotation": pick("rotation"), "translation": pick("translation"), "rest_vertices": rest}
    zero = torch.zeros(FRAMES, 1, dtype=torch.int64)
    masks = (task.render_masks(model, model.posed_vertices(target, zero)[:, 0]) >= 0.5).float()
    dts = L.exterior_distance_transform(masks)
    settings = dict(steps=150, points=2502, targets=1024)
    fixed = refine_chosen_hypothesis(model, out, chosen, masks, dts, SilhouetteRefineConfig(**settings))
    scaled = refine_chosen_hypothesis(model, out, chosen, masks, dts, SilhouetteRefineConfig(scale=True, **settings), frames_per_clip=FRAMES)
    assert torch.equal(fixed["scale"], torch.ones(FRAMES, 3)) and torch.allclose(scaled["scale"], scaled["scale"][:1])  # one per clip
    assert abs(float(scaled["scale"][0, 1]) - 1.2) < 0.07, scaled["scale"][0]  # the height the side view shows (1.17)
    assert (scaled["scale"].log().abs() <= 0.3 + 1e-6).all()
    iou_scaled = sum(_ious(task, model, scaled, torch.zeros_like(chosen), masks)) / FRAMES
    assert iou_scaled > 0.88  # (the fixed-shape refinement gets close too, by moving and bending: 0.90 vs 0.90)
    with pytest.raises(InputError, match="whole clips"):
        refine_chosen_hypothesis(model, out, chosen, masks, dts, SilhouetteRefineConfig(steps=1), frames_per_clip=2)
