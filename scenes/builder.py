"""Builds the Mitsuba scene of one object, camera and lights, and owns its parameter keys.

Everything that knows how a scene dictionary is laid out lives here, so that
the renderer bridge, the dataset renderer and the CLI never spell a Mitsuba
key themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ponymitsuba.backend import mitsuba
from ponymitsuba.scenes.camera import Camera

OBJECT_ID = "object"
SENSOR_ID = "sensor"
SUN_ID = "sun"
AMBIENT_ID = "ambient"
# Parameter keys as `mi.traverse(scene)` names them.
KEY_VERTICES = f"{OBJECT_ID}.vertex_positions"
KEY_FACES = f"{OBJECT_ID}.faces"
KEY_SENSOR_TO_WORLD = f"{SENSOR_ID}.to_world"


@dataclass
class Lighting:
    """Directional sun plus uniform ambient sky (SPEC section 5's shading model).

    Attributes:
        direction: unit vector pointing from the surface towards the light.
        diffuse: sun irradiance on a surface facing it (SPEC range [0.5, 1]).
        ambient: radiance of the uniform sky (SPEC range [0, 1]).
    """

    direction: tuple[float, float, float] = (0.3, 0.8, 0.5)
    diffuse: float = 0.7
    ambient: float = 0.3


def make_object_mesh(vertices: np.ndarray, faces: np.ndarray, albedo=(0.6, 0.45, 0.3)):
    """A Mitsuba mesh with smooth vertex normals from arrays (V, 3), (F, 3)."""
    mi = mitsuba()
    import drjit as dr

    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.uint32)
    mesh = mi.Mesh(
        OBJECT_ID,
        vertex_count=vertices.shape[0],
        face_count=faces.shape[0],
        has_vertex_normals=True,
        props=mi.Properties(),
    )
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.Point3f(vertices.T))
    params["faces"] = dr.ravel(mi.Vector3u(faces.T))
    params.update()
    mesh.recompute_vertex_normals()
    mesh.set_bsdf(mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(albedo)}}))
    return mesh


def scene_dict(mesh, camera: Camera, lighting: Lighting, spp: int = 16, integrator: dict | None = None) -> dict:
    """The scene dictionary of `mesh` seen by `camera` under `lighting`."""
    mi = mitsuba()
    direction = np.asarray(lighting.direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    return {
        "type": "scene",
        "integrator": integrator or {"type": "direct"},
        SENSOR_ID: {
            "type": "perspective",
            "fov": camera.fov_deg,
            "fov_axis": "x",
            "near_clip": 0.01,
            "far_clip": 1000.0,
            "to_world": mi.ScalarTransform4f(camera.to_world_mitsuba().tolist()),
            "sampler": {"type": "independent", "sample_count": spp},
            "film": {
                "type": "hdrfilm",
                "width": int(camera.width),
                "height": int(camera.height),
                "pixel_format": "rgba",
                "rfilter": {"type": "box"},
            },
        },
        # Mitsuba's `directional` points along the light's travel, opposite to `direction`.
        SUN_ID: {"type": "directional", "direction": (-direction).tolist(), "irradiance": {"type": "rgb", "value": [lighting.diffuse] * 3}},
        AMBIENT_ID: {"type": "constant", "radiance": {"type": "rgb", "value": [lighting.ambient] * 3}},
        OBJECT_ID: mesh,
    }


def render_preview(vertices, faces, camera: Camera, lighting: Lighting | None = None, spp: int = 16, seed: int = 0, albedo=(0.6, 0.45, 0.3)) -> np.ndarray:
    """Render a linear RGBA image (H, W, 4) of one mesh: a forward-only preview."""
    mi = mitsuba()
    scene = mi.load_dict(scene_dict(make_object_mesh(vertices, faces, albedo), camera, lighting or Lighting(), spp))
    return np.asarray(mi.render(scene, seed=seed, spp=spp), dtype=np.float32)
