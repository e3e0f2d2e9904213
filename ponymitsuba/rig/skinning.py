"""Skinning weights, linear blend skinning, forward kinematics and posing (supp Eq. 1, 2).

Pure torch, batched over leading dimensions (they broadcast), differentiable
w.r.t. vertices, joints, temperature, rotations and root pose.

Transform convention: 4x4 matrices act on column vectors, ``x' = M @ [x; 1]``.

Posing (supp Eq. 1)::

    V_i(xi) = R_root (sum_b w_ib G_b(xi) G_b(xi*)^-1 V_i) + t_root
    G_b(xi) G_b(xi*)^-1 = S_b = S_parent(b) A_b R(xi_b) A_b^-1,  S_parent = I for root-attached bones

where A_b is the rest-pose frame of bone b (``skeleton.rest_frames``: origin at
the bone's first joint, local z along the bone), R(xi_b) the bone's Euler XYZ
rotation in that frame and xi* = 0 the rest pose. This is the public code's
``skinning`` (chain composed leaf to root of A R A^-1) with the root pose
(xi_1 in SE(3)) applied after the articulation.
"""

from __future__ import annotations

import torch

from ponymitsuba.rig.rotations import axis_angle_to_matrix, euler_xyz_to_matrix
from ponymitsuba.rig.skeleton import Skeleton, rest_frames

#: default temperature per weight mode
DEFAULT_TEMPERATURE = {"supp": 0.5, "public": 0.05}
_PUBLIC_EPS = 1e-6  # public code: sqrt(d^2 + 1e-6)


def _bone_pairs(bones) -> torch.Tensor:
    if isinstance(bones, Skeleton):
        bones = bones.bones
    return torch.as_tensor(bones, dtype=torch.long).reshape(-1, 2)


def segment_sq_distance(points: torch.Tensor, heads: torch.Tensor, tails: torch.Tensor) -> torch.Tensor:
    """Squared distance from points (..., V, 3) to segments (..., K, 3)-(..., K, 3) -> (..., V, K).

    d^2 = |p - a|^2 - 2 t s + t^2 |b - a|^2 with s = (p - a).(b - a) and
    t = clamp(s / |b - a|^2, 0, 1), written with matrix products so that no
    (V, K, 3) intermediate is built.
    """
    ab = tails - heads  # (..., K, 3)
    denom = (ab * ab).sum(-1).clamp_min(1e-12)  # (..., K)
    pt = points.transpose(-1, -2)  # (..., 3, V)
    s = (ab @ pt).transpose(-1, -2) - (heads * ab).sum(-1)[..., None, :]  # (..., V, K)
    pa2 = ((points * points).sum(-1)[..., :, None] - 2.0 * (heads @ pt).transpose(-1, -2)
           + (heads * heads).sum(-1)[..., None, :])
    t = (s / denom[..., None, :]).clamp(0.0, 1.0)
    return (pa2 - 2.0 * t * s + t * t * denom[..., None, :]).clamp_min(0.0)


def skinning_weights(
    vertices: torch.Tensor,
    joints: torch.Tensor,
    bones,
    temperature: float | torch.Tensor | None = None,
    mode: str = "supp",
) -> torch.Tensor:
    """Soft skinning weights (..., V, K) that sum to 1 over the K bones.

    * ``mode='supp'`` (supp Eq. 2, default tau 0.5): softmax_b(-d_ib^2 / tau),
      d^2 the squared point-to-segment distance.
    * ``mode='public'`` (public code, default tau 0.05): softmax_b(-d_ib / tau),
      d = sqrt(d^2 + 1e-6) (the public ``line_segment_distance``).

    ``temperature`` None takes the mode's default; a tensor (scalar or
    broadcastable to (..., 1, 1)) is differentiated through.
    """
    if mode not in DEFAULT_TEMPERATURE:
        raise ValueError(f"unknown skinning mode {mode!r}: use 'supp' or 'public'")
    if temperature is None:
        temperature = DEFAULT_TEMPERATURE[mode]
    vertices = torch.as_tensor(vertices)
    joints = torch.as_tensor(joints, dtype=vertices.dtype, device=vertices.device)
    idx = _bone_pairs(bones).to(joints.device)
    heads, tails = joints[..., idx[:, 0], :], joints[..., idx[:, 1], :]
    d2 = segment_sq_distance(vertices, heads, tails)
    d = d2 if mode == "supp" else torch.sqrt(d2 + _PUBLIC_EPS)
    tau = torch.as_tensor(temperature, dtype=d.dtype, device=d.device)
    if tau.ndim > 0:
        tau = tau[..., None, None]
    return torch.softmax(-d / tau, dim=-1)


