"""The "pbr" mode's light and material, per frame, differentiable (torch side).

`render(..., lights=PbrLight(...), material=PbrMaterial(...))` with
``settings.mode == "pbr"``. Every field is an optional torch tensor whose
first dimension is the batch B (one value per frame); a scalar or a tensor
without the batch dimension is shared by every frame. None keeps the default
named at the field. Gradients flow to every field that requires grad,
through Mitsuba's projective integrators (`ponymitsuba.scenes.pbr`), frame by
frame: frame b's parameters get the gradient of frame b's image only.

How the fields reach Mitsuba: the sun's direction goes to camera space in
torch (so camera rotations are plain autograd) and becomes the directional
emitter's ``to_world``; the environment map's intensity and rotation are
applied to its texels in torch (the rotation about world +y is a periodic,
linear-interpolated shift of the lat-long columns), so Mitsuba
differentiates one tensor, its texels; the BSDF's parameters are written to
the principled BSDF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ponymitsuba.errors import InputError

DEFAULT_SUN_DIRECTION = (0.3, 0.8, 0.5)  # the default `Lights` direction
DEFAULT_SUN_INTENSITY = 0.7  # `Lights.diffuse`
DEFAULT_SKY_RADIANCE = 0.3  # `Lights.ambient`: the uniform sky's radiance when env_intensity is None


@dataclass
class PbrLight:
    """The sun and the sky of the "pbr" mode, per frame, in world space (y up).

    Attributes:
        sun_direction: [B, 3] or [3] direction towards the sun (any length but 0).
            Default (0.3, 0.8, 0.5).
        sun_intensity: [B], [B, 3] (RGB) or scalar irradiance of the sun. Default 0.7.
        env_intensity: [B], [B, 3] (RGB) or scalar: the uniform sky's radiance
            (default 0.3), or the multiplier of the environment map's texels
            (default 1; applied on top of `PbrOptions.envmap_scale`).
        env_rotation: [B] or scalar, radians: the environment map turned about
            world +y (right-handed). Environment maps only. Default 0.
        env_texels: [B, H, W, 3] or [H, W, 3] linear RGB lat-long texels
            (row 0 is the zenith), replacing the map's own; H x W must be the
            scene's map (`PbrOptions.envmap` or `PbrOptions.envmap_resolution`).
            Environment maps only. Default: the map's file, or texels 1.
    """

    sun_direction: torch.Tensor | None = None
    sun_intensity: torch.Tensor | None = None
    env_intensity: torch.Tensor | None = None
    env_rotation: torch.Tensor | None = None
    env_texels: torch.Tensor | None = None


@dataclass
class PbrMaterial:
    """The principled BSDF's parameters per frame (`PbrOptions.bsdf == "principled"` only).

    Attributes:
        roughness: [B] or scalar in [0, 1]. Default `PbrOptions.roughness`.
        metallic: [B] or scalar in [0, 1]. Default `PbrOptions.metallic`.
        specular: [B] or scalar in [0, 1]. Default `PbrOptions.specular`.
    """

    roughness: torch.Tensor | None = None
    metallic: torch.Tensor | None = None
    specular: torch.Tensor | None = None


def _tensor(name: str, value, dtype) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        value = torch.as_tensor(value, dtype=torch.float32)
    if not torch.is_floating_point(value):
        raise InputError(f"pbr: {name} must be a floating-point tensor, got dtype {value.dtype}")
    if not torch.isfinite(value).all():
        raise InputError(f"pbr: {name} holds NaN or Inf values")
    return value.to(dtype)


def _per_frame(name: str, value, batch: int, dtype, rgb: bool) -> torch.Tensor:
    """A scalar, [B] or (rgb) [B, 3] field as [B] or [B, 3]."""
    value = _tensor(name, value, dtype)
    if value.dim() == 0:
        value = value.expand(batch)
    if value.dim() == 1 and value.shape[0] == batch:
        return value[:, None].expand(batch, 3) if rgb else value
    if rgb and value.dim() == 2 and value.shape == (batch, 3):
        return value
    shapes = f"(), [B] or [B, 3] with B={batch}" if rgb else f"() or [B] with B={batch}"
    raise InputError(f"pbr: {name} must be {shapes}, got {tuple(value.shape)}")


def rotate_envmap(texels: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Texels [B, H, W, 3] of a lat-long map turned by `angle` [B] radians about +y.

    The rotated map at column j is the map at column j + angle * W / (2 pi),
    periodic, linearly interpolated (differentiable in `angle` and texels;
    a shift by a fraction of a texel blurs the map by up to one texel).
    """
    width = texels.shape[2]
    shift = angle * (width / (2.0 * math.pi))  # [B] columns
    whole = torch.floor(shift)
    frac = (shift - whole)[:, None, None, None]  # [B, 1, 1, 1]
    columns = torch.arange(width, device=texels.device)
    first = (columns[None, :] + whole.long()[:, None]) % width  # [B, W]
    second = (first + 1) % width
    gather = lambda idx: torch.gather(texels, 2, idx[:, None, :, None].expand(-1, texels.shape[1], -1, 3))  # noqa: E731
    return (1.0 - frac) * gather(first) + frac * gather(second)


