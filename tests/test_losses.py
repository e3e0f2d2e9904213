"""The SPEC section 5 loss terms against hand-computed values."""

import math

import pytest
import torch

from ponymitsuba import losses as L


def test_mask_l2_per_frame():
    pred = torch.tensor([[[1.0, 0.0], [0.5, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])
    target = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]])
    # frame 0: (0 + 1 + 0.25 + 0) / 4; frame 1: all wrong
    assert torch.allclose(L.mask_l2(pred, target), torch.tensor([0.3125, 1.0]))


def test_mask_inverse_dt_and_dt():
    pred = torch.tensor([[[1.0, 0.25], [0.0, 0.5]]])
    dt = torch.tensor([[[0.1, 0.2], [0.3, 0.4]]])
    # (1 - p) * dt: 0 + 0.75 * 0.2 + 1 * 0.3 + 0.5 * 0.4 = 0.65 over 4 pixels
    assert L.mask_inverse_dt(pred, dt).item() == pytest.approx(0.65 / 4)
    # p * dt: 0.1 + 0.05 + 0 + 0.2 = 0.35
    assert L.mask_dt(pred, dt).item() == pytest.approx(0.35 / 4)


def test_interior_distance_transform_square():
    mask = torch.zeros(1, 5, 5)
    mask[0, 1:4, 1:4] = 1.0
    dt = L.interior_distance_transform(mask)[0]
    expected = torch.zeros(5, 5)
    expected[1:4, 1:4] = 1.0
    expected[2, 2] = 2.0  # the centre is two pixels from the background ring
    assert torch.allclose(dt, expected / 5.0)


def test_interior_distance_transform_full_mask_uses_the_border():
    dt = L.interior_distance_transform(torch.ones(1, 1, 3, 3))[0, 0]
    assert dt[1, 1].item() == pytest.approx(2.0 / 3.0)
    assert dt[0, 0].item() == pytest.approx(1.0 / 3.0)


def test_exterior_distance_transform_single_pixel():
    mask = torch.zeros(2, 5, 5)
    mask[0, 2, 2] = 1.0
    mask[1, 0, 4] = 1.0
    dt = L.exterior_distance_transform(mask)
    ys, xs = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij")
    assert torch.allclose(dt[0], ((ys - 2) ** 2 + (xs - 2) ** 2).sqrt() / 5.0)  # euclidean distance to the one pixel
    assert torch.allclose(dt[1], (ys**2 + (xs - 4) ** 2).sqrt() / 5.0)
    assert dt.dtype == torch.float32


def test_eroded_intersection():
    pred = torch.zeros(1, 5, 5)
    pred[0, 1:4, 1:4] = 0.3  # any coverage > 0 counts, as in the public code
    target = torch.zeros(1, 5, 5)
    target[0, 1:4, 0:5] = 1.0
    both = L.eroded_intersection(pred, target, erode=1)[0]
    expected = torch.zeros(5, 5)
    expected[2, 2] = 1.0  # only the centre of the 3x3 intersection survives a 1-pixel erosion
    assert torch.equal(both, expected)
    assert torch.equal(L.eroded_intersection(pred, target, erode=0)[0], (pred[0] > 0).float())


def test_rgb_l1_mean_over_all_pixels():
    pred = torch.zeros(1, 3, 2, 2)
    target = torch.zeros(1, 3, 2, 2)
    target[0, :, 0, 0] = torch.tensor([0.3, 0.6, 0.9])
    target[0, :, 1, 1] = 5.0  # outside the weight: ignored
    weight = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    # (0.3 + 0.6 + 0.9) / (3 channels x 4 pixels)
    assert L.rgb_l1(pred, target, weight).item() == pytest.approx(1.8 / 12)


def test_rgb_l1_gradient_only_on_weighted_pixels():
    pred = torch.full((1, 3, 2, 2), 0.5, requires_grad=True)
    weight = torch.tensor([[[0.0, 1.0], [0.0, 0.0]]])
    L.rgb_l1(pred, torch.zeros(1, 3, 2, 2), weight).backward()
    assert torch.count_nonzero(pred.grad) == 3


def test_articulation_smoothness():
    t = torch.arange(5.0)
    steady = (0.1 * t).view(1, 5, 1).expand(2, 5, 3)  # constant velocity: no penalty
    assert L.articulation_smoothness(steady).item() == pytest.approx(0.0, abs=1e-12)
    accelerating = (t ** 2).view(1, 5, 1, 1).expand(1, 5, 20, 3)  # second difference 2 everywhere
    assert L.articulation_smoothness(accelerating).item() == pytest.approx(4.0)
    assert L.articulation_smoothness(torch.ones(1, 2, 3)).item() == 0.0


def test_regularisers_are_mean_squares():
    angles = torch.tensor([[0.1, -0.2], [0.3, 0.0]])
    assert L.articulation_regulariser(angles).item() == pytest.approx((0.01 + 0.04 + 0.09) / 4)
    offsets = torch.tensor([[[1.0, 2.0, 2.0]]])
    assert L.deformation_regulariser(offsets).item() == pytest.approx(3.0)


