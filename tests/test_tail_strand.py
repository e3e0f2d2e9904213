"""A hanging tail's strand: found on a body with a tail of known extent, bound to the tail bone
alone, and the tail bone's wider flexion range in the fit's constraint map."""

import numpy as np
import pytest
import torch
import trimesh

from ponymitsuba.rig.skeleton import TAIL_TIP
from ponymitsuba.rig.tail import find_tail_strand, strand_weights


@pytest.fixture(scope="module")
def horse_strand(horse_fit_instance):
    """The real horse's fit instance (as `fit` prepares it) and its tail strand."""
    _, instance = horse_fit_instance
    return instance, find_tail_strand(np.asarray(instance.rest_vertices), np.asarray(instance.mesh.faces))


def test_the_horses_strand_is_its_hanging_tail_and_stops_at_the_rump(horse_strand):
    """The real horse's rest mesh (decimated for the fit as `fit` does): its tail hangs behind the
    thighs from the top of the rump. The strand holds every vertex behind the thighs (z < -0.93 in
    the fit's rest units, the longest side 2), none of the front half, and leaves the body above
    the tail's hanging part."""
    from ponymitsuba.rig.tail import is_hanging_tail

    instance, strand = horse_strand
    rest = np.asarray(instance.rest_vertices)
    assert is_hanging_tail(instance.skeleton)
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


