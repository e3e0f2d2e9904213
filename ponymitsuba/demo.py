"""The main job on the built-in default, until the full Ponymation demo exists:
build the procedural animal, rig it, pose it mid-stride and render one frame
with the differentiable Mitsuba renderer."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.instance import builtin_instance, write_rig
from ponymitsuba.io.images import write_png_srgb
from ponymitsuba.mesh.io import save_mesh
from ponymitsuba.mesh.types import TriMesh

# Bones in the public order (see ponymitsuba.rig.skeleton): legs 8-19, each leg
# foot bone first; spine 0-3 towards the head.
_STRIDE = {
    "leg_front_left_1": 0.45, "leg_front_left_2": -0.3, "leg_front_left_3": 0.25,
    "leg_back_right_1": 0.45, "leg_back_right_2": 0.35, "leg_back_right_3": -0.2,
    "leg_front_right_1": -0.35, "leg_back_left_1": -0.35,
    "spine_front_1": -0.1, "spine_front_2": -0.15,
}


def stride_pose(skeleton) -> torch.Tensor:
    """[20, 3] Euler angles of a mid-stride pose (flexion about the bones' local x)."""
    rotations = torch.zeros(skeleton.num_bones, 3)
    for name, angle in _STRIDE.items():
        rotations[skeleton.bone_index(name), 0] = angle
    return rotations


def run_demo(out_dir: str | os.PathLike = "out", seed: int = 0, resolution: int = 256, spp: int = 64) -> list[Path]:
    from ponymitsuba.render import Lights, RenderSettings, render
    from ponymitsuba.scenes.camera import Camera

    out = Path(out_dir)
    started = time.perf_counter()
    # The public code's skinning: the supp's tau_s = 0.5 on squared distances is
    # so soft in the unit frame that a leg's rotation bends the whole body.
    instance = builtin_instance(seed, skinning="public")
    paths = write_rig(instance, out / "rig")
    rotations = stride_pose(instance.skeleton)
    # Root pose: turn the animal 60 degrees about y so the camera sees it three-quarter on.
    root = torch.tensor([[0.0, math.radians(60.0), 0.0]])
    posed = instance.pose(rotations[None], root, torch.zeros(1, 3))[0].detach()
    posed_path = out / "posed.ply"
    save_mesh(posed_path, TriMesh(posed.double().numpy(), instance.mesh.faces, "posed"))
    camera = Camera.orbit(0.0, 15.0, width=resolution, height=resolution)
    image = render(
        posed[None],
        torch.as_tensor(instance.mesh.faces),
        torch.tensor(camera.world_to_camera, dtype=torch.float32),
        Lights(torch.tensor([0.4, 0.8, 0.6]), torch.tensor(0.35), torch.tensor(0.75)),
        torch.tensor([0.55, 0.38, 0.24]),
        RenderSettings(width=resolution, height=resolution, mode="shading", spp=spp, seed=seed),
    )[0].numpy()
    background = np.array([0.82, 0.86, 0.9])
    composite = image[..., :3] + (1.0 - image[..., 3:4]) * background
    frame_path = out / "frame.png"
    write_png_srgb(frame_path, composite)
    mask_path = out / "mask.png"
    write_png_srgb(mask_path, np.repeat(image[..., 3:4], 3, axis=-1))
    print(f"demo: built, rigged, posed and rendered the built-in animal (seed {seed}, {instance.mesh.num_faces} faces) in {time.perf_counter() - started:.1f} s")
    return paths + [posed_path, frame_path, mask_path]
