"""Oracle rig fit: pose a rest mesh onto target meshes with known vertex correspondence.

A diagnostic of the articulation model (how well can 20 bones + a root pose
explain real motion), not part of training. 3D least squares with Adam over

* per-frame root pose: rotation (axis-angle) and translation,
* per-frame bone rotations: Euler XYZ angles, free (``constrained=False``) or
  through the public constraint map (``constrained=True``: raw values, so every
  angle stays within 60 degrees and leg side / twist within 18 degrees),
* optionally (``refine=True``) the rig: joint offsets (regularised towards the
  heuristic joints) and the skinning temperature (``RigRefinement``).

Schedule: ``root_steps`` steps of the root pose alone, then everything, with a
cosine learning-rate decay to 5 %.

Reported error: RMS over all frames and vertices of the Euclidean vertex error,
divided by the mesh size = the longest side of the rest mesh's bounding box.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ponymitsuba.rig.refine import RigRefinement
from ponymitsuba.rig.rotations import axis_angle_to_matrix, constrain_articulation
from ponymitsuba.rig.skeleton import Skeleton
from ponymitsuba.rig.skinning import pose


@dataclass
class FitResult:
    """Outcome of ``fit_poses_3d``; tensors are detached, float64 on the CPU.

    Attributes:
        rms: RMS vertex error / mesh size (all frames, all vertices).
        rms_per_frame: (T,) the same per frame.
        max_error: largest vertex error / mesh size.
        mesh_size: longest side of the rest mesh's bounding box.
        rotations: (T, B, 3) Euler XYZ angles (after the constraint map when constrained).
        root_rotation: (T, 3) axis-angle; root_translation: (T, 3).
        joints: (J, 3) rest joints used (refined or heuristic).
        temperature: skinning temperature used.
        posed: (T, V, 3) fitted vertices.
        seconds: wall time of the optimisation.
        history: loss every 50 steps.
    """

    rms: float
    rms_per_frame: np.ndarray
    max_error: float
    mesh_size: float
    rotations: torch.Tensor
    root_rotation: torch.Tensor
    root_translation: torch.Tensor
    joints: torch.Tensor
    temperature: float
    posed: torch.Tensor
    seconds: float
    mode: str
    refine: bool
    constrained: bool
    history: list[float] = field(default_factory=list)


def mesh_size(vertices) -> float:
    """Longest side of the axis-aligned bounding box."""
    v = torch.as_tensor(vertices, dtype=torch.float64).reshape(-1, 3)
    return float((v.max(0).values - v.min(0).values).max())


def fit_poses_3d(
    rest_vertices,
    target_vertices,
    skeleton: Skeleton,
    refine: bool = False,
    mode: str = "supp",
    steps: int = 1500,
    lr: float = 0.02,
    *,
    constrained: bool = False,
    temperature: float | None = None,
    learn_temperature: bool = True,
    reg_weight: float = 0.1,
    root_steps: int = 100,
    vertex_subsample: int | None = None,
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
) -> FitResult:
    """Fit per-frame root poses and bone rotations (and optionally the rig) to targets.

    Args:
        rest_vertices: (V, 3) rest mesh (SPEC frame).
        target_vertices: (T, V, 3) targets in the same frame, same vertex order.
        skeleton: heuristic skeleton of the rest mesh.
        refine: also optimise joint offsets and the skinning temperature.
        mode: skinning weights, 'supp' (squared distance, tau 0.5; the SPEC default) or
            'public' (distance, tau 0.05; fits the horse gallop better with fixed joints).
        steps, lr: Adam steps after the root-only warm-up and the base learning rate
            (angles, axis-angle, joint offsets in mesh units, log temperature).
        constrained: optimise raw values through ``constrain_articulation``.
        temperature: initial / fixed temperature (None: the mode's default).
        learn_temperature: with ``refine``, whether the temperature is learnt.
        reg_weight: weight of the mean squared joint offset (mesh units^2).
        root_steps: root-only warm-up steps.
        vertex_subsample: if given, each step uses that many random vertices
            (the reported error always uses all of them).
    """
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    rest = torch.as_tensor(rest_vertices, dtype=dtype).reshape(-1, 3)
    target = torch.as_tensor(target_vertices, dtype=dtype)
    if target.ndim == 2:
        target = target[None]
    if target.shape[-2:] != rest.shape:
        raise ValueError(f"targets {tuple(target.shape)} do not match the rest mesh {tuple(rest.shape)}")
    n_frames, n_verts = target.shape[0], rest.shape[0]
    size = mesh_size(rest)

    rig = RigRefinement(skeleton, mode=mode, temperature=temperature,
                        learn_temperature=refine and learn_temperature, dtype=dtype)
    if not refine:
        rig.joint_offsets.requires_grad_(False)
    root_aa = torch.zeros(n_frames, 3, dtype=dtype, requires_grad=True)
    root_t = (target.mean(1) - rest.mean(0)).clone().requires_grad_(True)
    arti = torch.zeros(n_frames, skeleton.num_bones, 3, dtype=dtype, requires_grad=True)
    # raw values move angles ~0.1 * 60 deg per unit: scale their step size to match
    arti_lr = lr / (0.1 * math.pi / 3.0) if constrained else lr

    def angles() -> torch.Tensor:
        return constrain_articulation(arti) if constrained else arti

    fixed_weights = None
    if not refine:
        with torch.no_grad():
            fixed_weights = rig.weights(rest)
            fixed_joints = rig.joints()

    def posed(idx: torch.Tensor | None) -> torch.Tensor:
        r = rest if idx is None else rest[idx]
        if fixed_weights is None:
            return rig.pose(r, angles(), axis_angle_to_matrix(root_aa), root_t)
        w = fixed_weights if idx is None else fixed_weights[idx]
        return pose(r, skeleton, angles(), axis_angle_to_matrix(root_aa), root_t, weights=w, joints=fixed_joints)

    def loss_fn(idx):
        tgt = target if idx is None else target[:, idx]
        err = ((posed(idx) - tgt) ** 2).sum(-1).mean()
        if refine:
            err = err + reg_weight * rig.regulariser()
        return err

    history: list[float] = []
    # 1. root pose alone
    opt = torch.optim.Adam([root_aa, root_t], lr=lr)
    for _ in range(root_steps):
        opt.zero_grad()
        idx = None if vertex_subsample is None else torch.randperm(n_verts, generator=gen)[:vertex_subsample]
        loss = loss_fn(idx)
        loss.backward()
        opt.step()
    # 2. everything
    groups = [{"params": [root_aa, root_t], "lr": lr}, {"params": [arti], "lr": arti_lr}]
    if refine:
        groups.append({"params": [rig.joint_offsets], "lr": lr * 0.5})
        if learn_temperature:
            groups.append({"params": [rig.log_temperature], "lr": lr * 2.0})
    opt = torch.optim.Adam(groups)
    base = [g["lr"] for g in opt.param_groups]
    for step in range(steps):
        f = 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * step / max(steps, 1)))
        for g, b in zip(opt.param_groups, base):
            g["lr"] = b * f
        opt.zero_grad()
        idx = None if vertex_subsample is None else torch.randperm(n_verts, generator=gen)[:vertex_subsample]
        loss = loss_fn(idx)
        loss.backward()
        opt.step()
        if step % 50 == 0:
            history.append(float(loss.detach()))
    seconds = time.perf_counter() - t0

    with torch.no_grad():
        out = posed(None)
        err = (out - target).double().norm(dim=-1)  # (T, V)
        rms = float(err.pow(2).mean().sqrt()) / size
        per_frame = (err.pow(2).mean(1).sqrt() / size).numpy()
        return FitResult(
            rms=rms, rms_per_frame=per_frame, max_error=float(err.max()) / size, mesh_size=size,
            rotations=angles().detach().double(), root_rotation=root_aa.detach().double(),
            root_translation=root_t.detach().double(), joints=rig.joints().detach().double(),
            temperature=float(rig.temperature()), posed=out.detach().double(), seconds=seconds,
            mode=mode, refine=refine, constrained=constrained, history=history,
        )


__all__ = ["FitResult", "fit_poses_3d", "mesh_size"]
