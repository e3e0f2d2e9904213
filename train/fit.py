"""`ponymitsuba fit`: test-time optimisation of one clip through the Mitsuba mask losses.

A first version of the per-video fit of issue 5 (mask and inverse-distance-
transform losses with temporal smoothness; shading, light and albedo are
not fitted yet). Per frame it optimises the root pose and the bone
rotations (through the SPEC constraint map), and per clip the rig
refinement (joint offsets, skinning temperature) of the given instance. It
works in crop space: every crop is seen by the SPEC camera (fov 25,
distance 10), as in the public code, and the crop box maps the result back
to the full frame.

Schedule: for each of `hypotheses` initial azimuths (the public code's
quadrants), a short coarse fit of the root pose alone; the best one then
gets the full coarse fit and a fine fit at full resolution.

Writes under --out: poses.json (per frame: root pose, bone rotations, and a
3x4 `projection` from the posed mesh's homogeneous coordinates to
full-frame pixels, u right, v down), meshes/<frame:07d>.ply (the input mesh
posed, with its vertex count and order), overlays/<frame:07d>.png and
metrics.json (mask IoU per frame against the clip's masks).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic


@dataclass
class FitConfig:
    """How to fit one clip.

    Attributes:
        resolution: crop size of the fine stage (pixels).
        coarse_resolution: crop size of the coarse stage.
        hypotheses: initial azimuths tried (evenly spaced over 360 degrees).
        hypothesis_steps: root-only steps per hypothesis.
        coarse_steps / fine_steps: Adam steps of the two stages.
        lr: Adam learning rate.
        mask_weight / dt_weight: SPEC section 5 loss weights (10, 100).
        smooth_weight: temporal smoothness of articulation and root pose.
        articulation_weight: mean(xi^2) regulariser.
        rig_weight: regulariser of the joint offsets.
        refine_rig: optimise joint offsets and skinning temperature.
        frames: first frames of the clip to fit (None = all).
        seed: sample seed.
    """

    resolution: int = 128
    coarse_resolution: int = 64
    hypotheses: int = 4
    hypothesis_steps: int = 25
    coarse_steps: int = 80
    fine_steps: int = 60
    lr: float = 0.03
    mask_weight: float = 10.0
    dt_weight: float = 100.0
    smooth_weight: float = 1.0
    articulation_weight: float = 0.1
    rig_weight: float = 10.0
    refine_rig: bool = True
    frames: int | None = None
    seed: int = 0


def _crop_camera(resolution: int):
    from ponymitsuba.scenes.camera import Camera

    return Camera(width=resolution, height=resolution)


def _targets(sequence, indices, resolution: int):
    """Masks [T, R, R] and distance transforms [T, R, R] of the clip's crops at `resolution`."""
    masks, dts, boxes, sizes = [], [], [], []
    for i in indices:
        frame = sequence.frame(i)
        mask = torch.tensor(frame.mask, dtype=torch.float32)
        dt = torch.tensor(frame.dt, dtype=torch.float32)
        if mask.shape[0] != resolution:
            mask = torch.nn.functional.interpolate(mask[None, None], size=(resolution, resolution), mode="area")[0, 0]
            dt = torch.nn.functional.interpolate(dt[None, None], size=(resolution, resolution), mode="area")[0, 0]
        masks.append(mask)
        dts.append(dt)
        boxes.append(np.asarray(frame.crop_box, dtype=np.float64))
        sizes.append(frame.full_size)
    return torch.stack(masks), torch.stack(dts), boxes, sizes


