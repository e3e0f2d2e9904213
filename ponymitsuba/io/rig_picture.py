"""A picture of a skeleton over its mesh: Mitsuba renders the mesh, PIL draws the bones."""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw

from ponymitsuba.io.atomic import atomic_path
from ponymitsuba.io.images import linear_to_srgb8
from ponymitsuba.mesh.types import TriMesh
from ponymitsuba.rig.skeleton import Skeleton

_SPINE, _LEFT, _RIGHT = (255, 220, 40), (60, 200, 255), (255, 90, 90)


def draw_rig(mesh: TriMesh, skeleton: Skeleton, path: str | os.PathLike, size: int = 384, spp: int = 16) -> None:
    """Side and front views side by side, bones as lines, joints as dots."""
    from ponymitsuba.scenes.builder import Lighting, render_preview
    from ponymitsuba.scenes.camera import Camera

    panels = []
    joints = skeleton.joints.numpy()
    for azimuth in (90.0, 0.0):  # looking at the animal's left side, then head-on
        camera = Camera.orbit(azimuth, 10.0, distance=6.5, width=size, height=size)  # closer than the SPEC camera: a figure, not a training view
        rgba = render_preview(mesh.vertices, mesh.faces, camera, Lighting(ambient=0.5, diffuse=0.5), spp=spp)
        background = np.array([0.9, 0.9, 0.92])
        rgb = rgba[..., :3] + (1.0 - rgba[..., 3:4]) * background
        picture = Image.fromarray(linear_to_srgb8(rgb))
        draw = ImageDraw.Draw(picture)
        uv = camera.project(joints)
        for b, (first, second) in enumerate(skeleton.bones):
            name = skeleton.names[b]
            colour = _SPINE if name.startswith("spine") else (_LEFT if "left" in name else _RIGHT)
            draw.line([tuple(uv[first]), tuple(uv[second])], fill=colour, width=3)
        for u, v in uv:
            draw.ellipse([u - 3, v - 3, u + 3, v + 3], fill=(20, 20, 20))
        panels.append(picture)
    sheet = Image.new("RGB", (size * len(panels), size))
    for i, panel in enumerate(panels):
        sheet.paste(panel, (i * size, 0))
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG")
