"""Evaluation metrics (SPEC section 7): mask IoU, PCK, Motion Chamfer Distance
and motion statistics (strength, diversity, foot skating, ground penetration,
left/right leg swaps).

Every function takes numpy arrays, torch tensors (converted with
``np.asarray(t.detach().cpu())``) or nested sequences, and returns plain
Python floats (or a numpy array for :func:`pck_per_keypoint`).  Bad shapes or
inputs raise :class:`ponymitsuba.errors.InputError`; the motion statistics
below also raise it on NaN / inf (:func:`leg_swap_rate`: anywhere in ``pred``,
and in the visible ``target`` keypoints; invisible ones may be NaN).

Exact definitions implemented
-----------------------------
Mask IoU
    A mask is binarised as ``mask >= threshold`` (boolean masks are used as
    they are).  ``IoU = |P AND G| / |P OR G|``; when both masks are empty
    (union of 0 pixels) the IoU is defined as 1.0 (the prediction is exactly
    right).  :func:`mean_mask_iou` is the unweighted mean of the per-frame IoU.

PCK@alpha
    For every ground-truth keypoint marked visible, the prediction counts as
    correct when ``||pred - target||_2 <= alpha * s`` (inclusive), where the
    normaliser ``s`` is ``max(w, h)`` of the frame's box ``[x0, y0, w, h]``
    (the public code's normalisation) or a given scalar.  PCK is
    ``#correct / #visible`` pooled over all frames and keypoints; invisible
    keypoints are ignored entirely, whatever their prediction.

Motion Chamfer Distance (MCD)
    A motion is an array ``(K, J, 2)``: K frames of J 2D keypoints.

    1. Cutting: a motion with ``K > piece`` frames is cut into the
       ``floor(K / piece)`` consecutive, non-overlapping pieces
       ``[0:piece], [piece:2*piece], ...``; an incomplete tail of
       ``K mod piece`` frames is dropped.  A motion with ``K <= piece`` is
       used whole (one piece).  ``piece=None`` disables cutting.
    2. Normalisation (:func:`normalise_motion`), per frame: subtract the mean
       of the frame's J keypoints, then divide by the RMS radius
       ``sqrt(mean_j ||x_j - mean||^2)``.  A degenerate frame (RMS radius 0,
       all keypoints at one point) becomes all zeros.
    3. Distance (:func:`motion_distance`): ``d(A, B)`` = mean over the K
       frames and J keypoints of the L2 distance between corresponding
       normalised keypoints.  A and B must have the same shape.  ``d`` is
       symmetric.
    4. ``MCD(G, R) = 0.5 * (mean_{g in G} min_{r in R} d(g, r)
       + mean_{r in R} min_{g in G} d(r, g))``, where G and R are the sets of
       pieces of the generated and reference motions.

    :func:`normalise_motion`, :func:`motion_distance` and the MCD take 2D
    keypoints only (``D = 2``); :func:`motion_diversity` applies the same
    normalisation and distance, with the same formulas, to ``D = 2`` or 3.

Motion strength
    :func:`motion_strength` of a motion ``(K, J, D)``, ``D`` = 2 or 3:
    ``mean_{t=1..K-1, j} ||x_{t,j} - x_{t-1,j}||_2 / box``, where ``box`` is
    the given ``box_size`` or, when None, the largest side of the motion's
    axis-aligned bounding box over all frames and keypoints
    (``max_d (max_{t,j} x_{t,j,d} - min_{t,j} x_{t,j,d})``).  A motion of one
    frame (``K = 1``) gives 0.0, and so does a motion whose automatic box is 0
    (every keypoint at one point in every frame, so it does not move).

Motion diversity
    :func:`motion_diversity` of N >= 2 motions of one shape ``(K, J, D)``:
    the mean over the ``N (N - 1) / 2`` unordered pairs ``i < j`` of
    ``d(M_i, M_j)`` (the normalised distance of :func:`motion_distance`).
    N identical motions give 0.0.

Foot contact and foot skating
    Feet are ``(K, F, 3)``: F foot points over K frames; ``up_axis`` (0, 1 or
    2, default 1 = y) is the vertical axis, the two others are horizontal.
    ``ground`` defaults to the minimum of the up coordinate over all frames
    and feet; ``contact_height`` defaults to 0.05 times the largest side of
    the feet's axis-aligned bounding box over the whole motion (all three
    axes, all frames and feet).  :func:`foot_contacts` marks foot ``f`` in
    contact in frame ``t`` when ``x_{t,f,up} - ground <= contact_height``
    (inclusive; a foot below the ground is in contact).
    :func:`foot_skating` is the mean, over the pairs ``(t, f)`` with
    ``t = 1..K-1`` and foot ``f`` in contact in both frames ``t - 1`` and
    ``t``, of the horizontal displacement ``||h(x_{t,f}) - h(x_{t-1,f})||_2``
    (``h`` drops the up coordinate), in the input's units (not normalised);
    0.0 when no such pair exists (including ``K = 1``).

Ground penetration
    :func:`ground_penetration` of points ``(K, P, 3)`` against a fixed
    ``ground`` height (default 0.0): ``mean_t max_p max(0, ground -
    x_{t,p,up})``, in the input's units.

Leg swap rate
    :func:`leg_swap_rate`: per frame t, ``PCK_t(pred)`` is PCK@alpha (as
    above, same normaliser) over that frame's visible keypoints, and
    ``PCK_t(pred[:, swap])`` the same with the prediction's keypoints
    permuted (keypoint j of the swapped prediction is ``pred[t, swap[j]]``).
    The rate is the share, among the frames with at least one visible
    keypoint, of frames where ``PCK_t(pred[:, swap]) > PCK_t(pred)``
    (strictly); 0.0 when no frame has a visible keypoint.  ``swap`` must be a
    permutation of ``range(J)``.  The constants :data:`JOINT_LEFT_RIGHT_SWAP`
    (21 skeleton joints), :data:`LANDMARK_LEFT_RIGHT_SWAP` (20 mesh
    landmarks, from their names) and :data:`JOINT_FEET` (the 4 foot joints)
    give the project's layouts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ponymitsuba.errors import InputError
from ponymitsuba.mesh.landmarks import NAMES as _LANDMARK_NAMES

__all__ = [
    "mask_iou",
    "mean_mask_iou",
    "pck",
    "pck_per_keypoint",
    "normalise_motion",
    "motion_distance",
    "cut_motion",
    "motion_chamfer_distance",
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
]


def _to_numpy(x: Any) -> np.ndarray:
    """Numpy view of ``x``; torch tensors are detached and moved to the CPU."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu()
    return np.asarray(x)


