"""Twenty fixed landmark vertices of a quadruped mesh, for bone-free 2D keypoints.

Chosen on the rest mesh in the SPEC frame (y up, head +z, left +x), by
geometry alone, so any quadruped mesh gets them and a mesh sequence with one
topology keeps them: per leg (quadrant) the hoof (lowest vertex), the knee
(the vertex nearest the point 35% up the leg above the hoof) and the
upper leg (55% up); the nose (largest z), the two ear tips (highest vertex
on each side in the front quarter), the withers (highest vertex of the
middle third), the rump (highest vertex of the back quarter), the tail tip
(smallest z), the chin (lowest vertex of the front tenth in the upper
half) and the belly (lowest vertex of the middle third above the legs, on the midline).
"""

from __future__ import annotations

import numpy as np

LEGS = (("front_left", 1, 1), ("back_left", 1, -1), ("back_right", -1, -1), ("front_right", -1, 1))
NAMES = tuple(
    [f"{leg}_{part}" for leg, _, _ in LEGS for part in ("hoof", "knee", "upper")]
    + ["nose", "ear_left", "ear_right", "withers", "rump", "tail", "chin", "belly"]
)


def landmark_vertices(vertices: np.ndarray) -> list[int]:
    """Indices of the 20 landmarks (order `NAMES`) on rest `vertices` (V, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    centre = 0.5 * (lo + hi)
    height = hi[1] - lo[1]
    length = hi[2] - lo[2]
    ids: list[int] = []
    for _, sx, sz in LEGS:
        quadrant = np.nonzero((sx * (v[:, 0] - centre[0]) > 0) & (sz * (v[:, 2] - centre[2]) > 0))[0]
        hoof = quadrant[np.argmin(v[quadrant, 1])]
        ids.append(int(hoof))
        for frac in (0.35, 0.55):
            target = v[hoof] + np.array([0.0, frac * height * 0.6, 0.0])
            ids.append(int(quadrant[np.argmin(np.linalg.norm(v[quadrant] - target, axis=1))]))
    ids.append(int(np.argmax(v[:, 2])))  # nose
    front = v[:, 2] > hi[2] - 0.25 * length
    for side in (1, -1):
        sel = np.nonzero(front & (side * (v[:, 0] - centre[0]) > 0))[0]
        ids.append(int(sel[np.argmax(v[sel, 1])]))  # ear tips
    middle = np.nonzero(np.abs(v[:, 2] - centre[2]) < length / 6)[0]
    ids.append(int(middle[np.argmax(v[middle, 1])]))  # withers / back
    back = np.nonzero(v[:, 2] < lo[2] + 0.25 * length)[0]
    ids.append(int(back[np.argmax(v[back, 1])]))  # rump
    ids.append(int(np.argmin(v[:, 2])))  # tail tip
    head = np.nonzero((v[:, 2] > hi[2] - 0.1 * length) & (v[:, 1] > centre[1]))[0]
    ids.append(int(head[np.argmin(v[head, 1])]) if len(head) else int(np.argmax(v[:, 2])))  # chin
    body = middle[(v[middle, 1] > lo[1] + 0.35 * height) & (np.abs(v[middle, 0] - centre[0]) < 0.1)]
    ids.append(int(body[np.argmin(v[body, 1])]) if len(body) else int(middle[np.argmin(v[middle, 1])]))  # belly
    return ids
