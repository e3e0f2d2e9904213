"""The physically based option: shadows, environment light, diffuse or principled BSDF, path traced.

Rendered by Mitsuba's own projective integrators (``prb_projective`` or
``direct_projective``), for research on shading losses. Same interface as
`ponymitsuba.scenes.training.TrainingScene` (one mesh in camera space, a
fixed OpenCV-axes sensor), so the bridge's per-frame engine drives it.

Differentiable: vertex positions (projective sampling of visibility,
shadows included) and per-vertex albedo. Not differentiated: the light
parameters, and the alpha channel's silhouette (Mitsuba's silhouette pass
splats colour only; use the mask mode for a mask loss).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ponymitsuba.backend import mitsuba
from ponymitsuba.errors import InputError
from ponymitsuba.scenes.training import camera_space_sensor, empty_mesh, faces_jit, write_frame_params

KEY_VERTICES = "object.vertex_positions"
KEY_ALBEDO = "object.vertex_albedo"
INTEGRATORS = ("prb_projective", "direct_projective")
BSDFS = ("diffuse", "principled")


@dataclass(frozen=True)
class PbrOptions:
    """Physically based rendering settings.

    Attributes:
        integrator: "prb_projective" (path traced, interreflections) or
            "direct_projective" (direct light with shadows).
        max_depth: path length for prb_projective (2 = direct light only).
        bsdf: "diffuse" or "principled" (base colour = the albedo).
        roughness: principled roughness.
        envmap: path of an EXR/HDR environment map (lat-long), or None for a
            uniform sky of radiance `Lights.ambient`.
        envmap_scale: multiplier of the environment map.
        sun: add the directional light of `Lights` (direction, diffuse).
    """

    integrator: str = "prb_projective"
    max_depth: int = 3
    bsdf: str = "diffuse"
    roughness: float = 0.6
    envmap: str | None = None
    envmap_scale: float = 1.0
    sun: bool = True

    def validate(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise InputError(f"pbr integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.bsdf not in BSDFS:
            raise InputError(f"pbr bsdf must be one of {BSDFS}, got {self.bsdf!r}")
        if self.max_depth < 2:
            raise InputError(f"pbr max_depth must be >= 2 (camera -> surface -> light), got {self.max_depth}")
        if self.envmap is not None:
            check_environment_map(self.envmap)


def check_environment_map(path: str | os.PathLike) -> None:
    """Fail with the file's name unless Mitsuba can read it as an image."""
    mi = mitsuba()
    if not os.path.isfile(path):
        raise InputError("environment map not found", path)
    try:
        bitmap = mi.Bitmap(os.fspath(path))
    except Exception as exc:  # Mitsuba raises RuntimeError with its own wording
        raise InputError(f"cannot read the environment map ({' '.join(str(exc).split())[:200]})", path) from exc
    if bitmap.width() < 2 or bitmap.height() < 2:
        raise InputError(f"environment map is {bitmap.width()} x {bitmap.height()} pixels; need at least 2 x 2", path)


def _sun_to_world(direction: np.ndarray):
    """A directional emitter shines along its local +z: point it against `direction` (towards the light)."""
    mi = mitsuba()
    travel = -np.asarray(direction, dtype=np.float64)
    travel /= np.linalg.norm(travel)
    up = np.array([0.0, 1.0, 0.0]) if abs(travel[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0], target=travel.tolist(), up=up.tolist())


