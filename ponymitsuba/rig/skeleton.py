"""The quadruped bone heuristic (supp 3.2, public code ``estimate_bones``).

Input: the rest mesh in the SPEC frame (y up, head towards +z, the animal's
left side is +x: facing +z with y up, +x is on the animal's left).

Construction (``build_skeleton``)
---------------------------------
* Spine end points: the vertices with the largest z (head end, ``point_a``) and
  the smallest z (tail end, ``point_b``), moved onto the symmetry plane x = 0
  (public code). Optionally (``spine_y_margin``, the public code's
  ``z_minmax_y+`` mode) only vertices above ``mean_y - spine_y_margin`` count.
* Root joint: the vertex mean (public code; not the bounding-box centre) with
  x = 0, raised by ``root_raise`` along +y. The public code adds 0.5 in its
  own units, where an animal spans roughly 4 (it fills the 25-degree view from
  distance 10); here ``root_raise`` is a length in the mesh's units, default
  0.25 (12.5 % of the SPEC frame's longest side 2, i.e. that 0.5 rescaled;
  on the horse gallop it fits better than 0.1 or 0: oracle RMS 5.0 % against
  5.6 % and 6.0 % with fixed joints).
* Spine joints: 4 equal bones on each of the segments root -> head end and
  root -> tail end (9 spine joints).
* Feet: in each xz-quadrant about the root joint (x split at 0 with a dead band
  of ``x_margin_frac`` (0.2) times the 5-95 % x spread, as in the public code;
  z split at the root joint's z, where the public code splits at z = 0), the
  vertex with the lowest y.
* Leg attachment (public code): the end joint of the spine bone whose end joint
  is nearest to the foot along z (the root joint, which ends no spine bone, is
  not a candidate); the right legs use the same spine bone as the left legs on
  the same end (symmetry). The segment from the foot to that joint is split
  into 3 equal bones.

Joints (21): 0..8 spine, 0 = head end, 4 = root, 8 = tail end; then for leg
``l`` = 0..3: ``9 + 3 l`` the foot, ``10 + 3 l`` and ``11 + 3 l`` the two
inner leg joints going up. A bone is ``(first, second)`` joint: its frame's
origin and pivot is the first joint (the one nearer the root), its forward
axis points to the second.

Bone order (exactly the public code's ``estimate_bones`` with 8 body bones,
4 legs of 3 bones); ``parent`` -1 means attached to the root (xi_1):

====  ======================  ===========  ======  =============================
bone  name                    joints       parent  note
====  ======================  ===========  ======  =============================
0     spine_front_4           (1, 0)       1       head tip
1     spine_front_3           (2, 1)       2
2     spine_front_2           (3, 2)       3
3     spine_front_1           (4, 3)       -1      from the root towards +z
4     spine_back_4            (7, 8)       5       tail tip
5     spine_back_3            (6, 7)       6
6     spine_back_2            (5, 6)       7
7     spine_back_1            (4, 5)       -1      from the root towards -z
8     leg_front_left_3        (10, 9)      9       foot bone (+x, +z quadrant)
9     leg_front_left_2        (11, 10)     10
10    leg_front_left_1        (a, 11)      s_fl    a: attachment spine joint
11    leg_back_left_3         (13, 12)     12      (+x, -z)
12    leg_back_left_2         (14, 13)     13
13    leg_back_left_1         (a, 14)      s_bl
14    leg_back_right_3        (16, 15)     15      (-x, -z)
15    leg_back_right_2        (17, 16)     16
16    leg_back_right_1        (a, 17)      s_bl
17    leg_front_right_3       (19, 18)     18      (-x, +z)
18    leg_front_right_2       (20, 19)     19
19    leg_front_right_1       (a, 20)      s_fl
====  ======================  ===========  ======  =============================

``s_fl`` / ``s_bl``: the spine bone (0..7) whose end joint the front / back legs
attach to (on the horse gallop rest mesh: bone 3, joint 3 and bone 6, joint 6).
Numbering in names counts from the body outwards (``_1`` next to the root or
the spine). Leg order is the public code's quadrant order 0..3.

Rest-pose bone frames (``rest_frames``, public ``_estimate_bone_rotation``):
forward = normalised bone vector (local z), right = world x made orthogonal
(local x), up = forward x right (local y); origin at the bone's first joint.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ponymitsuba.errors import RigError

NUM_SPINE_BONES = 8
NUM_LEGS = 4
NUM_LEG_BONES = 3
NUM_BONES = NUM_SPINE_BONES + NUM_LEGS * NUM_LEG_BONES  # 20
NUM_JOINTS = NUM_SPINE_BONES + 1 + NUM_LEGS * NUM_LEG_BONES  # 21
ROOT_JOINT = NUM_SPINE_BONES // 2  # 4
LEG_NAMES = ("front_left", "back_left", "back_right", "front_right")
#: quadrant signs (x, z) of legs 0..3, public code's order
LEG_QUADRANTS = ((1, 1), (1, -1), (-1, -1), (-1, 1))

# Named bone indices (the module docstring's table), for the code that poses a part by hand.
#: head-side spine bones, tip first (spine_front_4 .. spine_front_1)
HEAD_TIP, NECK, WITHERS, CHEST = 0, 1, 2, 3
#: tail-side spine bones, tip first (spine_back_4 .. spine_back_1); the tail is the tip bone
TAIL_TIP, TAIL_BASE, LOINS, BACK_ROOT = 4, 5, 6, 7
#: legs in the skeleton's (public code's) order, indices into LEG_NAMES
FRONT_LEFT, BACK_LEFT, BACK_RIGHT, FRONT_RIGHT = 0, 1, 2, 3
#: every leg bone (the spine's bones come first)
LEG_BONES: tuple[int, ...] = tuple(range(NUM_SPINE_BONES, NUM_BONES))


def foot_bone(leg: int) -> int:
    """Bone index of leg ``leg``'s foot bone (``leg_<name>_3``, the first of its three)."""
    return NUM_SPINE_BONES + NUM_LEG_BONES * leg


