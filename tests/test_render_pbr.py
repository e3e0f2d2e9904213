"""The physically based option (Mitsuba's projective integrators): lights, environment maps, gradients."""

import math

import numpy as np
import pytest
import torch
import trimesh

from ponymitsuba.errors import InputError
from ponymitsuba.render import Lights, PbrLight, PbrMaterial, RenderSettings, render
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




# ---- light and material gradients (issue 18) against central finite differences ----
#
# A linear loss (a fixed weight map times the image): its expectation's
# derivative is what both estimates aim at. AD: the mean of `ad_runs`
# backward passes with different seeds; FD: central differences, the same
# seed on both sides (common random numbers), many samples, averaged over
# `fd_seeds`. The sphere has 20,480 faces: the sun's direction moves the
# faceted terminator's self-shadowing, a visibility edge no integrator
# differentiates (measured: 1.4-2.7% of the azimuth derivative on 1,280 faces, under 1% on 20,480).

ENV_SHAPE = (8, 16)
FD_SPHERE = trimesh.creation.icosphere(5)
FD_VERTS = torch.tensor(FD_SPHERE.vertices, dtype=torch.float32)[None]
FD_FACES = torch.tensor(FD_SPHERE.faces)


def _smooth_envmap(height=ENV_SHAPE[0], width=ENV_SHAPE[1]):
    theta = (torch.arange(height) + 0.5) / height * math.pi
    phi = (torch.arange(width) + 0.5) / width * 2 * math.pi
    grey = 0.4 + 0.3 * torch.cos(theta)[:, None] + 0.2 * torch.sin(phi)[None, :] * torch.sin(theta)[:, None]
    return grey[..., None] * torch.tensor([1.0, 0.9, 0.8])


ENV = _smooth_envmap()
ENV_STEP = torch.rand(*ENV_SHAPE, 3, generator=torch.Generator().manual_seed(0)) - 0.5  # a direction in texel space


def _fd_camera(res):
    return torch.tensor(Camera.orbit(20.0, 20.0, width=res, height=res).world_to_camera, dtype=torch.float32)


def _ramp(res):
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, res), torch.linspace(-1, 1, res), indexing="ij")
    return torch.stack([1 + xx, 1 + yy, 1 - 0.5 * xx], -1)[None]


def _pbr_image(p, options, res, seed, spp, spp_grad=4):
    """p: scalar tensors by name (az, el: the sun's angles; sun; env; rot; texels: a step along
    ENV_STEP; rough, metal, spec; albedo: a gain); a missing name keeps the default."""
    direction = None
    if "az" in p:
        direction = torch.stack([torch.cos(p["el"]) * torch.sin(p["az"]), torch.sin(p["el"]), torch.cos(p["el"]) * torch.cos(p["az"])])
    texels = ENV + p["texels"] * ENV_STEP if "texels" in p else None
    light = PbrLight(direction, p.get("sun"), p.get("env"), p.get("rot"), texels)
    material = PbrMaterial(p.get("rough"), p.get("metal"), p.get("spec"))
    albedo = torch.tensor([0.7, 0.6, 0.5]) * p.get("albedo", torch.tensor(1.0))
    settings = RenderSettings(mode="pbr", width=res, height=res, spp=spp, spp_grad=spp_grad, seed=seed, pbr=options)
    return render(FD_VERTS, FD_FACES, _fd_camera(res), light, albedo, settings, material)[..., :3]


def _ad_and_fd(options, base, res, spp_grad, ad_runs, fd_spp, fd_seeds=(7,), weight=None, step=0.02, ad_seed=100):
    """Mean AD and central-FD derivatives of mean(weight * image) w.r.t. each scalar in `base`."""
    weight = _ramp(res) if weight is None else weight
    ad = {name: 0.0 for name in base}
    for run in range(ad_runs):
        p = {name: torch.tensor(value, requires_grad=True) for name, value in base.items()}
        (_pbr_image(p, options, res, seed=ad_seed + run, spp=1, spp_grad=spp_grad) * weight).mean().backward()
        for name in base:
            ad[name] += float(p[name].grad) / ad_runs
    fd = {name: 0.0 for name in base}
    with torch.no_grad():
        for name in base:
            for seed in fd_seeds:
                def at(delta, name=name, seed=seed):
                    p = {k: torch.tensor(v + (delta if k == name else 0.0)) for k, v in base.items()}
                    return float((_pbr_image(p, options, res, seed=seed, spp=fd_spp) * weight).mean())

                fd[name] += (at(step) - at(-step)) / (2 * step) / len(fd_seeds)
    return ad, fd


