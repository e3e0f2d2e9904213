"""The two ways the bridge drives Mitsuba, behind one small interface.

* `BatchedBackend` (default, the fast path): all B frames in one
  `BatchScene` and one wavefront (`ponymitsuba.integrators.batched`).
* `PerFrameBackend` (the reference): one `TrainingScene` per frame slot,
  rendered by the registered integrators (`ponymitsuba_silhouette`,
  `ponymitsuba_shading`) through Mitsuba's own `render` / `render_backward`.

Both take and return numpy arrays; `bridge.py` owns the torch side. A
backend's scene holds the frames of the last forward pass; `generation`
tells the backward pass whether they are still there (another forward in
between overwrites them, and they are then written back first).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ponymitsuba.backend import mitsuba


@dataclass
class FrameArrays:
    """One batch in camera space, float32 numpy: vertices (B, V, 3), light
    direction (B, 3), ambient (B,), diffuse (B,), albedo (B, V, 3) or None (mask mode)."""

    vertices: np.ndarray
    light_direction: np.ndarray
    ambient: np.ndarray
    diffuse: np.ndarray
    albedo: np.ndarray | None
    normals: np.ndarray | None = None  # (B, V, 3) host-computed normals (deterministic renders)
    pbr: dict | None = None  # mode "pbr": per-frame light and material arrays (B, ...) by `scenes.pbr.KEY_*`
    vertex_grad: bool = True  # mode "pbr": False skips the silhouette sampling of a vertex gradient nobody asked for
    track_grad: bool = True  # batched modes: False (no input needs a gradient) writes the scene without gradient tracking

    @property
    def frames(self) -> int:
        return int(self.vertices.shape[0])


@dataclass
class FrameGrads:
    """Gradients of the loss w.r.t. each field of FrameArrays (same shapes)."""

    vertices: np.ndarray
    light_direction: np.ndarray
    ambient: np.ndarray
    diffuse: np.ndarray
    albedo: np.ndarray | None
    pbr: dict | None = None  # the differentiable entries of FrameArrays.pbr, same shapes

    @classmethod
    def zeros_like(cls, arrays: FrameArrays) -> FrameGrads:
        grads = cls(*(None if a is None else np.zeros_like(a) for a in (arrays.vertices, arrays.light_direction, arrays.ambient, arrays.diffuse, arrays.albedo)))
        if arrays.pbr is not None:
            from ponymitsuba.scenes.pbr import KEY_ENV_TO_WORLD

            grads.pbr = {key: np.zeros_like(value) for key, value in arrays.pbr.items() if key != KEY_ENV_TO_WORLD}
        return grads


def _opaque_seed(seed: int):
    """A seed as an opaque JIT variable: a Python int would be baked into the
    kernels as a literal, so each new seed would compile new kernels."""
    mi = mitsuba()
    import drjit as dr

    return dr.opaque(mi.UInt32, int(seed) % (2**32))


class PerFrameBackend:
    """One scene per frame slot; Mitsuba's integrator interface frame by frame."""

    def __init__(self, key, faces: np.ndarray):
        self.key, self.faces, self.pool = key, faces, []

    def _scenes(self, frames: int) -> list:
        from ponymitsuba.scenes.pbr import PbrScene
        from ponymitsuba.scenes.training import TrainingScene

        while len(self.pool) < frames:
            if self.key.mode == "pbr":
                self.pool.append(PbrScene(self.key, self.faces, self.key.pbr))
            else:
                self.pool.append(TrainingScene(self.key, self.faces))
        return self.pool[:frames]

    def envmap_texels(self) -> np.ndarray | None:
        """Mode "pbr": the (H, W, 3) environment map texels the scenes loaded, or None (uniform sky)."""
        if self.key.mode != "pbr" or not self.key.pbr.has_envmap:
            return None
        return self._scenes(1)[0].envmap_texels

    def release(self, keep_frames: int | None) -> int:
        """Drop the frame slots beyond the first `keep_frames` (all: None); returns how many."""
        keep = 0 if keep_frames is None else keep_frames
        dropped = max(0, len(self.pool) - keep)
        del self.pool[keep:]
        return dropped

    def _write(self, scene, arrays: FrameArrays, b: int) -> dict:
        if self.key.mode == "pbr":
            normals = None if arrays.normals is None else arrays.normals[b]
            pbr = {key: value[b] for key, value in (arrays.pbr or {}).items()}
            return scene.set_frame(arrays.vertices[b], arrays.albedo[b], normals=normals, pbr=pbr, vertex_grad=arrays.vertex_grad)
        shading = arrays.albedo is not None
        light = (arrays.light_direction[b], arrays.ambient[b], arrays.diffuse[b]) if shading else None
        normals = None if arrays.normals is None else arrays.normals[b]
        return scene.set_frame(arrays.vertices[b], light, arrays.albedo[b] if shading else None, normals=normals)

    def forward(self, arrays: FrameArrays, seed: int, spp: int):
        images, state = [], []
        for b, scene in enumerate(self._scenes(arrays.frames)):
            written = self._write(scene, arrays, b)
            state.append((written, scene.generation))
            images.append(scene.render(seed=_opaque_seed(seed + 2 * b), spp=spp))
        return np.stack(images), state

    def backward(self, arrays: FrameArrays, state, grad: np.ndarray, seed: int, spp_grad: int) -> FrameGrads:
        import drjit as dr

        from ponymitsuba.scenes import training as keys

        out = FrameGrads.zeros_like(arrays)
        ran = False
        for b, scene in enumerate(self._scenes(arrays.frames)):
            if not grad[b].any():
                continue
            written, generation = state[b]
            # A frame's backward pass dispatches over the emitters, BSDFs and shapes of every scene
            # and frees the graph it touched, including this frame's derived parameters (the smooth
            # normals in every shaded mode; pbr: also the sun's transform, the map's texture, the
            # BSDF's specular): write the frame again after another frame's backward pass.
            if scene.generation != generation or ran:
                written = self._write(scene, arrays, b)
            ran = True
            for value in written.values():
                dr.clear_grad(value)
            scene.backward(grad[b], seed=_opaque_seed(seed + 2 * b + 1), spp=spp_grad)
            out.vertices[b] = np.array(dr.grad(written[keys.KEY_VERTICES])).reshape(-1, 3)
            if self.key.mode == "pbr":
                out.albedo[b] = np.array(dr.grad(written[keys.KEY_ALBEDO])).reshape(-1, 3)
                for key, grad_b in (out.pbr or {}).items():
                    grad_b[b] = np.array(dr.grad(written[key]), dtype=np.float32).reshape(grad_b.shape[1:])
            elif arrays.albedo is not None:
                out.light_direction[b] = np.array(dr.grad(written[keys.KEY_LIGHT_DIRECTION])).reshape(3)
                out.ambient[b] = np.array(dr.grad(written[keys.KEY_AMBIENT])).reshape(-1)[0]
                out.diffuse[b] = np.array(dr.grad(written[keys.KEY_DIFFUSE])).reshape(-1)[0]
                out.albedo[b] = np.array(dr.grad(written[keys.KEY_ALBEDO])).reshape(-1, 3)
        return out