def lbs(vertices: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: x_i' = sum_k w_ik (M_k @ [x_i; 1])[:3].

    vertices (..., V, 3), weights (..., V, K), transforms (..., K, 4, 4) (rigid or
    affine; the bottom row is ignored) -> (..., V, 3). Leading dims broadcast.
    """
    k = transforms.shape[-3]
    if weights.shape[-1] != k:
        raise ValueError(f"weights have {weights.shape[-1]} bones but transforms {k}")
    # x'_ic = sum_(k,j) (w_ik [x_i; 1]_j) M_kcj: one (V, 4K) @ (4K, 3) product per pose
    v4 = torch.cat([vertices, torch.ones_like(vertices[..., :1])], -1)
    a = weights[..., :, :, None] * v4[..., :, None, :]  # (..., V, K, 4)
    a = a.reshape(a.shape[:-2] + (4 * k,))
    m = transforms[..., :3, :].transpose(-1, -2)  # (..., K, 4, 3)
    m = m.reshape(m.shape[:-3] + (4 * k, 3))
    if a.ndim == 2 or all(d == 1 for d in a.shape[:-2]):
        # shared rest mesh and weights: a single matrix product for every pose
        a2 = a.reshape(a.shape[-2:])
        batch = torch.broadcast_shapes(a.shape[:-2], m.shape[:-2])
        cols = m.expand(batch + m.shape[-2:]).reshape((-1,) + m.shape[-2:]) if batch else m[None]
        n = cols.shape[0]
        out = (a2 @ cols.permute(1, 0, 2).reshape(4 * k, n * 3)).reshape(a2.shape[0], n, 3).permute(1, 0, 2)
        return out.reshape(batch + (a2.shape[0], 3))
    return a @ m


def hard_weights(weights: torch.Tensor) -> torch.Tensor:
    """One-hot of each vertex's largest weight (rigid skinning; for tests and inspection)."""
    return torch.nn.functional.one_hot(weights.argmax(-1), weights.shape[-1]).to(weights.dtype)


def _as_rotation_matrices(rotations: torch.Tensor, fmt: str) -> torch.Tensor:
    if fmt == "euler_xyz":
        return euler_xyz_to_matrix(rotations)
    if fmt == "axis_angle":
        return axis_angle_to_matrix(rotations)
    if fmt == "matrix":
        if rotations.shape[-2:] != (3, 3):
            raise ValueError(f"rotation matrices must be (..., 3, 3), got {tuple(rotations.shape)}")
        return rotations
    raise ValueError(f"unknown rotation format {fmt!r}: use 'euler_xyz', 'axis_angle' or 'matrix'")


def forward_kinematics(
    joints: torch.Tensor,
    skeleton: Skeleton,
    rotations: torch.Tensor,
    rotation_format: str = "euler_xyz",
) -> torch.Tensor:
    """Per-bone skinning transforms S_b = G_b(xi) G_b(xi*)^-1, (..., B, 4, 4).

    joints (..., J, 3) rest joints; rotations (..., B, 3) Euler XYZ angles in the
    bone frames (or (..., B, 3, 3) with ``rotation_format='matrix'``). Leading dims broadcast.
    """
    joints = torch.as_tensor(joints)
    rot = _as_rotation_matrices(torch.as_tensor(rotations, dtype=joints.dtype, device=joints.device), rotation_format)
    nb = skeleton.num_bones
    if rot.shape[-3] != nb:
        raise ValueError(f"expected rotations for {nb} bones, got shape {tuple(rotations.shape)}")
    heads, tails = skeleton.segments(joints)
    frames = rest_frames(heads, tails)  # (..., B, 4, 4)
    rrest = frames[..., :3, :3]
    # local rotation about the bone's first joint, in world axes: R_w = Rrest R Rrest^T
    rw = rrest @ rot @ rrest.transpose(-1, -2)
    tw = heads - (rw @ heads[..., None]).squeeze(-1)
    batch = torch.broadcast_shapes(rw.shape[:-3], tw.shape[:-2])
    rw = rw.expand(batch + rw.shape[-3:])
    tw = tw.expand(batch + tw.shape[-2:])
    s_rot: list[torch.Tensor | None] = [None] * nb
    s_tr: list[torch.Tensor | None] = [None] * nb
    for b in skeleton.order:
        p = int(skeleton.parents[b])
        r_b, t_b = rw[..., b, :, :], tw[..., b, :]
        if p < 0:
            s_rot[b], s_tr[b] = r_b, t_b
        else:
            s_rot[b] = s_rot[p] @ r_b
            s_tr[b] = (s_rot[p] @ t_b[..., None]).squeeze(-1) + s_tr[p]
    r_all = torch.stack(s_rot, dim=-3)
    t_all = torch.stack(s_tr, dim=-2)
    top = torch.cat([r_all, t_all[..., None]], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def pose(
    rest_vertices: torch.Tensor,
    skeleton: Skeleton,
    rotations: torch.Tensor,
    root_rotation: torch.Tensor | None = None,
    root_translation: torch.Tensor | None = None,
    *,
    weights: torch.Tensor | None = None,
    joints: torch.Tensor | None = None,
    temperature: float | torch.Tensor | None = None,
    mode: str = "supp",
    root_format: str = "matrix",
    rotation_format: str = "euler_xyz",
) -> torch.Tensor:
    """Posed vertices (..., V, 3) from rest vertices, bone rotations and a root pose.

    Args:
        rest_vertices: (..., V, 3), e.g. (V, 3) or (N, 1, V, 3) for N instances.
        skeleton: bone tree and default rest joints.
        rotations: (..., B, 3) Euler XYZ angles (radians) per bone, e.g. (N, T, 20, 3).
        root_rotation: (..., 3, 3) matrix (``root_format='matrix'``) or (..., 3)
            with ``root_format='axis_angle'`` / ``'euler_xyz'``; None = identity.
            Applied after the articulation, about the world origin.
        root_translation: (..., 3); None = zero.
        weights: (..., V, B) skinning weights; None computes them from
            ``rest_vertices``, ``joints``, ``temperature`` and ``mode``.
        joints: (..., J, 3) rest joints (e.g. refined); None = ``skeleton.joints``.

    Every leading dimension broadcasts; everything is differentiable.
    """
    rest_vertices = torch.as_tensor(rest_vertices)
    dt, dev = rest_vertices.dtype, rest_vertices.device
    if joints is None:
        joints = skeleton.joints.to(dtype=dt, device=dev)
    if weights is None:
        weights = skinning_weights(rest_vertices, joints, skeleton, temperature, mode)
    transforms = forward_kinematics(joints, skeleton, rotations, rotation_format)
    posed = lbs(rest_vertices, weights, transforms)
    if root_rotation is not None:
        r = _as_rotation_matrices(torch.as_tensor(root_rotation, dtype=dt, device=dev), root_format)
        posed = posed @ r.transpose(-1, -2)
    if root_translation is not None:
        posed = posed + torch.as_tensor(root_translation, dtype=dt, device=dev)[..., None, :]
    return posed


def posed_joints(
    joints: torch.Tensor,
    skeleton: Skeleton,
    rotations: torch.Tensor,
    root_rotation: torch.Tensor | None = None,
    root_translation: torch.Tensor | None = None,
    *,
    root_format: str = "matrix",
) -> torch.Tensor:
    """Posed joint positions (..., J, 3): each joint moves with the bone it ends
    (the spine root and any joint that ends no bone move with the root pose only)."""
    joints = torch.as_tensor(joints)
    transforms = forward_kinematics(joints, skeleton, rotations)
    owner = [-1] * skeleton.num_joints
    for b, (_, second) in enumerate(skeleton.bones):
        owner[int(second)] = b
    j4 = torch.cat([joints, torch.ones_like(joints[..., :1])], -1)
    batch = transforms.shape[:-3]
    out = []
    for j in range(skeleton.num_joints):
        if owner[j] < 0:
            out.append(joints[..., j, :].expand(batch + (3,)))
        else:
            out.append((transforms[..., owner[j], :3, :] @ j4[..., j, :, None]).squeeze(-1))
    pj = torch.stack(out, -2)
    if root_rotation is not None:
        r = _as_rotation_matrices(torch.as_tensor(root_rotation, dtype=pj.dtype), root_format)
        pj = pj @ r.transpose(-1, -2)
    if root_translation is not None:
        pj = pj + torch.as_tensor(root_translation, dtype=pj.dtype)[..., None, :]
    return pj


__all__ = [
    "DEFAULT_TEMPERATURE", "segment_sq_distance", "skinning_weights", "hard_weights", "lbs",
    "forward_kinematics", "pose", "posed_joints",
]
