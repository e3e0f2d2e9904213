"""Forward-only renders for datasets: colour, mask, depth and normals of one view."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ponymitsuba.render.bridge import Lights, RenderSettings, render
from ponymitsuba.scenes.camera import Camera


@dataclass
class View:
    """One rendered view. rgba: (H, W, 4) premultiplied linear; depth: (H, W)
    camera z (0 = background); normal: (H, W, 3) world-space unit normals."""

    rgba: np.ndarray
    depth: np.ndarray
    normal: np.ndarray


_depth_scenes: dict = {}


def render_view(vertices: np.ndarray, faces: np.ndarray, camera: Camera, lights: Lights, albedo, settings: RenderSettings) -> View:
    """Render world-space `vertices` (V, 3) seen by `camera` (settings' size and fov are taken from it)."""
    from ponymitsuba.backend import mitsuba
    from ponymitsuba.integrators.gbuffer import geometry_buffers
    from ponymitsuba.scenes.training import SceneKey, TrainingScene

    settings = RenderSettings(**{**settings.__dict__, "width": camera.width, "height": camera.height, "fov_deg": camera.fov_deg, "deterministic": True})
    # Move everything into camera space here, in float64 numpy, and hand the
    # bridge an identity camera: the result then does not depend on how torch
    # happens to schedule a float32 matmul in this process (byte-identical reruns).
    rotation, translation = camera.world_to_camera[:3, :3], camera.world_to_camera[:3, 3]
    vertices_cam = (np.asarray(vertices, dtype=np.float64) @ rotation.T + translation).astype(np.float32)
    direction = np.asarray(torch.as_tensor(lights.direction, dtype=torch.float64), dtype=np.float64)
    direction = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    lights_cam = Lights(torch.tensor(direction @ rotation.T, dtype=torch.float32), lights.ambient, lights.diffuse)
    with torch.no_grad():
        rgba = render(torch.from_numpy(vertices_cam)[None], torch.as_tensor(np.asarray(faces)), torch.eye(4), lights_cam, albedo, settings)[0].numpy()

    mitsuba()
    faces_np = np.asarray(faces, dtype=np.int64)
    key = SceneKey("mask", vertices_cam.shape[0], hash(faces_np.tobytes()), camera.width, camera.height, camera.fov_deg, 0)
    scene = _depth_scenes.get(key)
    if scene is None:
        _depth_scenes.clear()  # one geometry scene at a time is enough for datasets
        scene = _depth_scenes[key] = TrainingScene(key, faces_np)
    from ponymitsuba.mesh.types import vertex_normals

    # Host normals: Mitsuba's own accumulation is multi-threaded, not bit-reproducible.
    scene.set_frame(vertices_cam, grad=False, normals=vertex_normals(vertices_cam, faces_np))
    depth, normal, _ = geometry_buffers(scene.scene, camera.width, camera.height, camera.focal_px)
    depth = np.array(depth, dtype=np.float32).reshape(camera.height, camera.width)
    normal_cam = np.array(normal, dtype=np.float32).T.reshape(camera.height, camera.width, 3)
    normal_world = (normal_cam @ rotation).astype(np.float32)  # n_world = R^T n_cam
    return View(rgba=rgba, depth=depth, normal=normal_world)
