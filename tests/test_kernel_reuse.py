"""A training step compiles no new kernels once warm.

Anything that changes from step to step (seeds, the silhouettes' sums and edge
counts, the batch scene's copy spacing) must reach the kernels as data, not as
constants: a constant that changes compiles a new LLVM kernel at every step,
which cost about three quarters of a 64 px fitting step before it was found.
"""

import pytest
import torch

from ponymitsuba.bench.train import KernelCounter
from ponymitsuba.instance import builtin_instance
from ponymitsuba.render import Lights, RenderSettings, render
from ponymitsuba.rig.rotations import axis_angle_to_matrix
from ponymitsuba.scenes.camera import Camera


def _step(rest, faces, cameras, mode: str, angle: float, seed: int) -> None:
    """One forward + backward of a 3-frame batch, the mesh turned by `angle` about y."""
    rotation = torch.tensor([0.0, angle, 0.0], requires_grad=True)
    vertices = (rest @ axis_angle_to_matrix(rotation).T)[None].expand(len(cameras), -1, -1)
    settings = RenderSettings(mode=mode, width=64, height=64, spp=2, seed=seed)
    lights = Lights(direction=torch.tensor([0.3, 0.8, 0.5], requires_grad=True), ambient=torch.tensor(0.3), diffuse=torch.tensor(0.8))
    albedo = torch.full((3,), 0.6, requires_grad=True) if mode == "shading" else None
    image = render(vertices, faces, cameras, lights=lights if mode == "shading" else None, albedo=albedo, settings=settings)
    (image ** 2).mean().backward()
    assert rotation.grad is not None and float(rotation.grad.abs().sum()) > 0.0  # the step did differentiate


@pytest.mark.parametrize("mode", ["mask", "shading"])
def test_a_warm_step_with_a_new_pose_and_seed_compiles_no_kernels(mode):
    instance = builtin_instance(seed=0)
    rest = instance.rest_vertices
    faces = torch.as_tensor(instance.mesh.faces)
    cameras = torch.stack([torch.tensor(Camera.orbit(az, 10).world_to_camera, dtype=torch.float32) for az in (60, 150, -40)])
    _step(rest, faces, cameras, mode, 0.00, seed=11)  # compiles
    _step(rest, faces, cameras, mode, 0.02, seed=12)
    with KernelCounter() as kernels:  # a kernel loaded from the disk cache counts as new (an earlier run compiled it)
        _step(rest, faces, cameras, mode, 0.04, seed=13)  # other silhouettes, other seed
        history, compiled = kernels.take()
    assert history, "the step launched no kernels: the history did not record"
    assert not compiled, f"{len(compiled)} of {len(history)} kernels compiled anew (size, ops): {[(k['size'], k['operation_count']) for k in compiled]}"