class _ClipModel(torch.nn.Module):
    def __init__(self, instance, frames: int, refine: bool):
        from ponymitsuba.rig.refine import RigRefinement

        super().__init__()
        self.instance = instance
        self.root_rotation = torch.nn.Parameter(torch.zeros(frames, 3))
        self.root_translation = torch.nn.Parameter(torch.zeros(frames, 3))
        self.articulation = torch.nn.Parameter(torch.zeros(frames, instance.skeleton.num_bones, 3))
        self.rig = RigRefinement(instance.skeleton, mode="public", learn_temperature=refine)
        if not refine:
            self.rig.joint_offsets.requires_grad_(False)

    def rotations(self) -> torch.Tensor:
        from ponymitsuba.rig.rotations import constrain_articulation

        return constrain_articulation(self.articulation)

    def vertices(self, rest: torch.Tensor) -> torch.Tensor:
        return self.rig.pose(rest, self.rotations(), self.root_rotation, self.root_translation, root_format="axis_angle")


def _loss(model, rest, faces, camera_w2c, targets, cfg: FitConfig, resolution: int, articulate: bool):
    from ponymitsuba.render import RenderSettings, render

    masks, dts = targets
    vertices = model.vertices(rest)
    frames = vertices.shape[0]
    image = render(vertices, faces, camera_w2c.expand(frames, 4, 4), settings=RenderSettings(mode="mask", width=resolution, height=resolution))
    predicted = image[..., 3]
    loss_mask = ((predicted - masks) ** 2).mean()
    loss_dt = ((1.0 - predicted) * dts).mean()  # SPEC: (1 - M_pred) * DT(target), DT / image size
    loss = cfg.mask_weight * loss_mask + cfg.dt_weight * loss_dt
    if frames > 1:
        loss = loss + cfg.smooth_weight * ((model.root_rotation[1:] - model.root_rotation[:-1]) ** 2).mean()
        loss = loss + cfg.smooth_weight * ((model.root_translation[1:] - model.root_translation[:-1]) ** 2).mean()
    if articulate:
        rotations = model.rotations()
        if frames > 2:
            velocity = rotations[1:] - rotations[:-1]
            loss = loss + cfg.smooth_weight * ((velocity[1:] - velocity[:-1]) ** 2).mean()
        loss = loss + cfg.articulation_weight * (rotations ** 2).mean() + cfg.rig_weight * model.rig.regulariser()
    if not torch.isfinite(loss):
        raise FloatingPointError("the fitting loss became NaN or Inf")
    return loss, predicted.detach()


def _optimise(model, params, steps, rest, faces, w2c, targets, cfg, resolution, articulate, progress):
    optimiser = torch.optim.Adam(params, lr=cfg.lr)
    loss = None
    for _ in range(steps):
        optimiser.zero_grad()
        loss, _ = _loss(model, rest, faces, w2c, targets, cfg, resolution, articulate)
        loss.backward()
        optimiser.step()
        if progress:
            progress(1)
    return float(loss.detach()) if loss is not None else math.inf


def fit_clip(data: str | Path, mesh: str, out: str | Path, cfg: FitConfig | None = None, show_progress: bool = True) -> dict:
    """Fit the clip in `data` with the instance `mesh` (a path or 'builtin[:SEED]'); returns the metrics."""
    from ponymitsuba.data.clips import ClipDataConfig, load_sequence
    from ponymitsuba.dataset.jobs import progress_bar
    from ponymitsuba.instance import prepare_instance

    cfg = cfg or FitConfig()
    torch.manual_seed(cfg.seed)
    out = Path(out)
    sequence = load_sequence(data, ClipDataConfig(resolution=cfg.resolution))
    indices = list(range(len(sequence)))[: cfg.frames]
    if not indices:
        raise InputError("no frames to fit", data)
    instance = prepare_instance(mesh, skinning="public")
    rest = instance.rest_vertices
    faces = torch.as_tensor(instance.mesh.faces)
    w2c = torch.tensor(_crop_camera(cfg.resolution).world_to_camera, dtype=torch.float32)
    fine = _targets(sequence, indices, cfg.resolution)
    coarse = _targets(sequence, indices, cfg.coarse_resolution)
    total = cfg.hypotheses * cfg.hypothesis_steps + cfg.coarse_steps + cfg.fine_steps
    started = time.perf_counter()
    with progress_bar(total, "fit", disable=not show_progress) as bar:
        best = None
        for h in range(cfg.hypotheses):
            model = _ClipModel(instance, len(indices), cfg.refine_rig)
            with torch.no_grad():
                model.root_rotation[:, 1] = 2.0 * math.pi * h / cfg.hypotheses
            loss = _optimise(model, [model.root_rotation, model.root_translation], cfg.hypothesis_steps, rest, faces, w2c, coarse[:2], cfg, cfg.coarse_resolution, False, bar.update)
            if best is None or loss < best[0]:
                best = (loss, model)
        model = best[1]
        params = [p for p in model.parameters() if p.requires_grad]
        _optimise(model, params, cfg.coarse_steps, rest, faces, w2c, coarse[:2], cfg, cfg.coarse_resolution, True, bar.update)
        _optimise(model, params, cfg.fine_steps, rest, faces, w2c, fine[:2], cfg, cfg.resolution, True, bar.update)
    with torch.no_grad():
        _, predicted = _loss(model, rest, faces, w2c, fine[:2], cfg, cfg.resolution, True)
    return _write_outputs(out, cfg, sequence, indices, instance, model, w2c, fine, predicted, time.perf_counter() - started)