def _pad_envmap(texels: torch.Tensor) -> torch.Tensor:
    """[B, H, W, 3] -> [B, H, W + 2, 3] in Mitsuba's envmap layout (a wrapped column each side)."""
    return torch.cat([texels[:, :, -1:], texels, texels[:, :, :1]], dim=2)


def pbr_tensors(light: PbrLight, material: PbrMaterial | None, options, rotation: torch.Tensor, envmap_texels: np.ndarray | None, dtype) -> dict:
    """The per-frame Mitsuba parameters, by `scenes.pbr.KEY_*`, as torch tensors [B, ...].

    rotation: [B, 3, 3] world-to-camera rotations. envmap_texels: the scene's
    (H, W, 3) texels as Mitsuba loaded them, or None (uniform sky).
    """
    from ponymitsuba.scenes import pbr as keys

    batch = rotation.shape[0]
    out = {}
    # The sun.
    sun_given = [name for name in ("sun_direction", "sun_intensity") if getattr(light, name) is not None]
    if options.sun:
        direction = light.sun_direction if light.sun_direction is not None else torch.tensor(DEFAULT_SUN_DIRECTION)
        direction = _tensor("sun_direction", direction, dtype)
        if direction.dim() == 1:
            direction = direction.expand(batch, 3) if direction.shape == (3,) else direction
        if direction.shape != (batch, 3):
            raise InputError(f"pbr: sun_direction must be [B, 3] or [3] with B={batch}, got {tuple(direction.shape)}")
        if (direction.norm(dim=-1) < 1e-8).any():
            raise InputError("pbr: sun_direction has zero length")
        direction = direction / direction.norm(dim=-1, keepdim=True)
        out[keys.KEY_SUN_DIRECTION] = (rotation @ direction[:, :, None])[..., 0]  # camera space
        intensity = light.sun_intensity if light.sun_intensity is not None else DEFAULT_SUN_INTENSITY
        out[keys.KEY_SUN_IRRADIANCE] = _per_frame("sun_intensity", intensity, batch, dtype, rgb=True)
    elif sun_given:
        raise InputError(f"pbr: {', '.join(sun_given)} given but the scene has no sun (PbrOptions.sun is False)")
    # The sky.
    if envmap_texels is None:
        env_only = [name for name in ("env_rotation", "env_texels") if getattr(light, name) is not None]
        if env_only:
            raise InputError(f"pbr: {', '.join(env_only)} needs an environment map (PbrOptions.envmap or envmap_resolution); the uniform sky has none")
        intensity = light.env_intensity if light.env_intensity is not None else DEFAULT_SKY_RADIANCE
        out[keys.KEY_SKY_RADIANCE] = _per_frame("env_intensity", intensity, batch, dtype, rgb=True)
    else:
        out[keys.KEY_ENV_TO_WORLD] = rotation.detach()
        if any(getattr(light, name) is not None for name in ("env_intensity", "env_rotation", "env_texels")):
            height, width = envmap_texels.shape[:2]
            if light.env_texels is not None:
                texels = _tensor("env_texels", light.env_texels, dtype)
                texels = texels.expand(batch, *texels.shape) if texels.dim() == 3 else texels
                if texels.shape != (batch, height, width, 3):
                    raise InputError(f"pbr: env_texels must be [B, H, W, 3] or [H, W, 3] with B={batch}, H x W = {height} x {width} (the scene's map), got {tuple(light.env_texels.shape)}")
                if (texels.detach() < 0).any():
                    raise InputError("pbr: env_texels holds negative radiance")
            else:
                texels = torch.from_numpy(envmap_texels).to(dtype).expand(batch, height, width, 3)
            if light.env_rotation is not None:
                texels = rotate_envmap(texels, _per_frame("env_rotation", light.env_rotation, batch, dtype, rgb=False))
            if light.env_intensity is not None:
                texels = texels * _per_frame("env_intensity", light.env_intensity, batch, dtype, rgb=True)[:, None, None, :]
            out[keys.KEY_ENV_DATA] = _pad_envmap(texels)
    # The material.
    material = material or PbrMaterial()
    given = {name: getattr(material, name) for name in ("roughness", "metallic", "specular") if getattr(material, name) is not None}
    if given and options.bsdf != "principled":
        raise InputError(f"pbr: {', '.join(given)} given but PbrOptions.bsdf is {options.bsdf!r}; only 'principled' has them")
    for name, key in (("roughness", keys.KEY_ROUGHNESS), ("metallic", keys.KEY_METALLIC), ("specular", keys.KEY_SPECULAR)):
        if name in given:
            value = _per_frame(name, given[name], batch, dtype, rgb=False)
            if ((value.detach() < 0) | (value.detach() > 1)).any():
                raise InputError(f"pbr: {name} must lie in [0, 1], got values in [{float(value.min()):.3g}, {float(value.max()):.3g}]")
            out[key] = value[:, None]
    return out


