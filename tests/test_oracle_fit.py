"""Oracle 3D fit of the rig to the real horse gallop (known vertex correspondence).

RMS vertex error as a fraction of the mesh size (longest side of the rest
mesh's bounding box). Run with -s to see the figures.
"""


import numpy as np
import pytest

from ponymitsuba.mesh.normalise import normalise
from ponymitsuba.mesh.types import TriMesh
from ponymitsuba.rig.fit import fit_poses_3d
from ponymitsuba.rig.skeleton import build_skeleton
from ponymitsuba.shared_data import shared_data_dir

DATA = shared_data_dir()
HORSE = DATA / "horse_gallop" / "horse_gallop.npz"

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is missing")


@pytest.fixture(scope="module")
def gallop():
    data = np.load(HORSE)
    mesh, sim = normalise(TriMesh(data["rest_vertices"], data["faces"], name="horse_gallop"))
    targets = np.stack([sim.apply(frame) for frame in data["vertices"][0:10]])  # same similarity
    return mesh.vertices, targets, build_skeleton(mesh.vertices)


def _report(label, result):
    print(f"\n{label}: RMS {100 * result.rms:.2f}% of the mesh size (max {100 * result.max_error:.1f}%), "
          f"tau {result.temperature:.4f}, {result.seconds:.1f} s")


def test_oracle_fit_fast(gallop):
    """Default run: 600 Adam steps on 2000 random vertices per step (all vertices scored)."""
    rest, targets, skel = gallop
    common = dict(steps=600, lr=0.02, vertex_subsample=2000, seed=0)
    refined = fit_poses_3d(rest, targets, skel, refine=True, mode="public", **common)
    fixed_public = fit_poses_3d(rest, targets, skel, refine=False, mode="public", **common)
    _report("fixed joints, public skinning (distance, tau 0.05)", fixed_public)
    _report("refined joints + temperature (public)", refined)
    assert refined.rms < 0.02
    assert refined.rms < fixed_public.rms
    assert fixed_public.rms < 0.08  # the heuristic rig alone already explains most of the motion
    assert refined.rms_per_frame.shape == (10,) and refined.posed.shape == targets.shape
    # the refinement stays a refinement: joints move by a fraction of the mesh size
    offsets = (refined.joints - skel.joints).norm(dim=-1)
    assert float(offsets.max()) < 0.25 * refined.mesh_size
    assert refined.temperature != pytest.approx(0.05)  # the temperature was learnt


@pytest.mark.slow
def test_oracle_fit_full(gallop):
    """Longer fit on every vertex, free and constrained Euler angles."""
    rest, targets, skel = gallop
    common = dict(steps=1500, lr=0.02, seed=0)
    results = {
        "fixed public": fit_poses_3d(rest, targets, skel, refine=False, mode="public", **common),
        "fixed supp": fit_poses_3d(rest, targets, skel, refine=False, mode="supp", **common),
        "refined public": fit_poses_3d(rest, targets, skel, refine=True, mode="public", **common),
        "refined supp": fit_poses_3d(rest, targets, skel, refine=True, mode="supp", **common),
        "refined public, constrained": fit_poses_3d(rest, targets, skel, refine=True, mode="public",
                                                    constrained=True, **common),
    }
    for label, result in results.items():
        _report(label, result)
    assert results["refined public"].rms < 0.017
    assert results["refined supp"].rms < 0.02
    assert results["refined public, constrained"].rms < 0.02
    assert results["refined public"].rms < results["fixed public"].rms < results["fixed supp"].rms