def test_a_bent_strand_turns_its_far_part_about_the_pivot(horse_strand):
    """The strand bent by a flexion of 50 degrees: every vertex past the ramp (the tip among them) lands at
    pivot + R_x(50) (v - pivot), the rotation about the body's x written out by hand; the body and the
    strand's near half stay; the weight rises along the strand; no bend changes nothing."""
    import math

    from ponymitsuba.rig.tail import BEND_AT, BEND_RAMP, strand_bend

    instance, strand = horse_strand
    rest = instance.rest_vertices.detach()
    bend = strand_bend(rest.numpy(), strand)
    along = np.zeros(len(rest))
    along[strand.vertices] = strand.along
    in_strand = np.zeros(len(rest), bool)
    in_strand[strand.vertices] = True
    weight = bend.weight.numpy()
    assert np.all(weight[~in_strand] == 0) and np.all(weight[in_strand & (along <= BEND_AT - BEND_RAMP / 2)] == 0)
    far = in_strand & (along >= BEND_AT + BEND_RAMP / 2)
    assert far.sum() > 20 and np.all(weight[far] == 1)
    order = np.argsort(along[in_strand])
    assert np.all(np.diff(weight[in_strand][order]) >= 0), "the weight never falls towards the tip"

    torch.testing.assert_close(bend.bend(rest, torch.zeros(2, 2)), rest.expand(2, -1, -1))
    c, s = math.cos(math.radians(50.0)), math.sin(math.radians(50.0))
    turn = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    bent = bend.bend(rest, torch.tensor([[0.0, 0.0], [math.radians(50.0), 0.0]]))
    torch.testing.assert_close(bent[0], rest)
    expected = (rest[far] - bend.pivot) @ turn.T + bend.pivot
    torch.testing.assert_close(bent[1, far], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(bent[1, weight == 0], rest[weight == 0])
    tip = int(np.argmin(rest[:, 2].numpy()))
    assert far[tip] and float((bent[1, tip] - rest[tip]).norm()) > 0.1


def test_the_bend_moves_the_posed_strand_and_its_gradient_matches_finite_differences(horse_strand):
    """Through `ClipModel.vertices`: with a bend range the posed mesh is the unbent one at zero angles,
    only the strand's far part moves with the angles, and d(posed tip) / d(raw angles) agrees with
    central differences."""
    from ponymitsuba.train.fit import ClipModel

    instance, strand = horse_strand
    rest = instance.rest_vertices.detach()
    rigid = ClipModel(instance, 2, False, False, 90.0, tail_strand=strand)
    bent = ClipModel(instance, 2, False, False, 90.0, tail_strand=strand, tail_bend_deg=90.0)
    with torch.no_grad():
        for model in (rigid, bent):
            model.articulation[:, TAIL_TIP, 0] = 0.7  # the strand streams out
    torch.testing.assert_close(bent.vertices(rest), rigid.vertices(rest))
    tip = int(np.argmin(rest[:, 2].numpy()))
    probe = torch.tensor([0.3, -0.8, 0.5])

    def tip_along_probe(raw):
        with torch.no_grad():
            bent.tail_bend_raw.copy_(raw)
        return (bent.vertices(rest)[:, tip] @ probe).detach()  # [T]

    raw = torch.tensor([[0.4, -0.2], [-0.3, 0.6]])
    with torch.no_grad():
        bent.tail_bend_raw.copy_(raw)
    (bent.vertices(rest)[:, tip] @ probe).sum().backward()
    numeric = torch.zeros(2, 2)
    for t in range(2):
        for k in range(2):
            step = torch.zeros(2, 2)
            step[t, k] = 1e-2
            numeric[t, k] = (tip_along_probe(raw + step)[t] - tip_along_probe(raw - step)[t]) / 2e-2
    torch.testing.assert_close(bent.tail_bend_raw.grad, numeric, atol=2e-3, rtol=2e-2)
    assert float(numeric.abs().min()) > 1e-2, numeric
    moved = (bent.vertices(rest) - rigid.vertices(rest)).norm(dim=-1).detach()  # [T, V]
    assert np.all(moved.numpy()[:, bent.tail_bend.weight.numpy() == 0] < 1e-5)


def test_the_fit_bends_the_strand_to_a_hooked_target_tail(horse_strand):
    """The horse seen from the side, its tail streaming out; the target's strand bent by 55 and 35 degrees of
    flexion. From a straight strand, Adam on the bend's angles alone through the fit's loss (mask terms,
    one Mitsuba render a step) reaches each frame's flexion within 12 degrees and lowers the loss."""
    import math

    from test_fit import _mask_targets

    from ponymitsuba.scenes.camera import Camera
    from ponymitsuba.train.fit import ClipModel, FitConfig, FitContext, clip_loss, render_clip

    instance, strand = horse_strand
    resolution = 128
    cfg = FitConfig(rgb_weight=0.0, tail_bend_deg=90.0)
    ctx = FitContext(cfg, instance, 12.0, world_to_camera=Camera(width=resolution, height=resolution).world_to_camera)  # the horse fills the crop
    assert ctx.tail_strand is not None
    model = ClipModel(instance, 2, False, False, cfg.max_angle_deg, tail_strand=ctx.tail_strand, tail_max_angle_deg=ctx.tail_max_angle_deg,
                      tail_bend_deg=cfg.tail_bend_deg)
    truth = torch.tensor([55.0, 35.0])
    with torch.no_grad():
        model.root_rotation[:, 1] = math.pi / 2
        model.articulation[:, TAIL_TIP, 0] = 0.6
        model.tail_bend_raw[:, 0] = torch.atanh(torch.deg2rad(truth) / model.tail_bend_range) / model.tail_bend_multiplier
        targets = _mask_targets(render_clip(ctx, model, model.vertices(ctx.rest), resolution, False, seed=1)[..., 3])
        model.tail_bend_raw.zero_()
    optimiser = torch.optim.Adam([model.tail_bend_raw], lr=0.1)
    losses = []
    for step in range(60):
        optimiser.zero_grad()
        loss, _ = clip_loss(ctx, model, targets, True, False, seed=100 + step)
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    flexion = torch.rad2deg(model.tail_bend_angles().detach()[:, 0])
    assert torch.all((flexion - truth).abs() < 12.0), flexion
    assert np.mean(losses[-5:]) < np.mean(losses[:5]), losses


def test_the_bend_range_rate_and_the_smoothness_weight_are_validated():
    from ponymitsuba.errors import InputError
    from ponymitsuba.train.fit import FitConfig

    FitConfig(tail_bend_deg=0.0).validate()
    for bad in ({"tail_bend_deg": -5.0}, {"tail_bend_deg": 200.0}, {"tail_bend_deg": float("nan")}, {"smooth_weight": -1.0}, {"smooth_weight": float("inf")},
                {"tail_bend_multiplier": 0.0}, {"tail_bend_multiplier": float("nan")}):
        with pytest.raises(InputError, match=next(iter(bad))):
            FitConfig(**bad).validate()