def _assert_close(ad, fd, tol=0.03):
    errors = {name: abs(ad[name] - fd[name]) / abs(fd[name]) for name in fd}
    report = ", ".join(f"{name}: AD {ad[name]:.4g} FD {fd[name]:.4g} ({errors[name]:.1%})" for name in fd)
    print(report)
    assert max(errors.values()) < tol, report


SUN_BASE = dict(az=0.6, el=0.7, sun=2.0, albedo=1.0)
ENV_BASE = dict(env=0.8, rot=0.3, texels=0.0)  # rot: 0.76 of a column, +-0.05 with the FD step: one interpolation segment
MATERIAL_BASE = dict(sun=1.0, env=1.0, rough=0.6, metal=0.7, spec=0.6)


def test_pbr_sun_gradients_match_finite_differences():
    """The sun's direction (azimuth and elevation, through `PbrLight.sun_direction`) and
    intensity, and the albedo; diffuse BSDF under the uniform sky."""
    options = PbrOptions(integrator="direct_projective", bsdf="diffuse")
    _assert_close(*_ad_and_fd(options, SUN_BASE, res=32, spp_grad=128, ad_runs=8, fd_spp=1024))


def test_pbr_environment_gradients_match_finite_differences():
    """The environment map's intensity, rotation and texels (one direction in texel space),
    8 x 16 texels, under the principled BSDF and the sun."""
    options = PbrOptions(integrator="direct_projective", bsdf="principled", roughness=0.6, metallic=0.1, envmap_resolution=ENV_SHAPE)
    _assert_close(*_ad_and_fd(options, ENV_BASE, res=32, spp_grad=128, ad_runs=4, fd_spp=1024))


def test_pbr_material_gradients_match_finite_differences():
    """The principled BSDF's roughness, metallic and specular, and the uniform sky's radiance
    (the sun's intensity is in `SUN_BASE`)."""
    options = PbrOptions(integrator="direct_projective", bsdf="principled")
    base = {name: value for name, value in MATERIAL_BASE.items() if name != "sun"}
    _assert_close(*_ad_and_fd(options, base, res=32, spp_grad=128, ad_runs=12, fd_spp=2048))


def test_prb_projective_differentiates_the_sun_like_direct_projective():
    """The patched prb_projective (its own copy of the one-line change): on a convex object
    (no interreflection) its light gradients match direct_projective's."""
    grads = {}
    for integrator in ("direct_projective", "prb_projective"):
        p = {name: torch.tensor(value, requires_grad=True) for name, value in SUN_BASE.items()}
        (_pbr_image(p, PbrOptions(integrator=integrator, bsdf="diffuse"), 32, seed=11, spp=1, spp_grad=64) * _ramp(32)).mean().backward()
        grads[integrator] = torch.stack([p[name].grad for name in SUN_BASE])
    assert (grads["prb_projective"].abs() > 0).all()
    assert torch.allclose(grads["prb_projective"], grads["direct_projective"], rtol=0.05), grads


@pytest.mark.slow
@pytest.mark.parametrize("group", ["sun", "environment", "material"])
def test_pbr_gradients_match_finite_differences_at_128px(group):
    """The issue's bar (3% at 128 px), every parameter, prb_projective."""
    options, base = {
        "sun": (PbrOptions(bsdf="diffuse"), SUN_BASE),
        "environment": (PbrOptions(bsdf="principled", roughness=0.6, metallic=0.1, envmap_resolution=ENV_SHAPE), ENV_BASE),
        "material": (PbrOptions(bsdf="principled"), MATERIAL_BASE),
    }[group]
    _assert_close(*_ad_and_fd(options, base, res=128, spp_grad=32, ad_runs=6, fd_spp=512, fd_seeds=(7, 8)))


