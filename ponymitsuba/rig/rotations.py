"""Rotation helpers for the rig: Euler angles, axis-angle, the articulation constraint map.

All functions are torch, batched over leading dimensions and differentiable.

Euler convention (SPEC section 2, public code): three angles ``(a, b, c)`` in
radians, "XYZ" order as in PyTorch3D's ``euler_angles_to_matrix(..., "XYZ")``
used by the public 3DAnimals / MagicPony ``skinning``::

    R = Rx(a) @ Ry(b) @ Rz(c)

i.e. intrinsic rotations about the bone's local x, then the new y, then the new
z (equivalently extrinsic z, y, x). The angles are applied in the bone's local
frame (see ``ponymitsuba.rig.skeleton.rest_frames``): local z is the bone's
forward axis (along the bone, away from the root), local x is the world x
("right"; the animal's left side is +x) made orthogonal to the bone, local y
completes a right-handed frame. Hence, in the bone frame:

* angle 0 (about local x): bending in the bone's sagittal plane (flexion of a
  leg, pitch of a spine bone);
* angle 1 (about local y): "side" bending (abduction of a leg, yaw of a spine
  bone);
* angle 2 (about local z, the bone axis): "twist".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ponymitsuba.rig.skeleton import LEG_BONES  # the bones the public code's ``constrain_legs`` treats as leg bones

#: Euler components of a bone: which index is which motion (see module docstring).
FLEX_AXIS, SIDE_AXIS, TWIST_AXIS = 0, 1, 2


def _axis_rotation(axis: str, angle: torch.Tensor) -> torch.Tensor:
    cos, sin = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "X":
        flat = (one, zero, zero, zero, cos, -sin, zero, sin, cos)
    elif axis == "Y":
        flat = (cos, zero, sin, zero, one, zero, -sin, zero, cos)
    elif axis == "Z":
        flat = (cos, -sin, zero, sin, cos, zero, zero, zero, one)
    else:  # pragma: no cover - internal
        raise ValueError(axis)
    return torch.stack(flat, -1).reshape(angle.shape + (3, 3))


def euler_xyz_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """(..., 3) Euler angles (radians, XYZ) -> (..., 3, 3) with R = Rx @ Ry @ Rz."""
    angles = torch.as_tensor(angles)
    if angles.ndim == 0 or angles.shape[-1] != 3:
        raise ValueError(f"Euler angles must have a last dimension of 3, got shape {tuple(angles.shape)}")
    ax, ay, az = angles.unbind(-1)
    return _axis_rotation("X", ax) @ _axis_rotation("Y", ay) @ _axis_rotation("Z", az)


def matrix_to_euler_xyz(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`euler_xyz_to_matrix` (middle angle in [-pi/2, pi/2]); not smooth at gimbal lock."""
    m = torch.as_tensor(matrix)
    # R = Rx Ry Rz: R[0,2] = sin(b), R[1,2] = -sin(a)cos(b), R[2,2] = cos(a)cos(b),
    # R[0,1] = -cos(b)sin(c), R[0,0] = cos(b)cos(c)
    b = torch.asin(m[..., 0, 2].clamp(-1.0, 1.0))
    a = torch.atan2(-m[..., 1, 2], m[..., 2, 2])
    c = torch.atan2(-m[..., 0, 1], m[..., 0, 0])
    return torch.stack([a, b, c], -1)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors (axis times angle, radians) -> (..., 3, 3), Rodrigues.

    Smooth everywhere, including the identity (Taylor expansion for tiny angles),
    so it is safe as an optimisation variable initialised at zero.
    """
    aa = torch.as_tensor(axis_angle)
    if aa.ndim == 0 or aa.shape[-1] != 3:
        raise ValueError(f"axis-angle vectors must have a last dimension of 3, got shape {tuple(aa.shape)}")
    theta2 = (aa * aa).sum(-1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # A = sin(t)/t, B = (1 - cos(t))/t^2
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(aa.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors (angle in [0, pi)); for initialisation."""
    m = torch.as_tensor(matrix)
    cos = ((m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1.0) * 0.5).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    v = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sin = torch.sin(theta)
    scale = torch.where(sin.abs() < 1e-6, 0.5 + theta**2 / 12.0, theta / (2.0 * sin.clamp_min(1e-12)))
    return v * scale[..., None]


def constrain_articulation(
    raw: torch.Tensor,
    *,
    multiplier: float = 0.1,
    max_angle_deg: float = 60.0,
    leg_bones: Sequence[int] = LEG_BONES,
    leg_factor: float = 0.3,
    leg_axes: Sequence[int] = (SIDE_AXIS, TWIST_AXIS),
) -> torch.Tensor:
    """Public code's articulation constraint map (``apply_articulation_constraints``).

    ``raw`` (..., 20, 3) network outputs -> Euler angles (radians)::

        angles = tanh(multiplier * raw) * max_angle             (all bones, all axes)
        angles[..., leg_bones, leg_axes] *= leg_factor         (legs: side and twist)

    With the defaults (output multiplier 0.1, max 60 degrees, ``constrain_legs``):
    every angle lies in (-60, 60) degrees; the leg bones' side-bending angle
    (index 1, about the bone's local y) and twist angle (index 2, about the bone
    axis, local z) lie in (-18, 18) degrees. Flexion (index 0) of legs is not
    limited further.
    """
    raw = torch.as_tensor(raw)
    if raw.ndim < 2 or raw.shape[-1] != 3:
        raise ValueError(f"raw articulation must be (..., bones, 3), got shape {tuple(raw.shape)}")
    angles = torch.tanh(raw * multiplier)
    num_bones = raw.shape[-2]
    legs = [b for b in leg_bones if b < num_bones]
    if legs and leg_factor != 1.0:
        factor = torch.ones(num_bones, 3, dtype=angles.dtype, device=angles.device)
        for b in legs:
            for a in leg_axes:
                factor[b, a] = leg_factor
        angles = angles * factor
    return angles * (max_angle_deg * math.pi / 180.0)


def unconstrain_articulation(
    angles: torch.Tensor,
    *,
    multiplier: float = 0.1,
    max_angle_deg: float = 60.0,
    leg_bones: Sequence[int] = LEG_BONES,
    leg_factor: float = 0.3,
    leg_axes: Sequence[int] = (SIDE_AXIS, TWIST_AXIS),
    eps: float = 1e-6,
) -> torch.Tensor:
    """Inverse of :func:`constrain_articulation` (angles clipped just inside the limits)."""
    angles = torch.as_tensor(angles)
    num_bones = angles.shape[-2]
    limit = torch.full((num_bones, 3), max_angle_deg * math.pi / 180.0, dtype=angles.dtype, device=angles.device)
    for b in leg_bones:
        if b < num_bones:
            for a in leg_axes:
                limit[b, a] = limit[b, a] * leg_factor
    u = (angles / limit).clamp(-1.0 + eps, 1.0 - eps)
    return torch.atanh(u) / multiplier
