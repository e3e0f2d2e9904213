"""The procedural gait library: shapes, constraints, footfall patterns, eat / jump on the
built-in animal, root progress, the JSON motion format and its errors."""

import json
import math

import numpy as np
import pytest
import torch

from ponymitsuba.data.gaits import (
    ANGLE_LIMITS,
    BONE_NAMES,
    GAITS,
    GaitParams,
    Motion,
    generate_motion,
    load_motion,
    nominal_skeleton,
    save_motion,
    within_constraints,
)
from ponymitsuba.errors import InputError
from ponymitsuba.rig.skinning import posed_joints

FL, BL, BR, FR = 0, 1, 2, 3
SEEDS = (0, 1, 2, 3, 7)


@pytest.fixture(scope="module")
def animal():
    from ponymitsuba.instance import builtin_instance

    return builtin_instance(0, skinning="public")


def _top_flexion(motion, leg):
    return motion.rotations[:, 10 + 3 * leg, 0].double().numpy()


def _fine(gait, seed, cycles=2, per_cycle=40):
    """A motion sampled ``per_cycle`` frames per cycle over ``cycles`` whole cycles."""
    params = GaitParams.sample(gait, seed)
    params.fps = params.speed * per_cycle
    return generate_motion(params, cycles * per_cycle)


def _foot_heights(animal, motion):
    sk = animal.skeleton
    joints = posed_joints(sk.joints.float(), sk, motion.rotations, motion.root_rotation,
                          motion.root_translation, root_format="axis_angle")
    ground = float(animal.mesh.vertices[:, 1].min())
    return joints[:, sk.foot_joints].double().numpy(), ground


def _touchdowns(heights, eps=0.01):
    """Per leg, the frame at which the foot lands (a contact run starts), one per cycle."""
    down = heights < eps
    out = []
    for leg in range(4):
        starts = np.nonzero(down[:, leg] & ~np.roll(down[:, leg], 1))[0]
        assert len(starts) == 1, (leg, starts)
        out.append(int(starts[0]))
    return out


def _phase_after(a, b, n):
    """Phase (cycles) of event b after event a in an n-frame cycle."""
    return ((b - a) % n) / n


def test_bone_names_and_nominal_skeleton_match_the_builtin(animal):
    sk = animal.skeleton
    assert BONE_NAMES == sk.names
    nom = nominal_skeleton()
    assert np.array_equal(nom.bones, sk.bones) and np.array_equal(nom.parents, sk.parents)
    assert nom.leg_attachment == sk.leg_attachment
    assert torch.allclose(nom.joints, sk.joints, atol=2e-3)


def test_angle_limits_are_the_constraint_maps():
    deg = torch.rad2deg(ANGLE_LIMITS)
    assert torch.allclose(deg[:8], torch.full((8, 3), 60.0, dtype=deg.dtype))
    assert torch.allclose(deg[8:, 0], torch.full((12,), 60.0, dtype=deg.dtype))
    assert torch.allclose(deg[8:, 1:], torch.full((12, 2), 18.0, dtype=deg.dtype))
    ok = torch.zeros(20, 3)
    assert within_constraints(ok)
    bad = ok.clone()
    bad[1, 0] = math.radians(61)
    assert not within_constraints(bad)
    bad = ok.clone()
    bad[9, 1] = math.radians(19)
    assert not within_constraints(bad)
    bad = ok.clone()
    bad[9, 0] = math.radians(59)  # leg flexion may go to 60
    assert within_constraints(bad)
    bad = ok.clone()
    bad[3, 2] = float("nan")
    assert not within_constraints(bad)


@pytest.mark.parametrize("gait", GAITS)
def test_every_gait_is_finite_and_within_constraints(gait):
    for seed in SEEDS:
        params = GaitParams.sample(gait, seed)
        assert 0.0 <= params.phase < 1.0 and params.fps == 10.0
        for frames in (1, 10, 37):
            m = generate_motion(params, frames)
            assert isinstance(m, Motion) and m.gait == gait and m.params is params
            assert m.rotations.shape == (frames, 20, 3) and m.rotations.dtype == torch.float32
            assert m.root_rotation.shape == (frames, 3) and m.root_translation.shape == (frames, 3)
            for t in (m.rotations, m.root_rotation, m.root_translation):
                assert torch.isfinite(t).all()
            assert within_constraints(m.rotations), (gait, seed)
        # extreme parameters stay within the constraints too (angles are clipped)
        loud = GaitParams(gait, speed=params.speed, amplitude=2.0, head_bob=3.0, tail_swish=3.0)
        assert within_constraints(generate_motion(loud, 20).rotations)