def _binarise(mask: np.ndarray, threshold: float) -> np.ndarray:
    """``mask >= threshold``; boolean masks are returned unchanged."""
    if mask.dtype == np.bool_:
        return mask
    return mask >= threshold


# --------------------------------------------------------------------------
# Mask IoU
# --------------------------------------------------------------------------


def _iou_binary(p: np.ndarray, g: np.ndarray) -> float:
    union = int(np.count_nonzero(p | g))
    if union == 0:
        return 1.0
    return float(np.count_nonzero(p & g)) / float(union)


def mask_iou(pred: Any, target: Any, threshold: float = 0.5) -> float:
    """IoU of one frame's masks ``(H, W)``.

    Both masks are binarised as ``mask >= threshold`` (bool masks as given);
    returns ``|P AND G| / |P OR G|``, and 1.0 when both masks are empty.

    Raises:
        InputError: the masks are not 2D or their shapes differ.
    """
    p = _to_numpy(pred)
    g = _to_numpy(target)
    if p.shape != g.shape:
        raise InputError(f"mask_iou: shape mismatch, pred {p.shape} vs target {g.shape}")
    if p.ndim != 2:
        raise InputError(f"mask_iou: expected (H, W) masks, got shape {p.shape}")
    return _iou_binary(_binarise(p, threshold), _binarise(g, threshold))


