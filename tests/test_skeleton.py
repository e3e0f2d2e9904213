"""The quadruped bone heuristic on the real horse rest mesh, and its failure modes."""


import numpy as np
import pytest
import torch

from ponymitsuba.errors import RigError
from ponymitsuba.mesh.normalise import normalise
from ponymitsuba.mesh.types import TriMesh
from ponymitsuba.rig.skeleton import LEG_NAMES, LEG_QUADRANTS, ROOT_JOINT, build_skeleton
from ponymitsuba.rig.skinning import skinning_weights
from ponymitsuba.shared_data import shared_data_dir

DATA = shared_data_dir()
HORSE = DATA / "horse_gallop" / "horse_gallop.npz"

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is missing")

EXPECTED_NAMES = (
    [f"spine_front_{i}" for i in (4, 3, 2, 1)] + [f"spine_back_{i}" for i in (4, 3, 2, 1)]
    + [f"leg_{leg}_{i}" for leg in LEG_NAMES for i in (3, 2, 1)]
)


@pytest.fixture(scope="module")
def horse():
    data = np.load(HORSE)
    mesh, _ = normalise(TriMesh(data["rest_vertices"], data["faces"], name="horse_gallop"))
    return mesh


@pytest.fixture(scope="module")
def skeleton(horse):
    return build_skeleton(horse.vertices)


@needs_data
def test_twenty_bones_in_public_order(skeleton):
    assert skeleton.num_bones == 20
    assert skeleton.num_joints == 21
    assert list(skeleton.names) == EXPECTED_NAMES
    # spine: public estimate_bones bone -> joint pairs and parents
    assert skeleton.bones[:8].tolist() == [[1, 0], [2, 1], [3, 2], [4, 3], [7, 8], [6, 7], [5, 6], [4, 5]]
    assert skeleton.parents[:8].tolist() == [1, 2, 3, -1, 5, 6, 7, -1]
    # legs: foot bone first, the top bone hangs from a spine bone whose end joint it starts at
    for leg in range(4):
        b = 8 + 3 * leg
        assert skeleton.parents[b] == b + 1 and skeleton.parents[b + 1] == b + 2
        attach = skeleton.parents[b + 2]
        assert 0 <= attach < 8
        assert skeleton.bones[b + 2, 0] == skeleton.bones[attach, 1]
    # left / right legs on the same end share their spine bone
    assert skeleton.leg_attachment[0] == skeleton.leg_attachment[3]
    assert skeleton.leg_attachment[1] == skeleton.leg_attachment[2]


@needs_data
def test_parents_form_a_tree(skeleton):
    order = skeleton.order
    assert sorted(order) == list(range(20))
    position = {b: i for i, b in enumerate(order)}
    for b in range(20):
        seen, cur = set(), b
        while cur != -1:  # every bone reaches the root without a cycle
            assert cur not in seen
            seen.add(cur)
            cur = int(skeleton.parents[cur])
        p = int(skeleton.parents[b])
        if p >= 0:
            assert position[p] < position[b]
            # a child bone starts where its parent ends (connected chain)
            assert skeleton.bones[b, 0] == skeleton.bones[p, 1]
    assert sorted(b for b in range(20) if skeleton.parents[b] == -1) == [3, 7]


@needs_data
def test_spine_and_feet_geometry(horse, skeleton):
    v = horse.vertices
    j = skeleton.joints.numpy()
    height = float(v[:, 1].max() - v[:, 1].min())
    # spine ends at the z extremes, on the symmetry plane, root between them
    assert j[0, 2] == pytest.approx(v[:, 2].max()) and j[8, 2] == pytest.approx(v[:, 2].min())
    np.testing.assert_allclose(j[:9, 0], 0.0, atol=1e-12)
    assert j[ROOT_JOINT, 1] > v[:, 1].mean()  # raised
    # equal bone lengths within each spine half and each leg
    heads, tails = skeleton.segments()
    lengths = (tails - heads).norm(dim=-1).numpy()
    for group in ([0, 1, 2, 3], [4, 5, 6, 7]) + tuple([8 + 3 * i, 9 + 3 * i, 10 + 3 * i] for i in range(4)):
        np.testing.assert_allclose(lengths[group], lengths[group[0]], rtol=1e-9)
    # each foot is (near) the lowest vertex of its xz-quadrant about the root
    root = j[ROOT_JOINT]
    for leg, ((sx, sz), foot_joint) in enumerate(zip(LEG_QUADRANTS, skeleton.foot_joints)):
        q = v[(sx * v[:, 0] > 0) & (sz * (v[:, 2] - root[2]) > 0)]
        lowest = q[np.argmin(q[:, 1])]
        foot = j[foot_joint]
        assert np.linalg.norm(foot - lowest) < 0.05 * height, LEG_NAMES[leg]
        assert foot[1] - lowest[1] < 0.01 * height
        assert np.sign(foot[0]) == sx and np.sign(foot[2] - root[2]) == sz


@needs_data
@pytest.mark.parametrize("mode", ["supp", "public"])
def test_weights_sum_to_one(horse, skeleton, mode):
    v = torch.from_numpy(horse.vertices)
    w = skinning_weights(v, skeleton.joints, skeleton, mode=mode)
    assert w.shape == (horse.num_vertices, 20)
    assert torch.isfinite(w).all() and (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(horse.num_vertices, dtype=w.dtype), rtol=0, atol=1e-12)
    # every bone owns some vertices under the peaky public weights
    if mode == "public":
        assert len(torch.unique(w.argmax(-1))) == 20


@needs_data
def test_missing_quadrant_raises(horse):
    v = horse.vertices
    # no vertex with x > 0 in front of z = -0.5: the root (vertex mean) stays in front of that
    cut = v[~((v[:, 0] > 0) & (v[:, 2] > -0.5))]
    assert cut[:, 2].mean() > -0.5
    with pytest.raises(RigError, match="front-left quadrant"):
        build_skeleton(cut)


def test_degenerate_meshes_raise():
    rng = np.random.default_rng(0)
    flat = rng.uniform(-1, 1, size=(200, 3))
    flat[:, 1] = 0.0
    with pytest.raises(RigError, match="degenerate"):
        build_skeleton(flat)
    with pytest.raises(RigError, match="vertices"):
        build_skeleton(np.zeros((3, 3)))
    bad = rng.uniform(-1, 1, size=(200, 3))
    bad[0, 0] = np.nan
    with pytest.raises(RigError, match="NaN"):
        build_skeleton(bad)


def test_foot_above_its_spine_joint_raises():
    # the quadrants' lowest points lie above the (lowered) spine: no legs below the body
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2000, 3)) * [0.3, 0.05, 1.0]
    # a thin vertical strip in the centre (x ~ 0) hangs down: it is the only low part,
    # but it lies in the dead band around x = 0, so the quadrants only hold body points
    strip = np.stack([np.zeros(200), np.linspace(-1.0, 0.0, 200), np.zeros(200)], 1)
    pts = np.concatenate([pts, strip])
    with pytest.raises(RigError, match="not below"):
        build_skeleton(pts, root_raise=-0.5)
