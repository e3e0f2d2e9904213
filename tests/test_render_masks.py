"""Mitsuba masks against the torch reference and the analytic disc; bad input is refused."""

import math

import pytest
import torch
import trimesh

from ponymitsuba.errors import InputError
from ponymitsuba.render import Lights, RenderSettings, render
from ponymitsuba.render.reference import soft_silhouette
from ponymitsuba.scenes.camera import Camera

RES = 128


def iou(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum()) / float((a | b).sum())


def test_sphere_mask_area_matches_analytic_disc():
    """A centred unit sphere at distance d projects to a disc of radius f / sqrt(d^2 - 1) pixels."""
    sphere = trimesh.creation.icosphere(6)
    camera = Camera(width=RES, height=RES)  # at (0, 0, 10), looking at the origin
    img = render(torch.tensor(sphere.vertices, dtype=torch.float32)[None], torch.tensor(sphere.faces), torch.tensor(camera.world_to_camera, dtype=torch.float32), settings=RenderSettings(mode="mask", spp=64, seed=1))
    disc = math.pi * (camera.focal_px / math.sqrt(10.0**2 - 1.0)) ** 2
    # The icosphere is inscribed in the unit sphere: its silhouette is slightly
    # smaller than the disc (by at most the edge sagitta, < 0.1% at level 6).
    assert abs(float(img[0, ..., 3].sum()) / disc - 1.0) < 0.01


def test_sphere_mask_matches_torch_reference():
    sphere = trimesh.creation.icosphere(4)
    verts = torch.tensor(sphere.vertices, dtype=torch.float32)[None] + torch.tensor([0.3, -0.2, 0.1])
    cam = torch.tensor(Camera.orbit(35.0, 20.0).world_to_camera, dtype=torch.float32)
    faces = torch.tensor(sphere.faces)
    mitsuba_mask = render(verts, faces, cam, settings=RenderSettings(mode="mask", spp=64, seed=2))[0, ..., 3]
    reference = soft_silhouette(verts, faces, cam[None], RES, RES)[0]
    assert iou(mitsuba_mask, reference) > 0.98


def test_posed_builtin_animal_mask_matches_torch_reference(posed_animal):
    verts, faces = posed_animal
    cam = torch.tensor(Camera.orbit(60.0, 15.0).world_to_camera, dtype=torch.float32)
    mitsuba_mask = render(verts[None], faces, cam, settings=RenderSettings(mode="mask", spp=64, seed=3))[0, ..., 3]
    reference = soft_silhouette(verts[None], faces, cam[None], RES, RES)[0]
    assert float(mitsuba_mask.sum()) > 500, "the animal must fill a good part of the frame"
    assert iou(mitsuba_mask, reference) > 0.98


def test_shading_matches_closed_form_on_a_plane():
    """A square facing the camera: colour = albedo * (ambient + diffuse * cos), alpha = 1."""
    verts = torch.tensor([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])[None]
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    cam = torch.tensor(Camera().world_to_camera, dtype=torch.float32)
    light = torch.tensor([0.0, 0.6, 0.8])
    albedo = torch.tensor([0.2, 0.5, 0.9])
    img = render(verts, faces, cam, Lights(light, torch.tensor(0.3), torch.tensor(0.7)), albedo, RenderSettings(mode="shading", spp=4, seed=0))
    centre = img[0, RES // 2 - 5 : RES // 2 + 5, RES // 2 - 5 : RES // 2 + 5].reshape(-1, 4)
    expected = albedo * (0.3 + 0.7 * 0.8)
    assert torch.allclose(centre[:, :3], expected.expand(100, 3), atol=1e-5)
    assert torch.allclose(centre[:, 3], torch.ones(100))
    assert float(img[0, 0, 0, 3]) == 0.0  # the corner of the image sees nothing


def _sphere():
    s = trimesh.creation.icosphere(2)
    return torch.tensor(s.vertices, dtype=torch.float32)[None], torch.tensor(s.faces)


CAM = torch.tensor(Camera().world_to_camera, dtype=torch.float32)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda v, f: (v.clone().index_put_((torch.tensor([0]), torch.tensor([0]), torch.tensor([0])), torch.tensor(float("nan"))), f), "NaN or Inf"),
        (lambda v, f: (v * float("inf"), f), "NaN or Inf"),
        (lambda v, f: (v[:, :0], f), "empty"),
        (lambda v, f: (v, f[:0]), "non-empty"),
        (lambda v, f: (v, f + 1000), "out of range"),
        (lambda v, f: (v, -f), "out of range"),
        (lambda v, f: (v[0], f), r"\[B, V, 3\]"),
        (lambda v, f: (v[..., :2], f), r"\[B, V, 3\]"),
        (lambda v, f: (v.to(torch.int32), f), "floating-point"),
        (lambda v, f: (v, f.float()), "integer"),
    ],
)
def test_bad_geometry_is_refused_before_mitsuba(mutate, message):
    v, f = mutate(*_sphere())
    with pytest.raises(InputError, match=message):
        render(v, f, CAM, settings=RenderSettings(mode="mask"))