def mean_mask_iou(preds: Any, targets: Any, threshold: float = 0.5) -> float:
    """Unweighted mean over T frames of :func:`mask_iou` for ``(T, H, W)`` masks.

    Raises:
        InputError: shapes differ, are not ``(T, H, W)``, or T is 0.
    """
    p = _to_numpy(preds)
    g = _to_numpy(targets)
    if p.shape != g.shape:
        raise InputError(f"mean_mask_iou: shape mismatch, preds {p.shape} vs targets {g.shape}")
    if p.ndim != 3:
        raise InputError(f"mean_mask_iou: expected (T, H, W) masks, got shape {p.shape}")
    if p.shape[0] == 0:
        raise InputError("mean_mask_iou: no frames")
    pb = _binarise(p, threshold)
    gb = _binarise(g, threshold)
    return float(np.mean([_iou_binary(pb[t], gb[t]) for t in range(p.shape[0])]))


# --------------------------------------------------------------------------
# PCK
# --------------------------------------------------------------------------


def _pck_correct(
    pred: Any, target: Any, visible: Any, boxes: Any, alpha: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-keypoint ``correct`` and ``visible`` arrays, both shaped ``(T, N)``."""
    p = _to_numpy(pred).astype(np.float64)
    g = _to_numpy(target).astype(np.float64)
    v = _to_numpy(visible)
    if p.shape != g.shape:
        raise InputError(f"pck: shape mismatch, pred {p.shape} vs target {g.shape}")
    if p.ndim not in (2, 3) or p.shape[-1] != 2:
        raise InputError(f"pck: expected keypoints (N, 2) or (T, N, 2), got {p.shape}")
    if v.shape != p.shape[:-1]:
        raise InputError(f"pck: visible has shape {v.shape}, expected {p.shape[:-1]}")
    v = v.astype(bool)
    if p.ndim == 2:
        p, g, v = p[None], g[None], v[None]
    t = p.shape[0]

    b = _to_numpy(boxes).astype(np.float64)
    if b.ndim == 0:
        norm = np.full(t, float(b))
    elif b.shape[-1] == 4 and b.ndim in (1, 2):
        b2 = b.reshape(-1, 4)
        if b2.shape[0] not in (1, t):
            raise InputError(f"pck: boxes has shape {b.shape}, expected (4,) or ({t}, 4)")
        norm = np.broadcast_to(np.maximum(b2[:, 2], b2[:, 3]), (t,))
    else:
        raise InputError(
            f"pck: boxes must be [x0, y0, w, h] per frame or a scalar, got shape {b.shape}"
        )
    if not np.all(norm > 0):
        raise InputError("pck: normaliser max(w, h) must be positive")

    dist = np.linalg.norm(p - g, axis=-1)  # (T, N)
    correct = (dist <= alpha * norm[:, None]) & v
    return correct, v


def pck(
    pred: Any, target: Any, visible: Any, boxes: Any, alpha: float = 0.1
) -> float:
    """PCK@alpha pooled over all frames and visible keypoints.

    Args:
        pred, target: keypoints ``(N, 2)`` or ``(T, N, 2)`` in pixels.
        visible: bool ``(N,)`` / ``(T, N)``, True where the ground truth is visible.
        boxes: ``[x0, y0, w, h]`` as ``(4,)`` or ``(T, 4)``, or a scalar normaliser.
        alpha: threshold as a fraction of the normaliser.

    Returns:
        ``#{visible and ||pred - target|| <= alpha * max(w, h)} / #visible``.

    Raises:
        InputError: bad shapes, non-positive normaliser, or no visible keypoint.
    """
    correct, v = _pck_correct(pred, target, visible, boxes, alpha)
    n_vis = int(np.count_nonzero(v))
    if n_vis == 0:
        raise InputError("pck: no visible ground-truth keypoint")
    return float(np.count_nonzero(correct)) / n_vis


def pck_per_keypoint(
    pred: Any, target: Any, visible: Any, boxes: Any, alpha: float = 0.1
) -> np.ndarray:
    """PCK@alpha per keypoint index, shape ``(N,)``, pooled over frames.

    Same definition as :func:`pck`; a keypoint that is never visible gets NaN.
    """
    correct, v = _pck_correct(pred, target, visible, boxes, alpha)
    n_vis = v.sum(axis=0).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = correct.sum(axis=0) / n_vis
    out[n_vis == 0] = np.nan
    return out


# --------------------------------------------------------------------------
# Motion Chamfer Distance
# --------------------------------------------------------------------------


def _check_motion(m: np.ndarray, name: str) -> None:
    if m.ndim != 3 or m.shape[-1] != 2 or m.shape[0] == 0 or m.shape[1] == 0:
        raise InputError(f"{name}: expected a motion (K, J, 2) with K, J > 0, got {m.shape}")


def normalise_motion(m: Any) -> np.ndarray:
    """Per-frame normalisation of a motion ``(K, J, 2)``.

    Each frame is centred on the mean of its J keypoints and divided by its
    RMS radius ``sqrt(mean_j ||x_j - mean||^2)``; a frame whose radius is 0
    becomes all zeros.  Returns a new float64 array of the same shape.
    """
    a = _to_numpy(m).astype(np.float64)
    _check_motion(a, "normalise_motion")
    return _normalise(a)


def _normalise(a: np.ndarray) -> np.ndarray:
    """:func:`normalise_motion` of a checked float motion ``(..., K, J, D)``, any D."""
    c = a - a.mean(axis=-2, keepdims=True)
    rms = np.sqrt(np.mean(np.sum(c * c, axis=-1), axis=-1))  # (..., K)
    scale = np.where(rms > 0, rms, 1.0)
    return c / scale[..., None, None]


def motion_distance(a: Any, b: Any) -> float:
    """``d(A, B)``: mean over frames and keypoints of the L2 distance between
    corresponding keypoints of :func:`normalise_motion` (A) and (B).

    Raises:
        InputError: A and B are not motions of the same shape ``(K, J, 2)``.
    """
    na = normalise_motion(a)
    nb = normalise_motion(b)
    if na.shape != nb.shape:
        raise InputError(f"motion_distance: shape mismatch {na.shape} vs {nb.shape}")
    return float(np.mean(np.linalg.norm(na - nb, axis=-1)))


def cut_motion(m: Any, piece: int | None = 10) -> list[np.ndarray]:
    """Cut a motion ``(K, J, 2)`` into consecutive ``piece``-frame pieces.

    ``K > piece``: the ``floor(K / piece)`` pieces ``m[i*piece:(i+1)*piece]``,
    the incomplete tail dropped.  ``K <= piece`` or ``piece is None``: ``[m]``.
    """
    a = _to_numpy(m)
    _check_motion(a, "cut_motion")
    if piece is None or a.shape[0] <= piece:
        return [a]
    if piece < 1:
        raise InputError(f"cut_motion: piece must be >= 1, got {piece}")
    n = a.shape[0] // piece
    return [a[i * piece : (i + 1) * piece] for i in range(n)]


def _pieces(motions: Any, piece: int | None, name: str) -> list[np.ndarray]:
    if isinstance(motions, (list, tuple)):
        items: Sequence[Any] = motions
    else:
        arr = _to_numpy(motions)
        if arr.ndim != 4:
            raise InputError(
                f"{name}: expected a list of (K, J, 2) or an (M, K, J, 2) array, got {arr.shape}"
            )
        items = list(arr)
    out: list[np.ndarray] = []
    for m in items:
        out.extend(normalise_motion(p) for p in cut_motion(m, piece))
    if not out:
        raise InputError(f"{name}: empty set of motions")
    return out


def motion_chamfer_distance(generated: Any, reference: Any, piece: int | None = 10) -> float:
    """Motion Chamfer Distance of a generated set G against a reference set R.

    Both sets are lists of ``(K, J, 2)`` motions or ``(M, K, J, 2)`` arrays;
    every motion is first cut with :func:`cut_motion` (``piece`` frames, tail
    dropped).  With D[i, j] = ``motion_distance(g_i, r_j)`` over the pieces,
    ``MCD = 0.5 * (mean_i min_j D[i, j] + mean_j min_i D[i, j])``.

    Raises:
        InputError: an empty set, or pieces of different shapes.
    """
    g = _pieces(generated, piece, "motion_chamfer_distance(generated)")
    r = _pieces(reference, piece, "motion_chamfer_distance(reference)")
    shapes = {p.shape for p in g} | {p.shape for p in r}
    if len(shapes) != 1:
        raise InputError(f"motion_chamfer_distance: pieces of different shapes {sorted(shapes)}")
    G = np.stack(g)  # (Mg, K, J, 2), already normalised
    R = np.stack(r)
    D = np.linalg.norm(G[:, None] - R[None, :], axis=-1).mean(axis=(2, 3))  # (Mg, Mr)
    return float(0.5 * (D.min(axis=1).mean() + D.min(axis=0).mean()))


# --------------------------------------------------------------------------
# Motion statistics: strength, diversity, foot skating, ground penetration
# --------------------------------------------------------------------------


def _finite_array(x: Any, name: str, what: str) -> np.ndarray:
    """``x`` as float64; InputError when it is not numeric or holds NaN / inf."""
    try:
        a = _to_numpy(x).astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: {what} is not a numeric array ({exc})") from None
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: {what} contains NaN or infinite values")
    return a


def _finite_scalar(x: Any, name: str, what: str) -> float:
    a = _to_numpy(x)
    if a.ndim != 0 or a.dtype == np.bool_:
        raise InputError(f"{name}: {what} must be a number, got {x!r}")
    try:
        v = float(a)
    except (TypeError, ValueError):
        raise InputError(f"{name}: {what} must be a number, got {x!r}") from None
    if not np.isfinite(v):
        raise InputError(f"{name}: {what} must be finite, got {v}")
    return v


def _check_kjd(a: np.ndarray, name: str, dims: tuple[int, ...], what: str = "motion") -> None:
    if a.ndim != 3 or a.shape[-1] not in dims or a.shape[0] == 0 or a.shape[1] == 0:
        d = " or ".join(str(x) for x in dims)
        raise InputError(f"{name}: expected a {what} (K, J, {d}) with K, J > 0, got {a.shape}")


def motion_strength(keypoints: Any, box_size: float | None = None) -> float:
    """How much a motion moves: mean per-frame keypoint displacement / box size.

    Args:
        keypoints: ``(K, J, D)`` with ``D`` = 2 or 3.
        box_size: the normaliser (> 0); None: the largest side of the motion's
            axis-aligned bounding box over all frames and keypoints.

    Returns:
        ``mean_{t=1..K-1, j} ||x_t,j - x_t-1,j|| / box``; 0.0 for ``K = 1`` or
        when the automatic box is 0 (nothing moves).

    Raises:
        InputError: bad shape, NaN / inf, or a non-positive ``box_size``.
    """
    a = _finite_array(keypoints, "motion_strength", "keypoints")
    _check_kjd(a, "motion_strength", (2, 3))
    if box_size is None:
        box = float(np.max(a.max(axis=(0, 1)) - a.min(axis=(0, 1))))
    else:
        box = _finite_scalar(box_size, "motion_strength", "box_size")
        if box <= 0:
            raise InputError(f"motion_strength: box_size must be positive, got {box}")
    if a.shape[0] < 2 or box == 0.0:
        return 0.0
    step = np.linalg.norm(a[1:] - a[:-1], axis=-1)  # (K-1, J)
    return float(step.mean() / box)


def motion_diversity(motions: Any) -> float:
    """Mean normalised distance over the unordered pairs of N >= 2 motions.

    Args:
        motions: ``(N, K, J, D)`` or a list of N ``(K, J, D)`` motions of one
            shape, ``D`` = 2 or 3.

    Returns:
        ``mean_{i<j} d(M_i, M_j)`` with ``d`` as in :func:`motion_distance`
        (per-frame centring and RMS-radius scaling, mean keypoint L2 distance).

    Raises:
        InputError: N < 2, shapes differ or are not motions, NaN / inf.
    """
    name = "motion_diversity"
    if isinstance(motions, (list, tuple)):
        items = [_finite_array(m, name, f"motion {i}") for i, m in enumerate(motions)]
        for i, m in enumerate(items):
            _check_kjd(m, name, (2, 3), f"motion {i}")
        shapes = {m.shape for m in items}
        if len(shapes) > 1:
            raise InputError(f"{name}: motions of different shapes {sorted(shapes)}")
        if len(items) < 2:
            raise InputError(f"{name}: needs at least 2 motions, got {len(items)}")
        arr = np.stack(items)
    else:
        arr = _finite_array(motions, name, "motions")
        if arr.ndim != 4:
            raise InputError(
                f"{name}: expected a list of (K, J, D) or an (N, K, J, D) array, got {arr.shape}"
            )
        if arr.shape[0] < 2:
            raise InputError(f"{name}: needs at least 2 motions, got {arr.shape[0]}")
        _check_kjd(arr[0], name, (2, 3))
    n = arr.shape[0]
    nm = _normalise(arr)  # (N, K, J, D)
    i, j = np.triu_indices(n, k=1)
    d = np.linalg.norm(nm[i] - nm[j], axis=-1).mean(axis=(1, 2))  # (N(N-1)/2,)
    return float(d.mean())


def _check_up_axis(up_axis: Any, name: str) -> int:
    is_int = isinstance(up_axis, (int, np.integer)) and not isinstance(up_axis, (bool, np.bool_))
    if not is_int or not 0 <= up_axis <= 2:
        raise InputError(f"{name}: up_axis must be 0, 1 or 2, got {up_axis!r}")
    return int(up_axis)


def _contacts(
    feet: Any, up_axis: int, contact_height: float | None, ground: float | None, name: str
) -> tuple[np.ndarray, np.ndarray, int]:
    """Checked feet ``(K, F, 3)``, contact array ``(K, F)`` and the up axis."""
    up = _check_up_axis(up_axis, name)
    a = _finite_array(feet, name, "feet")
    _check_kjd(a, name, (3,), "feet array")
    g = float(a[..., up].min()) if ground is None else _finite_scalar(ground, name, "ground")
    if contact_height is None:
        h = 0.05 * float(np.max(a.max(axis=(0, 1)) - a.min(axis=(0, 1))))
    else:
        h = _finite_scalar(contact_height, name, "contact_height")
        if h < 0:
            raise InputError(f"{name}: contact_height must be >= 0, got {h}")
    return a, (a[..., up] - g) <= h, up


def foot_contacts(
    feet: Any, up_axis: int = 1, contact_height: float | None = None, ground: float | None = None
) -> np.ndarray:
    """Boolean ``(K, F)``: foot f touches the ground in frame t.

    Contact is ``x[t, f, up_axis] - ground <= contact_height``; ``ground``
    None is the lowest up coordinate over all frames and feet,
    ``contact_height`` None is 0.05 times the largest side of the feet's
    bounding box over the whole motion.  ``contacts.mean()`` is the contact
    share.

    Raises:
        InputError: feet not ``(K, F, 3)``, NaN / inf, bad ``up_axis``, or a
            negative ``contact_height``.
    """
    return _contacts(feet, up_axis, contact_height, ground, "foot_contacts")[1]


def foot_skating(
    feet: Any, up_axis: int = 1, contact_height: float | None = None, ground: float | None = None
) -> float:
    """Mean horizontal slide of feet that stay in contact from one frame to the next.

    Over the pairs ``(t, f)``, ``t = 1..K-1``, with foot f in contact (see
    :func:`foot_contacts`, same arguments) in frames t-1 and t: the mean of
    the displacement's norm over the two non-up axes, in the input's units.
    0.0 when there is no such pair (also for ``K = 1``).

    Raises:
        InputError: as :func:`foot_contacts`.
    """
    a, c, up = _contacts(feet, up_axis, contact_height, ground, "foot_skating")
    both = c[1:] & c[:-1]  # (K-1, F)
    if not np.any(both):
        return 0.0
    horiz = [ax for ax in range(3) if ax != up]
    step = np.linalg.norm((a[1:] - a[:-1])[..., horiz], axis=-1)  # (K-1, F)
    return float(step[both].mean())


def ground_penetration(points: Any, up_axis: int = 1, ground: float = 0.0) -> float:
    """Mean over frames of the deepest penetration below a fixed ground.

    ``mean_t max_p max(0, ground - x[t, p, up_axis])`` for points ``(K, P, 3)``.

    Raises:
        InputError: points not ``(K, P, 3)``, NaN / inf, bad ``up_axis`` or ground.
    """
    name = "ground_penetration"
    up = _check_up_axis(up_axis, name)
    a = _finite_array(points, name, "points")
    _check_kjd(a, name, (3,), "points array")
    g = _finite_scalar(ground, name, "ground")
    depth = np.maximum(0.0, g - a[..., up]).max(axis=1)  # (K,)
    return float(depth.mean())


# --------------------------------------------------------------------------
# Left / right leg swaps
# --------------------------------------------------------------------------


def _check_permutation(swap: Any, n: int, name: str) -> np.ndarray:
    s = _to_numpy(swap)
    if s.ndim != 1 or s.shape[0] != n:
        raise InputError(f"{name}: swap must be a permutation of range({n}), got shape {s.shape}")
    if s.dtype == np.bool_ or not (
        np.issubdtype(s.dtype, np.integer)
        or (
            np.issubdtype(s.dtype, np.floating)
            and np.all(np.isfinite(s))
            and np.all(s == np.round(s))
        )
    ):
        raise InputError(f"{name}: swap must hold integer indices, got dtype {s.dtype}")
    s = s.astype(np.int64)
    if not np.array_equal(np.sort(s), np.arange(n)):
        raise InputError(f"{name}: swap is not a permutation of range({n}): {s.tolist()}")
    return s


def _swap_inputs(pred: Any, target: Any, visible: Any, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked keypoints (T, J, 2) twice and visibility (T, J) of the leg-swap statistics."""
    p = _to_numpy(pred).astype(np.float64)
    g = _to_numpy(target).astype(np.float64)
    v = _to_numpy(visible)
    if p.shape != g.shape or p.ndim not in (2, 3) or p.shape[-1] != 2:
        raise InputError(
            f"{name}: expected pred and target (T, J, 2) of one shape, got {p.shape} and {g.shape}"
        )
    if v.shape != p.shape[:-1]:
        raise InputError(f"{name}: visible has shape {v.shape}, expected {p.shape[:-1]}")
    if p.ndim == 2:
        p, g, v = p[None], g[None], v[None]
    vb = v.astype(bool)
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name}: pred contains NaN or infinite values")
    if not np.all(np.isfinite(g[vb])):
        raise InputError(f"{name}: a visible target keypoint is NaN or infinite")
    return p, g, vb