@pytest.mark.parametrize("gait", GAITS)
def test_seeded_parameters_are_deterministic_and_differ(gait):
    a, b = GaitParams.sample(gait, 5), GaitParams.sample(gait, 5)
    assert a == b
    ma, mb = generate_motion(a, 10), generate_motion(b, 10)
    assert torch.equal(ma.rotations, mb.rotations) and torch.equal(ma.root_translation, mb.root_translation)
    others = [GaitParams.sample(gait, s) for s in (6, 7, 8)]
    assert all(o != a for o in others)
    assert len({(round(o.speed, 6), round(o.phase, 6)) for o in others + [a]}) == 4
    for o in others:
        assert not torch.allclose(generate_motion(o, 10).rotations, ma.rotations)
    lo, hi = {"walk": (0.8, 1.2), "trot": (1.2, 1.7), "gallop": (1.8, 2.4)}.get(gait, (0.2, 1.6))
    assert all(lo <= p.speed <= hi and 0.75 <= p.amplitude <= 1.25 for p in others + [a])


def test_trot_diagonal_pairs_in_phase_lateral_pairs_in_antiphase():
    for seed in SEEDS:
        m = _fine("trot", seed)
        f = {leg: _top_flexion(m, leg) for leg in range(4)}

        def c(a, b):
            return np.corrcoef(f[a], f[b])[0, 1]

        assert c(FL, BR) > 0.9 and c(FR, BL) > 0.9, seed
        assert c(FL, BL) < -0.9 and c(FR, BR) < -0.9, seed


def test_walk_lateral_sequence_footfalls(animal):
    """Walk: LH, LF, RH, RF touch down a quarter cycle apart; at least two feet always down."""
    for seed in (0, 3):
        m = _fine("walk", seed, cycles=1, per_cycle=40)
        feet, ground = _foot_heights(animal, m)
        h = feet[..., 1] - ground
        td = _touchdowns(h)
        for leg, phase in ((FL, 0.25), (BR, 0.5), (FR, 0.75)):
            assert abs(_phase_after(td[BL], td[leg], 40) - phase) <= 0.05, (seed, leg, td)
        down = h < 0.01
        assert down.sum(1).min() >= 2
        assert 0.55 < down.mean() < 0.75  # duty factor about 0.65
        assert np.abs(h).min(0).max() < 0.01  # every foot reaches the ground
        # the body moves over planted feet: a foot on the ground does not slide
        for leg in range(4):
            z = feet[:, leg, 2]
            steps = np.abs(np.diff(z))[down[1:, leg] & down[:-1, leg]]
            assert steps.max() < 0.02


def test_trot_and_gallop_footfalls(animal):
    ground = float(animal.mesh.vertices[:, 1].min())
    m = _fine("trot", 1, cycles=1, per_cycle=40)
    td = _touchdowns(_foot_heights(animal, m)[0][..., 1] - ground)
    assert abs(td[FL] - td[BR]) <= 1 and abs(td[FR] - td[BL]) <= 1  # diagonal pairs
    assert abs(_phase_after(td[FL], td[FR], 40) - 0.5) <= 0.05
    for seed in (0, 1, 2):  # transverse gallop: hind pair, then fore pair, then a suspension
        params = GaitParams.sample("gallop", seed)
        params.fps = params.speed * 50
        m = generate_motion(params, 50)
        h = _foot_heights(animal, m)[0][..., 1] - ground
        assert ((h > 0.01).all(1)).sum() >= 5, "no suspension phase"
        td = _touchdowns(h)
        trail_hind, lead_hind, trail_fore, lead_fore = (BL, BR, FL, FR) if params.lead == "right" else (BR, BL, FR, FL)
        after = [_phase_after(td[trail_hind], td[leg], 50) for leg in (lead_hind, trail_fore, lead_fore)]
        assert np.allclose(after, [0.12, 0.30, 0.42], atol=0.05), (seed, after)
        pitch = m.root_rotation[:, 0].numpy()
        assert pitch.max() - pitch.min() > math.radians(4)  # the body rocks


