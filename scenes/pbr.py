"""The physically based option: shadows, environment light, diffuse or principled BSDF, path traced.

Rendered by Mitsuba's own projective integrators (``prb_projective`` or
``direct_projective``, with the one-line change of
`ponymitsuba.integrators.pbr_projective` that lets the sun's direction carry
a gradient), for research on shading losses. Same interface as
`ponymitsuba.scenes.training.TrainingScene` (one mesh in camera space, a
fixed OpenCV-axes sensor), so the bridge's per-frame engine drives it.

Differentiable, per frame (the `KEY_*` parameters `set_frame` writes): vertex
positions (projective sampling of the primary visibility; shadow edges are
not differentiated while ``sppi`` is 0), per-vertex albedo, the sun's
direction and irradiance, the sky's radiance or the environment map's texels
(``sky.data``), and the principled BSDF's roughness, metallic and specular.
The environment map is anchored in the world (world +y up): its ``to_world``
is the frame's camera rotation, not differentiated. Not differentiated: the
alpha channel's silhouette (Mitsuba's silhouette pass splats colour only; use
the mask mode for a mask loss).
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
# Per-frame light and material parameters `PbrScene.set_frame` takes (numpy, one frame):
KEY_SUN_DIRECTION = "sun.direction"  # (3,) camera space, towards the sun; written as "sun.to_world"
KEY_SUN_IRRADIANCE = "sun.irradiance.value"  # (3,) RGB
KEY_SKY_RADIANCE = "sky.radiance.value"  # (3,) RGB, the uniform sky
KEY_ENV_DATA = "sky.data"  # (H, W + 2, 3) environment map texels, Mitsuba's layout (columns W-1, 0..W-1, 0)
KEY_ENV_TO_WORLD = "sky.to_world"  # (3, 3) the camera rotation (world to camera); not differentiated
KEY_ROUGHNESS = "object.bsdf.roughness.value"  # (1,) principled only
KEY_METALLIC = "object.bsdf.metallic.value"  # (1,) principled only
KEY_SPECULAR = "object.bsdf.specular"  # (1,) principled only
PRINCIPLED_KEYS = (KEY_ROUGHNESS, KEY_METALLIC, KEY_SPECULAR)
INTEGRATORS = ("prb_projective", "direct_projective")
BSDFS = ("diffuse", "principled")


@dataclass(frozen=True)
class PbrOptions:
    """Physically based rendering settings."""

    integrator: str = "prb_projective"
    """"prb_projective" (path traced, interreflections) or "direct_projective" (direct light with shadows)."""
    max_depth: int = 3
    """Path length for prb_projective (2 = direct light only)."""
    bsdf: str = "diffuse"
    """"diffuse" or "principled" (base colour = the albedo)."""
    roughness: float = 0.6
    """Principled roughness (`PbrMaterial.roughness` overrides it per frame)."""
    metallic: float = 0.0
    """Principled metallic (`PbrMaterial.metallic` overrides it)."""
    specular: float = 0.5
    """Principled specular (`PbrMaterial.specular` overrides it)."""
    envmap: str | None = None
    """Path of an EXR/HDR environment map (lat-long, world +y up), or None for a uniform sky of radiance
    `Lights.ambient` / `PbrLight.env_intensity` (unless `envmap_resolution` is set)."""
    envmap_scale: float = 1.0
    """Multiplier of the environment map."""
    envmap_resolution: tuple[int, int] | None = None
    """(height, width) of an environment map of texels 1 when `envmap` is None, for `PbrLight.env_texels`
    (light estimation)."""
    sun: bool = True
    """Add the directional light of `Lights` (direction, diffuse) / `PbrLight`."""
    sppi: int = 0
    """Mitsuba's indirect-visibility samples (shadow and reflected silhouettes); 0 (default) leaves cast shadows'
    edges undifferentiated and costs nothing, > 0 runs Mitsuba's guiding pass every backward pass."""

    def __post_init__(self) -> None:
        if self.envmap_resolution is not None:  # a list from a config file: hashable for the scene cache
            object.__setattr__(self, "envmap_resolution", tuple(self.envmap_resolution))

    def validate(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise InputError(f"pbr integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.bsdf not in BSDFS:
            raise InputError(f"pbr bsdf must be one of {BSDFS}, got {self.bsdf!r}")
        if self.max_depth < 2:
            raise InputError(f"pbr max_depth must be >= 2 (camera -> surface -> light), got {self.max_depth}")
        if self.envmap is not None:
            check_environment_map(self.envmap)
        if self.envmap_resolution is not None:
            if self.envmap is not None:
                raise InputError("pbr: give envmap or envmap_resolution, not both")
            if len(self.envmap_resolution) != 2 or min(int(n) for n in self.envmap_resolution) < 2:
                raise InputError(f"pbr envmap_resolution must be (height, width), each >= 2, got {self.envmap_resolution!r}")
        if self.sppi < 0:
            raise InputError(f"pbr sppi must be >= 0, got {self.sppi}")

    @property
    def has_envmap(self) -> bool:
        return self.envmap is not None or self.envmap_resolution is not None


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


def sun_to_world(direction):
    """The `to_world` of a directional emitter lighting from `direction` (towards the light, a
    drjit `Vector3f`, attached or not): the emitter shines along its local +z."""
    mi = mitsuba()
    import drjit as dr

    frame = mi.Frame3f(-dr.normalize(direction))
    s, t, n = frame.s, frame.t, frame.n
    return mi.Transform4f(mi.Matrix4f(s.x, t.x, n.x, 0.0, s.y, t.y, n.y, 0.0, s.z, t.z, n.z, 0.0, 0.0, 0.0, 0.0, 1.0))


def rotation_to_world(rotation: np.ndarray):
    """A (3, 3) rotation as a Mitsuba transform (no gradient)."""
    mi = mitsuba()
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    return mi.Transform4f(mi.Matrix4f(matrix.astype(np.float32)))


class PbrScene:
    """One mesh in camera space under a sun and a sky or environment map."""

    generation: int = 0

    def __init__(self, key, faces: np.ndarray, options: PbrOptions):
        mi = mitsuba()

        from ponymitsuba.integrators.pbr_projective import INTEGRATOR_NAMES

        options.validate()
        self.options = options
        mesh = empty_mesh("object", faces, key.num_vertices, normals=True, albedo=True)
        self.faces = faces_jit(faces)  # the smooth normals are written with each frame (`write_frame_params`)
        colour = {"type": "mesh_attribute", "name": "vertex_albedo"}
        if options.bsdf == "diffuse":
            bsdf = {"type": "twosided", "material": {"type": "diffuse", "reflectance": colour}}
        else:
            bsdf = {"type": "principled", "base_color": colour, "roughness": options.roughness, "metallic": options.metallic, "specular": options.specular}
        mesh.set_bsdf(mi.load_dict(bsdf))
        integrator = {"type": INTEGRATOR_NAMES[options.integrator], "sppi": options.sppi, "hide_emitters": True}
        if options.integrator == "prb_projective":
            integrator["max_depth"] = options.max_depth
        scene = {
            "type": "scene",
            # hide_emitters: a black background and coverage in alpha, as in the other modes.
            "integrator": integrator,
            "sensor": camera_space_sensor(key.width, key.height, key.fov_deg),
            "object": mesh,
        }
        if options.envmap is not None:
            scene["sky"] = {"type": "envmap", "filename": os.fspath(options.envmap), "scale": options.envmap_scale}
        elif options.envmap_resolution is not None:
            height, width = (int(n) for n in options.envmap_resolution)
            scene["sky"] = {"type": "envmap", "bitmap": mi.Bitmap(np.ones((height, width, 3), dtype=np.float32)), "scale": options.envmap_scale}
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
            keep += ["sun.to_world", KEY_SUN_IRRADIANCE]
        keep += [KEY_ENV_DATA, KEY_ENV_TO_WORLD] if options.has_envmap else [KEY_SKY_RADIANCE]
        if options.bsdf == "principled":
            keep += list(PRINCIPLED_KEYS)
        self.params.keep(keep)
        self.envmap_texels = None
        if options.has_envmap:  # (H, W, 3) as Mitsuba loaded them, before `envmap_scale`
            self.envmap_texels = np.array(self.params[KEY_ENV_DATA], dtype=np.float32)[:, 1:-1]

    def set_frame(self, vertices: np.ndarray, albedo: np.ndarray | None = None, grad: bool = True, normals: np.ndarray | None = None, pbr: dict | None = None, vertex_grad: bool = True) -> dict:
        """Write one frame; with `grad`, the written variables track gradients.

        vertices: (V, 3) camera space. albedo: (V, 3). pbr: the frame's light
        and material parameters by `KEY_*` name (numpy, shapes at the keys);
        a missing key keeps the scene's value. vertex_grad False: the
        positions (and normals) track no gradient even with `grad`, and the
        backward pass skips Mitsuba's silhouette sampling (light and material
        fits on a fixed mesh); the image is the same. Returns the drjit
        variables written, by key, for reading their gradients after a
        backward pass.
        """
        mi = mitsuba()
        import drjit as dr

        written = {KEY_VERTICES: mi.Float(np.ascontiguousarray(vertices, dtype=np.float32).ravel())}
        if albedo is not None:
            written[KEY_ALBEDO] = mi.Float(np.ascontiguousarray(albedo, dtype=np.float32).ravel())
        pbr = dict(pbr or {})
        if KEY_ENV_TO_WORLD in pbr:
            self.params[KEY_ENV_TO_WORLD] = rotation_to_world(pbr.pop(KEY_ENV_TO_WORLD))
        values = {}
        for name, value in pbr.items():
            value = np.ascontiguousarray(value, dtype=np.float32)
            if name == KEY_ENV_DATA:
                values[name] = mi.TensorXf(value)
            elif name in (KEY_SUN_DIRECTION, KEY_SUN_IRRADIANCE, KEY_SKY_RADIANCE):
                values[name] = (mi.Vector3f if name == KEY_SUN_DIRECTION else mi.Color3f)(*(float(c) for c in value.reshape(3)))
            else:
                values[name] = mi.Float(float(value.reshape(-1)[0]))
            if grad:
                dr.enable_grad(values[name])
        if grad and not vertex_grad:
            from ponymitsuba.scenes.normals import smooth_vertex_normals

            positions = written[KEY_VERTICES]
            write_frame_params(self.params, {key: value for key, value in written.items() if key != KEY_VERTICES}, True, None)
            write_frame_params(self.params, {KEY_VERTICES: positions}, False, normals)
            if normals is None:  # the normals a gradient write computes (`write_frame_params`), detached
                self.params["object.vertex_normals"] = smooth_vertex_normals(positions, self.faces, dr.width(positions) // 3)
        else:
            write_frame_params(self.params, written, grad, normals, self.faces)
        for name, value in values.items():
            if name == KEY_SUN_DIRECTION:
                # The parameter is flagged non-differentiable (stock integrators detach it) and
                # SceneParameters warns on a write with gradients; the patched integrators use it.
                level = mi.log_level()
                mi.set_log_level(mi.LogLevel.Error)
                try:
                    self.params["sun.to_world"] = sun_to_world(value)
                finally:
                    mi.set_log_level(level)
            else:
                self.params[name] = value
        self.params.update()
        self.generation += 1
        out = {key: self.params[key] for key in written}
        out.update(values)
        return out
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
