"""What `fit` writes under --out: poses.json, meshes/, overlays/ and overlays.mp4, metrics.json
(the package docstring)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic
from ponymitsuba.train.fit.context import FitContext
from ponymitsuba.train.fit.model import ClipModel


def full_frame_overlay(frame, rendered: np.ndarray, resolution: int) -> np.ndarray:
    """The frame (full size, linear) with the crop-space render [R, R, 4] composited where it lies,
    and the target mask's outline; sRGB uint8 [H, W, 3] (the crop alone when only a crop is on disk)."""
    from PIL import Image
    from scipy import ndimage

    from ponymitsuba.io.images import linear_to_srgb8, srgb8_to_linear

    full = np.asarray(Image.open(frame.path).convert("RGB"))
    if (full.shape[1], full.shape[0]) != tuple(frame.full_size):
        # The rgb file is a crop of a frame we do not have (the public code's layout): picture the crop.
        alpha = np.clip(rendered[..., 3:4], 0.0, 1.0)
        return linear_to_srgb8(np.clip(frame.image * (1.0 - 0.85 * alpha) + 0.85 * rendered[..., :3], 0.0, 1.0))
    x0, y0, side = (float(v) for v in frame.crop_box)
    width, height = full.shape[1], full.shape[0]
    # Resample the crop render into the frame: full-frame pixel (x, y) sees crop point ((x - x0) R / side, ...).
    ys, xs = np.mgrid[0:height, 0:width]
    u = (xs + 0.5 - x0) * resolution / side - 0.5
    v = (ys + 0.5 - y0) * resolution / side - 0.5
    channels = [ndimage.map_coordinates(rendered[..., c], [v, u], order=1, mode="constant", cval=0.0) for c in range(4)]
    colour, alpha = np.stack(channels[:3], -1), np.clip(channels[3], 0.0, 1.0)[..., None]
    linear = srgb8_to_linear(full) * (1.0 - 0.85 * alpha) + 0.85 * colour  # premultiplied render
    out = linear_to_srgb8(np.clip(linear, 0.0, 1.0))
    if frame.mask_path is not None:
        mask = np.asarray(Image.open(frame.mask_path).convert("L").resize((width, height), Image.Resampling.NEAREST)) >= 128
        outline = mask & ~ndimage.binary_erosion(mask, iterations=2)
        out[outline] = (40, 230, 40)
    return out


def write_outputs(out: Path, data, ctx: FitContext, sequence, indices, frames, model: ClipModel, image: torch.Tensor, seconds: float, log: dict) -> dict:
    """Write the fit of `model` (its render at the fine size: `image` [T, R, R, 4]) under `out`; returns the metrics."""
    from ponymitsuba.io.images import write_png_u8
    from ponymitsuba.io.video import write_mp4
    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.metrics import mask_iou
    from ponymitsuba.scenes.camera import Camera

    cfg, instance, fov = ctx.cfg, ctx.instance, ctx.fov
    camera = Camera(width=cfg.resolution, height=cfg.resolution, fov_deg=fov)
    K_crop = camera.intrinsics
    with torch.no_grad():
        rotations = model.rotations()
        weights_input = instance.clean.transfer_to_input(model.weights(instance.rest_vertices))
        rest_input = torch.as_tensor(instance.similarity.apply(instance.input_mesh.vertices), dtype=torch.float32)
        bend_input = None if model.tail_bend is None else instance.clean.transfer_to_input(model.tail_bend.weight[:, None])[:, 0]
        posed_input = model.vertices(rest_input, weights=weights_input, rotations=rotations, bend_weight=bend_input)
        bends = model.tail_bend_angles()
    records, pictures = [], []
    for t, index in enumerate(indices):
        number = int(sequence.indices[index])
        x0, y0, side = frames[t].crop_box
        scale = side / cfg.resolution
        crop_to_full = np.array([[scale, 0.0, x0], [0.0, scale, y0], [0.0, 0.0, 1.0]])
        projection = crop_to_full @ K_crop @ camera.world_to_camera[:3, :]
        records.append({
            "frame": number,
            "root_pose": {"axis_angle": model.root_rotation[t].tolist(), "translation": model.root_translation[t].tolist()},
            "bone_rotations_euler_xyz": rotations[t].tolist(),
            **({} if bends is None else {"tail_bend_deg": torch.rad2deg(bends[t]).tolist()}),  # the strand's (flexion, side)
            "projection": projection.tolist(),
            "crop_box": [float(x0), float(y0), float(side)],
            "full_size": [int(s) for s in frames[t].full_size],
        })
        save_mesh(out / "meshes" / f"{number:07d}.ply", TriMesh(posed_input[t].double().numpy(), instance.input_mesh.faces))
        picture = full_frame_overlay(frames[t], image[t].numpy(), cfg.resolution)
        write_png_u8(out / "overlays" / f"{number:07d}.png", picture)
        pictures.append(picture)
    with torch.no_grad():
        lights, temperature, albedo, scale = model.lights(), float(model.rig.temperature()), model.albedo().tolist(), model.log_scale.exp().tolist()
        joints = (model.rig.joints() * model.log_scale.exp()).tolist()
    clip = {
        "crop_fov_deg": fov,
        "light": {"direction": (lights.direction / lights.direction.norm()).tolist(), "ambient": float(lights.ambient), "diffuse": float(lights.diffuse)},
        "albedo": albedo,
        "scale": scale,
        "skinning_temperature": temperature,
        "rest_joints": joints,  # the fitted rig's joints (rest units, after refinement and the tail-pivot search)
    }
    if model.roughness_raw is not None:  # shading "pbr" with the principled BSDF
        clip["roughness"] = float(torch.sigmoid(model.roughness_raw.detach()))
    write_text_atomic(out / "poses.json", json.dumps({"config": asdict(cfg), "mesh": instance.input_mesh.name, "clip": clip, "frames": records}, indent=1))
    write_mp4(out / "overlays.mp4", pictures, fps=cfg.video_fps)
    ious = [mask_iou(image[t, ..., 3].numpy(), ctx.fine.masks[t].numpy()) for t in range(len(indices))]
    metrics = {"mask_iou": float(np.mean(ious)), "mask_iou_per_frame": ious, "seconds": seconds, "frames": len(indices), "search": log}
    if (Path(data) / "ground_truth.json").exists():
        from ponymitsuba.fit_score import score_fit

        try:
            metrics["from_files"] = score_fit(out, data)
        except InputError as err:  # e.g. ground truth of another mesh: its landmarks index other vertices
            metrics["from_files"] = {"not_scored": str(err)}
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=1))
    return metrics