def test_kl_divergence():
    assert L.kl_divergence(torch.zeros(4, 8), torch.zeros(4, 8)).item() == pytest.approx(0.0)
    mu = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    logvar = torch.tensor([[0.0, 0.0], [math.log(2.0), 0.0]])
    # sample 0: -0.5 * ((1 + 0 - 1 - 1) + (1 + 0 - 4 - 1)) = 2.5
    # sample 1: -0.5 * ((1 + ln 2 - 0 - 2) + 0) = 0.5 - 0.5 ln 2
    expected = (2.5 + 0.5 - 0.5 * math.log(2.0)) / 2
    assert L.kl_divergence(mu, logvar).item() == pytest.approx(expected)


def test_teacher_loss_does_not_train_the_teacher():
    student = torch.tensor([1.0, 2.0], requires_grad=True)
    teacher = torch.tensor([0.0, 0.0], requires_grad=True)
    loss = L.teacher_loss(student, teacher)
    assert loss.item() == pytest.approx(2.5)
    loss.backward()
    assert teacher.grad is None
    assert torch.allclose(student.grad, torch.tensor([1.0, 2.0]))


def test_hypothesis_score_loss_regresses_to_the_detached_loss():
    predicted = torch.tensor([[1.0, 3.0]], requires_grad=True)
    actual = torch.tensor([[2.0, 2.0]], requires_grad=True)
    loss = L.hypothesis_score_loss(predicted, actual)
    assert loss.item() == pytest.approx(1.0)
    loss.backward()
    assert actual.grad is None
    assert torch.allclose(predicted.grad, torch.tensor([[-1.0, 1.0]]))


def test_default_weights_are_the_spec_values():
    assert L.DEFAULT_WEIGHTS["mask"] == 10 and L.DEFAULT_WEIGHTS["mask_inv_dt"] == 100 and L.DEFAULT_WEIGHTS["rgb"] == 1
    assert L.DEFAULT_WEIGHTS["articulation_smooth"] == 1 and L.DEFAULT_WEIGHTS["articulation_reg"] == 0.1
    assert L.DEFAULT_WEIGHTS["deformation_reg"] == 10 and L.DEFAULT_WEIGHTS["kl"] == 0.001


def test_silhouette_chamfer_hand_case():
    size = 8
    mask = torch.zeros(1, size, size)
    mask[0, :, :4] = 1.0  # the left half
    from scipy import ndimage

    exterior = torch.from_numpy(ndimage.distance_transform_edt(mask[0].numpy() < 0.5) / size).float()[None]
    assert exterior[0, 2, 4].item() == pytest.approx(1 / 8)  # first column outside the mask
    # hypothesis 0: one point on the mask, one a column outside it; the target pixel is covered
    # hypothesis 1: both points on the mask, at (1.5, 2.5); the target pixel (3.5, 2.5) is 2 px away
    points = torch.tensor([[[[1.5, 2.5], [4.5, 2.5]], [[1.5, 2.5], [1.5, 2.5]]]])  # [F=1, H=2, P=2, 2]
    targets = torch.tensor([[[1.5, 2.5]]])
    assert torch.allclose(L.silhouette_chamfer(points[:, :1], targets, exterior, size), torch.tensor([[1 / 16]]))
    targets = torch.tensor([[[3.5, 2.5]]])
    scores = L.silhouette_chamfer(points, targets, exterior, size)
    assert scores.shape == (1, 2)
    assert scores[0, 0].item() == pytest.approx(1 / 16 + 1 / 8)  # outside: (0 + 1/8) / 2; uncovered: 1 px / 8
    assert scores[0, 1].item() == pytest.approx(2 / 8)


def test_silhouette_chamfer_matches_min_over_a_differentiable_cdist_and_is_finite_at_zero_distance():
    """The fast path (nearest point found without autograd) against the obvious one: same values and gradients."""
    import torch.nn.functional as F

    def reference(points_uv, target_uv, exterior_dt, image_size):
        frames, hypotheses, count = points_uv.shape[:3]
        grid = (points_uv / image_size * 2.0 - 1.0).reshape(frames, hypotheses * count, 1, 2)
        outside = F.grid_sample(exterior_dt[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
        targets = target_uv[:, None].expand(-1, hypotheses, -1, -1).reshape(frames * hypotheses, -1, 1, 2)
        distances = (targets - points_uv.reshape(frames * hypotheses, 1, count, 2)).norm(dim=-1)  # [F H, M, P]
        return outside.view(frames, hypotheses, count).mean(-1) + distances.min(-1).values.mean(-1).view(frames, hypotheses) / image_size

    generator = torch.Generator().manual_seed(0)
    points = (torch.rand(3, 4, 50, 2, generator=generator, dtype=torch.float64) * 32).requires_grad_(True)
    targets = torch.rand(3, 70, 2, generator=generator, dtype=torch.float64) * 32
    dt = torch.rand(3, 32, 32, generator=generator, dtype=torch.float64)
    weights = torch.arange(12.0, dtype=torch.float64).view(3, 4)
    fast = L.silhouette_chamfer(points, targets, dt, 32)
    slow = reference(points, targets, dt, 32)
    assert torch.allclose(fast, slow, atol=1e-10)
    g_fast, = torch.autograd.grad((fast * weights).sum(), points)
    g_slow, = torch.autograd.grad((slow * weights).sum(), points)
    assert torch.allclose(g_fast, g_slow, atol=1e-10)
    on_point = targets.clone()
    on_point[:, 0] = points.detach()[:, 0, 0]  # a target exactly on a projected vertex
    g, = torch.autograd.grad(L.silhouette_chamfer(points, on_point, dt, 32).sum(), points)
    assert torch.isfinite(g).all()
