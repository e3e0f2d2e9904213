"""The project's LBS reproduces the libigl wolf rig's posed meshes (real ground truth)."""


import numpy as np
import pytest
import torch

from ponymitsuba.rig.libigl_io import read_dmat, read_obj_vertices, read_tgf, read_tmat, tmat_to_matrices
from ponymitsuba.rig.skinning import lbs
from ponymitsuba.shared_data import shared_data_dir

WOLF = shared_data_dir() / "wolf_rig"

pytestmark = pytest.mark.skipif(not WOLF.is_dir(), reason=f"real data folder {WOLF} is missing")


@pytest.fixture(scope="module")
def wolf():
    rest = read_obj_vertices(WOLF / "wolf.obj")
    weights = read_dmat(WOLF / "wolf.DMAT")
    return rest, weights


def test_wolf_files_parse(wolf):
    rest, weights = wolf
    assert rest.shape == (5075, 3)  # the `v` lines, not trimesh's UV-split 5,337
    assert weights.shape == (5075, 21)
    np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-6)
    joints, bones = read_tgf(WOLF / "wolf.tgf")
    assert joints.shape == (22, 3) and bones.shape == (21, 2)
    assert bones.min() == 0 and bones.max() == 21
    blocks = read_tmat(WOLF / "poses-1" / "wolf-1.Tmat")
    assert blocks.shape == (21, 4, 3)


@pytest.mark.parametrize("n", range(1, 7))
def test_lbs_reproduces_wolf_pose(wolf, n):
    rest, weights = wolf
    target = read_obj_vertices(WOLF / "poses-1" / f"wolf-{n}.obj")
    transforms = tmat_to_matrices(read_tmat(WOLF / "poses-1" / f"wolf-{n}.Tmat"))
    posed = lbs(torch.from_numpy(rest), torch.from_numpy(weights), torch.from_numpy(transforms)).numpy()
    size = float((rest.max(0) - rest.min(0)).max())
    err = np.linalg.norm(posed - target, axis=1).max() / size
    assert err < 1e-4, f"pose {n}: max vertex error {err:.2e} of the mesh size"
    # and the pose is not trivially the rest pose
    assert np.linalg.norm(target - rest, axis=1).max() / size > 1e-2


def test_lbs_batched_matches_single(wolf):
    rest, weights = wolf
    mats = np.stack([tmat_to_matrices(read_tmat(WOLF / "poses-1" / f"wolf-{n}.Tmat")) for n in (1, 2, 3)])
    r, w, m = torch.from_numpy(rest), torch.from_numpy(weights), torch.from_numpy(mats)
    batched = lbs(r, w, m)
    assert batched.shape == (3, 5075, 3)
    for i in range(3):
        torch.testing.assert_close(batched[i], lbs(r, w, m[i]), rtol=0, atol=1e-12)
    # per-instance weights and vertices (no shared fast path) agree too
    general = lbs(r.expand(3, -1, -1), w.expand(3, -1, -1), m)
    torch.testing.assert_close(general, batched, rtol=0, atol=1e-12)
