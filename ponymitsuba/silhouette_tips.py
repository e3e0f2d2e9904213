"""The tips of a silhouette: the ends of its protrusions (hooves, muzzle, tail tip), found by
geodesic distance inside the mask.

A leg that the fit has laid onto its partner's silhouette leaves the other target leg uncovered,
yet costs the mask terms little: a thin leg has few pixels and a small depth inside the mask
(the inverse distance transform's weight). Its tip, though, is a point of the silhouette far from
everything else, and a point the fit's hooves can be matched to (`losses.tip_matching`).

The tips are chosen as geodesic extrema: start from the body's core (the pixels at least
`core_depth` times as deep inside the mask as its deepest one), take the pixel whose geodesic
distance to the sources is largest, make it a source, and go on while that distance is at least
`min_reach` times the body's half-thickness (the deepest pixel's depth). A pixel taken is a tip
when it is the farthest from the core within a half-thickness of it (the end of its protrusion,
not the flank of a long one). Measured from the core, not from one pixel, so the far end of the
body itself (a horse's rump seen from the chest) is no tip.
"""

from __future__ import annotations

import numpy as np

__all__ = ["silhouette_tips"]

_STEPS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, np.sqrt(2.0)), (1, -1, np.sqrt(2.0)))


def _pixel_graph(mask: np.ndarray):
    """The 8-connected graph of the pixels of `mask` [H, W] (sparse [H W, H W], edge lengths 1 and sqrt 2)."""
    from scipy.sparse import coo_matrix

    h, w = mask.shape
    index = np.arange(h * w).reshape(h, w)
    rows, cols, weights = [], [], []
    for dr, dc, length in _STEPS:
        r0, r1 = max(0, -dr), h - max(0, dr)
        c0, c1 = max(0, -dc), w - max(0, dc)
        both = mask[r0:r1, c0:c1] & mask[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        rows.append(index[r0:r1, c0:c1][both])
        cols.append(index[r0 + dr:r1 + dr, c0 + dc:c1 + dc][both])
        weights.append(np.full(int(both.sum()), length))
    rows, cols, weights = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    return coo_matrix((weights, (rows, cols)), shape=(h * w, h * w)).tocsr()


def _geodesic(graph, inside: np.ndarray, sources: list[int]) -> np.ndarray:
    """Geodesic distance [H W] (pixels) over `graph` (`_pixel_graph`) from the flat pixel indices `sources`;
    inf outside the mask (`inside`, [H W] bool)."""
    from scipy.sparse.csgraph import dijkstra

    return np.where(inside, dijkstra(graph, directed=False, indices=sources, min_only=True), np.inf)


def silhouette_tips(mask: np.ndarray, min_reach: float = 1.5, core_depth: float = 0.5, max_tips: int = 8) -> np.ndarray:
    """Tips [K, 2] (u right, v down; pixel centres at half-integers, as `render.reference.project`)
    of the largest connected part of `mask` [H, W] (bool, or coverage thresholded at 0.5), farthest
    first, K <= `max_tips`; [0, 2] for an empty mask."""
    from scipy import ndimage

    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"silhouette_tips: a mask must be [H, W], got shape {mask.shape}")
    solid = mask > 0.5 if mask.dtype != bool else mask
    labels, count = ndimage.label(solid, structure=np.ones((3, 3)))
    if count == 0:
        return np.zeros((0, 2))
    if count > 1:
        sizes = ndimage.sum(solid, labels, index=np.arange(1, count + 1))
        solid = labels == (1 + int(np.argmax(sizes)))
    depth = ndimage.distance_transform_edt(solid)
    half_thickness = float(depth.max())
    core = np.flatnonzero(depth.reshape(-1) >= core_depth * half_thickness).tolist()
    graph, inside = _pixel_graph(solid), solid.reshape(-1)  # built once: every geodesic below runs on it
    from_core = _geodesic(graph, inside, core)
    distance = from_core.copy()  # to the core and every pixel taken so far
    tips = []
    for _ in range(4 * max_tips):
        reach = np.where(np.isfinite(distance), distance, -1.0)
        far = int(np.argmax(reach))
        if reach[far] < min_reach * half_thickness or len(tips) == max_tips:
            break
        around = _geodesic(graph, inside, [far])
        # An end is the farthest point from the core of its neighbourhood; a point on the flank of a
        # long protrusion (the outside of a curved tail's bend) is far from every source yet not an end.
        if from_core[far] >= from_core[around <= half_thickness].max() - 1e-6:
            tips.append(far)
        distance = np.minimum(distance, around)
    rows, cols = np.divmod(np.asarray(tips, dtype=np.int64), solid.shape[1])
    return np.stack([cols + 0.5, rows + 0.5], axis=1).astype(np.float64) if tips else np.zeros((0, 2))