class BatchedBackend:
    """Every frame in one scene and one wavefront."""

    def __init__(self, key, faces: np.ndarray):
        from ponymitsuba.integrators.batched import Pinhole

        self.key, self.faces, self.scenes = key, faces, {}
        self.camera = Pinhole(key.width, key.height, 0.5 * key.width / math.tan(math.radians(key.fov_deg) / 2.0))

    def _scene(self, frames: int):
        from ponymitsuba.scenes.batch import BatchScene

        if frames not in self.scenes:
            self.scenes[frames] = BatchScene(self.faces, self.key.num_vertices, frames, with_albedo=self.key.mode == "shading")
        return self.scenes[frames]

    def release(self, keep_frames: int | None) -> int:
        """Drop the batch scenes of every size but `keep_frames` (all: None); returns their frames."""
        sizes = [frames for frames in self.scenes if frames != keep_frames]
        for frames in sizes:
            del self.scenes[frames]
        return sum(sizes)

    def _lights(self, arrays: FrameArrays, grad: bool):
        mi = mitsuba()
        import drjit as dr

        from ponymitsuba.integrators.batched import FrameLights

        if arrays.albedo is None:
            return None
        lights = FrameLights(mi.Vector3f(arrays.light_direction.T.astype(np.float32)), mi.Float(arrays.ambient.astype(np.float32)), mi.Float(arrays.diffuse.astype(np.float32)))
        if grad:
            dr.enable_grad(lights.direction, lights.ambient, lights.diffuse)
        return lights

    def forward(self, arrays: FrameArrays, seed: int, spp: int):
        from ponymitsuba.integrators.batched import render_primal

        scene = self._scene(arrays.frames)
        written = scene.set_frames(arrays.vertices, arrays.albedo, self.camera.half_diagonal_fov, arrays.normals, track_grad=arrays.track_grad)
        image = render_primal(scene, self.camera, arrays.albedo is not None, self._lights(arrays, False), spp, _opaque_seed(seed))
        return np.array(image, dtype=np.float32), (written, scene.generation)

    def backward(self, arrays: FrameArrays, state, grad: np.ndarray, seed: int, spp_grad: int) -> FrameGrads:
        import drjit as dr

        from ponymitsuba.integrators.batched import render_backward

        scene = self._scene(arrays.frames)
        written, generation = state
        if scene.generation != generation:
            written = scene.set_frames(arrays.vertices, arrays.albedo, self.camera.half_diagonal_fov, arrays.normals)
        for value in written["vertices"] + written["albedo"]:
            dr.clear_grad(value)
        lights = self._lights(arrays, True)
        render_backward(scene, self.camera, arrays.albedo is not None, lights, grad.ravel(), spp_grad, self.key.silhouette_samples, _opaque_seed(seed + 1))
        out = FrameGrads.zeros_like(arrays)
        for b in range(arrays.frames):
            out.vertices[b] = np.array(dr.grad(written["vertices"][b])).reshape(-1, 3)
            if arrays.albedo is not None:
                out.albedo[b] = np.array(dr.grad(written["albedo"][b])).reshape(-1, 3)
        if lights is not None:
            out.light_direction[:] = np.array(dr.grad(lights.direction)).T
            out.ambient[:] = np.array(dr.grad(lights.ambient))
            out.diffuse[:] = np.array(dr.grad(lights.diffuse))
        return out
