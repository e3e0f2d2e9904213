"""The silhouette tips (`ponymitsuba.silhouette_tips`) and the tip term of the fit (`losses.tip_matching`,
`train.fit.objective.tip_term`)."""

import numpy as np
import pytest
import torch

from ponymitsuba.losses import tip_matching
from ponymitsuba.silhouette_tips import silhouette_tips


def _drawn_animal() -> np.ndarray:
    """A 100 x 120 mask: a body (rows 30-59, columns 20-99), four legs 4 wide down to row 94, a
    tail that leaves the body's right end, runs right and then bends down (an L, its end at
    row 66), and a 3-pixel ear on the body's top."""
    mask = np.zeros((100, 120), dtype=bool)
    mask[30:60, 20:100] = True
    for left in (24, 36, 80, 92):
        mask[60:95, left:left + 4] = True
    mask[32:36, 100:114] = True  # the tail, out to the right ...
    mask[32:67, 110:114] = True  # ... and down
    mask[27:30, 50:53] = True  # an ear
    return mask


def test_the_tips_of_a_drawn_animal_are_its_hooves_and_tail_end():
    tips = silhouette_tips(_drawn_animal())

    hooves = [(left + 2.0, 94.5) for left in (24, 36, 80, 92)]
    expected = np.array(hooves + [(112.0, 66.5)])
    assert len(tips) == len(expected), tips
    distance = np.linalg.norm(tips[:, None] - expected[None], axis=-1)
    # every expected end has a tip within 2 pixels (the end row's pixel centres, a leg 4 wide), one each
    assert (distance.min(0) <= 2.0).all() and (distance.min(1) <= 2.0).all(), tips
    # the flank of the tail's bend, the body's corners and the ear are no tips
    assert not (np.linalg.norm(tips - [113.5, 32.5], axis=1) < 4).any()
    assert not (tips[:, 1] < 60).any()


def test_the_tips_of_a_blob_and_of_nothing():
    yy, xx = np.mgrid[:64, :64]
    disc = (yy - 32) ** 2 + (xx - 32) ** 2 < 20**2
    assert silhouette_tips(disc).shape == (0, 2)  # no protrusion
    assert silhouette_tips(np.zeros((16, 16))).shape == (0, 2)
    # a speck apart from the animal is not part of it
    mask = _drawn_animal()
    mask[2:4, 2:4] = True
    assert not (silhouette_tips(mask)[:, 1] < 10).any()
    # coverage is thresholded at 0.5
    np.testing.assert_allclose(silhouette_tips(_drawn_animal() * 0.9), silhouette_tips(_drawn_animal()))
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        silhouette_tips(np.zeros((2, 8, 8)))


def test_tip_matching_by_hand():
    """Two tips, three points: the one-to-one match of least total distance (not each tip's nearest:
    both tips' nearest point is point 0), the left-over point costs nothing, a frame without tips 0."""
    points = torch.tensor([[[10.0, 10.0], [10.0, 20.0], [50.0, 50.0]], [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]], requires_grad=True)
    nan = float("nan")
    tips = torch.tensor([[[10.0, 12.0], [10.0, 9.0]], [[nan, nan], [nan, nan]]])

    value = tip_matching(points, tips, image_size=100, eps=1e-6)

    # tip (10, 9) -> point 0 (distance 1), tip (10, 12) -> point 1 (distance 8): 9 pixels, /100;
    # the other match (tip (10, 12) -> point 0 and (10, 9) -> point 1: 2 + 11) costs 13
    np.testing.assert_allclose(value.detach().numpy(), [0.09, 0.0], atol=1e-5)
    value.sum().backward()
    grad = points.grad.numpy()
    # the unit vectors from the matched tips, / 100: descent moves point 0 to v = 9, point 1 to v = 12
    np.testing.assert_allclose(grad[0, 0], [0.0, 0.01], atol=1e-5)
    np.testing.assert_allclose(grad[0, 1], [0.0, 0.01], atol=1e-5)
    np.testing.assert_allclose(grad[0, 2], 0.0)
    np.testing.assert_allclose(grad[1], 0.0)
    with pytest.raises(ValueError, match=r"tips \[T, K, 2\]"):
        tip_matching(points, tips[:1], image_size=100)
    np.testing.assert_allclose(tip_matching(points, torch.zeros(2, 0, 2), image_size=100).detach().numpy(), 0.0)