def leg_swap_rate(
    pred: Any, target: Any, visible: Any, boxes_or_size: Any, swap: Any, alpha: float = 0.1
) -> float:
    """Share of frames whose PCK@alpha rises strictly when ``pred`` is permuted by ``swap``.

    Args:
        pred, target: keypoints ``(T, J, 2)`` (or ``(J, 2)``, one frame).
        visible: bool ``(T, J)`` (or ``(J,)``).
        boxes_or_size: ``[x0, y0, w, h]`` as ``(4,)`` / ``(T, 4)``, or a scalar
            normaliser, as for :func:`pck`.
        swap: a permutation of ``range(J)`` exchanging left and right legs,
            e.g. :data:`JOINT_LEFT_RIGHT_SWAP` or :data:`LANDMARK_LEFT_RIGHT_SWAP`.
        alpha: PCK threshold.

    Returns:
        ``#{t : PCK_t(pred[:, swap]) > PCK_t(pred)} / #{t : frame t has a
        visible keypoint}``; 0.0 when no frame has a visible keypoint.

    Raises:
        InputError: bad shapes, NaN / inf in ``pred`` or in a visible
            ``target`` keypoint, non-positive normaliser, ``swap`` not a
            permutation of ``range(J)``.
    """
    name = "leg_swap_rate"
    p, g, vb = _swap_inputs(pred, target, visible, name)
    s = _check_permutation(swap, p.shape[1], name)
    correct, vb = _pck_correct(p, g, vb, boxes_or_size, alpha)
    correct_sw, _ = _pck_correct(p[:, s], g, vb, boxes_or_size, alpha)
    n_vis = vb.sum(axis=1)  # (T,)
    used = n_vis > 0
    if not np.any(used):
        return 0.0
    # Same denominator per frame, so PCK rises strictly iff the correct count does.
    rises = correct_sw.sum(axis=1) > correct.sum(axis=1)
    return float(np.count_nonzero(rises & used)) / float(np.count_nonzero(used))


