"""Where a NaN gradient can be born with a finite loss, and that it no longer is.

Found hunting a stage-1 run's rare "non-finite gradient (norm nan)" with a
finite loss. The one source the experiments showed: Mitsuba's own smooth
vertex normals (recomputed from the positions at each update) differentiate
through unguarded normalisations, so a face with a zero-length edge (a vertex
at exactly the position of a neighbour) gives that vertex a NaN position
gradient in every mode that shades with smooth normals ("shading", "pbr"),
while the image and the loss stay finite. The scenes now write normals of
their own (`scenes.normals`), the same weighting with guarded divisions.
"""

import numpy as np
import pytest
import torch

from ponymitsuba.render import Lights, RenderSettings, render
from ponymitsuba.scenes.camera import Camera

RES = 64
CAMERA = torch.tensor(Camera(width=RES, height=RES).world_to_camera, dtype=torch.float32)
LIGHT = Lights(torch.tensor([0.0, 0.6, 0.8]), torch.tensor(0.5), torch.tensor(0.75))


def _collapsed_edges(posed_animal, frames_wanted: int = 4, faces_tried: int = 8):
    """Frames of the posed animal, each with one vertex moved exactly onto another vertex of a face.

    Which vertex of a face is moved onto which decides whether Mitsuba's own normals have a NaN
    derivative (some do, some do not), so the candidates (every ordered vertex pair of the faces
    nearest the camera) are screened on Mitsuba's normals alone, without rendering, and the first
    `frames_wanted` with a NaN are kept (the first candidates if none has one).
    Returns (vertices [B, V, 3], faces, the moved vertex of each frame).
    """
    from ponymitsuba.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    vertices, faces = posed_animal
    depth = (vertices[faces].mean(1) @ CAMERA[:3, :3].T + CAMERA[:3, 3])[:, 2]
    weights = mi.Float(np.random.default_rng(0).standard_normal(3 * len(vertices)).astype(np.float32))
    candidates, nan_in_mitsuba = [], []
    for face in depth.argsort()[:faces_tried].tolist():
        corners = faces[face].tolist()
        for k in range(3):
            for a, b in ((corners[k], corners[(k + 1) % 3]), (corners[(k + 1) % 3], corners[k])):
                collapsed = vertices.clone()
                collapsed[b] = collapsed[a]
                params, pos = _mitsuba_mesh((collapsed @ CAMERA[:3, :3].T + CAMERA[:3, 3]).numpy(), faces.numpy())
                dr.backward(dr.sum(params["vertex_normals"] * weights))
                candidates.append((collapsed, b))
                nan_in_mitsuba.append(not np.isfinite(np.array(dr.grad(pos))).all())
    chosen = [c for c, bad in zip(candidates, nan_in_mitsuba) if bad][:frames_wanted] or candidates[:frames_wanted]
    return torch.stack([c[0] for c in chosen]), faces, [c[1] for c in chosen]


def _loss(images: torch.Tensor) -> torch.Tensor:
    return ((images[..., 3] - 0.5) ** 2).mean() + images[..., :3].mean()


def _assert_finite(grad: torch.Tensor, moved: list[int]) -> None:
    for frame, vertex in enumerate(moved):
        bad = (~torch.isfinite(grad[frame])).any(-1).nonzero()[:, 0].tolist()
        assert bad == [], f"frame {frame}: non-finite vertex gradients at {bad} (vertex {vertex} was moved onto a vertex of its face)"


@pytest.mark.parametrize("engine", ["batched", "per_frame"])
def test_shading_gradient_is_finite_when_a_vertex_sits_on_its_neighbour(posed_animal, engine):
    vertices, faces, moved = _collapsed_edges(posed_animal)
    # The per-frame engine renders one frame per call here: in a batch its frames after the
    # first get no derivative through the normals at all (measured; a separate issue), so a
    # NaN born there could only show in the first frame.
    batches = [slice(None)] if engine == "batched" else [slice(b, b + 1) for b in range(len(moved))]
    for frames, seed in [(frames, seed) for frames in batches for seed in (1, 2)]:
        v = vertices[frames].clone().requires_grad_(True)
        settings = RenderSettings(width=RES, height=RES, mode="shading", seed=seed, engine=engine)
        loss = _loss(render(v, faces, CAMERA, LIGHT, torch.full((3,), 0.5), settings))
        assert torch.isfinite(loss)
        loss.backward()
        _assert_finite(v.grad, moved[frames])
        assert all(g.abs().sum() > 0 for g in v.grad)  # every frame was differentiated


def test_pbr_gradient_is_finite_when_a_vertex_sits_on_its_neighbour(posed_animal):
    vertices, faces, moved = _collapsed_edges(posed_animal, frames_wanted=3)
    v = vertices.clone().requires_grad_(True)
    images = render(v, faces, CAMERA, None, torch.full((3,), 0.5), RenderSettings(width=RES, height=RES, mode="pbr", spp=2, seed=1))
    _loss(images).backward()
    _assert_finite(v.grad, moved)


