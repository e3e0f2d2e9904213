"""Gradients of the Mitsuba bridge against central finite differences of the same renderer.

A box-filtered image is piecewise smooth in an edge's position: a loss's
derivative jumps each time an edge crosses a pixel boundary, so a finite
difference over a fraction of a pixel is not the derivative at a point
(measured: 4-10% apart on an L2 mask loss). Both sides are therefore
averaged over the same 16 sub-pixel shifts of the object (a 4 x 4 grid over
one pixel), which turns the loss into a smooth one whose derivative both
estimate. AD uses a large silhouette budget and one seed per shift; finite
differences use many samples per pixel and a fixed seed.
"""

import math

import pytest
import torch
import trimesh

from ponymitsuba.render import Lights, RenderSettings, render
from ponymitsuba.scenes.camera import Camera

RES = 128
SPHERE = trimesh.creation.icosphere(4, radius=1.0)
FACES = torch.tensor(SPHERE.faces)
BASE = torch.tensor(SPHERE.vertices, dtype=torch.float32)
CAMERA_POSE = Camera.orbit(20.0, 15.0, width=RES, height=RES)
CAMERA = torch.tensor(CAMERA_POSE.world_to_camera, dtype=torch.float32)
FD_SETTINGS = dict(width=RES, height=RES, spp=256, seed=7)
AD_SETTINGS = dict(width=RES, height=RES, spp=4, spp_grad=32, silhouette_samples=32768)
LIGHT = Lights(torch.tensor([0.6, 0.5, 0.6]), torch.tensor(0.25), torch.tensor(0.8))
TOLERANCE = 0.03


def _pixel_shifts() -> list[torch.Tensor]:
    """16 world-space shifts spanning one pixel along the image axes."""
    pixel = 10.0 / CAMERA_POSE.focal_px  # world units per pixel at the object's depth
    right, down = CAMERA[0, :3], CAMERA[1, :3]  # camera axes in world coordinates
    return [((i + 0.5) / 4 - 0.5) * pixel * right + ((j + 0.5) / 4 - 0.5) * pixel * down for i in range(4) for j in range(4)]


SHIFTS = _pixel_shifts()


def rel_err(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-12)


def check_gradient(loss_of, p0: torch.Tensor, directions, h: float, mode: str) -> None:
    """loss_of(param, settings, shift) -> scalar. Compares shift-averaged AD and central FD."""
    ad = torch.zeros_like(p0)
    fd = torch.zeros(len(directions))
    fd_settings = RenderSettings(mode=mode, **FD_SETTINGS)
    for k, shift in enumerate(SHIFTS):
        p = p0.detach().clone().requires_grad_()
        loss_of(p, RenderSettings(mode=mode, seed=100 + k, **AD_SETTINGS), shift).backward()
        ad += p.grad / len(SHIFTS)
        with torch.no_grad():
            for i, d in enumerate(directions):
                plus = loss_of(p0 + h * d, fd_settings, shift)
                minus = loss_of(p0 - h * d, fd_settings, shift)
                fd[i] += float(plus - minus) / (2 * h) / len(SHIFTS)
    for i, d in enumerate(directions):
        assert abs(float(fd[i])) > 1e-7, "test setup: the loss must depend on this parameter"
        got = float(ad @ d)
        assert rel_err(got, float(fd[i])) < TOLERANCE, f"direction {d.tolist()}: AD {got:.6g} vs FD {float(fd[i]):.6g}"


def target_image(mode: str, offset) -> torch.Tensor:
    verts = (BASE + torch.tensor(offset))[None]
    with torch.no_grad():
        return render(verts, FACES, CAMERA, LIGHT, settings=RenderSettings(mode=mode, **FD_SETTINGS))


def mask_loss(img, target):
    return ((img[..., 3] - target[..., 3]) ** 2).mean()


def shade_loss(img, target):
    return ((img[..., :3] - target[..., :3]) ** 2).mean()


# A target displaced along the axis under test: every silhouette point pulls
# the same way, so the gradient is not a small difference of large opposite
# contributions.
AXIS_TARGET_OFFSETS = {0: (0.1, 0.0, 0.0), 1: (0.0, 0.1, 0.0), 2: (0.0, 0.0, 0.5)}


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_mask_loss_vertex_translation(axis):
    target = target_image("mask", AXIS_TARGET_OFFSETS[axis])

    def loss_of(t, settings, shift):
        return mask_loss(render((BASE + t + shift)[None], FACES, CAMERA, settings=settings), target)

    check_gradient(loss_of, torch.zeros(3), [torch.eye(3)[axis]], 1e-2, "mask")


@pytest.mark.parametrize("axis", [0, 2])
def test_shading_loss_vertex_translation(axis):
    target = target_image("shading", AXIS_TARGET_OFFSETS[axis])

    def loss_of(t, settings, shift):
        return shade_loss(render((BASE + t + shift)[None], FACES, CAMERA, LIGHT, settings=settings), target)

    check_gradient(loss_of, torch.zeros(3), [torch.eye(3)[axis]], 1e-2, "shading")


