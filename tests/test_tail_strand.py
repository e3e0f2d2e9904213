"""A hanging tail's strand: found on a body with a tail of known extent, bound to the tail bone
alone, and the tail bone's wider flexion range in the fit's constraint map."""

import numpy as np
import torch
import trimesh

from ponymitsuba.rig.skeleton import TAIL_TIP
from ponymitsuba.rig.tail import find_tail_strand, strand_weights


def test_the_horses_strand_is_its_hanging_tail_and_stops_at_the_rump(data_dir, tmp_path):
    """The real horse's rest mesh (decimated for the fit as `fit` does): its tail hangs behind the
    thighs from the top of the rump. The strand holds every vertex behind the thighs (z < -0.93 in
    the fit's rest units, the longest side 2), none of the front half, and leaves the body above
    the tail's hanging part."""
    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.rig.tail import is_hanging_tail
    from ponymitsuba.train.fit import FitConfig, prepare_fit_instance

    data = np.load(data_dir / "horse_gallop" / "horse_gallop.npz")
    save_mesh(tmp_path / "horse_rest.ply", TriMesh(data["rest_vertices"], data["faces"]))
    instance, _ = prepare_fit_instance(str(tmp_path / "horse_rest.ply"), FitConfig())
    rest = np.asarray(instance.rest_vertices)
    assert is_hanging_tail(instance.skeleton)
    strand = find_tail_strand(rest, np.asarray(instance.mesh.faces))
    assert strand is not None
    found = np.zeros(len(rest), bool)
    found[strand.vertices] = True
    assert found[rest[:, 2] < -0.93].all(), "the hanging part is the strand"
    assert not found[rest[:, 2] > -0.5].any(), "the body's front is not"
    assert found.sum() < 0.2 * len(rest)
    assert strand.attachment[1] > rest[found, 1].min() + 0.5, "it leaves the body well above the tail's tip"


def test_the_built_in_animals_tail_is_not_hanging():
    from ponymitsuba.instance import prepare_instance
    from ponymitsuba.rig.tail import is_hanging_tail

    assert not is_hanging_tail(prepare_instance("builtin:0", skinning="public").skeleton)


def test_a_body_without_a_protrusion_has_no_strand():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    assert find_tail_strand(sphere.vertices, sphere.faces) is None


def test_strand_weights_bind_the_strand_to_the_tail_bone_alone():
    generator = torch.Generator().manual_seed(0)
    weights = torch.rand(6, 20, generator=generator)
    weights = weights / weights.sum(-1, keepdim=True)
    strand = torch.tensor([True, True, False, False, False, False])
    bound = strand_weights(weights, strand)
    torch.testing.assert_close(bound.sum(-1), torch.ones(6))
    torch.testing.assert_close(bound[:2], torch.nn.functional.one_hot(torch.tensor([TAIL_TIP, TAIL_TIP]), 20).float())
    assert (bound[2:, TAIL_TIP] == 0).all()
    others = weights[2:].clone()
    others[:, TAIL_TIP] = 0
    torch.testing.assert_close(bound[2:], others / others.sum(-1, keepdim=True))
    only_tail = torch.nn.functional.one_hot(torch.tensor([TAIL_TIP]), 20).float()  # outside the strand, nothing else to give it to
    torch.testing.assert_close(strand_weights(only_tail, torch.tensor([False])), only_tail)


def test_the_tail_range_widens_the_tail_bone_flexion_only():
    from ponymitsuba.instance import prepare_instance
    from ponymitsuba.train.fit import ClipModel

    instance = prepare_instance("builtin:0", skinning="public")
    model = ClipModel(instance, 2, False, False, 90.0, tail_max_angle_deg=150.0)
    raw = torch.full((2, 20, 3), 1e3)  # saturated: every angle at its range
    angles = torch.rad2deg(model.to_angles(raw))
    assert abs(float(angles[0, TAIL_TIP, 0]) - 150.0) < 1e-3
    assert abs(float(angles[0, TAIL_TIP, 1]) - 90.0) < 1e-3 and abs(float(angles[0, 0, 0]) - 90.0) < 1e-3
    some = torch.deg2rad(torch.tensor([[[120.0, 10.0, -5.0]] * 20] * 2))
    some[:, TAIL_TIP + 1 :, :] = 0.2  # other bones inside 90
    some[:, :TAIL_TIP, :] = -0.3
    torch.testing.assert_close(model.to_angles(model.to_raw(some))[:, TAIL_TIP], some[:, TAIL_TIP], atol=1e-4, rtol=0)


def test_the_fits_tail_range_follows_the_strand_unless_given():
    from ponymitsuba.instance import prepare_instance
    from ponymitsuba.rig.tail import TailStrand
    from ponymitsuba.train.fit import FitConfig, FitContext
    from ponymitsuba.train.fit.config import STRAND_MAX_ANGLE_DEG

    instance = prepare_instance("builtin:0", skinning="public")
    assert FitContext(FitConfig(tail_strand=True), instance, 25.0).tail_max_angle_deg == FitConfig().max_angle_deg  # no hanging tail
    assert FitContext(FitConfig(tail_max_angle_deg=120.0), instance, 25.0).tail_max_angle_deg == 120.0
    with_strand = FitContext(FitConfig(), instance, 25.0)
    with_strand.tail_strand = TailStrand(np.arange(3), np.zeros(3))
    assert with_strand.tail_max_angle_deg == STRAND_MAX_ANGLE_DEG