def leg_pair_swaps(
    pred: Any, target: Any, visible: Any, boxes_or_size: Any, pairs: dict | None = None, alpha: float = 0.1
) -> dict[str, np.ndarray]:
    """Per leg pair, the frames in which that pair alone is exchanged: PCK@alpha over the pair's
    keypoints rises strictly when its left and right keypoints trade places.

    `leg_swap_rate` exchanges every left/right twin at once, so it cannot say which pair a fit put
    on its mirror side, nor in which frames; this does, pair by pair.

    Args:
        pred, target, visible, boxes_or_size, alpha: as for :func:`leg_swap_rate`.
        pairs: ``{name: ((left, right), ...)}`` keypoint indices of each pair's twins
            (default :data:`LANDMARK_LEG_PAIRS`: the front and back legs' hoof, knee and upper
            landmarks).

    Returns:
        ``{name: (T,) bool}``; a frame with none of the pair's keypoints visible is False.

    Raises:
        InputError: as :func:`leg_swap_rate`, or a pair's index out of range or used twice.
    """
    name = "leg_pair_swaps"
    p, g, vb = _swap_inputs(pred, target, visible, name)
    pairs = LANDMARK_LEG_PAIRS if pairs is None else pairs
    out = {}
    for pair, twins in pairs.items():
        ids = [int(i) for twin in twins for i in twin]
        if len(set(ids)) != len(ids) or min(ids, default=0) < 0 or max(ids, default=0) >= p.shape[1]:
            raise InputError(f"{name}: pair {pair!r} has indices {ids}: each must be in [0, {p.shape[1]}) and used once")
        swap = _swap_legs([tuple(twin) for twin in twins], p.shape[1])
        correct, _ = _pck_correct(p[:, ids], g[:, ids], vb[:, ids], boxes_or_size, alpha)
        exchanged, _ = _pck_correct(p[:, swap][:, ids], g[:, ids], vb[:, ids], boxes_or_size, alpha)
        out[pair] = exchanged.sum(axis=1) > correct.sum(axis=1)
    return out


