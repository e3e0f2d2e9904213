"""A hanging tail as a strand of its own: which vertices it is, where it leaves the body, and
skinning weights that move it with the tail bone alone.

The heuristic skeleton runs the back half of its spine straight from the body's centre to the
mesh's rear-most point. For a tail that hangs down behind the thighs that point is the tail's
tip, so the last spine bone (the tail bone) lies inside the thigh, and distance-based skinning
shares the strand's vertices with the rump and the hind legs: turning the tail bone then bends
the rump, and the fit keeps the tail hidden behind the thigh however the target's tail streams
out (the benchmark's horse clips, docs/experiments/2026-12-17-fit-speed-tail.md). Here the strand
is found on the mesh (a protrusion grown from the tip while it stays thin), the tail bone pivots
where it leaves the body, and only the strand follows it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ponymitsuba.rig.skeleton import BACK_ROOT, TAIL_TIP

HANGING_TAIL_DROP = 0.4
"""A tail bone whose end lies this far (rest units; the longest side is 2) below the back's middle
joint is taken for the tip of a hanging tail."""


def is_hanging_tail(skeleton, drop: float = HANGING_TAIL_DROP) -> bool:
    """Whether `skeleton`'s tail bone ends more than `drop` below the back's middle (the root joint)."""
    back_height = float(skeleton.joints[int(skeleton.bones[BACK_ROOT][0]), 1])
    return back_height - float(skeleton.joints[int(skeleton.bones[TAIL_TIP][1]), 1]) > drop


@dataclass
class TailStrand:
    """The vertices of a hanging tail and the place the tail bone pivots about."""

    vertices: np.ndarray  # [S] indices into the rest vertices
    attachment: np.ndarray  # [3] rest position where the strand leaves the body (the tail bone's pivot)
    along: np.ndarray | None = None  # [S] geodesic share of the way from the attachment (0) to the tip (1); None: unknown

    def mask(self, count: int) -> torch.Tensor:
        """bool [count]: True on the strand's vertices of a mesh with `count` vertices."""
        found = torch.zeros(count, dtype=torch.bool)
        found[torch.as_tensor(self.vertices, dtype=torch.long)] = True
        return found


def hanging_tail_strand(instance) -> TailStrand | None:
    """The strand `fit` binds to the tail bone alone (`FitConfig.tail_strand`) on an `Instance`'s cleaned rest
    mesh: `find_tail_strand`'s where the skeleton's tail hangs (`is_hanging_tail`), else None."""
    if not is_hanging_tail(instance.skeleton):
        return None
    return find_tail_strand(instance.rest_vertices.detach().numpy(), np.asarray(instance.mesh.faces))


