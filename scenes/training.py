"""The training scene: one object seen by a fixed camera, re-posed frame by frame.

The camera sits at the origin looking down +z with OpenCV axes (x right,
y down); callers move the object into camera space in torch, so camera-pose
gradients flow through torch and Mitsuba never needs a sensor derivative.
This class owns the Mitsuba scene and every parameter key the bridge uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ponymitsuba.backend import mitsuba

KEY_VERTICES = "object.vertex_positions"
KEY_ALBEDO = "object.vertex_albedo"
KEY_LIGHT_DIRECTION = "integrator.light_direction"
KEY_AMBIENT = "integrator.ambient"
KEY_DIFFUSE = "integrator.diffuse"

INTEGRATOR_BY_MODE = {"mask": "ponymitsuba_silhouette", "shading": "ponymitsuba_shading"}
_OPENCV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class SceneKey:
    """What makes two training scenes interchangeable."""

    mode: str
    num_vertices: int
    faces_digest: int
    width: int
    height: int
    fov_deg: float
    silhouette_samples: int
    pbr: object = None  # PbrOptions for mode "pbr"


def camera_space_sensor(width: int, height: int, fov_deg: float) -> dict:
    """A pinhole at the origin with OpenCV axes (x right, y down, z forward), RGBA film, box filter."""
    mi = mitsuba()
    return {
        "type": "perspective",
        "fov": fov_deg,
        "fov_axis": "x",
        "near_clip": 0.01,
        "far_clip": 1e4,
        "to_world": mi.ScalarTransform4f(_OPENCV_TO_MITSUBA.tolist()),
        "sampler": {"type": "independent", "sample_count": 1},
        "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgba", "rfilter": {"type": "box"}},
    }


def empty_mesh(name: str, faces: np.ndarray, num_vertices: int, normals: bool, albedo: bool):
    """A Mitsuba mesh with the given faces and zero positions, to be posed by `params`.

    normals: smooth vertex normals (recomputed from the positions on update).
    albedo: a per-vertex ``vertex_albedo`` attribute (0.5 grey).
    """
    mi = mitsuba()
    import drjit as dr

    mesh = mi.Mesh(name, vertex_count=num_vertices, face_count=len(faces), has_vertex_normals=normals)
    params = mi.traverse(mesh)
    params["faces"] = dr.ravel(mi.Vector3u(np.ascontiguousarray(faces, dtype=np.uint32).T))
    params["vertex_positions"] = mi.Float(np.zeros(3 * num_vertices, dtype=np.float32))
    params.update()
    if albedo:
        mesh.add_attribute("vertex_albedo", 3, mi.Float(np.full(3 * num_vertices, 0.5, dtype=np.float32)))
    return mesh


def write_frame_params(params, written: dict, grad: bool, normals: np.ndarray | None, faces=None) -> None:
    """Write `written` (key -> drjit value) into `params`, tracking gradients if `grad`.

    Host-computed `normals` are written with the positions: Mitsuba then keeps
    them instead of recomputing its own (deterministic renders). Without them,
    a `grad` write with `faces` (the mesh's `mi.Vector3u`) writes the smooth
    normals of `scenes.normals` computed from the positions, so that their
    derivative stays finite on collapsed faces (Mitsuba's own gives NaN there).
    """
    mi = mitsuba()
    import drjit as dr

    for key, value in written.items():
        if grad:
            dr.enable_grad(value)
        params[key] = value
    if normals is not None:
        params["object.vertex_normals"] = mi.Float(np.ascontiguousarray(normals, dtype=np.float32).ravel())
    elif grad and faces is not None:
        from ponymitsuba.scenes.normals import smooth_vertex_normals

        positions = written[KEY_VERTICES]
        params["object.vertex_normals"] = smooth_vertex_normals(positions, faces, dr.width(positions) // 3)


def faces_jit(faces: np.ndarray):
    """(F, 3) vertex indices as the `mi.Vector3u` that `scenes.normals.smooth_vertex_normals` takes."""
    mi = mitsuba()
    return mi.Vector3u(np.ascontiguousarray(faces, dtype=np.uint32).T)


class TrainingScene:
    """A Mitsuba scene of one mesh in camera space, for the torch bridge.

    The bridge keeps one scene per frame of a batch: each scene's BVH then
    still matches its frame when the backward pass runs, so no frame pays for
    a second rebuild (about 6 ms a frame, a third of a step's cost).
    `generation` counts writes, so a caller can tell whether the frame it
    wrote is still the one in the scene.
    """

    generation: int = 0

    def __init__(self, key: SceneKey, faces: np.ndarray):
        mi = mitsuba()

        import ponymitsuba.integrators  # noqa: F401  (registers the integrators)

        if key.mode not in INTEGRATOR_BY_MODE:
            raise ValueError(f"unknown render mode {key.mode!r}; choose one of {sorted(INTEGRATOR_BY_MODE)}")
        self.key = key
        self.mode = key.mode
        mesh = empty_mesh("object", faces, key.num_vertices, normals=True, albedo=self.mode == "shading")
        self.scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": INTEGRATOR_BY_MODE[self.mode], "silhouette_samples": key.silhouette_samples},
                "sensor": camera_space_sensor(key.width, key.height, key.fov_deg),
                "object": mesh,
            }
        )
        self.integrator = self.scene.integrator()
        # Shading differentiates the smooth normals: written with each frame (`write_frame_params`).
        self.faces = faces_jit(faces) if self.mode == "shading" else None
        self.params = mi.traverse(self.scene)
        keep = [KEY_VERTICES, "object.vertex_normals"] + ([KEY_ALBEDO, KEY_LIGHT_DIRECTION, KEY_AMBIENT, KEY_DIFFUSE] if self.mode == "shading" else [])
        self.params.keep(keep)

    def set_frame(self, vertices: np.ndarray, light=None, albedo: np.ndarray | None = None, grad: bool = True, normals: np.ndarray | None = None) -> dict:
        """Write one frame into the scene; with `grad`, the written variables track gradients.

        Gradient tracking is on by default and costs nothing in a primal
        render; it must be on when the BVH is built for the mesh to take part
        in silhouette sampling later.

        vertices: (V, 3) float32 camera-space positions. light: (direction (3,),
        ambient, diffuse) or None. albedo: (V, 3) or None. Returns the drjit
        variables written, by key, for reading their gradients after a backward pass.
        """
        mi = mitsuba()
        written = {KEY_VERTICES: mi.Float(np.ascontiguousarray(vertices, dtype=np.float32).ravel())}
        if self.mode == "shading":
            if light is not None:
                direction, ambient, diffuse = light
                written[KEY_LIGHT_DIRECTION] = mi.Vector3f(*[float(c) for c in direction])
                written[KEY_AMBIENT] = mi.Float(float(ambient))
                written[KEY_DIFFUSE] = mi.Float(float(diffuse))
            if albedo is not None:
                written[KEY_ALBEDO] = mi.Float(np.ascontiguousarray(albedo, dtype=np.float32).ravel())
        write_frame_params(self.params, written, grad, normals, self.faces)
        self.params.update()
        self.generation += 1
        return {key: self.params[key] for key in written}

    def render(self, seed, spp: int) -> np.ndarray:
        """Primal RGBA image (H, W, 4) of the frame last written."""
        return np.array(self.integrator.render(self.scene, seed=seed, spp=spp), dtype=np.float32)

    def backward(self, grad_image: np.ndarray, seed, spp: int) -> None:
        """Accumulate d(sum(grad_image * image)) into the variables written with grad=True."""
        mi = mitsuba()
        grad = mi.TensorXf(np.ascontiguousarray(grad_image, dtype=np.float32))
        self.integrator.render_backward(self.scene, self.params, grad, seed=seed, spp=spp)