def mid_bone(leg: int) -> int:
    """Bone index of leg ``leg``'s middle bone (``leg_<name>_2``)."""
    return foot_bone(leg) + 1


def top_bone(leg: int) -> int:
    """Bone index of leg ``leg``'s top bone (``leg_<name>_1``, the one that hangs from the spine)."""
    return foot_bone(leg) + 2


def leg_bones(leg: int) -> tuple[int, int, int]:
    """Bone indices of leg ``leg``, in the skeleton's order: foot, middle, top."""
    return foot_bone(leg), mid_bone(leg), top_bone(leg)


#: each leg's mirror-side partner (left <-> right), indices into LEG_NAMES
LEG_PARTNERS = {FRONT_LEFT: FRONT_RIGHT, FRONT_RIGHT: FRONT_LEFT, BACK_LEFT: BACK_RIGHT, BACK_RIGHT: BACK_LEFT}


def mirror_joints(skeleton: Skeleton) -> list[int]:
    """The joint permutation [J] of the left-right mirror: each leg joint's partner on the other side (the end
    joint of the partner leg's bone of the same place), every other joint (the spine's) itself."""
    partner = list(range(skeleton.num_joints))
    for leg, other in LEG_PARTNERS.items():
        for bone, other_bone in zip(leg_bones(leg), leg_bones(other)):
            partner[int(skeleton.bones[bone][1])] = int(skeleton.bones[other_bone][1])
    return partner


