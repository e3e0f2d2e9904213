"""The physically based option (Mitsuba's projective integrators): lights, environment maps, gradients."""

import numpy as np
import pytest
import torch
import trimesh

from ponymitsuba.errors import InputError
from ponymitsuba.render import Lights, RenderSettings, render
from ponymitsuba.scenes.camera import Camera
from ponymitsuba.scenes.pbr import PbrOptions

SPHERE = trimesh.creation.icosphere(3)
VERTS = torch.tensor(SPHERE.vertices, dtype=torch.float32)[None]
FACES = torch.tensor(SPHERE.faces)
CAMERA = torch.tensor(Camera.orbit(20.0, 20.0, width=64, height=64).world_to_camera, dtype=torch.float32)
LIGHT = Lights(torch.tensor([0.5, 0.8, 0.3]), torch.tensor(0.3), torch.tensor(2.0))


def _settings(**pbr):
    return RenderSettings(mode="pbr", width=64, height=64, spp=32, spp_grad=8, seed=3, pbr=PbrOptions(**pbr))


def _write_envmap(path, value):
    from ponymitsuba.backend import mitsuba

    mi = mitsuba()
    mi.Bitmap(np.full((16, 32, 3), value, dtype=np.float32)).write(str(path))


@pytest.mark.parametrize("integrator", ["prb_projective", "direct_projective"])
def test_pbr_renders_and_differentiates_vertices_and_albedo(integrator):
    v = VERTS.clone().requires_grad_()
    albedo = torch.full((VERTS.shape[1], 3), 0.6, requires_grad=True)
    img = render(v, FACES, CAMERA, LIGHT, albedo, _settings(integrator=integrator))
    assert img.shape == (1, 64, 64, 4) and torch.isfinite(img).all()
    assert 0.1 < float(img[0, ..., 3].detach().mean()) < 0.6
    ((img[..., :3] - 0.2) ** 2).mean().backward()
    assert torch.isfinite(v.grad).all() and float(v.grad.norm()) > 0
    assert torch.isfinite(albedo.grad).all() and float(albedo.grad.norm()) > 0


def test_pbr_albedo_gradient_matches_finite_differences():
    """Radiance is linear in a uniform albedo gain along direct paths; AD vs central FD."""
    settings = RenderSettings(mode="pbr", width=64, height=64, spp=64, spp_grad=32, seed=None, pbr=PbrOptions(integrator="direct_projective"))
    base = torch.full((VERTS.shape[1], 3), 0.5)

    def loss_with(gain, s):
        return (render(VERTS, FACES, CAMERA, LIGHT, base * gain, s)[..., :3] ** 2).mean()

    def loss(gain):
        return loss_with(gain, settings)

    gain = torch.tensor(1.0, requires_grad=True)
    ad = torch.stack([torch.autograd.grad(loss(gain), gain)[0] for _ in range(12)]).mean()
    fixed = RenderSettings(mode="pbr", width=64, height=64, spp=512, seed=5, pbr=settings.pbr)
    with torch.no_grad():
        fd = (loss_with(torch.tensor(1.05), fixed) - loss_with(torch.tensor(0.95), fixed)) / 0.1
    assert abs(float(ad) - float(fd)) < 0.03 * abs(float(fd)), (float(ad), float(fd))


def test_environment_map_lights_the_object(tmp_path):
    dim, bright = tmp_path / "dim.exr", tmp_path / "bright.exr"
    _write_envmap(dim, 0.2)
    _write_envmap(bright, 0.8)
    images = [render(VERTS, FACES, CAMERA, LIGHT, torch.tensor([0.5, 0.5, 0.5]), _settings(envmap=str(p), sun=False))[0] for p in (dim, bright)]
    inside = images[0][..., 3] > 0.99
    ratio = float(images[1][inside][:, :3].mean() / images[0][inside][:, :3].mean())
    assert abs(ratio - 4.0) < 0.1  # no sun: radiance is linear in the environment


def test_unreadable_environment_map_is_refused(tmp_path):
    bad = tmp_path / "sky.exr"
    bad.write_text("not an image")
    with pytest.raises(InputError, match="sky.exr.*cannot read"):
        render(VERTS, FACES, CAMERA, LIGHT, settings=_settings(envmap=str(bad)))
    with pytest.raises(InputError, match="not found"):
        render(VERTS, FACES, CAMERA, LIGHT, settings=_settings(envmap=str(tmp_path / "missing.hdr")))


def test_pbr_refuses_light_gradients():
    lights = Lights(torch.tensor([0.5, 0.8, 0.3], requires_grad=True), torch.tensor(0.3), torch.tensor(1.0))
    with pytest.raises(InputError, match="does not differentiate light"):
        render(VERTS, FACES, CAMERA, lights, settings=_settings())