def _mitsuba_mesh(positions: np.ndarray, faces: np.ndarray):
    """A Mitsuba mesh with smooth normals, positions tracking gradients: (params, positions variable)."""
    from ponymitsuba.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    mesh = mi.Mesh("probe", vertex_count=len(positions), face_count=len(faces), has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["faces"] = mi.UInt32(np.ascontiguousarray(faces, dtype=np.uint32).ravel())
    pos = mi.Float(np.ascontiguousarray(positions, dtype=np.float32).ravel())
    dr.enable_grad(pos)
    params["vertex_positions"] = pos
    params.update()  # Mitsuba recomputes the normals
    return params, pos


def _ours(positions: np.ndarray, faces: np.ndarray, weights: np.ndarray):
    """(normals (V, 3), d(sum(weights * normals))/d(positions) (V, 3)) of `scenes.normals`."""
    from ponymitsuba.backend import mitsuba
    from ponymitsuba.scenes.normals import smooth_vertex_normals
    from ponymitsuba.scenes.training import faces_jit

    mi = mitsuba()
    import drjit as dr

    pos = mi.Float(np.ascontiguousarray(positions, dtype=np.float32).ravel())
    dr.enable_grad(pos)
    normals = smooth_vertex_normals(pos, faces_jit(faces), len(positions))
    dr.backward(dr.sum(normals * mi.Float(weights.ravel())))
    return np.array(normals).reshape(-1, 3), np.array(dr.grad(pos)).reshape(-1, 3)


def test_smooth_vertex_normals_are_mitsubas_on_a_regular_mesh(posed_animal):
    """Behaviour unchanged: on the posed animal the normals and their derivative are Mitsuba's."""
    from ponymitsuba.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    vertices, faces = posed_animal
    camera_space = (vertices @ CAMERA[:3, :3].T + CAMERA[:3, 3]).numpy()
    faces = faces.numpy()
    weights = np.random.default_rng(0).standard_normal(camera_space.shape).astype(np.float32)
    params, pos = _mitsuba_mesh(camera_space, faces)
    reference = params["vertex_normals"]
    dr.backward(dr.sum(reference * mi.Float(weights.ravel())))
    reference_grad = np.array(dr.grad(pos)).reshape(-1, 3)
    normals, grad = _ours(camera_space, faces, weights)
    np.testing.assert_allclose(normals, np.array(reference).reshape(-1, 3), atol=1e-6)
    # the same sums in another order (atomic scatter-adds): float32 rounding apart
    np.testing.assert_allclose(grad, reference_grad, rtol=1e-4, atol=1e-5 * np.abs(reference_grad).max())


def test_smooth_vertex_normals_are_finite_on_collapsed_faces():
    """A zero-length edge, a zero-area face and a vertex with only collapsed faces: finite values and derivatives."""
    positions = np.array([
        [0.0, 0.0, 5.0], [0.0, 0.0, 5.0],  # 0 and 1 coincide
        [1.0, 0.0, 5.0], [0.0, 1.0, 5.0], [1.0, 1.0, 5.2],
        [2.0, 0.0, 5.0], [3.0, 0.0, 5.0],  # 2, 5, 6 collinear
    ])
    faces = np.array([
        [0, 2, 3], [2, 4, 3],   # regular
        [1, 2, 0], [0, 3, 1],   # collapsed by the zero-length edge 0-1: vertex 1 has no other face
        [2, 5, 6],              # zero area: 5 and 6 have no other face
        [2, 5, 4],              # regular, so that 5 has a normal again
    ])
    weights = np.random.default_rng(1).standard_normal(positions.shape).astype(np.float32)
    normals, grad = _ours(positions, faces, weights)
    assert np.isfinite(normals).all() and np.isfinite(grad).all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(normals[0], [0.0, 0.0, 1.0], atol=1e-6)  # from the regular face 0 alone
    np.testing.assert_allclose(normals[1], [1.0, 0.0, 0.0])  # no face of nonzero area: the fallback
    np.testing.assert_allclose(normals[6], [1.0, 0.0, 0.0])
    assert np.abs(normals[5] - [1.0, 0.0, 0.0]).max() > 0.1  # face 5 gives it a real normal


def test_bridge_names_the_frames_when_mitsuba_returns_nonfinite_gradients(posed_animal, monkeypatch):
    """A NaN born in the renderer is reported as such (and passed on unchanged); a finite backward says nothing."""
    import warnings

    from ponymitsuba.render import backends

    vertices, faces = posed_animal
    settings = RenderSettings(width=32, height=32, mode="shading", seed=1)

    def rendered_grad():
        v = vertices[None].expand(2, -1, -1).clone().requires_grad_(True)
        _loss(render(v, faces, CAMERA, LIGHT, torch.full((3,), 0.5), settings)).backward()
        return v.grad

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert torch.isfinite(rendered_grad()).all()
    assert not [w for w in caught if "non-finite gradients" in str(w.message)]

    backward = backends.BatchedBackend.backward

    def poisoned(self, *args):
        grads = backward(self, *args)
        grads.vertices[1, 7] = np.nan
        return grads

    monkeypatch.setattr(backends.BatchedBackend, "backward", poisoned)
    with pytest.warns(RuntimeWarning, match=r"non-finite gradients of vertices \(frame 1: 1 of"):
        grad = rendered_grad()
    assert torch.isnan(grad[1, 7]).all() and torch.isfinite(grad[0]).all()
