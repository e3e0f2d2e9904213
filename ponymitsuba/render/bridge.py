"""`render`: torch in, torch out, Mitsuba in between, gradients for everything.

Gradients flow to vertices, camera pose, light and albedo. Mitsuba sees the
object in camera space with a fixed sensor: the world-to-camera transform is
applied in torch, so camera gradients are plain autograd.

Every frame of a batch gets its own gradient: Mitsuba's backward pass uses
the scene as it is when backward runs (pitfall 1 of the findings note), so
each frame of a batch has its own cached scene; a `torch.autograd.Function`
renders frame b into scene b in the forward pass and runs Mitsuba's
`render_backward` on scene b in the backward pass. If another call reused a
scene in between, the frame is written back first.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.render.pbr import PbrLight, PbrMaterial
from ponymitsuba.scenes.camera import DEFAULT_FOV_DEG
from ponymitsuba.scenes.pbr import PbrOptions

MODES = ("mask", "shading", "pbr")
ENGINES = ("batched", "per_frame")


@dataclass
class RenderSettings:
    """How to render.

    Attributes:
        width: image width in pixels.
        height: image height in pixels.
        fov_deg: horizontal field of view of every camera.
        mode: "mask" (alpha only; colour channels equal the mask), "shading"
            (mask in alpha plus Lambertian colour, one pass) or "pbr" (path
            traced with shadows and an environment light by Mitsuba's own
            projective integrators, see `pbr`; per-frame engine only; light
            and material per frame with `PbrLight` / `PbrMaterial`).
        pbr: options of the "pbr" mode.
        deterministic: compute smooth vertex normals on the host in a fixed
            order instead of Mitsuba's multi-threaded accumulation, so that a
            rerun gives identical bytes (datasets, sharding). Normals then
            carry no gradient: for rendering, not for training.
        spp: samples per pixel of the primal image.
        spp_grad: samples per pixel of the interior (continuous) derivative.
        silhouette_samples: silhouette samples per frame for the visibility
            derivative (the main cost of the backward pass).
        seed: base seed; None draws a fresh one each call so that the noise
            of successive optimisation steps is independent.
        engine: "batched" (all frames in one Mitsuba wavefront, the fast path)
            or "per_frame" (the registered integrators, one Mitsuba render per
            frame: the reference the fast path is tested against).
    """

    width: int = 128
    height: int = 128
    fov_deg: float = DEFAULT_FOV_DEG
    mode: str = "shading"
    spp: int = 4
    spp_grad: int = 4
    silhouette_samples: int = 4096
    seed: int | None = None
    engine: str = "batched"
    pbr: PbrOptions = field(default_factory=PbrOptions)
    deterministic: bool = False

    def validate(self) -> None:
        if self.engine not in ENGINES:
            raise InputError(f"render engine must be one of {ENGINES}, got {self.engine!r}")
        if self.mode not in MODES:
            raise InputError(f"render mode must be one of {MODES}, got {self.mode!r}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"image size must be positive, got {self.width} x {self.height}")
        if self.spp <= 0 or self.spp_grad <= 0:
            raise InputError(f"spp and spp_grad must be positive, got {self.spp} and {self.spp_grad}")
        if self.silhouette_samples < 0:
            raise InputError(f"silhouette_samples must be >= 0, got {self.silhouette_samples}")
        if self.mode == "pbr":
            self.pbr.validate()


@dataclass
class Lights:
    """A directional light plus ambient, per frame (SPEC section 5).

    Attributes:
        direction: (B, 3) or (3,) direction towards the light, world space.
        ambient: (B,) or scalar ambient intensity.
        diffuse: (B,) or scalar directional intensity.
    """

    direction: torch.Tensor = field(default_factory=lambda: torch.tensor([0.3, 0.8, 0.5]))
    ambient: torch.Tensor = field(default_factory=lambda: torch.tensor(0.3))
    diffuse: torch.Tensor = field(default_factory=lambda: torch.tensor(0.7))


_seed_counter = itertools.count(1)
_backend_cache: dict = {}


def _as_float_tensor(name: str, value, shape_hint: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        value = torch.as_tensor(value, dtype=torch.float32)
    if not torch.is_floating_point(value):
        raise InputError(f"{name} must be a floating-point tensor {shape_hint}, got dtype {value.dtype}")
    if not torch.isfinite(value).all():
        raise InputError(f"{name} holds NaN or Inf values; refusing to write them into the scene")
    return value


def _check_inputs(vertices, faces, world_to_camera, albedo):
    if not isinstance(vertices, torch.Tensor) or vertices.dim() != 3 or vertices.shape[-1] != 3:
        shape = tuple(vertices.shape) if isinstance(vertices, torch.Tensor) else type(vertices).__name__
        raise InputError(f"vertices must be a tensor [B, V, 3], got {shape}")
    vertices = _as_float_tensor("vertices", vertices, "[B, V, 3]")
    batch, num_vertices = vertices.shape[:2]
    if batch == 0 or num_vertices == 0:
        raise InputError(f"empty mesh or batch: vertices has shape {tuple(vertices.shape)}")
    faces = torch.as_tensor(faces)
    if faces.dim() != 2 or faces.shape[-1] != 3 or faces.shape[0] == 0:
        raise InputError(f"faces must be a non-empty integer tensor [F, 3], got shape {tuple(faces.shape)}")
    if torch.is_floating_point(faces):
        raise InputError(f"faces must be integer indices, got dtype {faces.dtype}")
    if int(faces.min()) < 0 or int(faces.max()) >= num_vertices:
        raise InputError(f"faces index vertices out of range [0, {num_vertices}): min {int(faces.min())}, max {int(faces.max())}")
    world_to_camera = _as_float_tensor("cameras", world_to_camera, "[B, 4, 4]")
    if world_to_camera.shape == (4, 4):
        world_to_camera = world_to_camera.expand(batch, 4, 4)
    if world_to_camera.shape != (batch, 4, 4):
        raise InputError(f"cameras must be world-to-camera matrices [B, 4, 4] or [4, 4], got {tuple(world_to_camera.shape)} for B={batch}")
    if albedo is not None:
        albedo = _as_float_tensor("albedo", albedo, "[B, V, 3], [V, 3] or [3]")
        if albedo.shape[-1] != 3 or albedo.dim() > 3 or (albedo.dim() >= 2 and albedo.shape[-2] != num_vertices):
            raise InputError(f"albedo must be [B, V, 3], [V, 3] or [3] with V={num_vertices}, got {tuple(albedo.shape)}")
        albedo = albedo.expand(batch, num_vertices, 3) if albedo.dim() < 3 else albedo
        if albedo.shape[0] != batch:
            raise InputError(f"albedo batch {albedo.shape[0]} does not match vertices batch {batch}")
    return vertices, faces, world_to_camera, albedo


def _lights_tensors(lights: Lights | None, batch: int, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    lights = lights or Lights()
    direction = _as_float_tensor("light direction", lights.direction, "[B, 3]").to(dtype)
    ambient = _as_float_tensor("ambient", lights.ambient, "[B]").to(dtype)
    diffuse = _as_float_tensor("diffuse", lights.diffuse, "[B]").to(dtype)
    if direction.shape[-1] != 3 or direction.dim() > 2:
        raise InputError(f"light direction must be [B, 3] or [3], got {tuple(direction.shape)}")
    if (direction.norm(dim=-1) < 1e-8).any():
        raise InputError("light direction has zero length")
    return direction.expand(batch, 3), ambient.expand(batch), diffuse.expand(batch)


def _backend_for(settings: RenderSettings, faces: torch.Tensor, num_vertices: int):
    """The cached backend (and its scenes) for this configuration."""
    from ponymitsuba.render.backends import BatchedBackend, PerFrameBackend
    from ponymitsuba.scenes.training import SceneKey

    faces_np = faces.detach().cpu().numpy().astype(np.int64)
    key = SceneKey(
        mode=settings.mode,
        num_vertices=num_vertices,
        faces_digest=hash(faces_np.tobytes()),
        width=int(settings.width),
        height=int(settings.height),
        fov_deg=float(settings.fov_deg),
        silhouette_samples=int(settings.silhouette_samples),
        pbr=settings.pbr if settings.mode == "pbr" else None,
    )
    # The batched engine implements the closed-form models; pbr runs frame by frame.
    engine = "per_frame" if settings.mode == "pbr" else settings.engine
    cache_key = (engine, key)
    backend = _backend_cache.get(cache_key)
    if backend is None:
        if len(_backend_cache) >= 4:  # a few configurations in flight (e.g. train and eval resolutions)
            _backend_cache.pop(next(iter(_backend_cache)))
        backend = _backend_cache[cache_key] = (BatchedBackend if engine == "batched" else PerFrameBackend)(key, faces_np)
    return backend


def release_scenes(keep_frames: int | None = None) -> int:
    """Free the cached scenes of every batch size but `keep_frames` (None: all of them); returns
    the frame slots freed. A later render of a freed size builds its scene again. Call it
    between renders, not between a render and its backward pass.

    Call it after rendering one-off large batches (a grid search scores 80 frames at once).
    Mitsuba's vectorised calls dispatch over every live shape, so such scenes, left in the
    cache, slow every later render of the small batch: measured on the fit, its fine-stage
    steps took 1.4 times as long after the searches (0.99 s against 0.69 s a step).
    """
    import gc

    freed = sum(backend.release(keep_frames) for backend in _backend_cache.values())
    gc.collect()  # the scenes' shapes must be destroyed, not just unreferenced, to leave the registry
    return freed


def renderer_backward(ctx, grad_images: torch.Tensor):
    """The backend's backward pass of an autograd render function's saved `ctx` -> (FrameGrads, a function
    numpy array -> tensor of the inputs' dtype and device, None passing through)."""
    grad_np = grad_images.detach().cpu().numpy().astype(np.float32)
    if not np.isfinite(grad_np).all():
        raise FloatingPointError("the loss gradient reaching the renderer holds NaN or Inf; check the loss")
    grads = ctx.backend.backward(ctx.arrays, ctx.state, grad_np, ctx.seed, ctx.settings.spp_grad)
    _warn_if_nonfinite(grads)

    def back(array):
        return None if array is None else torch.from_numpy(array).to(device=ctx.device, dtype=ctx.dtype)

    return grads, back


def _warn_if_nonfinite(grads) -> None:
    """Warn, naming the frames, when Mitsuba hands back NaN or Inf gradients.

    The loss gradient reaching the renderer is checked (`backward` raises on
    it), so a non-finite value here was born inside the renderer's backward
    pass. The values go on to torch unchanged; the warning says where to look
    when a training step then reports a NaN gradient norm with a finite loss.
    """
    named = {"vertices": grads.vertices, "light direction": grads.light_direction, "ambient": grads.ambient,
             "diffuse": grads.diffuse, "albedo": grads.albedo, **(getattr(grads, "pbr", None) or {})}
    parts = []
    for name, array in named.items():
        if array is None or np.isfinite(array).all():
            continue
        frames = np.nonzero(~np.isfinite(array).reshape(array.shape[0], -1).all(1))[0].tolist()
        if name == "vertices":
            counts = (~np.isfinite(array)).any(-1).sum(-1)
            parts.append("vertices (" + ", ".join(f"frame {b}: {int(counts[b])} of {array.shape[1]}" for b in frames) + ")")
        else:
            parts.append(f"{name} (frames {frames})")
    if parts:
        warnings.warn(f"render: Mitsuba's backward pass returned non-finite gradients of {'; '.join(parts)}", RuntimeWarning)


class _MitsubaRender(torch.autograd.Function):
    """Camera-space vertices, light and albedo -> RGBA images."""

    @staticmethod
    def forward(ctx, vertices_cam, light_dir_cam, ambient, diffuse, albedo, backend, settings, seed):
        # vertices_cam: [B, V, 3]  light_dir_cam: [B, 3]  ambient, diffuse: [B]  albedo: [B, V, 3]
        from ponymitsuba.render.backends import FrameArrays

        def np32(t):
            return t.detach().cpu().numpy().astype(np.float32)

        shading = settings.mode in ("shading", "pbr")
        arrays = FrameArrays(np32(vertices_cam), np32(light_dir_cam), np32(ambient), np32(diffuse), np32(albedo) if shading else None)
        arrays.track_grad = any(ctx.needs_input_grad[:5])
        if shading and settings.deterministic:
            from ponymitsuba.mesh.types import vertex_normals

            faces_np = backend.faces
            arrays.normals = np.stack([vertex_normals(v, faces_np) for v in arrays.vertices]).astype(np.float32)
        images, state = backend.forward(arrays, seed, settings.spp)
        ctx.backend, ctx.settings, ctx.seed, ctx.arrays, ctx.state = backend, settings, seed, arrays, state
        ctx.dtype, ctx.device = vertices_cam.dtype, vertices_cam.device
        return torch.from_numpy(images).to(device=vertices_cam.device, dtype=vertices_cam.dtype)

    @staticmethod
    def backward(ctx, grad_images):
        grads, back = renderer_backward(ctx, grad_images)
        return back(grads.vertices), back(grads.light_direction), back(grads.ambient), back(grads.diffuse), back(grads.albedo), None, None, None


def render(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    cameras: torch.Tensor,
    lights: Lights | PbrLight | None = None,
    albedo: torch.Tensor | None = None,
    settings: RenderSettings | None = None,
    material: PbrMaterial | None = None,
) -> torch.Tensor:
    """Render B frames of one mesh topology.

    Args:
        vertices: [B, V, 3] world-space positions (posed meshes).
        faces: [F, 3] integer vertex indices shared by every frame.
        cameras: [B, 4, 4] or [4, 4] world-to-camera rigid transforms, OpenCV
            axes (x right, y down, z forward), see `ponymitsuba.scenes.camera`.
        lights: directional + ambient light per frame, world space. Mode
            "pbr" also takes a `PbrLight` (sun, sky or environment map); its
            `Lights` are the sun (direction, diffuse) and the uniform sky (ambient).
        albedo: [B, V, 3], [V, 3] or [3] linear RGB albedo (shading and pbr modes).
        settings: resolution, mode, sample counts, seed.
        material: mode "pbr" only: the principled BSDF's parameters per frame.

    Returns:
        [B, H, W, 4] linear images: colour premultiplied by coverage (black
        background) and the soft mask in channel 3. Differentiable w.r.t.
        vertices, cameras, light parameters and albedo (and, in mode "pbr",
        every field of `PbrLight` and `PbrMaterial`).
    """
    settings = settings or RenderSettings()
    settings.validate()
    vertices, faces, world_to_camera, albedo = _check_inputs(vertices, faces, cameras, albedo)
    batch, num_vertices = vertices.shape[:2]
    dtype = vertices.dtype
    rotation = world_to_camera[:, :3, :3].to(dtype)  # [B, 3, 3]
    translation = world_to_camera[:, :3, 3].to(dtype)  # [B, 3]
    vertices_cam = vertices @ rotation.transpose(1, 2) + translation[:, None, :]  # [B, V, 3]
    if settings.mode == "pbr":
        return _render_pbr(vertices_cam, faces, rotation, lights, albedo, material, settings)
    if material is not None:
        raise InputError(f"material (a PbrMaterial) is for mode 'pbr' only, got mode {settings.mode!r}")
    if isinstance(lights, PbrLight):
        raise InputError(f"PbrLight is for mode 'pbr' only, got mode {settings.mode!r}; use Lights")
    direction, ambient, diffuse = _lights_tensors(lights, batch, dtype)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    light_dir_cam = (rotation @ direction[:, :, None])[..., 0]  # [B, 3]
    if albedo is None:
        albedo = torch.full((batch, num_vertices, 3), 0.5, dtype=dtype)
    seed = settings.seed if settings.seed is not None else next(_seed_counter) * 1000003 % (2**31 - 1)
    backend = _backend_for(settings, faces, num_vertices)
    return _MitsubaRender.apply(vertices_cam, light_dir_cam, ambient, diffuse, albedo.to(dtype), backend, settings, int(seed))


def _render_pbr(vertices_cam, faces, rotation, lights, albedo, material, settings) -> torch.Tensor:
    """Mode "pbr": `render` from camera-space vertices on."""
    from ponymitsuba.render.pbr import PbrRender, from_lights, pbr_tensors

    batch, num_vertices = vertices_cam.shape[:2]
    dtype = vertices_cam.dtype
    if lights is None:
        lights = PbrLight()
    elif isinstance(lights, Lights):
        _lights_tensors(lights, batch, dtype)  # the shading mode's checks (NaN, shapes, zero direction)
        lights = from_lights(lights, settings.pbr)
    elif not isinstance(lights, PbrLight):
        raise InputError(f"lights must be Lights or PbrLight, got {type(lights).__name__}")
    if material is not None and not isinstance(material, PbrMaterial):
        raise InputError(f"material must be a PbrMaterial, got {type(material).__name__}")
    if albedo is None:
        albedo = torch.full((batch, num_vertices, 3), 0.5, dtype=dtype)
    backend = _backend_for(settings, faces, num_vertices)
    params = pbr_tensors(lights, material, settings.pbr, rotation, backend.envmap_texels(), dtype)
    seed = settings.seed if settings.seed is not None else next(_seed_counter) * 1000003 % (2**31 - 1)
    names = tuple(params)
    return PbrRender.apply(vertices_cam, albedo.to(dtype), backend, settings, int(seed), names, *(params[name] for name in names))