def _write_outputs(out: Path, cfg: FitConfig, sequence, indices, instance, model, w2c, fine, predicted, seconds: float) -> dict:
    from ponymitsuba.io.images import linear_to_srgb8, write_png_u8
    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.metrics import mask_iou
    from ponymitsuba.rig.skinning import pose

    masks, _, boxes, sizes = fine
    camera = _crop_camera(cfg.resolution)
    K_crop = camera.intrinsics
    with torch.no_grad():
        rotations = model.rotations()
        weights_clean = model.rig.weights(instance.rest_vertices)
        weights_input = instance.clean.transfer_to_input(weights_clean)
        rest_input = torch.as_tensor(instance.similarity.apply(instance.input_mesh.vertices), dtype=torch.float32)
        posed_input = pose(rest_input, instance.skeleton, rotations, model.root_rotation, model.root_translation, weights=weights_input, joints=model.rig.joints(), root_format="axis_angle")
    frames = []
    for t, index in enumerate(indices):
        x0, y0, side = boxes[t]
        scale = side / cfg.resolution
        crop_to_full = np.array([[scale, 0.0, x0], [0.0, scale, y0], [0.0, 0.0, 1.0]])
        projection = crop_to_full @ K_crop @ camera.world_to_camera[:3, :]
        frames.append({
            "frame": int(sequence.indices[index]),
            "root_pose": {"axis_angle": model.root_rotation[t].tolist(), "translation": model.root_translation[t].tolist()},
            "bone_rotations_euler_xyz": rotations[t].tolist(),
            "projection": projection.tolist(),
            "crop_box": [float(x0), float(y0), float(side)],
            "full_size": [int(s) for s in sizes[t]],
        })
        save_mesh(out / "meshes" / f"{int(sequence.indices[index]):07d}.ply", TriMesh(posed_input[t].double().numpy(), instance.input_mesh.faces))
        image = sequence.frame(index).image
        overlay = image * 0.6 + 0.4 * np.stack([predicted[t].numpy(), masks[t].numpy(), np.zeros_like(masks[t].numpy())], -1)
        write_png_u8(out / "overlays" / f"{int(sequence.indices[index]):07d}.png", linear_to_srgb8(overlay))
    write_text_atomic(out / "poses.json", json.dumps({"config": asdict(cfg), "mesh": instance.input_mesh.name, "frames": frames}, indent=1))
    ious = [mask_iou(predicted[t].numpy(), masks[t].numpy()) for t in range(len(indices))]
    metrics = {"mask_iou": float(np.mean(ious)), "mask_iou_per_frame": ious, "seconds": seconds, "frames": len(indices)}
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=1))
    return metrics