@pytest.mark.parametrize("gait", ("walk", "trot", "gallop"))
def test_locomotion_moves_forward_monotonically(gait):
    for seed in SEEDS:
        m = generate_motion(GaitParams.sample(gait, seed), 10)
        z = m.root_translation[:, 2].numpy()
        assert z[0] == 0.0 and (np.diff(z) > 0).all()
        assert np.abs(m.root_translation[:, 0].numpy()).max() < 1e-6
    assert generate_motion(GaitParams(gait), 10).root_translation[-1, 2] > 0.5


@pytest.mark.parametrize("gait", ("eat", "jump", "idle"))
def test_stationary_gaits_stay_in_place(gait):
    m = generate_motion(GaitParams.sample(gait, 2), 20)
    assert m.root_translation[:, [0, 2]].abs().max() < 0.1


def test_eat_lowers_the_head_towards_the_ground(animal):
    rest = animal.mesh.vertices
    head = rest[:, 2] > 0.8
    ground = float(rest[:, 1].min())
    rest_low = float(rest[head, 1].min())
    for seed in (0, 1, 4):
        m = generate_motion(GaitParams.sample("eat", seed), 10)
        v = m.posed_vertices(animal).detach().numpy()
        low = v[:, head, 1].min(1)
        assert low.min() < rest_low - 0.3, (seed, low.min(), rest_low)
        assert (low < rest_low - 0.45).all()  # the head stays down in every frame
        assert v[:, :, 1].min() > ground - 0.03  # nothing sinks into the ground
        feet, _ = _foot_heights(animal, m)
        assert np.abs(feet[..., 1] - ground).max() < 0.05  # all four feet stay down


def test_jump_rears_front_legs_up(animal):
    ground = float(animal.mesh.vertices[:, 1].min())
    for seed in (0, 1, 4):
        params = GaitParams.sample("jump", seed)
        frames = int(math.ceil(params.fps / params.speed)) + 1  # a whole rear
        m = generate_motion(params, frames)
        feet, _ = _foot_heights(animal, m)
        h = feet[..., 1] - ground
        peak = int(np.argmax(h[:, [FL, FR]].min(1)))
        assert h[peak, FL] > 0.2 and h[peak, FR] > 0.2, h[peak]
        assert h[:, [BL, BR]].max() < 0.1  # the hind feet stay (nearly) on the ground
        assert m.root_rotation[peak, 0] < -math.radians(15)  # nose up
        assert h[:, [FL, FR]].min() < 0.02  # it starts or ends with the front feet down
        v = m.posed_vertices(animal).detach().numpy()
        assert v[:, :, 1].min() > ground - 0.03


def test_idle_moves_a_little(animal):
    m = generate_motion(GaitParams.sample("idle", 0), 20)
    r = m.rotations.numpy()
    assert np.abs(r[:, 4, 1]).max() > math.radians(5)  # tail swish
    assert np.ptp(r[:, 1, 1]) > math.radians(2)  # head turns
    assert np.ptp(m.root_translation[:, 0].numpy()) > 0.005  # weight shift
    feet, _ = _foot_heights(animal, m)
    assert np.ptp(feet[:, :, [0, 2]], axis=0).max() < 0.03  # feet planted


def test_save_load_round_trip_is_exact(tmp_path):
    for gait in GAITS:
        m = generate_motion(GaitParams.sample(gait, 3), 10)
        path = save_motion(tmp_path / f"{gait}.json", m)
        back = load_motion(path)
        assert torch.equal(back.rotations, m.rotations)
        assert torch.equal(back.root_rotation, m.root_rotation)
        assert torch.equal(back.root_translation, m.root_translation)
        assert back.gait == gait and back.fps == m.fps and back.params == m.params
    doc = json.loads(path.read_text())
    assert doc["bone_names"] == list(BONE_NAMES) and doc["num_frames"] == 10 and doc["num_bones"] == 20
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temporary behind


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


