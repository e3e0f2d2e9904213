"""Shared fixtures: real data folders and the posed built-in animal."""

from pathlib import Path

import pytest
import torch

from ponymitsuba.shared_data import shared_data_dir

DATA = shared_data_dir()


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"real data not found at {DATA}")
    return DATA


@pytest.fixture(scope="session")
def posed_animal():
    """The built-in animal (seed 0), rigged and posed mid-stride: (vertices [V, 3], faces [F, 3])."""
    from ponymitsuba.demo import stride_pose
    from ponymitsuba.instance import builtin_instance

    instance = builtin_instance(seed=0, skinning="public")
    rotations = stride_pose(instance.skeleton)
    posed = instance.pose(rotations[None], torch.zeros(1, 3), torch.zeros(1, 3))[0]
    return posed.detach().float(), torch.as_tensor(instance.mesh.faces)


@pytest.fixture(scope="session")
def horse_fit_instance(data_dir, tmp_path_factory):
    """(the real horse's rest mesh file, its fit instance as `fit` prepares it at the defaults)."""
    import numpy as np

    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.train.fit import FitConfig, prepare_fit_instance

    data = np.load(data_dir / "horse_gallop" / "horse_gallop.npz")
    mesh_path = tmp_path_factory.mktemp("horse") / "horse_rest.ply"
    save_mesh(mesh_path, TriMesh(data["rest_vertices"], data["faces"]))
    return mesh_path, prepare_fit_instance(str(mesh_path), FitConfig())[0]