def _spine_topology() -> tuple[list[tuple[int, int]], list[int], list[str]]:
    half = NUM_SPINE_BONES // 2
    bones, parents, names = [], [], []
    for i in range(half):  # head side, tip first
        bones.append((i + 1, i))
        parents.append(i + 1 if i + 1 < half else -1)
        names.append(f"spine_front_{half - i}")
    for k, i in enumerate(range(NUM_SPINE_BONES - 1, half - 1, -1)):  # tail side, tip first
        bones.append((i, i + 1))
        b = half + k
        parents.append(b + 1 if k + 1 < half else -1)
        names.append(f"spine_back_{half - k}")
    return bones, parents, names


@dataclass
class Skeleton:
    """A rest-pose skeleton: joints, bones (joint pairs), bone tree.

    Attributes:
        joints: (J, 3) float64 rest joint positions (J = 21 for the quadruped heuristic).
        bones: (B, 2) int64 (first joint, second joint) per bone; the first is the pivot.
        parents: (B,) int64 parent bone per bone, -1 for bones attached to the root.
        names: B bone names.
        leg_attachment: spine bone each leg hangs from (legs in the public order).
    """

    joints: torch.Tensor
    bones: np.ndarray
    parents: np.ndarray
    names: tuple[str, ...]
    leg_attachment: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        self.joints = torch.as_tensor(self.joints, dtype=torch.float64).detach().reshape(-1, 3)
        self.bones = np.asarray(self.bones, dtype=np.int64).reshape(-1, 2)
        self.parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        self.names = tuple(self.names)
        if not (len(self.bones) == len(self.parents) == len(self.names)):
            raise RigError(
                f"skeleton has {len(self.bones)} bones, {len(self.parents)} parents and {len(self.names)} names"
            )
        if self.bones.size and (self.bones.min() < 0 or self.bones.max() >= len(self.joints)):
            raise RigError(f"bone joint index out of range for {len(self.joints)} joints")
        self.order  # validates the tree

    @property
    def num_bones(self) -> int:
        return int(len(self.bones))

    @property
    def num_joints(self) -> int:
        return int(len(self.joints))

    @property
    def order(self) -> list[int]:
        """Bones in topological order (every parent before its children). Raises RigError on a cycle."""
        n = self.num_bones
        depth = [-1] * n
        for b in range(n):
            chain, cur = [], b
            while cur != -1 and depth[cur] < 0:
                if cur in chain or not (-1 <= self.parents[cur] < n):
                    raise RigError(f"bone parents do not form a tree (at bone {cur})")
                chain.append(cur)
                cur = int(self.parents[cur])
            base = -1 if cur == -1 else depth[cur]
            for c in reversed(chain):
                base += 1
                depth[c] = base
        return sorted(range(n), key=lambda b: (depth[b], b))

    def children(self, bone: int) -> list[int]:
        return [b for b in range(self.num_bones) if self.parents[b] == bone]

    def descendants(self, bone: int) -> list[int]:
        """All bones below ``bone`` (not including itself)."""
        out, stack = [], self.children(bone)
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(self.children(b))
        return sorted(out)

    def chain(self, bone: int) -> list[int]:
        """Bone and its ancestors, leaf first, ending at a root-attached bone."""
        out = [bone]
        while self.parents[out[-1]] != -1:
            out.append(int(self.parents[out[-1]]))
        return out

    def bone_index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no bone named {name!r}; bones are {', '.join(self.names)}") from None

    def segments(self, joints: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., B, 3) first and second joint positions of each bone."""
        j = self.joints if joints is None else joints
        idx = torch.as_tensor(self.bones, device=j.device)
        return j[..., idx[:, 0], :], j[..., idx[:, 1], :]

    @property
    def foot_joints(self) -> list[int]:
        return [NUM_SPINE_BONES + 1 + NUM_LEG_BONES * leg for leg in range(NUM_LEGS)] if self.leg_attachment else []

    def joints_as(self, dtype=None, device=None) -> torch.Tensor:
        """The joints as a tensor of the given dtype / device (the skeleton keeps float64)."""
        return self.joints.to(dtype=dtype, device=device)


def rest_frames(heads: torch.Tensor, tails: torch.Tensor) -> torch.Tensor:
    """(..., B, 4, 4) rest-pose bone frames A_b (local -> world), public ``_estimate_bone_rotation``.

    Columns of the rotation: right (world x made orthogonal), up = forward x right,
    forward = normalised (tail - head). Origin at ``heads`` (the first joints).
    Differentiable w.r.t. the joints. A bone parallel to world x (where this
    construction has no answer) falls back to world z as the reference.
    """
    fwd_raw = tails - heads
    fwd = fwd_raw / fwd_raw.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    ex = torch.zeros_like(fwd)
    ex[..., 0] = 1.0
    ez = torch.zeros_like(fwd)
    ez[..., 2] = 1.0
    up = torch.linalg.cross(fwd, ex, dim=-1)
    n_up = up.norm(dim=-1, keepdim=True)
    # fall back for bones (nearly) along x
    alt = torch.linalg.cross(ez, fwd, dim=-1)
    use_alt = n_up < 1e-6
    up = torch.where(use_alt, alt, up)
    up = up / up.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    right = torch.linalg.cross(up, fwd, dim=-1)
    rot = torch.stack([right, up, fwd], dim=-1)
    top = torch.cat([rot, heads[..., None]], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def build_skeleton(
    vertices,
    root_raise: float = 0.25,
    *,
    x_margin_frac: float = 0.2,
    spine_y_margin: float | None = None,
    name: str = "<mesh>",
) -> Skeleton:
    """The supp 3.2 / public-code quadruped heuristic on a rest mesh in the SPEC frame.

    Args:
        vertices: (V, 3) rest vertices, y up, head towards +z.
        root_raise: how far (mesh units) the root joint is lifted above the vertex mean.
        x_margin_frac: half-width of the excluded band around x = 0 when choosing
            the quadrants, as a fraction of the 5-95 % x spread (public code: 0.2).
        spine_y_margin: if given, only vertices with y > mean_y - spine_y_margin may
            be the spine ends (public code's ``z_minmax_y+`` mode, 0.5 in its units).
        name: used in error messages.

    Raises:
        RigError: when the mesh is degenerate, a quadrant holds no vertex, or a
        foot is not below the body.
    """
    v = np.asarray(vertices.detach().cpu() if isinstance(vertices, torch.Tensor) else vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise RigError(f"{name}: vertices must be (V, 3), got shape {v.shape}")
    if len(v) < 8:
        raise RigError(f"{name}: a quadruped rig needs a mesh; got only {len(v)} vertices")
    if not np.isfinite(v).all():
        raise RigError(f"{name}: vertices contain NaN or infinity")
    extent = v.max(0) - v.min(0)
    size = float(extent.max())
    if not size > 0 or extent[1] <= 1e-6 * size or extent[2] <= 1e-6 * size:
        raise RigError(f"{name}: degenerate mesh (bounding box extent {extent.tolist()}); cannot place a skeleton")

    mean = v.mean(0)
    cand = v
    if spine_y_margin is not None:
        cand = v[v[:, 1] > mean[1] - spine_y_margin]
        if len(cand) < 2:
            raise RigError(f"{name}: no vertices above mean_y - {spine_y_margin} to place the spine on")
    point_a = cand[np.argmax(cand[:, 2])].copy()
    point_b = cand[np.argmin(cand[:, 2])].copy()
    point_a[0] = point_b[0] = 0.0
    root = mean.copy()
    root[0] = 0.0
    root[1] += root_raise
    if not (point_a[2] > root[2] > point_b[2]):
        raise RigError(
            f"{name}: the root (z={root[2]:.4g}) does not lie between the spine ends "
            f"(z={point_b[2]:.4g} .. {point_a[2]:.4g}); is the body along z?"
        )

    half = NUM_SPINE_BONES // 2
    t = np.linspace(0.0, 1.0, half + 1)[:, None]
    joints_a = point_a * (1 - t) + root * t  # head end -> root
    joints_b = root * (1 - t) + point_b * t  # root -> tail end
    spine = np.concatenate([joints_a[:-1], joints_b], 0)  # (9, 3), 4 = root

    bones, parents, names = _spine_topology()
    spine_end_joint = np.array([b for _, b in bones])  # end joint of each spine bone

    xs, zs = v[:, 0], v[:, 2]
    x_margin = x_margin_frac * float(np.quantile(xs, 0.95) - np.quantile(xs, 0.05))
    z0 = root[2]
    feet = []
    for leg, (sx, sz) in enumerate(LEG_QUADRANTS):
        mask = (sx * xs > x_margin) & (sz * (zs - z0) > 0)
        if not mask.any():
            raise RigError(
                f"{name}: no vertices in the {LEG_NAMES[leg].replace('_', '-')} quadrant "
                f"(x {'>' if sx > 0 else '<'} {sx * x_margin:+.3g}, z {'>' if sz > 0 else '<'} {z0:.3g}); "
                "the quadruped heuristic needs four leg quadrants"
            )
        q = v[mask]
        foot = q[np.argmin(q[:, 1])]
        feet.append(foot)

    attach_bone: list[int] = [0] * NUM_LEGS
    for leg in (0, 1):
        attach_bone[leg] = int(np.argmin(np.abs(spine[spine_end_joint, 2] - feet[leg][2])))
    attach_bone[2], attach_bone[3] = attach_bone[1], attach_bone[0]

    all_joints = [spine]
    for leg in range(NUM_LEGS):
        foot = feet[leg]
        top = spine[spine_end_joint[attach_bone[leg]]]
        if not foot[1] < top[1] - 1e-6 * size:
            raise RigError(
                f"{name}: the {LEG_NAMES[leg]} foot (y={foot[1]:.4g}) is not below its spine joint "
                f"(y={top[1]:.4g}); the mesh has no legs below the body"
            )
        s = np.linspace(0.0, 1.0, NUM_LEG_BONES + 1)[:, None]
        leg_joints = foot * (1 - s) + top * s  # foot, inner..., top (spine joint)
        all_joints.append(leg_joints[:-1])
        base = NUM_SPINE_BONES + 1 + NUM_LEG_BONES * leg  # joint index of this foot
        first_bone = len(bones)
        for k in range(NUM_LEG_BONES):
            upper = base + k + 1 if k + 1 < NUM_LEG_BONES else int(spine_end_joint[attach_bone[leg]])
            bones.append((upper, base + k))
            parents.append(first_bone + k + 1 if k + 1 < NUM_LEG_BONES else attach_bone[leg])
            names.append(f"leg_{LEG_NAMES[leg]}_{NUM_LEG_BONES - k}")
    joints = np.concatenate(all_joints, 0)
    lengths = np.linalg.norm(joints[[a for a, _ in bones]] - joints[[b for _, b in bones]], axis=1)
    if (lengths <= 1e-6 * size).any():
        raise RigError(f"{name}: zero-length bones {np.nonzero(lengths <= 1e-6 * size)[0].tolist()}")
    return Skeleton(joints=torch.from_numpy(joints), bones=np.array(bones), parents=np.array(parents),
                    names=tuple(names), leg_attachment=tuple(attach_bone))


__all__ = [
    "Skeleton", "build_skeleton", "rest_frames",
    "NUM_BONES", "NUM_JOINTS", "ROOT_JOINT", "LEG_NAMES", "LEG_QUADRANTS",
    "HEAD_TIP", "NECK", "WITHERS", "CHEST", "TAIL_TIP", "TAIL_BASE", "LOINS", "BACK_ROOT",
    "FRONT_LEFT", "BACK_LEFT", "BACK_RIGHT", "FRONT_RIGHT", "LEG_BONES",
    "foot_bone", "mid_bone", "top_bone", "leg_bones",
]
