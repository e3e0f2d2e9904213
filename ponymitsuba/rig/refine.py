"""Rig refinement (ours, beyond the paper): learnable joint offsets and skinning temperature."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ponymitsuba.rig.skeleton import Skeleton
from ponymitsuba.rig.skinning import DEFAULT_TEMPERATURE, pose, skinning_weights


class RigRefinement(torch.nn.Module):
    """Per-instance joint offsets (zero init) and a log skinning temperature.

    Args:
        skeleton: the heuristic skeleton (its joints are the fixed reference).
        mode: skinning mode, 'supp' (SPEC default) or 'public' (see ``skinning_weights``).
        temperature: initial temperature; None = the mode's default (0.5 / 0.05).
        batch_shape: leading shape of the offsets, e.g. (N,) for N instances
            -> offsets (N, J, 3); () for one instance.
        learn_temperature: whether the log temperature is a parameter.
        dtype: parameter dtype.
        symmetric: keep the refinement left-right symmetric (the offsets are used through their mirror-
            symmetric part, `symmetric_offsets`): an animal's left and right legs have one length, and a
            rig free to make them differ fits the mirror image of a clip's legs as well as the clip.
    """

    def __init__(
        self,
        skeleton: Skeleton,
        mode: str = "supp",
        temperature: float | None = None,
        batch_shape: Sequence[int] = (),
        learn_temperature: bool = True,
        dtype: torch.dtype = torch.float32,
        symmetric: bool = False,
    ):
        super().__init__()
        if mode not in DEFAULT_TEMPERATURE:
            raise ValueError(f"unknown skinning mode {mode!r}: use 'supp' or 'public'")
        self.skeleton = skeleton
        self.mode = mode
        tau = DEFAULT_TEMPERATURE[mode] if temperature is None else float(temperature)
        self.register_buffer("base_joints", skeleton.joints.to(dtype).clone())
        self.joint_offsets = torch.nn.Parameter(torch.zeros(tuple(batch_shape) + (skeleton.num_joints, 3), dtype=dtype))
        self.mirror = None  # [J] the mirror's joint permutation, where the refinement is symmetric
        if symmetric:
            from ponymitsuba.rig.skeleton import mirror_joints

            self.mirror = torch.tensor(mirror_joints(skeleton), dtype=torch.long)
        log_tau = torch.full(tuple(batch_shape), math.log(tau), dtype=dtype)
        if learn_temperature:
            self.log_temperature = torch.nn.Parameter(log_tau)
        else:
            self.register_buffer("log_temperature", log_tau)

    def symmetric_offsets(self) -> torch.Tensor:
        """(..., J, 3) the offsets in use: as learnt, or (`symmetric`) their mirror-symmetric part
        0.5 (O + M O[mirror]), M = diag(-1, 1, 1) (the SPEC frame's left is +x), so a joint and its
        partner move as mirror images and a spine joint keeps its x."""
        if self.mirror is None:
            return self.joint_offsets
        flip = self.joint_offsets.new_tensor([-1.0, 1.0, 1.0])
        return 0.5 * (self.joint_offsets + self.joint_offsets[..., self.mirror, :] * flip)

    def joints(self) -> torch.Tensor:
        """(..., J, 3) refined rest joints = heuristic joints + offsets (`symmetric_offsets`)."""
        return self.base_joints + self.symmetric_offsets()

    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp()

    def _aligned(self, rest_vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joints (..., J, 3) and temperature (...) with frame axes inserted so
        that their leading dims line up with ``rest_vertices`` (..., V, 3)."""
        joints, tau = self.joints(), self.temperature()
        while joints.ndim < rest_vertices.ndim:
            joints = joints.unsqueeze(-3)
            tau = tau.unsqueeze(-1) if tau.ndim > 0 else tau
        return joints, tau

    def weights(self, rest_vertices: torch.Tensor) -> torch.Tensor:
        """(..., V, B) skinning weights with the refined joints and temperature.

        With batch_shape (N,), pass rest_vertices (N, V, 3) or (N, 1, V, 3)."""
        joints, tau = self._aligned(rest_vertices)
        return skinning_weights(rest_vertices, joints, self.skeleton, tau, self.mode)

    def regulariser(self) -> torch.Tensor:
        """Mean squared joint offset in use (pulls the joints towards the heuristic ones)."""
        return (self.symmetric_offsets() ** 2).mean()

    def pose(
        self,
        rest_vertices: torch.Tensor,
        rotations: torch.Tensor,
        root_rotation: torch.Tensor | None = None,
        root_translation: torch.Tensor | None = None,
        *,
        root_format: str = "matrix",
        rotation_format: str = "euler_xyz",
    ) -> torch.Tensor:
        """``skinning.pose`` with the refined joints and temperature.

        With batch_shape (N,), pass rest_vertices (N, 1, V, 3) and rotations
        (N, T, B, 3): the joints and weights get a frame axis inserted.
        """
        joints, _ = self._aligned(rest_vertices)
        weights = self.weights(rest_vertices)
        return pose(rest_vertices, self.skeleton, rotations, root_rotation, root_translation,
                    weights=weights, joints=joints, mode=self.mode,
                    root_format=root_format, rotation_format=rotation_format)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, joints={tuple(self.joint_offsets.shape)}, symmetric={self.mirror is not None}"
