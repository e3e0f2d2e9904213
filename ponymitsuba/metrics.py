"""Evaluation metrics (SPEC section 7): mask IoU, PCK and Motion Chamfer Distance.

Every function takes numpy arrays, torch tensors (converted with
``np.asarray(t.detach().cpu())``) or nested sequences, and returns plain
Python floats (or a numpy array for :func:`pck_per_keypoint`).  Bad shapes or
inputs raise :class:`ponymitsuba.errors.InputError`.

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
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ponymitsuba.errors import InputError

__all__ = [
    "mask_iou",
    "mean_mask_iou",
    "pck",
    "pck_per_keypoint",
    "normalise_motion",
    "motion_distance",
    "cut_motion",
    "motion_chamfer_distance",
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
    c = a - a.mean(axis=1, keepdims=True)
    rms = np.sqrt(np.mean(np.sum(c * c, axis=-1), axis=1))  # (K,)
    scale = np.where(rms > 0, rms, 1.0)
    return c / scale[:, None, None]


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
