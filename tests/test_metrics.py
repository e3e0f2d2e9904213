"""Hand-computed checks of ponymitsuba.metrics (SPEC section 7)."""

import math

import numpy as np
import pytest
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.metrics import (
    cut_motion,
    mask_iou,
    mean_mask_iou,
    motion_chamfer_distance,
    motion_distance,
    normalise_motion,
    pck,
    pck_per_keypoint,
)

SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------- mask IoU


def _rects():
    # pred: rows 0..3, cols 0..3 (16 px); target: rows 2..5, cols 2..5 (16 px).
    # intersection: rows 2..3, cols 2..3 = 4 px; union = 16 + 16 - 4 = 28 px.
    # IoU = 4 / 28 = 1 / 7.
    pred = np.zeros((10, 10))
    target = np.zeros((10, 10))
    pred[0:4, 0:4] = 1.0
    target[2:6, 2:6] = 1.0
    return pred, target


def test_iou_overlapping_rectangles():
    pred, target = _rects()
    assert mask_iou(pred, target) == pytest.approx(1.0 / 7.0)
    assert mask_iou(pred.astype(bool), target.astype(bool)) == pytest.approx(1.0 / 7.0)


def test_iou_soft_masks_binarised_at_half():
    # >= 0.5 is foreground: pred -> [[0, 1], [1, 0]]; target -> [[0, 1], [1, 1]].
    # intersection 2, union 3 -> 2/3.
    pred = np.array([[0.2, 0.6], [0.5, 0.49]])
    target = np.array([[0.0, 1.0], [0.7, 0.5]])
    assert mask_iou(pred, target) == pytest.approx(2.0 / 3.0)
    # A higher threshold: pred -> [[0, 1], [0, 0]], target -> [[0, 1], [1, 0]]: 1/2.
    assert mask_iou(pred, target, threshold=0.55) == pytest.approx(0.5)


def test_iou_both_empty_is_one_and_one_empty_is_zero():
    z = np.zeros((4, 5))
    assert mask_iou(z, z) == 1.0
    o = z.copy()
    o[1, 1] = 1.0
    assert mask_iou(z, o) == 0.0


def test_mean_iou_over_frames_and_torch_input():
    pred, target = _rects()
    empty = np.zeros_like(pred)
    preds = np.stack([pred, empty])
    targets = np.stack([target, empty])
    # frame 0: 1/7, frame 1: both empty -> 1; mean = (1/7 + 1) / 2 = 4/7.
    assert mean_mask_iou(preds, targets) == pytest.approx(4.0 / 7.0)
    tp = torch.tensor(preds, requires_grad=True)
    assert mean_mask_iou(tp, torch.tensor(targets)) == pytest.approx(4.0 / 7.0)


def test_iou_shape_mismatch_raises():
    with pytest.raises(InputError):
        mask_iou(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(InputError):
        mean_mask_iou(np.zeros((2, 4, 4)), np.zeros((3, 4, 4)))
    with pytest.raises(InputError):
        mean_mask_iou(np.zeros((4, 4)), np.zeros((4, 4)))  # not (T, H, W)


# ---------------------------------------------------------------- PCK


def _pck_case():
    # box [x0, y0, w, h] = [10, 20, 50, 100]: max(w, h) = 100, threshold 0.1 * 100 = 10 px.
    target = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0], [50.0, 50.0]])
    offsets = np.array(
        [
            [3.0, 4.0],  # distance 5  -> correct
            [6.0, 8.0],  # distance 10 -> correct (inclusive boundary)
            [0.0, 11.0],  # distance 11 -> wrong
            [0.0, 0.0],  # invisible: ignored though its prediction is perfect
        ]
    )
    visible = np.array([True, True, True, False])
    box = np.array([10.0, 20.0, 50.0, 100.0])
    return target + offsets, target, visible, box


