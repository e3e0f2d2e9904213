"""Renderer-free silhouette refinement of the per-frame model's chosen hypothesis (ours, beyond the public code).

The network's root pose and bone angles land near the animal in the frame
but not on it: at 128 px a 13 degree error of the root rotation (the quick
preset's median after 1,100 steps) moves the thin legs off their
silhouettes. Starting from the chosen hypothesis of each frame, a few Adam
steps on a per-frame correction of the root (axis-angle and translation)
and, optionally, of every bone angle and of the clip's proportions (a scale
per object axis) minimise `losses.silhouette_chamfer`
between the projected mesh vertices and the frame's mask:

    mean_p DT_exterior(point_p) + mean_m min_p |target_m - point_p| / R

(vertices off the mask, mask pixels no vertex covers). The mask is an input
of the model wherever this runs (the quick preset's encoder takes it, and
the crops are cut from it), so this is part of the model's prediction, not a
fit to held-back ground truth; `Stage1Task.evaluate` reports the IoU with
and without it. No Mitsuba and no network weights are involved: each frame is
refined independently, in a few milliseconds a step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ponymitsuba import losses as L
from ponymitsuba.errors import InputError

__all__ = ["SilhouetteRefineConfig", "refine_chosen_hypothesis"]


@dataclass
class SilhouetteRefineConfig:
    """Per-frame refinement of the chosen hypothesis by the silhouette chamfer (0 steps: off)."""

    steps: int = 0
    """Adam steps per frame (0: the network's prediction as it is)."""

    lr: float = 0.02
    """Adam step size of the root correction (radians, world units) and the bone angles (radians)."""

    points: int = 800
    """Mesh vertices (evenly sub-sampled) projected per frame; more points cover the thin legs better."""

    targets: int = 512
    """Mask pixels sampled per frame (with replacement, from `seed`)."""

    articulation: bool = True
    """Refine the bone angles too (kept inside the constraint map's limits); False: the root pose only."""

    scale: bool = False
    """Refine a scale of the rest shape along each object axis, one per clip (proportions the deformation missed:
    body length, leg length, width), within exp(+-max_log_scale)."""

    max_log_scale: float = 0.3
    """Bound of each refined log-scale."""

    seed: int = 0
    """Seed of the sampled mask pixels (a refinement is a deterministic function of its inputs)."""

    def validate(self) -> None:
        if self.steps < 0 or self.points < 1 or self.targets < 1 or not self.lr > 0 or not self.max_log_scale >= 0:
            raise InputError(f"refine: steps must be >= 0, points and targets >= 1, lr > 0 and max_log_scale >= 0, got {self}")


def refine_chosen_hypothesis(model, out: dict, chosen: torch.Tensor, masks: torch.Tensor, exterior_dt: torch.Tensor,
                             cfg: SilhouetteRefineConfig, frames_per_clip: int | None = None) -> dict[str, torch.Tensor]:
    """The chosen hypothesis of every frame, refined against its mask.

    model: a `PerFrameModel` (its skeleton, skinning and camera); out: its forward's output (F frames, H
    hypotheses); chosen [F] the hypothesis of each frame; masks [F, R, R] (foreground > 0.5) and exterior_dt
    [F, R, R] (the masks' exterior DT / R, `ClipDataset`'s "dts"); frames_per_clip: K, for the per-clip scale
    (None: all F frames are one clip).
    -> {"rotation" [F, 1, 3, 3], "translation" [F, 1, 3], "angles" [F, 1, B, 3], "bone_transforms" [F, 1, B, 3, 4],
    "rest_vertices" [F, V, 3], "rest_joints" [F, J, 3], "scale" [F, 3]} (detached), for
    `model.posed_vertices(result, zeros [F, 1])`.
    Frames with an empty mask keep the network's pose.
    """
    from ponymitsuba.model.articulation import project_to_pixels
    from ponymitsuba.model.per_frame import select_hypothesis
    from ponymitsuba.rig.rotations import axis_angle_to_matrix, constrain_articulation
    from ponymitsuba.rig.skinning import forward_kinematics

    cfg.validate()
    frames = chosen.shape[0]
    resolution = masks.shape[-1]
    if masks.shape != (frames, resolution, resolution) or exterior_dt.shape != masks.shape:
        raise InputError(f"refine: masks and exterior_dt must be [{frames}, R, R], got {tuple(masks.shape)} and {tuple(exterior_dt.shape)}")
    frames_per_clip = frames if frames_per_clip is None else int(frames_per_clip)
    if frames_per_clip < 1 or frames % frames_per_clip:
        raise InputError(f"refine: {frames} frames are not whole clips of {frames_per_clip}")
    clip_of_frame = torch.arange(frames) // frames_per_clip

    rotation0, translation0, angles0 = (select_hypothesis(out[key].detach(), chosen) for key in ("rotation", "translation", "angles"))  # [F, 3, 3], [F, 3], [F, B, 3]
    rest0, joints0 = out["rest_vertices"].detach(), out["rest_joints"].detach()  # [F, V, 3], [F, J, 3]
    limits = constrain_articulation(torch.full(angles0.shape[1:], 1e4, dtype=angles0.dtype), max_angle_deg=model.articulation.max_angle_deg)
    count = rest0.shape[1]
    vertex_index = torch.arange(0, count, max(1, count // cfg.points))

    foreground = masks.flatten(1) > 0.5  # [F, R R]
    has_mask = foreground.any(1)
    generator = torch.Generator().manual_seed(int(cfg.seed))
    weights = torch.where(has_mask[:, None], foreground.float(), torch.ones_like(foreground, dtype=torch.float32))
    picks = torch.multinomial(weights, cfg.targets, replacement=True, generator=generator)  # [F, M]
    target_uv = torch.stack([picks % resolution, picks // resolution], -1).to(rest0.dtype) + 0.5

    d_rotation = torch.zeros(frames, 3, requires_grad=True)
    d_translation = torch.zeros(frames, 3, requires_grad=True)
    angles = angles0.clone().requires_grad_(cfg.articulation)
    log_scale = torch.zeros(frames // frames_per_clip, 3, requires_grad=cfg.scale)
    optimiser = torch.optim.Adam([d_rotation, d_translation] + ([angles] if cfg.articulation else []) + ([log_scale] if cfg.scale else []), lr=cfg.lr)

    def pose(vertex_subset):
        rotation = axis_angle_to_matrix(d_rotation) @ rotation0
        translation = translation0 + d_translation
        scale = log_scale.exp()[clip_of_frame]  # [F, 3]
        rest, joints = rest0 * scale[:, None], joints0 * scale[:, None]
        transforms = forward_kinematics(joints[:, None], model.skeleton, angles[:, None])[..., :3, :]  # [F, 1, B, 3, 4]
        posed = {"bone_transforms": transforms, "rotation": rotation[:, None], "translation": translation[:, None],
                 "rest_vertices": rest, "rest_joints": joints, "angles": angles[:, None], "scale": scale}
        return posed, (None if vertex_subset is None else model.posed_vertices(posed, None, vertex_subset)[:, 0])

    with torch.enable_grad():
        for _ in range(cfg.steps):
            _, points = pose(vertex_index)
            points_uv = project_to_pixels(model._to_camera(points), model.focal_px, resolution, resolution)  # [F, P, 2]
            per_frame = L.silhouette_chamfer(points_uv[:, None], target_uv, exterior_dt, resolution)[:, 0]  # [F]
            optimiser.zero_grad()
            (per_frame * has_mask).sum().backward()
            optimiser.step()
            with torch.no_grad():
                angles.copy_(torch.maximum(torch.minimum(angles, limits), -limits))
                log_scale.clamp_(-cfg.max_log_scale, cfg.max_log_scale)
    with torch.no_grad():
        keep = ~has_mask
        d_rotation[keep], d_translation[keep] = 0.0, 0.0
        angles[keep] = angles0[keep]
        posed, _ = pose(None)
    return {key: value.detach() for key, value in posed.items()}