def test_bad_settings_and_cameras_are_refused():
    v, f = _sphere()
    with pytest.raises(InputError, match="image size"):
        render(v, f, CAM, settings=RenderSettings(width=0))
    with pytest.raises(InputError, match="render mode"):
        render(v, f, CAM, settings=RenderSettings(mode="xray"))
    with pytest.raises(InputError, match="cameras"):
        render(v, f, CAM[:3], settings=RenderSettings(mode="mask"))
    with pytest.raises(InputError, match="albedo"):
        render(v, f, CAM, albedo=torch.ones(7, 3))
    with pytest.raises(InputError, match="zero length"):
        render(v, f, CAM, Lights(torch.zeros(3)))
    with pytest.raises(InputError, match="NaN"):
        render(v, f, CAM, Lights(torch.tensor([float("nan"), 1.0, 0.0])))


def test_nan_loss_gradient_is_refused_and_scene_keeps_no_nan():
    v, f = _sphere()
    v = v.clone().requires_grad_()
    img = render(v, f, CAM, settings=RenderSettings(mode="mask", seed=1))
    with pytest.raises(FloatingPointError, match="NaN"):
        (img * float("nan")).sum().backward()
    # The next render of the same configuration is clean.
    again = render(v.detach(), f, CAM, settings=RenderSettings(mode="mask", seed=1))
    assert torch.isfinite(again).all() and torch.allclose(again, img.detach())


def test_released_scenes_are_rebuilt_and_render_the_same():
    from ponymitsuba.render import release_scenes

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    camera = Camera(width=24, height=24)
    faces = torch.tensor(sphere.faces)
    shifts = torch.linspace(-0.3, 0.3, 6)[:, None] * torch.tensor([1.0, 0.0, 0.0])
    verts = torch.tensor(sphere.vertices, dtype=torch.float32)[None] + shifts[:, None]  # [6, V, 3]
    w2c = torch.tensor(camera.world_to_camera, dtype=torch.float32)
    settings = RenderSettings(mode="mask", width=24, height=24, spp=4, seed=3)
    six = render(verts, faces, w2c, settings=settings)
    two = render(verts[:2], faces, w2c, settings=settings)
    assert release_scenes(keep_frames=2) >= 6  # the 6-frame scene is gone, the 2-frame one kept
    assert release_scenes(keep_frames=2) == 0
    assert torch.equal(render(verts, faces, w2c, settings=settings), six)  # rebuilt on demand
    assert torch.equal(render(verts[:2], faces, w2c, settings=settings), two)


@pytest.mark.parametrize("mode", ["mask", "shading"])
def test_forward_only_render_is_the_same_image_and_a_later_backward_still_works(posed_animal, mode):
    """A render nobody differentiates writes its scene without gradient tracking (faster
    updates); it must give the same image as a tracked one (to float rounding: the kernels
    traced differ, as two tracked renders' do after an untracked one), and the tracked render
    after it its gradients."""
    verts, faces = posed_animal
    cam = torch.tensor(Camera.orbit(60.0, 15.0).world_to_camera, dtype=torch.float32)
    lights = Lights(torch.tensor([0.3, 0.8, 0.5]), torch.tensor(0.3), torch.tensor(0.7))
    settings = RenderSettings(mode=mode, width=48, height=48, spp=2, seed=5)
    with torch.no_grad():
        untracked = render(verts[None], faces, cam, lights, torch.tensor([0.6, 0.5, 0.4]), settings)
    tracked_verts = verts[None].clone().requires_grad_(True)
    tracked = render(tracked_verts, faces, cam, lights, torch.tensor([0.6, 0.5, 0.4]), settings)
    assert float((untracked - tracked.detach()).abs().max()) < 1e-6
    tracked[..., 3].sum().backward()
    assert tracked_verts.grad is not None and float(tracked_verts.grad.abs().sum()) > 0
