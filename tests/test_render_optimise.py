"""Inverse rendering: the mask loss alone recovers the root pose of the built-in animal."""

import math

import torch

from ponymitsuba.instance import builtin_instance
from ponymitsuba.render import RenderSettings, render
from ponymitsuba.rig.rotations import axis_angle_to_matrix
from ponymitsuba.scenes.camera import Camera


def rotation_angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    cos = ((a.detach().transpose(-1, -2) @ b.detach()).diagonal().sum() - 1.0) / 2.0
    return math.degrees(math.acos(float(cos.clamp(-1.0, 1.0))))


def test_adam_on_mask_loss_recovers_root_pose():
    torch.manual_seed(0)
    instance = builtin_instance(seed=0)
    rest = instance.rest_vertices
    faces = torch.as_tensor(instance.mesh.faces)
    # Three views of the same pose (one step renders them as a batch of 3 frames).
    cameras = torch.stack([torch.tensor(Camera.orbit(az, el).world_to_camera, dtype=torch.float32) for az, el in ((70, 10), (160, 25), (-60, 5))])
    true_rot = torch.tensor([0.1, 0.6, -0.05])
    true_trans = torch.tensor([0.1, -0.05, 0.15])

    def posed(rot, trans):
        verts = rest @ axis_angle_to_matrix(rot).T + trans
        return verts[None].expand(len(cameras), -1, -1)

    settings = RenderSettings(mode="mask", width=128, height=128, spp=4, silhouette_samples=4096)
    with torch.no_grad():
        target = render(posed(true_rot, true_trans), faces, cameras, settings=RenderSettings(mode="mask", spp=16, seed=1))[..., 3]

    # Start 15 degrees of rotation (about a random axis) and 10% of the mesh size (0.2) away.
    axis = torch.nn.functional.normalize(torch.randn(3), dim=0)
    start_rot = axis_angle_to_matrix(axis * math.radians(15.0)) @ axis_angle_to_matrix(true_rot)
    from ponymitsuba.rig.rotations import matrix_to_axis_angle

    rot = matrix_to_axis_angle(start_rot).clone().requires_grad_()
    offset = torch.nn.functional.normalize(torch.randn(3), dim=0) * 0.2
    trans = (true_trans + offset).clone().requires_grad_()
    assert abs(rotation_angle_deg(axis_angle_to_matrix(rot), axis_angle_to_matrix(true_rot)) - 15.0) < 1e-3

    optimiser = torch.optim.Adam([rot, trans], lr=0.01)
    for step in range(100):
        optimiser.zero_grad()
        mask = render(posed(rot, trans), faces, cameras, settings=settings)[..., 3]
        loss = ((mask - target) ** 2).mean()
        loss.backward()
        optimiser.step()

    error = rotation_angle_deg(axis_angle_to_matrix(rot.detach()), axis_angle_to_matrix(true_rot))
    print(f"root rotation error after 100 steps: {error:.3f} deg, translation error {float((trans.detach() - true_trans).norm()):.4f}")
    assert error < 2.0
    assert float((trans.detach() - true_trans).norm()) < 0.02
