"""Motion statistics of ponymitsuba.metrics on hand-computed cases.

Every expected number is worked out by hand in the comment next to it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ponymitsuba.metrics as metrics
from ponymitsuba.errors import InputError
from ponymitsuba.mesh.landmarks import NAMES
from ponymitsuba.metrics import (
    JOINT_FEET,
    JOINT_LEFT_RIGHT_SWAP,
    LANDMARK_LEFT_RIGHT_SWAP,
    LANDMARK_LEG_PAIRS,
    foot_contacts,
    foot_skating,
    ground_penetration,
    leg_pair_swaps,
    leg_swap_rate,
    motion_distance,
    motion_diversity,
    motion_strength,
)

SQRT2 = math.sqrt(2.0)


def test_new_names_exported():
    for name in (
        "motion_strength",
        "motion_diversity",
        "foot_contacts",
        "foot_skating",
        "ground_penetration",
        "leg_swap_rate",
        "leg_pair_swaps",
        "LANDMARK_LEG_PAIRS",
        "JOINT_LEFT_RIGHT_SWAP",
        "JOINT_FEET",
        "LANDMARK_LEFT_RIGHT_SWAP",
    ):
        assert name in metrics.__all__


# --------------------------------------------------------------------------
# motion_strength
# --------------------------------------------------------------------------


def test_motion_strength_unit_steps_in_box_of_four():
    # One keypoint at x = 0, 1, 2, 3, 4 (y = 0): every step is 1, the box's
    # sides are 4 (x) and 0 (y), so strength = 1 / 4 = 0.25.
    m = np.array([[[float(t), 0.0]] for t in range(5)])
    assert motion_strength(m) == pytest.approx(0.25)
    # A given box of 2 instead: 1 / 2.
    assert motion_strength(m, box_size=2.0) == pytest.approx(0.5)
    # As nested lists too.
    assert motion_strength(m.tolist()) == pytest.approx(0.25)


def test_motion_strength_3d_two_keypoints():
    # kp0 stays at the origin (steps 0, 0); kp1 goes (2,0,0) -> (2,3,4) -> (2,3,4)
    # (steps 5, 0).  Mean step = 5 / 4 = 1.25.  Box sides x 2, y 3, z 4 -> 4.
    # Strength = 1.25 / 4 = 0.3125.
    m = np.array(
        [
            [[0, 0, 0], [2, 0, 0]],
            [[0, 0, 0], [2, 3, 4]],
            [[0, 0, 0], [2, 3, 4]],
        ],
        dtype=float,
    )
    assert motion_strength(m) == pytest.approx(0.3125)


def test_motion_strength_edge_cases():
    # K = 1: no step at all -> 0, whatever the box.
    assert motion_strength(np.array([[[1.0, 2.0], [3.0, 5.0]]])) == 0.0
    assert motion_strength(np.array([[[1.0, 2.0]]]), box_size=3.0) == 0.0
    # A motion that never moves from one point: box 0, strength 0 (no division by 0).
    assert motion_strength(np.ones((4, 3, 2))) == 0.0
    # Static but spread keypoints: box > 0, steps 0 -> 0.
    still = np.repeat(np.array([[[0.0, 0.0], [1.0, 1.0]]]), 3, axis=0)
    assert motion_strength(still) == 0.0


def test_motion_strength_torch():
    torch = pytest.importorskip("torch")
    m = torch.tensor([[[float(t), 0.0]] for t in range(5)])
    assert motion_strength(m) == pytest.approx(0.25)


def test_motion_strength_errors():
    with pytest.raises(InputError):
        motion_strength(np.zeros((4, 2)))  # not (K, J, D)
    with pytest.raises(InputError):
        motion_strength(np.zeros((4, 2, 4)))  # D = 4
    with pytest.raises(InputError):
        motion_strength(np.zeros((0, 2, 2)))  # K = 0
    bad = np.zeros((3, 2, 2))
    bad[1, 0, 0] = np.nan
    with pytest.raises(InputError):
        motion_strength(bad)
    with pytest.raises(InputError):
        motion_strength(np.zeros((3, 2, 2)), box_size=0.0)
    with pytest.raises(InputError):
        motion_strength(np.zeros((3, 2, 2)), box_size=-1.0)
    with pytest.raises(InputError):
        motion_strength(np.zeros((3, 2, 2)), box_size=float("nan"))


# --------------------------------------------------------------------------
# motion_diversity
# --------------------------------------------------------------------------

# One-frame, two-keypoint motions.  All normalise to themselves (centre 0,
# RMS radius 1):
#   A: (-1, 0), (1, 0)    B: (0, -1), (0, 1)    C: (1, 0), (-1, 0)
# d(A, B) = mean(||(-1,0)-(0,-1)||, ||(1,0)-(0,1)||) = sqrt 2
# d(A, C) = mean(2, 2) = 2
# d(B, C) = mean(||(0,-1)-(1,0)||, ||(0,1)-(-1,0)||) = sqrt 2
A = np.array([[[-1.0, 0.0], [1.0, 0.0]]])
B = np.array([[[0.0, -1.0], [0.0, 1.0]]])
C = np.array([[[1.0, 0.0], [-1.0, 0.0]]])


def test_motion_diversity_hand_computed_pairs():
    assert motion_diversity([A, B]) == pytest.approx(SQRT2)
    assert motion_diversity([A, C]) == pytest.approx(2.0)
    # Three pairs: (sqrt 2 + 2 + sqrt 2) / 3.
    expected = (2 * SQRT2 + 2.0) / 3.0
    assert motion_diversity([A, B, C]) == pytest.approx(expected)
    # Same as an (N, K, J, D) array.
    assert motion_diversity(np.stack([A, B, C])) == pytest.approx(expected)


def test_motion_diversity_identical_and_invariant():
    # Scaled and translated copies normalise to the same motion: 0.
    assert motion_diversity([A, 3.0 * A + 5.0, A]) == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 5, 2))
    assert motion_diversity(np.stack([m] * 4)) == pytest.approx(0.0, abs=1e-12)


def test_motion_diversity_matches_motion_distance_in_2d():
    # The mean of the three pairwise motion_distance values, 2D unchanged.
    rng = np.random.default_rng(1)
    ms = [rng.normal(size=(4, 5, 2)) for _ in range(3)]
    pairs = [motion_distance(ms[0], ms[1]), motion_distance(ms[0], ms[2]), motion_distance(ms[1], ms[2])]
    assert motion_diversity(ms) == pytest.approx(sum(pairs) / 3.0)


def test_motion_diversity_3d():
    # A3 along x, B3 along z: both normalise to themselves, d = sqrt 2 as in 2D.
    # (Dropping z would make B3 degenerate (zeros) and give d = 1 instead.)
    a3 = np.array([[[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    b3 = np.array([[[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    assert motion_diversity([a3, b3]) == pytest.approx(SQRT2)
    assert motion_diversity([a3, 2.0 * a3 + 1.0]) == pytest.approx(0.0, abs=1e-12)


def test_motion_diversity_errors():
    with pytest.raises(InputError):
        motion_diversity([A])  # N = 1
    with pytest.raises(InputError):
        motion_diversity([])
    with pytest.raises(InputError):
        motion_diversity(np.stack([A]))  # (1, K, J, D)
    with pytest.raises(InputError):
        motion_diversity([A, np.zeros((2, 2, 2))])  # shapes differ
    with pytest.raises(InputError):
        motion_diversity(A)  # a single (K, J, D) array, not a set
    with pytest.raises(InputError):
        motion_diversity([np.zeros((1, 2, 4)), np.zeros((1, 2, 4))])  # D = 4
    bad = B.copy()
    bad[0, 1, 1] = np.nan
    with pytest.raises(InputError):
        motion_diversity([A, bad])


# --------------------------------------------------------------------------
# foot_contacts / foot_skating
# --------------------------------------------------------------------------


def _two_feet() -> np.ndarray:
    # Foot 0 on the ground (y = 0), sliding 0.5 in x per frame: x = 0, 0.5, 1.
    # Foot 1 lifted (y = 2) moving 1 per frame in z: z = 0, 1, 2.
    # Ground = min y = 0.  Box sides: x 1, y 2, z 2 -> 2; contact height 0.1.
    feet = np.zeros((3, 2, 3))
    feet[:, 0, 0] = [0.0, 0.5, 1.0]
    feet[:, 1, 1] = 2.0
    feet[:, 1, 2] = [0.0, 1.0, 2.0]
    return feet


def test_foot_skating_one_sliding_one_lifted():
    feet = _two_feet()
    c = foot_contacts(feet)
    assert c.dtype == np.bool_ and c.shape == (3, 2)
    np.testing.assert_array_equal(c, [[True, False]] * 3)
    assert c.mean() == pytest.approx(0.5)  # contact share
    # Pairs in contact: foot 0 at t = 1, 2, each sliding 0.5 -> 0.5.
    # (Foot 1's z-steps of 1 are not in contact and must not count.)
    assert foot_skating(feet) == pytest.approx(0.5)


def test_foot_skating_only_pairs_in_contact_in_both_frames():
    # Foot 0: x = 0, 0.5, 3.5 with y = 0, 0, 1 (lifted in frame 2).
    # Foot 1: static at (0, 2, 0).  Box sides: x 3.5, y 2, z 0 -> contact height
    # 0.05 * 3.5 = 0.175; foot 0's y = 1 in frame 2 is not in contact.
    # Only the pair (0, 1) of foot 0 counts: 0.5.  (Counting (1, 2) would give
    # (0.5 + 3) / 2 = 1.75.)
    feet = np.zeros((3, 2, 3))
    feet[:, 0, 0] = [0.0, 0.5, 3.5]
    feet[:, 0, 1] = [0.0, 0.0, 1.0]
    feet[:, 1, 1] = 2.0
    np.testing.assert_array_equal(foot_contacts(feet), [[True, False], [True, False], [False, False]])
    assert foot_skating(feet) == pytest.approx(0.5)


def test_foot_skating_horizontal_norm_and_up_axis():
    # One foot in contact sliding (0.3, *, 0.4) per frame: horizontal step 0.5;
    # its vertical wobble 0 -> 0.05 (within contact_height 0.1) must not count.
    feet = np.array([[[0.0, 0.0, 0.0]], [[0.3, 0.05, 0.4]], [[0.6, 0.0, 0.8]]])
    assert foot_skating(feet, contact_height=0.1) == pytest.approx(0.5)
    # Same motion with z as the up axis: move axis 1 to axis 2.
    feet_z = feet[..., [0, 2, 1]]
    assert foot_skating(feet_z, up_axis=2, contact_height=0.1) == pytest.approx(0.5)
    # A purely vertical motion within contact: horizontal step 0 -> 0.
    vert = np.array([[[1.0, 0.0, 1.0]], [[1.0, 0.05, 1.0]]])
    assert foot_skating(vert, contact_height=0.1) == 0.0


def test_foot_skating_explicit_ground_and_height():
    # ground = -1, contact_height = 0.5: heights above ground of foot 0 are 1
    # (no contact) and of foot 1 are 0.25 (contact).  Foot 1 slides 2 in x -> 2.
    feet = np.zeros((2, 2, 3))
    feet[:, 0, 0] = [0.0, 7.0]  # foot 0 slides 7 but is lifted
    feet[:, 1, 1] = -0.75
    feet[:, 1, 0] = [0.0, 2.0]
    np.testing.assert_array_equal(
        foot_contacts(feet, ground=-1.0, contact_height=0.5), [[False, True], [False, True]]
    )
    assert foot_skating(feet, ground=-1.0, contact_height=0.5) == pytest.approx(2.0)


def test_foot_skating_no_contact_and_one_frame():
    feet = _two_feet()
    # ground -1 and contact height 0: every foot is >= 1 above ground -> 0.0.
    assert not foot_contacts(feet, ground=-1.0, contact_height=0.0).any()
    assert foot_skating(feet, ground=-1.0, contact_height=0.0) == 0.0
    # K = 1: no frame pair.
    assert foot_skating(feet[:1]) == 0.0
    np.testing.assert_array_equal(foot_contacts(feet[:1]), [[True, False]])


def test_foot_skating_errors():
    for fn in (foot_skating, foot_contacts):
        with pytest.raises(InputError):
            fn(np.zeros((3, 2, 2)))  # not 3D points
        with pytest.raises(InputError):
            fn(np.zeros((3, 3)))
        with pytest.raises(InputError):
            fn(np.zeros((0, 2, 3)))
        bad = _two_feet()
        bad[2, 1, 0] = np.nan
        with pytest.raises(InputError):
            fn(bad)
        for axis in (3, -1, True, 1.0):
            with pytest.raises(InputError):
                fn(_two_feet(), up_axis=axis)
        with pytest.raises(InputError):
            fn(_two_feet(), contact_height=-0.1)
        with pytest.raises(InputError):
            fn(_two_feet(), ground=float("nan"))


# --------------------------------------------------------------------------
# ground_penetration
# --------------------------------------------------------------------------


def test_ground_penetration_hand_computed():
    # Frame 0: y = 0.5, -0.2 -> deepest 0.2; frame 1: y = 1, 2 -> 0.  Mean 0.1.
    pts = np.zeros((2, 2, 3))
    pts[0, :, 1] = [0.5, -0.2]
    pts[1, :, 1] = [1.0, 2.0]
    assert ground_penetration(pts) == pytest.approx(0.1)
    # ground = 1: frame 0 depths 0.5, 1.2 -> 1.2; frame 1 depths 0, -1 -> 0. Mean 0.6.
    assert ground_penetration(pts, ground=1.0) == pytest.approx(0.6)
    # Up axis x: x is 0 everywhere, ground 0 -> nothing below, 0.
    assert ground_penetration(pts, up_axis=0) == 0.0
    # Up axis x with the y values moved to x: same 0.1.
    assert ground_penetration(pts[..., [1, 0, 2]], up_axis=0) == pytest.approx(0.1)


def test_ground_penetration_errors():
    with pytest.raises(InputError):
        ground_penetration(np.zeros((2, 3, 2)))
    with pytest.raises(InputError):
        ground_penetration(np.zeros((2, 0, 3)))
    bad = np.zeros((2, 2, 3))
    bad[0, 0, 2] = np.inf
    with pytest.raises(InputError):
        ground_penetration(bad)
    with pytest.raises(InputError):
        ground_penetration(np.zeros((2, 2, 3)), ground=float("nan"))
    with pytest.raises(InputError):
        ground_penetration(np.zeros((2, 2, 3)), up_axis=5)


# --------------------------------------------------------------------------
# leg_swap_rate
# --------------------------------------------------------------------------

# Three keypoints, swap exchanges 0 and 1.  Normaliser 10, alpha 0.1: a
# keypoint is correct within distance 1.
SWAP3 = [1, 0, 2]
TARGET3 = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 5.0]])
EXCHANGED3 = TARGET3[[1, 0, 2]]


def _swap_case():
    # frame 0: pred exact -> PCK 1; swapped 1/3 -> no rise.
    # frame 1: legs exchanged -> PCK 1/3; swapped 1 -> rise.
    # frame 2: all wrong -> 0 and 0 -> not strict, no rise.
    # frame 3: nothing visible -> left out.
    # frame 4: kp1 invisible, legs exchanged -> PCK 1/2 (kp2); swapped: kp0 gets
    #          pred[1] = (0, 0), correct -> 2/2 -> rise.
    # Rate = 2 rises / 4 frames with a visible keypoint = 0.5.
    pred = np.stack([TARGET3, EXCHANGED3, np.full((3, 2), 100.0), TARGET3, EXCHANGED3])
    target = np.stack([TARGET3] * 5)
    visible = np.ones((5, 3), dtype=bool)
    visible[3] = False
    visible[4, 1] = False
    return pred, target, visible


def test_leg_swap_rate_hand_computed():
    pred, target, visible = _swap_case()
    assert leg_swap_rate(pred, target, visible, 10.0, SWAP3) == pytest.approx(0.5)
    # The same with boxes [x0, y0, w, h], max(w, h) = 10.
    boxes = np.tile([0.0, 0.0, 10.0, 5.0], (5, 1))
    assert leg_swap_rate(pred, target, visible, boxes, np.array(SWAP3)) == pytest.approx(0.5)
    # Only frame 1: rate 1; only frame 0: rate 0.
    assert leg_swap_rate(pred[1:2], target[1:2], visible[1:2], 10.0, SWAP3) == 1.0
    assert leg_swap_rate(pred[0], target[0], visible[0], 10.0, SWAP3) == 0.0
    # The identity permutation never raises PCK.
    assert leg_swap_rate(pred, target, visible, 10.0, [0, 1, 2]) == 0.0
    # alpha 0.5 (threshold 5): frame 1's exchanged kp0 is 10 away, still wrong;
    # frame 2's pred is far away -> same rate.
    assert leg_swap_rate(pred, target, visible, 10.0, SWAP3, alpha=0.5) == pytest.approx(0.5)
    # alpha 1.1 (threshold 11): everything in frames 0, 1, 4 is correct either way
    # -> no strict rise; frame 2 (distance ~ 134) is still wrong both ways -> 0.
    assert leg_swap_rate(pred, target, visible, 10.0, SWAP3, alpha=1.1) == 0.0


def test_leg_swap_rate_no_visible_frame():
    pred, target, _ = _swap_case()
    assert leg_swap_rate(pred, target, np.zeros((5, 3), dtype=bool), 10.0, SWAP3) == 0.0


def test_leg_swap_rate_skeleton_swap():
    # 21 joints at distinct, far apart places; the prediction has the left and
    # right legs exchanged in both frames -> rate 1.0; the exact one -> 0.0.
    rng = np.random.default_rng(3)
    target = np.stack([np.arange(21.0)[:, None] * np.array([[50.0, 0.0]])] * 2)
    target += rng.uniform(0, 1, size=target.shape)
    pred = target[:, list(JOINT_LEFT_RIGHT_SWAP)]
    vis = np.ones((2, 21), dtype=bool)
    assert leg_swap_rate(pred, target, vis, 10.0, JOINT_LEFT_RIGHT_SWAP) == 1.0
    assert leg_swap_rate(target, target, vis, 10.0, JOINT_LEFT_RIGHT_SWAP) == 0.0


def test_leg_swap_rate_nan_in_invisible_target_is_ignored():
    pred, target, visible = _swap_case()
    target = target.copy()
    target[3] = np.nan  # frame 3 has nothing visible
    target[4, 1] = np.nan  # invisible keypoint
    assert leg_swap_rate(pred, target, visible, 10.0, SWAP3) == pytest.approx(0.5)


def test_leg_swap_rate_errors():
    pred, target, visible = _swap_case()
    for bad_swap in ([0, 0, 2], [0, 1], [0, 1, 3], [0.5, 1, 2], [[1, 0, 2]], [True, False, True]):
        with pytest.raises(InputError):
            leg_swap_rate(pred, target, visible, 10.0, bad_swap)
    with pytest.raises(InputError):
        leg_swap_rate(pred[:, :2], target, visible, 10.0, SWAP3)  # shape mismatch
    with pytest.raises(InputError):
        leg_swap_rate(pred, target, visible[:, :2], 10.0, SWAP3)
    with pytest.raises(InputError):
        leg_swap_rate(np.zeros((5, 3, 3)), np.zeros((5, 3, 3)), visible, 10.0, SWAP3)
    bad = pred.copy()
    bad[3, 0, 0] = np.nan  # even in a frame with nothing visible: it could be swapped in
    with pytest.raises(InputError):
        leg_swap_rate(bad, target, visible, 10.0, SWAP3)
    bad_t = target.copy()
    bad_t[0, 2, 1] = np.nan  # a visible target keypoint
    with pytest.raises(InputError):
        leg_swap_rate(pred, bad_t, visible, 10.0, SWAP3)
    with pytest.raises(InputError):
        leg_swap_rate(pred, target, visible, 0.0, SWAP3)  # non-positive normaliser


# --------------------------------------------------------------------------
# leg_pair_swaps
# --------------------------------------------------------------------------

# Four keypoints on a line 10 apart: pair "a" is (0, 1), pair "b" is (2, 3).
# Normaliser 10, alpha 0.1: a keypoint is correct within distance 1.
PAIRS4 = {"a": ((0, 1),), "b": ((2, 3),)}
TARGET4 = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])


def test_leg_pair_swaps_hand_computed():
    # frame 0: exact -> neither pair.
    # frame 1: a exchanged, b exact -> a (PCK over a: 0/2 -> 2/2), not b.
    # frame 2: both exchanged -> both.
    # frame 3: a exchanged with kp0 invisible: kp1's pred sits on kp0's target, 0/1; exchanged,
    #          kp1 gets pred[0] = (10, 0), 1/1 -> a. b exchanged but invisible -> not b.
    # frame 4: a's pred 0.5 off each side, b both at kp2's target: b exchanged gives 1/2 either
    #          way -> not strict, not b.
    pred = np.stack([TARGET4, TARGET4[[1, 0, 2, 3]], TARGET4[[1, 0, 3, 2]], TARGET4[[1, 0, 3, 2]],
                     TARGET4 + [[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0], [-10.0, 0.0]]])
    target = np.stack([TARGET4] * 5)
    visible = np.ones((5, 4), dtype=bool)
    visible[3, 0] = False
    visible[3, 2:] = False
    swaps = leg_pair_swaps(pred, target, visible, 10.0, PAIRS4)
    assert set(swaps) == {"a", "b"}
    assert swaps["a"].tolist() == [False, True, True, True, False]
    assert swaps["b"].tolist() == [False, False, True, False, False]
    # One frame, (J, 2): the same as frame 2.
    assert {k: v.tolist() for k, v in leg_pair_swaps(pred[2], target[2], visible[2], 10.0, PAIRS4).items()} == {"a": [True], "b": [True]}


def test_leg_pair_swaps_default_pairs_are_the_legs_landmarks():
    for end, twins in LANDMARK_LEG_PAIRS.items():
        assert [(NAMES[a], NAMES[b]) for a, b in twins] == [
            (f"{end}_left_{part}", f"{end}_right_{part}") for part in ("hoof", "knee", "upper")]
    # The 20 landmarks far apart; the back pair exchanged in frame 1 only.
    target = np.stack([np.arange(20.0)[:, None] * np.array([[50.0, 0.0]])] * 2)
    pred = target.copy()
    for a, b in LANDMARK_LEG_PAIRS["back"]:
        pred[1, [a, b]] = target[1, [b, a]]
    swaps = leg_pair_swaps(pred, target, np.ones((2, 20), dtype=bool), 10.0)
    assert swaps["front"].tolist() == [False, False]
    assert swaps["back"].tolist() == [False, True]


def test_leg_pair_swaps_errors():
    visible = np.ones((1, 4), dtype=bool)
    for bad in ({"a": ((0, 4),)}, {"a": ((0, 0),)}, {"a": ((0, 1), (1, 2))}, {"a": ((-1, 1),)}):
        with pytest.raises(InputError, match="leg_pair_swaps"):
            leg_pair_swaps(TARGET4[None], TARGET4[None], visible, 10.0, bad)
    with pytest.raises(InputError, match="leg_pair_swaps"):
        leg_pair_swaps(TARGET4[None], TARGET4[None, :3], visible, 10.0, PAIRS4)
    bad_pred = TARGET4[None].copy()
    bad_pred[0, 1, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        leg_pair_swaps(bad_pred, TARGET4[None], visible, 10.0, PAIRS4)


# --------------------------------------------------------------------------
# Layout constants
# --------------------------------------------------------------------------


def _is_involution(p) -> bool:
    p = list(p)
    return sorted(p) == list(range(len(p))) and all(p[p[i]] == i for i in range(len(p)))


def test_joint_constants():
    # Legs: FL 9-11, BL 12-14, BR 15-17, FR 18-20; FL <-> FR, BL <-> BR.
    expected = tuple(range(9)) + (18, 19, 20, 15, 16, 17, 12, 13, 14, 9, 10, 11)
    assert tuple(JOINT_LEFT_RIGHT_SWAP) == expected
    assert _is_involution(JOINT_LEFT_RIGHT_SWAP)
    assert tuple(JOINT_FEET) == (9, 12, 15, 18)
    # Feet go to feet: 9 <-> 18, 12 <-> 15.
    assert sorted(JOINT_LEFT_RIGHT_SWAP[f] for f in JOINT_FEET) == list(JOINT_FEET)
    assert JOINT_LEFT_RIGHT_SWAP[9] == 18 and JOINT_LEFT_RIGHT_SWAP[12] == 15


def test_landmark_swap_from_names():
    swap = LANDMARK_LEFT_RIGHT_SWAP
    assert len(swap) == len(NAMES) == 20
    assert _is_involution(swap)
    # NAMES: 0-2 front_left_*, 3-5 back_left_*, 6-8 back_right_*, 9-11
    # front_right_*, 12 nose, 13 ear_left, 14 ear_right, 15-19 midline.
    expected = (9, 10, 11, 6, 7, 8, 3, 4, 5, 0, 1, 2, 12, 14, 13, 15, 16, 17, 18, 19)
    assert tuple(swap) == expected
    for i, name in enumerate(NAMES):
        twin = NAMES[swap[i]]
        if "left" in name.split("_"):
            assert twin == name.replace("left", "right")
        elif "right" in name.split("_"):
            assert twin == name.replace("right", "left")
        else:
            assert twin == name