def find_tail_strand(vertices: np.ndarray, faces: np.ndarray, band: float = 0.06, widen: float = 2.0, min_rings: int = 5) -> TailStrand | None:
    """The thin protrusion that ends at the rear-most vertex (the tail's tip), or None.

    Geodesic distance from the tip (Dijkstra over the edges) orders the vertices; the ring of
    vertices within `band` below a distance d is a cross-section of the strand while the strand
    lasts. Walking d up in steps of band / 1.5, the front has spread over the body at the first
    ring whose radius (largest distance from its centroid) exceeds `widen` times the median ring
    before it (after `min_rings`: the tip's cap grows at first). The strand then ends at the last
    ring before it no wider than 1.25 times the strand's median ring (the front widens over a few
    rings as it crosses onto the body); it is every vertex nearer than that ring, and the
    attachment is that ring's centroid. None when the front never spreads (no protrusion).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    graph = coo_matrix((np.r_[lengths, lengths], (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])), shape=(len(v), len(v))).tocsr()
    tip = int(np.argmin(v[:, 2]))  # the rear-most vertex (+z is forward)
    distance = dijkstra(graph, indices=tip)
    reach = float(distance[np.isfinite(distance)].max())
    rings = []  # (d, radius, centre)
    d = band
    while d < reach:
        ring = (distance > d - band) & (distance <= d)
        if ring.any():
            centre = v[ring].mean(0)
            radius = float(np.linalg.norm(v[ring] - centre, axis=1).max())
            if len(rings) >= min_rings and radius > widen * float(np.median([r for _, r, _ in rings])):
                typical = 1.25 * float(np.median([r for _, r, _ in rings]))
                end = next(k for k in range(len(rings) - 1, -1, -1) if rings[k][1] <= typical)
                end_d, _, attachment = rings[end]
                strand = np.nonzero(distance <= end_d - band / 1.5)[0]
                return TailStrand(strand, attachment, np.clip(1.0 - distance[strand] / end_d, 0.0, 1.0))
            rings.append((d, radius, centre))
        d += band / 1.5
    return None


def strand_weights(weights: torch.Tensor, strand: torch.Tensor, bone: int = TAIL_TIP) -> torch.Tensor:
    """Skinning weights [V, B] with the strand's vertices (bool [V]) bound to `bone` alone and every
    other vertex's share of `bone` given to its other bones (rows renormalised; a vertex with no
    weight left on another bone keeps its row rather than collapse to the origin)."""
    others = weights.clone()
    others[:, bone] = 0.0
    left = others.sum(-1, keepdim=True)
    others = torch.where(left > 1e-8, others / left.clamp_min(1e-8), weights)
    rigid = torch.zeros_like(weights)
    rigid[:, bone] = 1.0
    return torch.where(strand[:, None], rigid, others)


BEND_AT = 0.6
"""Where along the strand (attachment 0, tip 1) a bent tail bends: a gallop's streaming tail hooks
down over its last third or so (docs/experiments/2026-12-24-fit-smoothness-tail-bend.md)."""
BEND_RAMP = 0.2
"""The length (in the same share of the strand) over which the bend's weight rises from 0 to 1,
centred on `BEND_AT`: a rounded bend, not a kink."""


@dataclass
class StrandBend:
    """A second joint inside a tail strand: the strand's far part turns about `pivot` by per-frame
    (flexion, side) angles, blended in by `weight` (rest space, before the tail bone moves the strand)."""

    weight: torch.Tensor  # [V] 0 on the body and the strand's near part, rising to 1 past the bend
    pivot: torch.Tensor  # [3] rest position of the bend (the strand's centre line at `BEND_AT`)
    axes: torch.Tensor  # [2, 3] unit axes of the flexion (the body's left-right x) and of the side bend

    def bend(self, rest: torch.Tensor, angles: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """Rest vertices [V, 3] with the strand bent by `angles` [T, 2] (radians: flexion, side) -> [T, V, 3];
        `weight` [V] (default `self.weight`) for another mesh of the same rest space (e.g. the input mesh)."""
        from ponymitsuba.rig.rotations import axis_angle_to_matrix

        weight = self.weight if weight is None else weight
        turn = axis_angle_to_matrix(angles.to(rest.dtype) @ self.axes.to(rest.dtype))  # [T, 3, 3]
        pivot = self.pivot.to(rest.dtype)
        turned = (rest - pivot) @ turn.transpose(-1, -2) + pivot  # [T, V, 3]
        return rest + weight.to(rest.dtype)[:, None] * (turned - rest)


def strand_bend(rest: np.ndarray, strand: TailStrand, at: float = BEND_AT, ramp: float = BEND_RAMP) -> StrandBend:
    """The `StrandBend` of `strand` on rest vertices [V, 3]: the pivot the centroid of the strand's
    vertices within 0.05 of `at` along it, the side axis perpendicular to the body's x and to the
    strand's direction past the bend (pivot to the centroid of its last tenth)."""
    if strand.along is None:
        raise ValueError("the tail strand has no positions along it (`TailStrand.along`): it cannot bend")
    v = np.asarray(rest, dtype=np.float64)
    along = np.asarray(strand.along, dtype=np.float64)
    ring = np.abs(along - at) <= 0.05
    pivot = v[strand.vertices[ring]].mean(0) if ring.any() else v[strand.vertices[np.argmin(np.abs(along - at))]]
    direction = v[strand.vertices[along >= 0.9]].mean(0) - pivot
    flexion = np.array([1.0, 0.0, 0.0])
    side = np.cross(direction, flexion)
    if np.linalg.norm(side) < 1e-9:  # a strand along the body's x: no side bend to tell apart
        side = np.array([0.0, 1.0, 0.0])
    weight = np.zeros(len(v))
    weight[strand.vertices] = np.clip((along - (at - ramp / 2)) / ramp, 0.0, 1.0)
    weight = weight * weight * (3.0 - 2.0 * weight)  # smoothstep: no kink where the bend starts or ends
    return StrandBend(torch.tensor(weight, dtype=torch.float32), torch.tensor(pivot, dtype=torch.float32),
                      torch.tensor(np.stack([flexion, side / np.linalg.norm(side)]), dtype=torch.float32))