def from_lights(lights, options) -> PbrLight:
    """The `PbrLight` of the shading mode's `Lights` (direction, ambient, diffuse): the sun's
    direction and irradiance (ignored without a sun), and the uniform sky's radiance (ignored
    by an environment map)."""
    sun = dict(sun_direction=lights.direction, sun_intensity=lights.diffuse) if options.sun else {}
    return PbrLight(**sun, env_intensity=None if options.has_envmap else lights.ambient)


class PbrRender(torch.autograd.Function):
    """Camera-space vertices, albedo and the per-frame pbr parameters -> RGBA images."""

    @staticmethod
    def forward(ctx, vertices_cam, albedo, backend, settings, seed, names, *values):
        # vertices_cam: [B, V, 3]  albedo: [B, V, 3]  values: [B, ...] by names (scenes.pbr.KEY_*)
        from ponymitsuba.render.backends import FrameArrays

        def np32(t):
            return np.ascontiguousarray(t.detach().cpu().numpy().astype(np.float32))

        batch = vertices_cam.shape[0]
        zeros = np.zeros(batch, dtype=np.float32)
        arrays = FrameArrays(np32(vertices_cam), np.zeros((batch, 3), np.float32), zeros, zeros, np32(albedo), pbr={name: np32(v) for name, v in zip(names, values)})
        arrays.vertex_grad = bool(ctx.needs_input_grad[0])
        if settings.deterministic:
            from ponymitsuba.mesh.types import vertex_normals

            arrays.normals = np.stack([vertex_normals(v, backend.faces) for v in arrays.vertices]).astype(np.float32)
        images, state = backend.forward(arrays, seed, settings.spp)
        ctx.backend, ctx.settings, ctx.seed, ctx.arrays, ctx.state, ctx.names = backend, settings, seed, arrays, state, names
        ctx.dtype, ctx.device = vertices_cam.dtype, vertices_cam.device
        return torch.from_numpy(images).to(device=vertices_cam.device, dtype=vertices_cam.dtype)

    @staticmethod
    def backward(ctx, grad_images):
        from ponymitsuba.render.bridge import renderer_backward

        grads, back = renderer_backward(ctx, grad_images)
        pbr = grads.pbr or {}
        return (back(grads.vertices) if ctx.arrays.vertex_grad else None, back(grads.albedo), None, None, None, None, *(back(pbr.get(name)) for name in ctx.names))
