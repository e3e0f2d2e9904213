"""Batched light transport: every frame of a clip in one wavefront.

The fast path of `ponymitsuba.render`. It renders a `BatchScene` (B mesh
copies, one per frame, each in front of its own pinhole camera) with the same
shading model and the same projective-sampling silhouette estimator as the
registered integrators (`ponymitsuba_silhouette`, `ponymitsuba_shading`),
which remain the per-frame reference it is tested against. What it does
differently is organisational: one ray-generation kernel for B x H x W x spp
rays, one silhouette pass over all frames (a fixed budget per frame), and a
single backward traversal, so a step pays the JIT and tracing overheads once
rather than B times.

Estimators (box pixel filter, pixel centres at half-integers):

* primal: the mean of `spp` jittered samples per pixel; alpha = coverage;
* interior derivative (shading only): rays traced with gradients attached,
  radiance weighted by the incoming image gradient;
* silhouette derivative: points sampled on each frame's precomputed
  silhouette, weighted by the (colour, alpha) difference between the ray that
  hits and the ray that just misses, their normal motion, the pinhole's
  Jacobian in pixel units and 1 / pdf.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ponymitsuba.integrators.base import silhouette_foreground
from ponymitsuba.integrators.shading import lambertian


@dataclass
class Pinhole:
    """Intrinsics shared by every frame: principal point at the image centre."""

    width: int
    height: int
    focal: float

    @property
    def half_diagonal_fov(self) -> float:
        return math.atan(0.5 * math.hypot(self.width, self.height) / self.focal)


@dataclass
class FrameLights:
    """Per-frame light, camera space: direction (B) Vector3f, ambient and diffuse (B) Float."""

    direction: mi.Vector3f
    ambient: mi.Float
    diffuse: mi.Float


def _rng(count: int, seed, stream: mi.UInt32) -> mi.PCG32:
    """Independent streams: `seed` (per lane or shared) picks the sequence, `stream` the lane's place in it.

    Frame b of a call with seed s draws from seed s + 2b, so a frame's
    samples do not depend on which batch it is rendered in.
    """
    initstate = mi.UInt64(seed) * 0x9E3779B97F4A7C15 + 0x853C49E6748FEA9B
    return mi.PCG32(count, initstate=initstate, initseq=mi.UInt64(stream))


def camera_rays(camera: Pinhole, frames: int, spp: int, seed, offsets: mi.Point3f):
    """Jittered rays for every (frame, pixel, sample); returns (ray, frame, pixel index)."""
    per_frame = camera.width * camera.height * spp
    index = dr.arange(mi.UInt32, frames * per_frame)
    frame = index // per_frame
    pixel_in_frame = (index % per_frame) // spp
    px = pixel_in_frame % camera.width
    py = pixel_in_frame // camera.width
    rng = _rng(frames * per_frame, seed + 2 * frame, index % per_frame)
    u = mi.Float(px) + rng.next_float32()
    v = mi.Float(py) + rng.next_float32()
    direction = dr.normalize(mi.Vector3f((u - 0.5 * camera.width) / camera.focal, (v - 0.5 * camera.height) / camera.focal, 1.0))
    origin = dr.gather(mi.Point3f, offsets, frame)
    return mi.Ray3f(origin, direction), frame, frame * (camera.width * camera.height) + pixel_in_frame


def _shade(shading: bool, si: mi.SurfaceInteraction3f, frame: mi.UInt32, lights: FrameLights | None, active: mi.Bool) -> mi.Color3f:
    if not shading:
        return mi.Color3f(1.0)
    albedo = si.shape.eval_attribute_3("vertex_albedo", si, active)
    direction = dr.gather(mi.Vector3f, lights.direction, frame, active)
    ambient = dr.gather(mi.Float, lights.ambient, frame, active)
    diffuse = dr.gather(mi.Float, lights.diffuse, frame, active)
    return lambertian(albedo, si.sh_frame.n, direction, ambient, diffuse)


def render_primal(scene, camera: Pinhole, shading: bool, lights: FrameLights | None, spp: int, seed) -> mi.TensorXf:
    """(B, H, W, 4) images: premultiplied colour, coverage in alpha."""
    frames = len(scene.shapes)
    with dr.suspend_grad():
        ray, frame, _ = camera_rays(camera, frames, spp, seed, mi.Point3f(*scene.offsets_jit))
        si = scene.scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        hit = si.is_valid()
        colour = dr.select(hit, _shade(shading, si, frame, lights, hit), mi.Color3f(0.0))
        # A pixel's samples are contiguous: block sums are exact pixel means in a
        # fixed order (atomic scatter-adds are not, and would break byte-identical reruns).
        weight = 1.0 / spp
        channels = [dr.block_sum(colour[c] * weight, spp) for c in range(3)]
        channels.append(dr.block_sum(dr.select(hit, weight, 0.0), spp))
        image = dr.ravel(mi.Vector4f(*channels))
        return mi.TensorXf(image, shape=(frames, camera.height, camera.width, 4))


def _opaque_floats(values: list[float]) -> mi.Float:
    """Python floats as one evaluated array (a one-element list would otherwise become a literal)."""
    array = mi.Float(values)
    dr.make_opaque(array)
    return array


def _silhouette_term(scene, camera: Pinhole, shading: bool, lights, grad: mi.Float, samples: int, seed) -> mi.Float:
    """Sum over all frames' silhouette samples of d(image)/d(params) . grad, attached to the parameters.

    Each frame gets `samples` samples from its own silhouette distribution;
    all frames are sampled, traced and shaded in one vectorised pass (the
    shapes are dispatched per lane), so the tracing cost is paid once.
    """
    frames = len(scene.shapes)
    with dr.suspend_grad():
        # Each frame's silhouette edges, concatenated; frame b owns one segment of the global CDF.
        # Joined on the host: dr.concat bakes each part's offset into its kernel, and the parts'
        # lengths (the silhouettes' edge counts) change at every step.
        edge_lists, weight_lists = [], []
        for b, shape in enumerate(scene.shapes):
            viewpoint = mi.ScalarPoint3f(*[float(c) for c in scene.offsets[b]])
            indices, weights = shape.precompute_silhouette(viewpoint)
            edge_lists.append(np.asarray(indices, dtype=np.uint32))
            weight_lists.append(np.asarray(weights, dtype=np.float32))
        totals = [float(weights.sum()) for weights in weight_lists]
        if sum(totals) <= 0.0:
            return mi.Float(0.0)
        distribution = mi.DiscreteDistribution(mi.Float(np.concatenate(weight_lists)))
        all_edges = mi.UInt32(np.concatenate(edge_lists))
        starts = [sum(totals[:b]) for b in range(frames)]
        # The sums change at every step: as opaque variables, not kernel constants (new kernels each step).
        grand_total = dr.opaque(mi.Float, sum(totals))

        lane = dr.arange(mi.UInt32, frames * samples)
        frame = lane // samples
        rng = _rng(frames * samples, seed + 2 * frame, lane % samples + 0x5117)
        start = dr.gather(mi.Float, _opaque_floats(starts), frame)
        total = dr.gather(mi.Float, _opaque_floats(totals), frame)
        chosen, global_pmf = distribution.sample_pmf((start + rng.next_float32() * total) / grand_total)
        pmf = global_pmf * (grand_total / dr.maximum(total, 1e-30))  # within frame b's distribution
        edge = dr.gather(mi.UInt32, all_edges, chosen)
        centre = dr.gather(mi.Point3f, mi.Point3f(*scene.offsets_jit), frame)
        shape = dr.gather(mi.ShapePtr, mi.ShapePtr(scene.shapes), frame)
        ss = shape.sample_precomputed_silhouette(centre, edge, rng.next_float32(), (pmf > 0) & (total > 0))
        ss.pdf *= pmf
        active = ss.is_valid() & (ss.pdf > 0) & (total > 0)

        # Visible from the camera (not occluded by another part of the animal)?
        towards_camera = mi.SilhouetteSample3f(ss)
        towards_camera.d = -towards_camera.d
        test = towards_camera.spawn_ray()
        test.maxt = dr.norm(centre - test.o) * (1.0 - mi.math.ShadowEpsilon)
        active &= ~scene.scene.ray_test(test, active)

        # Pixel of the silhouette point, and the pinhole's Jacobian (pixels per unit length squared).
        local = ss.p - centre
        inv_z = dr.rcp(local.z)
        u = camera.focal * local.x * inv_z + 0.5 * camera.width
        v = camera.focal * local.y * inv_z + 0.5 * camera.height
        active &= (local.z > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)

        def project_direction(t):
            return mi.Vector2f(camera.focal * inv_z * (t.x - local.x * inv_z * t.z), camera.focal * inv_z * (t.y - local.y * inv_z * t.z))

        a, c = project_direction(ss.silhouette_d), project_direction(ss.n)
        jacobian = dr.abs(a.x * c.y - a.y * c.x)

        # Colour and alpha difference of the rays that hit and just miss the silhouette point.
        ray_bg = ss.spawn_ray()
        si_bg = scene.scene.ray_intersect(ray_bg, ray_flags=mi.RayFlags.All, coherent=False, active=active)
        hit_bg = active & si_bg.is_valid()
        colour_bg = dr.select(hit_bg, _shade(shading, si_bg, frame, lights, hit_bg), mi.Color3f(0.0))
        si_fg = silhouette_foreground(ss, active)
        colour_fg = _shade(shading, si_fg, frame, lights, active)
        delta_colour = colour_fg - colour_bg
        delta_alpha = dr.select(hit_bg, 0.0, 1.0)

        pixel = (frame * camera.height + mi.UInt32(dr.floor(v))) * camera.width + mi.UInt32(dr.floor(u))
        g = [dr.gather(mi.Float, grad, pixel * 4 + k, active) for k in range(4)]
        weighted_difference = delta_colour.x * g[0] + delta_colour.y * g[1] + delta_colour.z * g[2] + delta_alpha * g[3]
        scale = jacobian * dr.rcp(ss.pdf) / samples

    si = dr.zeros(mi.SurfaceInteraction3f)
    si.p = ss.p
    si.prim_index = ss.prim_index
    si.uv = ss.uv
    motion = dr.dot(ss.shape.differential_motion(dr.detach(si), active), ss.n)
    return dr.sum(dr.select(active, weighted_difference * scale * motion, 0.0))


def render_backward(scene, camera: Pinhole, shading: bool, lights: FrameLights | None, grad_image, spp_grad: int, silhouette_samples: int, seed) -> None:
    """Accumulate d(sum(grad_image * image)) into every gradient-tracking parameter of the scene and lights."""
    frames = len(scene.shapes)
    grad = mi.Float(grad_image)
    total = mi.Float(0.0)
    if shading and spp_grad > 0:
        with dr.suspend_grad():
            ray, frame, pixel = camera_rays(camera, frames, spp_grad, seed, mi.Point3f(*scene.offsets_jit))
            g = mi.Color3f(*[dr.gather(mi.Float, grad, pixel * 4 + k) for k in range(3)])
        si = scene.scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        hit = si.is_valid()
        colour = dr.select(hit, _shade(shading, si, frame, lights, hit), mi.Color3f(0.0))
        total += dr.sum(dr.dot(colour, g)) / spp_grad
    if silhouette_samples > 0:
        total += _silhouette_term(scene, camera, shading, lights, grad, silhouette_samples, seed)
    dr.backward(total)