def test_load_errors_name_the_file(tmp_path):
    good = json.loads(save_motion(tmp_path / "good.json", generate_motion(GaitParams("walk"), 4)).read_text())

    def expect(path, *words):
        with pytest.raises(InputError) as info:
            load_motion(path)
        assert info.value.path == str(path) and str(info.value).startswith(str(path))
        for w in words:
            assert w in str(info.value)

    expect(tmp_path / "missing.json", "not found")
    (tmp_path / "corrupt.json").write_text('{"format": "ponymitsuba-motion", "rotations": [[[0, ')
    expect(tmp_path / "corrupt.json", "not a JSON")
    expect(_write(tmp_path / "list.json", [1, 2]), "not a motion file")
    bad = dict(good, rotations=[frame[:19] for frame in good["rotations"]])
    expect(_write(tmp_path / "bones19.json", bad), "19 bones")
    expect(_write(tmp_path / "nbones.json", dict(good, num_bones=21)), "21 bones")
    expect(_write(tmp_path / "frames.json", dict(good, root_translation=good["root_translation"][:3])),
           "inconsistent frame counts")
    expect(_write(tmp_path / "count.json", dict(good, num_frames=5)), "inconsistent frame counts")
    ragged = dict(good, rotations=good["rotations"][:3] + [good["rotations"][3][:5]])
    expect(_write(tmp_path / "ragged.json", ragged), "rotations")
    expect(_write(tmp_path / "nan.json", dict(good, root_rotation=[[float("nan")] * 3] * 4)), "NaN")
    expect(_write(tmp_path / "names.json", dict(good, bone_names=list(reversed(BONE_NAMES)))), "bone order")
    expect(_write(tmp_path / "params.json", dict(good, params={"gait": "fly"})), "unknown gait")


def test_parameter_validation():
    with pytest.raises(InputError, match="unknown gait"):
        GaitParams("canter")
    with pytest.raises(InputError, match="unknown gait"):
        GaitParams.sample("canter", 0)
    with pytest.raises(InputError):
        GaitParams("walk", speed=0.0)
    with pytest.raises(InputError):
        GaitParams("walk", lead="up")
    assert GaitParams("walk", phase=1.25).phase == 0.25
    assert GaitParams("trot").speed > 0
    with pytest.raises(InputError):
        generate_motion(GaitParams("walk"), 0)
    with pytest.raises(InputError):
        generate_motion("walk", 10)


def _toy_quadruped(seed=0):
    """Points of an ellipsoid body along z (head +z) with four vertical legs, y up."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(600, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    body = d * [0.3, 0.22, 1.0] + [0.0, 0.25, 0.0]
    legs = []
    for sx, sz in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        y = rng.uniform(-0.75, 0.1, 80)
        a = rng.uniform(0, 2 * np.pi, 80)
        legs.append(np.stack([sx * 0.15 + 0.05 * np.cos(a), y, sz * 0.6 + 0.05 * np.sin(a)], 1))
    return np.concatenate([body] + legs)


@pytest.mark.parametrize("gait", GAITS)
def test_generate_on_another_skeleton(gait):
    """Given another animal's skeleton, the feet meet that animal's ground."""
    from ponymitsuba.rig.skeleton import build_skeleton

    sk = build_skeleton(_toy_quadruped())
    rest_feet = sk.joints[sk.foot_joints, 1].double().numpy()
    # locomotion puts the feet down on the lowest foot's level, the standing gaits where they stand
    ground = rest_feet.min() if gait in ("walk", "trot", "gallop") else rest_feet
    m = generate_motion(GaitParams.sample(gait, 1), 30, skeleton=sk)
    assert within_constraints(m.rotations)
    joints = posed_joints(sk.joints.float(), sk, m.rotations, m.root_rotation, m.root_translation,
                          root_format="axis_angle")
    h = joints[:, sk.foot_joints, 1].double().numpy() - ground
    assert h.min() > -0.02
    if gait != "jump":  # (the rear lifts the front feet for most of the clip)
        assert np.abs(h).min(0).max() < 0.01  # every foot is on the ground at some point