def test_pbr_frames_get_their_own_light_and_material_gradients():
    """Frame 1's parameters get frame 1's gradient only: the same whatever frame 0's loss is,
    and frame 0's parameters get exactly 0 when only frame 1 is in the loss. (Mitsuba's
    backward pass of frame 0 used to wipe the graph of frame 1's derived parameters: the
    sun's transform, the map's texture, the BSDF's specular, the smooth normals.)"""
    cameras = torch.stack([_fd_camera(32), torch.tensor(Camera.orbit(-30.0, 10.0, width=32, height=32).world_to_camera, dtype=torch.float32)])
    settings = RenderSettings(mode="pbr", width=32, height=32, spp=2, spp_grad=8, seed=5, pbr=PbrOptions(integrator="direct_projective", bsdf="principled", envmap_resolution=ENV_SHAPE))

    def grads(weight0):
        p = dict(
            sun_direction=torch.tensor([[0.5, 0.8, 0.3], [-0.3, 0.6, 0.7]], requires_grad=True),
            sun_intensity=torch.tensor([2.0, 1.5], requires_grad=True),
            env_intensity=torch.tensor([[0.8, 0.8, 0.8], [0.5, 0.6, 0.7]], requires_grad=True),
            env_rotation=torch.tensor([0.3, -1.0], requires_grad=True),
            env_texels=ENV.expand(2, *ENV.shape).clone().requires_grad_(),
            roughness=torch.tensor([0.5, 0.7], requires_grad=True),
            metallic=torch.tensor([0.2, 0.6], requires_grad=True),
            specular=torch.tensor([0.5, 0.4], requires_grad=True),
            albedo=torch.tensor([[0.6, 0.5, 0.4], [0.3, 0.5, 0.7]], requires_grad=True),
            vertices=VERTS.expand(2, -1, -1).clone().requires_grad_(),
        )
        light = PbrLight(*(p[name] for name in ("sun_direction", "sun_intensity", "env_intensity", "env_rotation", "env_texels")))
        material = PbrMaterial(p["roughness"], p["metallic"], p["specular"])
        albedo = p["albedo"][:, None, :].expand(2, VERTS.shape[1], 3)
        images = render(p["vertices"], FACES, cameras, light, albedo, settings, material)
        (weight0 * images[0, ..., :3].mean() + images[1, ..., :3].mean()).backward()
        return {name: value.grad for name, value in p.items()}

    only_frame1, both = grads(0.0), grads(10.0)
    for name in only_frame1:
        assert (only_frame1[name][0] == 0).all(), name
        assert only_frame1[name][1].abs().sum() > 0, name
        assert torch.allclose(only_frame1[name][1], both[name][1], rtol=1e-3, atol=1e-7), name
        assert both[name][0].abs().sum() > 0, name


def test_environment_rotation_turns_the_map_about_world_up():
    """Turning the world (object, camera) by phi about +y and the map by env_rotation=phi
    leaves the image as it was; -phi does not. phi is 2 columns: the shift is exact."""
    width = ENV_SHAPE[1]
    phi = 2 * math.pi * 2 / width
    theta = (torch.arange(width) + 0.5) / width * 2 * math.pi
    texels = (0.1 + torch.relu(torch.sin(theta)))[None, :, None].expand(*ENV_SHAPE, 3)  # one bright side
    rotation = torch.tensor([[math.cos(phi), 0.0, math.sin(phi)], [0.0, 1.0, 0.0], [-math.sin(phi), 0.0, math.cos(phi)]])
    camera = _fd_camera(32)
    turned_camera = camera.clone()
    turned_camera[:3, :3] = camera[:3, :3] @ rotation.T
    settings = RenderSettings(mode="pbr", width=32, height=32, spp=256, seed=3, pbr=PbrOptions(integrator="direct_projective", sun=False, envmap_resolution=ENV_SHAPE))
    albedo = torch.tensor([0.6, 0.6, 0.6])

    def image(vertices, cam, angle):
        return render(vertices, FACES, cam, PbrLight(env_rotation=torch.tensor(angle), env_texels=texels), albedo, settings)[0, ..., :3]

    reference = image(VERTS, camera, 0.0)
    turned = VERTS @ rotation.T
    same, opposite = image(turned, turned_camera, phi), image(turned, turned_camera, -phi)
    scale = float(reference.abs().mean())
    assert float((same - reference).abs().mean()) < 0.02 * scale
    assert float((opposite - reference).abs().mean()) > 0.1 * scale


