"""Per-frame outputs shared by turntables and videos: EXR, sRGB PNG, mask PNG; camera JSON."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ponymitsuba.io.exr import write_exr
from ponymitsuba.io.images import linear_to_srgb8, write_png_u8
from ponymitsuba.render.views import View
from ponymitsuba.scenes.camera import Camera

_OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def straight_alpha(rgba: np.ndarray) -> np.ndarray:
    """Premultiplied -> straight colour (PNG convention), alpha unchanged."""
    alpha = rgba[..., 3:4]
    rgb = np.where(alpha > 1e-6, rgba[..., :3] / np.maximum(alpha, 1e-6), 0.0)
    return np.concatenate([rgb, alpha], axis=-1)


def write_view(view: View, exr_path: Path | None, png_path: Path, mask_path: Path, background=None) -> None:
    """EXR (linear RGBA + Z + N), sRGB PNG (RGBA, or RGB over `background`), 8-bit mask PNG."""
    if exr_path is not None:
        write_exr(exr_path, view.rgba, view.depth, view.normal)
    if background is None:
        write_png_u8(png_path, linear_to_srgb8(straight_alpha(view.rgba)))
    else:
        rgb = view.rgba[..., :3] + (1.0 - view.rgba[..., 3:4]) * np.asarray(background, dtype=np.float32)
        write_png_u8(png_path, linear_to_srgb8(rgb))
    write_png_u8(mask_path, np.round(np.clip(view.rgba[..., 3], 0.0, 1.0) * 255.0).astype(np.uint8))


def camera_record(camera: Camera) -> dict:
    """Intrinsics and extrinsics of a camera in both conventions, for JSON."""
    return {
        "width": camera.width,
        "height": camera.height,
        "fov_x_deg": camera.fov_deg,
        "K": camera.intrinsics.tolist(),
        "world_to_camera_opencv": camera.world_to_camera.tolist(),
    }


def nerfstudio_transforms(cameras: list[Camera], file_paths: list[str]) -> dict:
    """transforms.json in the NeRF / nerfstudio convention (OpenGL camera-to-world)."""
    first = cameras[0]
    return {
        "camera_model": "OPENCV",
        "camera_angle_x": math.radians(first.fov_deg),
        "fl_x": first.focal_px,
        "fl_y": first.focal_px,
        "cx": first.width / 2.0,
        "cy": first.height / 2.0,
        "w": first.width,
        "h": first.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": [
            {"file_path": path, "transform_matrix": (camera.camera_to_world @ _OPENCV_TO_OPENGL).tolist()}
            for camera, path in zip(cameras, file_paths)
        ],
    }


def keypoints_with_visibility(points: np.ndarray, camera: Camera, view: View, thickness: float = 0.25) -> list[list[float]]:
    """[[u, v, visible], ...] for 3D points: visible when inside the frame and, at its pixel
    or one of its 8 neighbours (the point may sit on a silhouette), on the mask and at most
    `thickness` behind the visible surface (joints lie inside the body)."""
    uv = camera.project(points)
    depth = (points @ camera.world_to_camera[:3, :3].T + camera.world_to_camera[:3, 3])[:, 2]
    out = []
    for (u, v), z in zip(uv, depth):
        inside = 0.0 <= u < camera.width and 0.0 <= v < camera.height and z > 0
        visible = False
        if inside:
            px, py = int(u), int(v)
            ys = slice(max(py - 1, 0), py + 2)
            xs = slice(max(px - 1, 0), px + 2)
            surface, alpha = view.depth[ys, xs], view.rgba[ys, xs, 3]
            visible = bool(((alpha > 0.5) & (surface > 0) & (z - surface < thickness)).any())
        out.append([float(u), float(v), 1.0 if visible else 0.0])
    return out
