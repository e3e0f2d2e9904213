"""Geometry buffers: depth and normals by one ray per pixel centre.

For dataset renders (EXR depth and normal channels). Rays leave the
pinhole at `origin` (a `BatchScene` frame's offset; zero for a camera-space
scene) through pixel centres, OpenCV axes, so depth is the camera-space z
of the first hit.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


def geometry_buffers(scene: mi.Scene, width: int, height: int, focal: float, origin=(0.0, 0.0, 0.0)):
    """(depth (H*W,), normal (H*W, 3) in the scene's axes, hit (H*W,)) as drjit arrays; 0 where nothing is hit."""
    with dr.suspend_grad():
        index = dr.arange(mi.UInt32, width * height)
        u = mi.Float(index % width) + 0.5
        v = mi.Float(index // width) + 0.5
        direction = dr.normalize(mi.Vector3f((u - 0.5 * width) / focal, (v - 0.5 * height) / focal, 1.0))
        ray = mi.Ray3f(mi.Point3f(*origin), direction)
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        hit = si.is_valid()
        depth = dr.select(hit, si.t * direction.z, 0.0)
        normal = dr.select(hit, si.sh_frame.n, mi.Normal3f(0.0))
        return depth, normal, hit