def test_shading_loss_light_direction():
    target = target_image("shading", (0.0, 0.0, 0.0))
    verts = (BASE + torch.tensor([0.03, -0.02, 0.05]))[None]

    def loss_of(d, settings, shift):
        lights = Lights(d, LIGHT.ambient, LIGHT.diffuse)
        return shade_loss(render(verts + shift, FACES, CAMERA, lights, settings=settings), target)

    d0 = torch.tensor([0.9, 0.2, 0.5])
    check_gradient(loss_of, d0, [torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0])], 2e-2, "shading")


def test_shading_loss_ambient_diffuse_and_albedo():
    target = target_image("shading", (0.0, 0.0, 0.0))
    verts = (BASE + torch.tensor([0.03, -0.02, 0.05]))[None]
    # Per-vertex albedo varying over the sphere, scaled by a gain under test.
    albedo0 = (0.4 + 0.3 * torch.sigmoid(BASE * 2.0)).contiguous()

    def loss_of(params, settings, shift):
        ambient, diffuse, gain = params
        lights = Lights(LIGHT.direction, ambient, diffuse)
        return shade_loss(render(verts + shift, FACES, CAMERA, lights, albedo0 * gain, settings=settings), target)

    check_gradient(loss_of, torch.tensor([0.4, 0.6, 1.2]), list(torch.eye(3)), 1e-2, "shading")


def test_per_vertex_albedo_gradient_is_local():
    """Each vertex's albedo gradient: FD of a few single vertices (no edge moves, no shift needed)."""
    target = target_image("shading", (0.0, 0.0, 0.0))
    verts = (BASE + torch.tensor([0.03, -0.02, 0.05]))[None]
    albedo0 = torch.full_like(BASE, 0.6)
    # Vertices facing the camera, where each one's albedo reaches several pixels.
    facing = (BASE @ torch.tensor(Camera.orbit(20.0, 15.0).camera_to_world[:3, 3], dtype=torch.float32)).argsort(descending=True)[:3]

    def loss_of(albedo, settings):
        return shade_loss(render(verts, FACES, CAMERA, LIGHT, albedo, settings=settings), target)

    ad = torch.zeros_like(albedo0)
    for seed in range(8):
        a = albedo0.clone().requires_grad_()
        loss_of(a, RenderSettings(mode="shading", seed=seed, **AD_SETTINGS)).backward()
        ad += a.grad / 8
    settings = RenderSettings(mode="shading", **FD_SETTINGS)
    for v in facing.tolist():
        d = torch.zeros_like(albedo0)
        d[v, 1] = 1.0
        with torch.no_grad():
            fd = float(loss_of(albedo0 + 0.05 * d, settings) - loss_of(albedo0 - 0.05 * d, settings)) / 0.1
        assert abs(fd) > 1e-9
        assert rel_err(float(ad[v, 1]), fd) < TOLERANCE, (v, float(ad[v, 1]), fd)