def _swap_legs(pairs: Sequence[tuple[int, int]], n: int) -> tuple[int, ...]:
    out = list(range(n))
    for a, b in pairs:
        out[a], out[b] = b, a
    return tuple(out)


JOINT_FEET: tuple[int, ...] = (9, 12, 15, 18)
"""The 4 foot joints of the 21-joint skeleton (``9 + 3 l`` for leg l = 0..3)."""

# Skeleton legs l = 0..3: front-left, back-left, back-right, front-right; leg l
# holds joints 9 + 3 l (foot), 10 + 3 l, 11 + 3 l.  front-left (0) <-> front-right
# (3), back-left (1) <-> back-right (2); the 9 spine joints map to themselves.
JOINT_LEFT_RIGHT_SWAP: tuple[int, ...] = _swap_legs(
    [(9 + 3 * la + k, 9 + 3 * lb + k) for la, lb in ((0, 3), (1, 2)) for k in range(3)], 21
)
"""Permutation of the 21 skeleton joints exchanging the left and right legs."""


def _landmark_swap(names: Sequence[str]) -> tuple[int, ...]:
    """Every name with a ``left`` / ``right`` token maps to its twin; others to themselves."""
    index = {nm: i for i, nm in enumerate(names)}
    flip = {"left": "right", "right": "left"}
    out = []
    for nm in names:
        twin = "_".join(flip.get(tok, tok) for tok in nm.split("_"))
        if twin not in index:
            raise RuntimeError(f"landmark {nm!r} has no left/right twin {twin!r}")
        out.append(index[twin])
    return tuple(out)


LANDMARK_LEFT_RIGHT_SWAP: tuple[int, ...] = _landmark_swap(_LANDMARK_NAMES)
"""Permutation of the 20 mesh landmarks (``ponymitsuba.mesh.landmarks.NAMES``)
pairing each left name with its right twin (legs and ears); others map to themselves."""


def _landmark_leg_pairs(names: Sequence[str]) -> dict[str, tuple[tuple[int, int], ...]]:
    index = {nm: i for i, nm in enumerate(names)}
    return {end: tuple((index[f"{end}_left_{part}"], index[f"{end}_right_{part}"]) for part in ("hoof", "knee", "upper"))
            for end in ("front", "back")}


LANDMARK_LEG_PAIRS: dict[str, tuple[tuple[int, int], ...]] = _landmark_leg_pairs(_LANDMARK_NAMES)
"""The front and back leg pairs' (left, right) landmark indices (hoof, knee, upper), for
:func:`leg_pair_swaps`."""