def test_pck_two_of_three_visible():
    pred, target, visible, box = _pck_case()
    # 2 correct / 3 visible. (Counting the invisible one would give 3/4 or 2/4.)
    assert pck(pred, target, visible, box) == pytest.approx(2.0 / 3.0)
    assert pck(pred, target, visible, 100.0) == pytest.approx(2.0 / 3.0)


def test_pck_uses_max_of_box_width_and_height():
    pred, target, visible, box = _pck_case()
    # With w and h swapped max(w, h) is still 100 -> same answer.
    box_swapped = np.array([10.0, 20.0, 100.0, 50.0])
    assert pck(pred, target, visible, box_swapped) == pytest.approx(2.0 / 3.0)
    # With box 50 x 40, max = 50, threshold 5 px: only keypoint 0 (distance 5) is correct -> 1/3.
    assert pck(pred, target, visible, np.array([0.0, 0.0, 50.0, 40.0])) == pytest.approx(1.0 / 3.0)
    # alpha 0.2 with max 50 -> threshold 10 -> back to 2/3.
    assert pck(pred, target, visible, np.array([0.0, 0.0, 50.0, 40.0]), alpha=0.2) == pytest.approx(
        2.0 / 3.0
    )


def test_pck_frames_with_per_frame_boxes_and_per_keypoint():
    pred, target, visible, box = _pck_case()
    # frame 0: box max 100 -> 2 of 3; frame 1: box max 200 -> threshold 20 -> 3 of 3.
    preds = np.stack([pred, pred])
    targets = np.stack([target, target])
    vis = np.stack([visible, visible])
    boxes = np.array([box, [0.0, 0.0, 200.0, 10.0]])
    # pooled: 5 correct / 6 visible.
    assert pck(preds, targets, vis, boxes) == pytest.approx(5.0 / 6.0)
    per = pck_per_keypoint(preds, targets, vis, boxes)
    assert per[:3] == pytest.approx([1.0, 1.0, 0.5])
    assert np.isnan(per[3])  # never visible
    got = pck(torch.tensor(preds), torch.tensor(targets), torch.tensor(vis), boxes)
    assert got == pytest.approx(5.0 / 6.0)


def test_pck_errors():
    pred, target, visible, box = _pck_case()
    with pytest.raises(InputError):
        pck(pred, target, np.zeros(4, dtype=bool), box)  # no visible keypoint
    with pytest.raises(InputError):
        pck(pred[:3], target, visible, box)  # shape mismatch
    with pytest.raises(InputError):
        pck(pred, target, visible[:3], box)  # visible shape
    with pytest.raises(InputError):
        pck(pred, target, visible, np.array([0.0, 0.0, 0.0, 0.0]))  # zero normaliser


# ---------------------------------------------------------------- MCD


def _line(theta_deg: float, frames: int = 1) -> np.ndarray:
    """K frames of J = 2 keypoints at +-(cos t, sin t): already normalised (mean 0, RMS 1)."""
    t = math.radians(theta_deg)
    u = np.array([math.cos(t), math.sin(t)])
    return np.repeat(np.stack([-u, u])[None], frames, axis=0)


def _random_motion(seed: int, k: int = 10, j: int = 5) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(k, j, 2)) * 30.0 + 100.0