class PbrScene:
    """One mesh in camera space under a sun and a sky or environment map."""

    generation: int = 0

    def __init__(self, key, faces: np.ndarray, options: PbrOptions):
        mi = mitsuba()

        options.validate()
        self.options = options
        mesh = empty_mesh("object", faces, key.num_vertices, normals=True, albedo=True)
        self.faces = faces_jit(faces)  # the smooth normals are written with each frame (`write_frame_params`)
        colour = {"type": "mesh_attribute", "name": "vertex_albedo"}
        if options.bsdf == "diffuse":
            bsdf = {"type": "twosided", "material": {"type": "diffuse", "reflectance": colour}}
        else:
            bsdf = {"type": "principled", "base_color": colour, "roughness": options.roughness}
        mesh.set_bsdf(mi.load_dict(bsdf))
        scene = {
            "type": "scene",
            # hide_emitters: a black background and coverage in alpha, as in the other modes.
            "integrator": {"type": options.integrator, "sppi": 0, "hide_emitters": True, **({"max_depth": options.max_depth} if options.integrator == "prb_projective" else {})},
            "sensor": camera_space_sensor(key.width, key.height, key.fov_deg),
            "object": mesh,
        }
        if options.envmap is not None:
            scene["sky"] = {"type": "envmap", "filename": os.fspath(options.envmap), "scale": options.envmap_scale}
        else:
            scene["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
        if options.sun:
            scene["sun"] = {"type": "directional", "direction": [0.0, -1.0, 0.0], "irradiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
        self.scene = mi.load_dict(scene)
        self.integrator = self.scene.integrator()
        self.integrator.sample_border_warning = False
        self.params = mi.traverse(self.scene)
        keep = [KEY_VERTICES, KEY_ALBEDO, "object.vertex_normals"]
        if options.sun:
            keep += ["sun.to_world", "sun.irradiance.value"]
        if options.envmap is None:
            keep += ["sky.radiance.value"]
        self.params.keep(keep)

    def set_frame(self, vertices: np.ndarray, light=None, albedo: np.ndarray | None = None, grad: bool = True, normals: np.ndarray | None = None) -> dict:
        mi = mitsuba()
        written = {KEY_VERTICES: mi.Float(np.ascontiguousarray(vertices, dtype=np.float32).ravel())}
        if albedo is not None:
            written[KEY_ALBEDO] = mi.Float(np.ascontiguousarray(albedo, dtype=np.float32).ravel())
        write_frame_params(self.params, written, grad, normals, self.faces)
        if light is not None:
            direction, ambient, diffuse = light
            if self.options.sun:
                self.params["sun.to_world"] = _sun_to_world(direction)
                self.params["sun.irradiance.value"] = mi.Color3f(float(diffuse))
            if self.options.envmap is None:
                self.params["sky.radiance.value"] = mi.Color3f(float(ambient))
        self.params.update()
        self.generation += 1
        return {key: self.params[key] for key in written}

    def render(self, seed, spp: int) -> np.ndarray:
        image = np.array(self.integrator.render(self.scene, seed=seed, spp=spp), dtype=np.float32)
        # Mitsuba's direct_projective reports every pixel as valid: take the
        # alpha channel from a coverage pass instead, for all integrators alike.
        image[..., 3] = self._coverage(seed, spp)
        return image

    def _coverage(self, seed, spp: int) -> np.ndarray:
        mi = mitsuba()
        import drjit as dr

        from ponymitsuba.integrators.batched import Pinhole, camera_rays

        film = self.scene.sensors()[0].film()
        width, height = (int(c) for c in film.crop_size())
        fov_x = float(mi.traverse(self.scene.sensors()[0])["x_fov"][0])
        camera = Pinhole(width, height, 0.5 * width / np.tan(np.radians(fov_x) / 2.0))
        with dr.suspend_grad():
            ray, _, _ = camera_rays(camera, 1, spp, seed, mi.Point3f(0.0))
            hit = self.scene.ray_intersect(ray, ray_flags=mi.RayFlags.Minimal, coherent=True).is_valid()
            coverage = dr.block_sum(dr.select(hit, 1.0 / spp, 0.0), spp)  # a pixel's samples are contiguous
            return np.array(coverage, dtype=np.float32).reshape(height, width)

    def backward(self, grad_image: np.ndarray, seed, spp: int) -> None:
        mi = mitsuba()
        grad = mi.TensorXf(np.ascontiguousarray(grad_image, dtype=np.float32))
        self.integrator.render_backward(self.scene, self.params, grad, seed=seed, spp=spp)
