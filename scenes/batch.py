"""One Mitsuba scene holding every frame of a batch: B copies of the mesh, far apart.

The batched renderer (`ponymitsuba.integrators.batched`) traces all frames of
a clip in one wavefront: one acceleration-structure build, one kernel per
stage and one backward traversal per step, instead of B of each (per-frame
fixed costs dominated a 10-frame step). Frame b's mesh, given in its
camera's space, sits at offset `offsets[b]`, where frame b's pinhole camera
is; copies are spaced so that no ray of one frame's view frustum can reach
another frame's copy.
"""

from __future__ import annotations

import math

import numpy as np

from ponymitsuba.backend import mitsuba
from ponymitsuba.scenes.normals import smooth_vertex_normals
from ponymitsuba.scenes.training import empty_mesh, faces_jit


def object_key(frame: int) -> str:
    return f"object_{frame}"


class BatchScene:
    """B copies of one mesh topology, one per frame.

    Args:
        faces: (F, 3) vertex indices shared by every frame.
        num_vertices: V.
        frames: B.
        with_albedo: give each copy a ``vertex_albedo`` attribute and smooth
            vertex normals (the shading model needs both; a mask needs neither).
    """

    generation: int = 0

    def __init__(self, faces: np.ndarray, num_vertices: int, frames: int, with_albedo: bool):
        mi = mitsuba()

        self.frames = frames
        self.num_vertices = num_vertices
        self.with_albedo = with_albedo
        scene = {"type": "scene"}
        for b in range(frames):
            scene[object_key(b)] = empty_mesh(object_key(b), faces, num_vertices, normals=with_albedo, albedo=with_albedo)
        self.scene = mi.load_dict(scene)
        self.shapes = list(self.scene.shapes())
        order = {shape.id(): shape for shape in self.shapes}
        self.shapes = [order[object_key(b)] for b in range(frames)]
        self.params = mi.traverse(self.scene)
        keys = [f"{object_key(b)}.vertex_positions" for b in range(frames)]
        if with_albedo:
            keys += [f"{object_key(b)}.vertex_albedo" for b in range(frames)]
            keys += [f"{object_key(b)}.vertex_normals" for b in range(frames)]
        self.params.keep(keys)
        self.offsets = np.zeros((frames, 3))
        self.faces = faces_jit(faces) if with_albedo else None

    @staticmethod
    def spacing(vertices_cam: np.ndarray, half_diagonal_fov: float) -> float:
        """Copy spacing such that no frame's frustum reaches a neighbour's copy.

        Rounded up to a power of two: the offsets (the cameras' positions)
        enter the silhouette kernels as constants, so a spacing that followed
        the mesh's extent at every step compiled new kernels at every step
        (about three quarters of a 64 px step's time). A power of two changes
        only when the extent crosses one, and stays a pure function of the
        input, so reruns stay byte-identical.
        """
        depth = max(float(vertices_cam[..., 2].max()), 1e-3)
        lateral = float(np.abs(vertices_cam[..., :2]).max())
        needed = 2.0 * (depth * math.tan(half_diagonal_fov) + lateral) + 1.0
        return float(2.0 ** math.ceil(math.log2(needed)))

    def set_frames(self, vertices_cam: np.ndarray, albedo: np.ndarray | None, half_diagonal_fov: float, normals: np.ndarray | None = None,
                   track_grad: bool = True) -> dict:
        """Write B frames (camera-space vertices (B, V, 3)); returns the variables written.

        With `track_grad`, gradient tracking is enabled before the single
        `params.update()`: a mesh takes part in silhouette sampling only if its
        positions track gradients when its acceleration structure is built.
        Without it (a forward-only render: the fit's searches score thousands
        of poses) the update skips that precomputation, about a quarter of its
        time; the primal image is the same.
        """
        mi = mitsuba()
        import drjit as dr

        spacing = self.spacing(vertices_cam, half_diagonal_fov)
        cols = math.ceil(math.sqrt(self.frames))
        self.offsets = np.array([[spacing * (b % cols), spacing * (b // cols), 0.0] for b in range(self.frames)])
        written = {"vertices": [], "albedo": []}
        for b in range(self.frames):
            positions = mi.Float(np.ascontiguousarray(vertices_cam[b] + self.offsets[b], dtype=np.float32).ravel())
            if track_grad:
                dr.enable_grad(positions)
            self.params[f"{object_key(b)}.vertex_positions"] = positions
            if self.with_albedo and albedo is not None:
                values = mi.Float(np.ascontiguousarray(albedo[b], dtype=np.float32).ravel())
                if track_grad:
                    dr.enable_grad(values)
                self.params[f"{object_key(b)}.vertex_albedo"] = values
            if self.with_albedo and normals is not None:  # kept by Mitsuba instead of recomputed
                self.params[f"{object_key(b)}.vertex_normals"] = mi.Float(np.ascontiguousarray(normals[b], dtype=np.float32).ravel())
            elif self.with_albedo:
                # Ours rather than Mitsuba's recomputation: the same normals, with a derivative that stays
                # finite on collapsed faces (`scenes.normals`); Mitsuba keeps normals written with the positions.
                self.params[f"{object_key(b)}.vertex_normals"] = smooth_vertex_normals(positions, self.faces, self.num_vertices)
        self.params.update()
        for b in range(self.frames):
            written["vertices"].append(self.params[f"{object_key(b)}.vertex_positions"])
            if self.with_albedo and albedo is not None:
                written["albedo"].append(self.params[f"{object_key(b)}.vertex_albedo"])
        self.offsets_jit = [[float(c) for c in column] for column in self.offsets.T]
        self.generation += 1
        return written