def test_tip_matching_gradient_against_finite_differences():
    generator = torch.Generator().manual_seed(0)
    points = (torch.rand(3, 6, 2, generator=generator, dtype=torch.float64) * 64).requires_grad_(True)
    tips = torch.rand(3, 6, 2, generator=generator, dtype=torch.float64) * 64
    tips[0, 4:] = float("nan")  # 4, 6 and 1 tips
    tips[2, 1:] = float("nan")
    torch.autograd.gradcheck(lambda p: tip_matching(p, tips, image_size=64, eps=0.5), (points,), eps=1e-6, atol=1e-6)


def test_the_tip_term_is_low_for_the_pose_the_target_was_rendered_with_and_prices_a_collapsed_leg_pair():
    """The built-in animal seen from the side, its forelegs swung apart: the tips of its Mitsuba mask
    lie on its projected hooves (the projection and the renderer agree), so the tip term of that pose
    is under 2 pixels a tip; laying the front right leg on the front left one (the pose a fit gets stuck
    in) leaves the front right hoof's tip to the nearest free end point: the term rises by over half the
    distance between the two hooves."""
    import math

    from test_fit import _mask_targets, _side_view

    from ponymitsuba.render.reference import project
    from ponymitsuba.rig.skeleton import FRONT_LEFT, FRONT_RIGHT, leg_bones, top_bone
    from ponymitsuba.train.fit import FitConfig, FitContext, render_clip
    from ponymitsuba.train.fit.context import TIP_LANDMARKS
    from ponymitsuba.train.fit.objective import tip_term

    resolution = 96
    cfg = FitConfig(rgb_weight=0.0, tip_weight=1.0)
    ctx, model = _side_view(cfg, resolution, 1)
    assert isinstance(ctx, FitContext) and len(ctx.end_vertices) == 6
    with torch.no_grad():
        truth = model.to_angles(model.articulation.detach()).clone()
        truth[:, top_bone(FRONT_LEFT), 0] = math.radians(-40.0)
        truth[:, top_bone(FRONT_RIGHT), 0] = math.radians(10.0)  # not back to the hind legs: their hooves are end points too
        collapsed = truth.clone()
        collapsed[:, list(leg_bones(FRONT_RIGHT))] = truth[:, list(leg_bones(FRONT_LEFT))]
        poses = {name: model.vertices(ctx.rest, rotations=angles) for name, angles in (("truth", truth), ("collapsed", collapsed))}
        targets = _mask_targets(render_clip(ctx, model, poses["truth"], resolution, False, seed=1)[..., 3])
        tips = {name: float(tip_term(ctx, vertices, targets)[0]) for name, vertices in poses.items()}
        uv = project(poses["truth"][:, ctx.end_vertices], ctx.w2c[None], ctx.fov, resolution, resolution)[0, :, :2]
    front_left, front_right = (TIP_LANDMARKS.index(f"{leg}_hoof") for leg in ("front_left", "front_right"))
    hooves_apart = float((uv[front_left] - uv[front_right]).norm()) / resolution

    found = int((~targets.frame_tips()[0, :, 0].isnan()).sum())
    assert found >= 4 and targets.repeat(3).frame_tips().shape[0] == 3
    assert tips["truth"] < 2.0 * found / resolution, tips
    assert hooves_apart > 0.15
    assert tips["collapsed"] - tips["truth"] > 0.5 * hooves_apart, (tips, hooves_apart)


def test_a_negative_tip_weight_is_named():
    from ponymitsuba.errors import InputError
    from ponymitsuba.train.fit import FitConfig

    with pytest.raises(InputError, match="tip_weight"):
        FitConfig(tip_weight=-1.0).validate()