def _envmap_settings(**pbr):
    return RenderSettings(mode="pbr", width=16, height=16, spp=1, spp_grad=1, seed=1, pbr=PbrOptions(**pbr))


@pytest.mark.parametrize(
    "light, material, pbr, message",
    [
        (PbrLight(sun_direction=torch.tensor([float("nan"), 1.0, 0.0])), None, {}, "sun_direction holds NaN"),
        (PbrLight(sun_intensity=torch.tensor(float("nan"))), None, {}, "sun_intensity holds NaN"),
        (PbrLight(env_intensity=torch.tensor([float("nan")])), None, {}, "env_intensity holds NaN"),
        (PbrLight(env_rotation=torch.tensor(float("nan"))), None, {"envmap_resolution": ENV_SHAPE}, "env_rotation holds NaN"),
        (PbrLight(env_texels=torch.full((*ENV_SHAPE, 3), float("nan"))), None, {"envmap_resolution": ENV_SHAPE}, "env_texels holds NaN"),
        (None, PbrMaterial(roughness=torch.tensor(float("nan"))), {"bsdf": "principled"}, "roughness holds NaN"),
        (None, PbrMaterial(metallic=torch.tensor([float("nan")])), {"bsdf": "principled"}, "metallic holds NaN"),
        (None, PbrMaterial(specular=torch.tensor(float("inf"))), {"bsdf": "principled"}, "specular holds NaN"),
        (None, PbrMaterial(metallic=torch.tensor(0.5)), {"bsdf": "diffuse"}, "metallic given but PbrOptions.bsdf is 'diffuse'"),
        (None, PbrMaterial(roughness=torch.tensor(0.5)), {"bsdf": "diffuse"}, "roughness given but"),
        (None, PbrMaterial(roughness=torch.tensor(1.5)), {"bsdf": "principled"}, r"roughness must lie in \[0, 1\]"),
        (PbrLight(env_rotation=torch.tensor(0.1)), None, {}, "env_rotation needs an environment map"),
        (PbrLight(env_texels=torch.ones(4, 8, 3)), None, {"envmap_resolution": ENV_SHAPE}, "env_texels must be"),
        (PbrLight(env_texels=-torch.ones(*ENV_SHAPE, 3)), None, {"envmap_resolution": ENV_SHAPE}, "negative"),
        (PbrLight(sun_direction=torch.tensor([0.0, 1.0, 0.0])), None, {"sun": False}, "sun_direction given but the scene has no sun"),
        (PbrLight(sun_intensity=torch.ones(3, 3)), None, {}, "sun_intensity must be"),
        (PbrLight(sun_direction=torch.zeros(3)), None, {}, "zero length"),
    ],
)
def test_bad_pbr_inputs_are_refused_by_name(light, material, pbr, message):
    with pytest.raises(InputError, match=message):
        render(VERTS, FACES, CAMERA, light, settings=_envmap_settings(**pbr), material=material)


def test_pbr_light_and_material_are_refused_outside_pbr_mode():
    settings = RenderSettings(mode="shading", width=16, height=16)
    with pytest.raises(InputError, match="PbrLight is for mode 'pbr'"):
        render(VERTS, FACES, CAMERA, PbrLight(), settings=settings)
    with pytest.raises(InputError, match="PbrMaterial.*mode 'pbr'"):
        render(VERTS, FACES, CAMERA, None, settings=settings, material=PbrMaterial(roughness=torch.tensor(0.5)))


def test_pbr_lights_are_differentiable():
    """The shading mode's `Lights` drive the sun and the uniform sky, now with gradients."""
    lights = Lights(torch.tensor([0.5, 0.8, 0.3], requires_grad=True), torch.tensor(0.3, requires_grad=True), torch.tensor(1.0, requires_grad=True))
    img = render(VERTS, FACES, CAMERA, lights, settings=_envmap_settings(integrator="direct_projective"))
    img[..., :3].mean().backward()
    for value in (lights.direction, lights.ambient, lights.diffuse):
        assert value.grad is not None and float(value.grad.abs().sum()) > 0