def test_normalise_motion_centre_and_rms():
    # frame [[2, 5], [6, 5]]: mean (4, 5), centred (-2, 0), (2, 0), RMS radius 2 -> (-1, 0), (1, 0).
    m = np.array([[[2.0, 5.0], [6.0, 5.0]]])
    np.testing.assert_allclose(normalise_motion(m), [[[-1.0, 0.0], [1.0, 0.0]]])
    n = normalise_motion(_random_motion(0))
    np.testing.assert_allclose(n.mean(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sqrt((n**2).sum(-1).mean(1)), 1.0)


def test_motion_distance_hand_computed_rotation():
    # A -> (-1, 0), (1, 0); B = [[0, 0], [0, 10]] -> (0, -1), (0, 1) (rotated by 90 degrees).
    # Each keypoint moves by |(-1, 0) - (0, -1)| = sqrt(2), so d = sqrt(2).
    a = np.array([[[2.0, 5.0], [6.0, 5.0]]])
    b = np.array([[[0.0, 0.0], [0.0, 10.0]]])
    assert motion_distance(a, b) == pytest.approx(SQRT2)
    assert motion_distance(b, a) == pytest.approx(SQRT2)
    # 60 degrees: each keypoint moves by 2 sin(30 deg) = 1.
    assert motion_distance(_line(0), _line(60)) == pytest.approx(1.0)


def test_motion_distance_translation_and_scale_invariant():
    m = _random_motion(1)
    copy = 3.5 * m + np.array([40.0, -7.0])
    assert motion_distance(m, copy) == pytest.approx(0.0, abs=1e-12)
    assert motion_distance(m, _random_motion(2)) > 0.1


def test_mcd_identical_sets_is_zero():
    motions = [_random_motion(s) for s in range(3)]
    assert motion_chamfer_distance(motions, motions) == pytest.approx(0.0, abs=1e-12)
    scaled = [m * 2 + 1 for m in motions]
    assert motion_chamfer_distance(np.stack(motions), scaled) == pytest.approx(0.0, abs=1e-12)


def test_mcd_asymmetric_min_structure():
    # G = {theta 0}; R = {theta 60, theta 90}. d(0, 60) = 1, d(0, 90) = sqrt(2).
    # mean_g min_r = min(1, sqrt 2) = 1; mean_r min_g = (1 + sqrt 2) / 2.
    # MCD = 0.5 * (1 + (1 + sqrt 2) / 2) = 0.75 + sqrt(2) / 4.
    g = [_line(0)]
    r = [_line(60), _line(90)]
    expected = 0.75 + SQRT2 / 4.0
    assert motion_chamfer_distance(g, r) == pytest.approx(expected)
    assert motion_chamfer_distance(r, g) == pytest.approx(expected)
    # G = {0}, R = {0 (scaled, shifted), 90}: 0.5 * (0 + (0 + sqrt 2) / 2) = sqrt(2) / 4.
    r2 = [_line(0) * 4.0 + 3.0, _line(90)]
    assert motion_chamfer_distance(g, r2) == pytest.approx(SQRT2 / 4.0)


def test_cut_25_frames_into_two_pieces_of_10():
    m = _random_motion(3, k=25)
    pieces = cut_motion(m, 10)
    assert len(pieces) == 2
    np.testing.assert_array_equal(pieces[0], m[0:10])
    np.testing.assert_array_equal(pieces[1], m[10:20])
    assert len(cut_motion(m[:10], 10)) == 1  # K == piece: whole
    # 25 frames: frames 0..9 at 0 deg, 10..19 at 90 deg, tail 20..24 at 45 deg (dropped).
    gen = np.concatenate([_line(0, 10), _line(90, 10), _line(45, 5)])
    ref = [_line(0, 10)]
    # G pieces {0, 90}, R {0}: 0.5 * ((0 + sqrt 2) / 2 + 0) = sqrt(2) / 4.
    assert motion_chamfer_distance([gen], ref) == pytest.approx(SQRT2 / 4.0)
    # Tail dropped: a 20-frame all-0-deg motion plus a 5-frame 90-deg tail matches ref exactly.
    gen2 = np.concatenate([_line(0, 20), _line(90, 5)])
    assert motion_chamfer_distance([gen2], ref) == pytest.approx(0.0, abs=1e-12)


def test_mcd_errors():
    with pytest.raises(InputError):
        motion_distance(_random_motion(0, k=10), _random_motion(0, k=9))
    with pytest.raises(InputError):
        motion_chamfer_distance([], [_random_motion(0)])
    with pytest.raises(InputError):
        motion_chamfer_distance([_random_motion(0, k=10)], [_random_motion(0, k=8)])
    with pytest.raises(InputError):
        normalise_motion(np.zeros((10, 5, 3)))