def _yaw(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    return torch.stack([torch.stack([c, zero, s]), torch.stack([zero, one, zero]), torch.stack([-s, zero, c])])


@pytest.mark.parametrize("mode", ["mask", "shading"])
def test_camera_rotation(mode):
    """d loss / d (camera yaw about the world origin); the sphere sits off the origin so yaw moves it."""
    target = target_image(mode, (0.5, 0.0, 0.0))
    centre = torch.tensor([0.4, 0.0, 0.0])

    def loss_of(angle, settings, shift):
        w2c = torch.cat([torch.cat([CAMERA[:3, :3] @ _yaw(angle[0]), CAMERA[:3, 3:]], 1), CAMERA[3:]], 0)
        img = render((BASE + centre + shift)[None], FACES, w2c, LIGHT, settings=settings)
        return mask_loss(img, target) if mode == "mask" else shade_loss(img, target)

    check_gradient(loss_of, torch.zeros(1), [torch.ones(1)], math.radians(0.5), mode)


@pytest.mark.parametrize("engine", ["batched", "per_frame"])
def test_every_frame_of_a_batch_gets_its_own_gradient(engine):
    """10 frames in one call: none gets zero, and each equals that frame rendered alone.

    Frame b of a call with seed s draws its samples from seed s + 2b, so the
    same frame rendered alone with seed s + 2b sees the same random numbers.
    The per-frame engine then gives identical gradients. The batched engine
    places frame b's copy of the mesh at its own offset in one scene, so its
    floating-point values (and with them which silhouette edges are found)
    differ slightly for b > 0: there the comparison is of means over seeds.
    """
    frames = 10
    target = target_image("mask", (0.0, 0.0, 0.0))
    offsets = torch.tensor([[0.02 * b - 0.1, 0.015 * (b % 3) - 0.015, 0.0] for b in range(frames)])

    def grads(t, seed):
        t = t.clone().requires_grad_()
        img = render(BASE[None] + t[:, None, :], FACES, CAMERA, settings=RenderSettings(mode="mask", seed=seed, engine=engine, **AD_SETTINGS))
        ((img[..., 3] - target[..., 3]) ** 2).mean(dim=(1, 2)).sum().backward()
        return t.grad

    batched = grads(offsets, 20)
    norms = batched.norm(dim=1)
    assert (norms > 0.1 * norms.max()).all(), f"frames with (near) zero gradient: {norms}"
    assert (batched[0] - batched[9]).norm() > 0.1 * norms.max()  # frames differ as their poses do
    alone0 = grads(offsets[:1], 20)[0]
    # rtol 1e-3: the same samples, but Mitsuba's threads sum a 10-frame scene's contributions in another order
    # (on a loaded 2-core machine frame 0 differed from its lone render by 1e-4 relative, the landed code too)
    assert torch.allclose(batched[0], alone0, rtol=1e-3, atol=1e-6 * float(alone0.norm())), (batched[0], alone0)
    for b in (4, 9):
        if engine == "per_frame":
            alone = grads(offsets[b : b + 1], 20 + 2 * b)[0]
            assert torch.allclose(batched[b], alone, rtol=1e-4, atol=1e-6 * float(alone.norm())), (b, batched[b], alone)
        else:
            seeds = range(30, 36)
            in_batch = torch.stack([grads(offsets, s)[b] for s in seeds]).mean(0)
            alone = torch.stack([grads(offsets[b : b + 1], s + 2 * b)[0] for s in seeds]).mean(0)
            assert (in_batch - alone).norm() < 0.05 * alone.norm(), (b, in_batch, alone)


@pytest.mark.parametrize("mode", ["mask", "shading"])
def test_batched_engine_matches_per_frame_reference(mode):
    """The fast path against the registered integrators: same images, same expected gradients."""
    offsets = torch.tensor([[0.05 * b - 0.1, 0.02 * b, 0.1 * b] for b in range(3)])
    target = target_image(mode, (0.05, 0.0, 0.0))
    albedo = (0.4 + 0.3 * torch.sigmoid(BASE * 2.0)).contiguous()

    def run(engine, seed, spp=4):
        t = offsets.clone().requires_grad_()
        light = Lights(torch.tensor([[0.6, 0.5, 0.6], [0.1, 0.9, 0.3], [-0.5, 0.5, 0.7]]), torch.tensor([0.2, 0.3, 0.25]), torch.tensor([0.8, 0.6, 0.7]))
        img = render(BASE[None] + t[:, None, :], FACES, CAMERA, light, albedo, RenderSettings(mode=mode, seed=seed, engine=engine, width=RES, height=RES, spp=spp, spp_grad=16, silhouette_samples=16384))
        loss = mask_loss(img, target) if mode == "mask" else shade_loss(img, target)
        loss.backward()
        return img.detach(), t.grad

    fast_img, _ = run("batched", 1, spp=64)
    ref_img, _ = run("per_frame", 1, spp=64)
    assert (fast_img - ref_img).abs().mean() < 2e-3
    assert (fast_img[..., 3].sum() - ref_img[..., 3].sum()).abs() < 1e-3 * ref_img[..., 3].sum()
    fast = torch.stack([run("batched", s)[1] for s in range(40, 46)]).mean(0)
    ref = torch.stack([run("per_frame", s)[1] for s in range(40, 46)]).mean(0)
    assert (fast - ref).norm() < 0.05 * ref.norm(), (fast, ref)


def test_per_frame_shading_keeps_each_frames_normals_gradient():
    """Shading, per-frame engine: frame 1's vertex gradient must not depend on frame 0's loss weight.

    A frame's backward pass frees the graph of every live scene it touches, the smooth normals of
    the other frames' meshes included: frames after the first are written again before their own
    backward pass (before, frame 1's gradient changed by up to a third when frame 0 was in the loss)."""
    verts = torch.stack([BASE, BASE + torch.tensor([0.05, 0.0, 0.0])])

    def frame1_grad(weight0: float) -> torch.Tensor:
        v = verts.clone().requires_grad_()
        settings = RenderSettings(mode="shading", seed=3, engine="per_frame", width=48, height=48, spp=4, spp_grad=8,
                                  silhouette_samples=4096)
        img = render(v, FACES, CAMERA, LIGHT, torch.tensor([0.6, 0.5, 0.4]), settings)
        per_frame = img[..., :3].mean(dim=(1, 2, 3))
        (weight0 * per_frame[0] + per_frame[1]).backward()
        return v.grad[1]

    alone, beside = frame1_grad(0.0), frame1_grad(10.0)
    assert alone.norm() > 0
    assert torch.allclose(beside, alone, rtol=1e-4, atol=1e-6 * float(alone.abs().max())), float((beside - alone).abs().max() / alone.abs().max())
