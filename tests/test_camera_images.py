"""Camera conventions against Mitsuba, and sRGB encoding."""

import math

import numpy as np
import pytest
import trimesh

from ponymitsuba.io.images import linear_to_srgb8, srgb8_to_linear
from ponymitsuba.scenes.camera import Camera, look_at


def test_srgb_encoding_hand_values():
    # sRGB OETF: 12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055.
    lin = np.array([[0.0, 0.002, 0.2140, 1.0]]).T.repeat(3, 1)
    enc = linear_to_srgb8(lin)[:, 0]
    assert enc[0] == 0
    assert enc[1] == round(0.002 * 12.92 * 255)
    assert abs(int(enc[2]) - 128) <= 1
    assert enc[3] == 255
    assert np.allclose(srgb8_to_linear(linear_to_srgb8(np.full((1, 3), 0.5)))[0], 0.5, atol=3e-3)


def test_look_at_is_rigid_and_centres_target():
    w2c = look_at((3.0, 4.0, 5.0), target=(0.5, 0.2, -0.1))
    r = w2c[:3, :3]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1.0)
    cam = Camera(w2c, width=64, height=48)
    assert np.allclose(cam.project(np.array([0.5, 0.2, -0.1])), [32.0, 24.0])


def test_bad_camera_is_refused():
    with pytest.raises(ValueError, match="image size"):
        Camera(width=0)
    with pytest.raises(ValueError, match="field of view"):
        Camera(fov_deg=0.0)


def test_projection_matches_mitsuba_render():
    """A sphere's rendered mask: centroid where the camera projects its centre, area of the analytic disc."""
    from ponymitsuba.scenes.builder import render_preview

    sphere = trimesh.creation.icosphere(5, radius=1.0)
    centre = np.array([0.6, -0.3, 0.2])
    cam = Camera.orbit(azimuth_deg=30.0, elevation_deg=20.0, width=128, height=96)
    img = render_preview(sphere.vertices + centre, sphere.faces, cam, spp=16)
    mask = img[..., 3]
    ys, xs = np.mgrid[0:96, 0:128] + 0.5
    centroid = np.array([(xs * mask).sum(), (ys * mask).sum()]) / mask.sum()
    assert np.allclose(centroid, cam.project(centre), atol=0.5)
    # Silhouette of a sphere at distance d seen by a pinhole: an ellipse; near the axis ~ a disc of
    # radius f * r / sqrt(d^2 - r^2).
    d = np.linalg.norm((cam.world_to_camera @ np.append(centre, 1.0))[:3])
    disc = math.pi * (cam.focal_px / math.sqrt(d * d - 1.0)) ** 2
    assert abs(mask.sum() / disc - 1.0) < 0.02


def test_training_cameras_compose_root_pose_with_spec_camera():
    import torch

    from ponymitsuba.scenes.camera import training_cameras

    rot = torch.tensor([[0.0, math.pi / 2, 0.0]], requires_grad=True)
    trans = torch.tensor([[0.5, 0.0, 0.0]], requires_grad=True)
    w2c = training_cameras(rot, trans)
    # Identity pose -> the SPEC camera; a point on +x turned 90 degrees about y goes to -z (away from the camera).
    assert torch.allclose(training_cameras(torch.zeros(1, 3), torch.zeros(1, 3))[0].double(), torch.tensor(Camera().world_to_camera))
    p = w2c[0] @ torch.tensor([1.0, 0.0, 0.0, 1.0])
    assert torch.allclose(p[:3], torch.tensor([0.5, 0.0, 11.0]), atol=1e-6)  # seen from +z, world +x is on the right
    p[2].backward()
    assert rot.grad.abs().sum() > 0 and trans.grad is not None
