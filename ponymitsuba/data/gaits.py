"""A procedural gait library on the project's own 20-bone skeleton.

Gaits (``GAITS``): ``walk``, ``trot``, ``gallop``, ``eat`` (head down to the
ground), ``jump`` (a rear: front legs up) and ``idle``, each with speed,
amplitude and phase randomised from a seed (:meth:`GaitParams.sample`).
:func:`generate_motion` turns the parameters into a :class:`Motion`: Euler
angles per bone and frame plus the root pose, ready for
``Instance.pose(motion.rotations, motion.root_rotation, motion.root_translation)``.

Skeleton and conventions (see ``ponymitsuba.rig.skeleton`` and
``ponymitsuba.rig.rotations``): bones 0-3 spine towards the head (0 the head
tip, 3 attached to the root), 4-7 spine towards the tail (4 the tail tip),
8-19 the legs front_left, back_left, back_right, front_right, each foot bone
(``_3``) first, then ``_2``, then the top bone ``_1``. The front legs hang
from spine bone 2, the back legs from spine bone 6. Angles are Euler XYZ in
the bone's rest frame, whose local x is the world x (the animal's left) made
orthogonal to the bone; angle 0 is flexion about it, 1 side bending, 2 twist.

Sign of flexion: every sagittal rotation here (bone flexion and the root's
pitch) is a rotation about +x, and a positive angle turns +z (forward)
towards -y (down). So a positive flexion swings a leg's lower end
*backwards* (towards the tail, -z) and a negative one forwards; it bends the
head-side spine *down* (nose down) and the tail-side spine *up* (tail up); a
positive root pitch (axis-angle ``(a, 0, 0)``) tips the nose down. A
positive side angle (axis 1) on a leg's top bone moves its foot towards +x.
Rotations about parallel axes add, so the world angle of a bone in the
sagittal plane is its rest angle plus the root pitch plus the flexions of the
bone and all its ancestors; the generator uses that to place the feet.

How the motion is made: the body (root pitch, bounce, forward progress,
spine and neck flexion, tail) follows periodic curves of the cycle phase
``phase + speed * t``; each foot follows a target in the sagittal plane
(stance: fixed on the ground while the body moves over it; swing: lifted on
an arc and carried forwards) and the three leg bones are solved for it by
planar inverse kinematics on the skeleton's sagittal projection (a "Z" fold:
front elbow back and carpus forwards, hind stifle forwards and hock back;
see ``_Rig2D.solve_leg``). The body never rises higher than the stance legs
reach. With ``skeleton=None`` the geometry of the built-in animal (seed 0) is
used; pass the animal's skeleton for exact foot contact on another one.
Finally every angle is clipped to 97 % of the articulation constraint
(:data:`ANGLE_LIMITS`).

The gaits:

* ``walk``: 4-beat lateral sequence, touch-downs LH 0, LF 0.25, RH 0.5, RF
  0.75 of the cycle, duty factor 0.65 (two or three feet always down), small
  double bounce, head nodding twice per stride.
* ``trot``: diagonal pairs LF + RH, then RF + LH half a cycle later, duty 0.42
  (a short suspension), body lowest at each mid-stance, tail lifted.
* ``gallop``: transverse (horse) gallop, right lead LH 0, RH 0.12, LF 0.30,
  RF 0.42 (``lead='left'`` mirrors it), duty 0.32, a gathered suspension of
  about a quarter cycle, body pitching nose-up over the hind stance and
  nose-down over the fore stance, spine arching and extending, neck pumping.
* ``eat``: grazing; the neck bends down at the withers and its base, the head
  turns so the muzzle points down, chewing and slow nodding; one front foot
  forward, the other back, legs folded a little. The skeleton has only two
  bones (about half a leg long) in front of the front legs' attachment, so
  within the 60-degree limits the muzzle gets to about half a leg above the
  ground (on the built-in animal the head's lowest point drops by 0.5 or more).
* ``jump``: a rear (courbette): crouch, the body pitches up to about 35 degrees
  about the hind hips with the front legs folded, a small hop on the hind legs
  at the top, then the front legs reach forwards and land, absorbing.
* ``idle``: standing with feet planted: slow sideways and fore-aft weight
  shifts, breathing, looking around, tail swishing and flicking.

JSON motion format (:func:`save_motion` / :func:`load_motion`), one object::

    {
      "format": "ponymitsuba-motion", "version": 1,
      "gait": "walk", "fps": 10.0, "num_frames": T, "num_bones": 20,
      "bone_names": ["spine_front_4", ..., "leg_front_right_1"],   # for the record
      "rotation_convention": "...", "root_convention": "...",
      "rotations": [T][20][3],         # radians, Euler XYZ per bone
      "root_rotation": [T][3],         # axis-angle, radians, about the world origin
      "root_translation": [T][3],      # SPEC frame units, applied after the rotation
      "params": {GaitParams fields} or null
    }

Numbers are written with Python's shortest round-trip repr, so a float32
motion loads back bit for bit.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic
from ponymitsuba.rig.rotations import constrain_articulation
from ponymitsuba.rig.skeleton import (
    BACK_LEFT,
    BACK_RIGHT,
    BACK_ROOT,
    CHEST,
    FRONT_LEFT,
    FRONT_RIGHT,
    HEAD_TIP,
    LEG_NAMES,
    LOINS,
    NECK,
    NUM_BONES,
    TAIL_BASE,
    TAIL_TIP,
    WITHERS,
    Skeleton,
    foot_bone,
    mid_bone,
    top_bone,
)

__all__ = [
    "GAITS", "BONE_NAMES", "ANGLE_LIMITS", "MOTION_FORMAT", "GaitParams", "Motion",
    "generate_motion", "within_constraints", "save_motion", "load_motion", "nominal_skeleton",
]

GAITS = ("walk", "trot", "gallop", "eat", "jump", "idle")
LOCOMOTION = ("walk", "trot", "gallop")
MOTION_FORMAT = "ponymitsuba-motion"
MOTION_VERSION = 1

#: The 20 bone names in the skeleton's order (``ponymitsuba.rig.skeleton``).
BONE_NAMES: tuple[str, ...] = (
    tuple(f"spine_front_{k}" for k in (4, 3, 2, 1))
    + tuple(f"spine_back_{k}" for k in (4, 3, 2, 1))
    + tuple(f"leg_{leg}_{k}" for leg in LEG_NAMES for k in (3, 2, 1))
)

#: (20, 3) largest |angle| (radians) the articulation constraint map can produce:
#: ``constrain_articulation`` saturated (60 degrees; leg side/twist 18 degrees).
ANGLE_LIMITS: torch.Tensor = constrain_articulation(torch.full((NUM_BONES, 3), 1e4, dtype=torch.float64))
_CLIP = 0.97  # generated angles stay strictly inside the open constraint range

# Legs in the skeleton order (bone indices: `ponymitsuba.rig.skeleton`).
FL, BL, BR, FR = FRONT_LEFT, BACK_LEFT, BACK_RIGHT, FRONT_RIGHT
FRONT, BACK = (FL, FR), (BL, BR)


# ----------------------------------------------------------------------------- parameters

# Nominal speed (cycles per second) and the (low, high) ranges GaitParams.sample draws from.
_SPEED = {"walk": 1.0, "trot": 1.45, "gallop": 2.1, "eat": 1.2, "jump": 1.0, "idle": 0.45}
_SPEED_RANGE = {
    "walk": (0.8, 1.2), "trot": (1.2, 1.7), "gallop": (1.8, 2.4),
    "eat": (0.9, 1.5), "jump": (0.9, 1.15), "idle": (0.3, 0.6),
}
_AMPLITUDE_RANGE = (0.75, 1.25)
_HEAD_BOB_RANGE = (0.6, 1.4)
_TAIL_SWISH_RANGE = (0.5, 1.5)


@dataclass
class GaitParams:
    """Parameters of one procedural motion clip."""

    gait: str
    """One of :data:`GAITS`."""

    speed: float | None = None
    """Cycles per second: stride frequency for walk / trot / gallop, chewing-and-nodding
    frequency for eat, rears per second for jump, weight-shift frequency for idle.
    None takes the gait's nominal value."""

    amplitude: float = 1.0
    """Scale of the motion's joint angles, stride length, bounce and pitch (~1 = natural;
    0 freezes the cyclic part). Angles are clipped to the articulation constraint."""

    phase: float = 0.0
    """Cycle phase at frame 0, in [0, 1) (other values wrap)."""

    fps: float = 10.0
    """Frames per second of the generated motion (the SPEC clips are 10 frames at 10 fps)."""

    head_bob: float = 1.0
    """Scale of the head and neck oscillation (nodding, chewing, looking around)."""

    tail_swish: float = 1.0
    """Scale of the tail's side-to-side swish and bounce."""

    lead: str = "right"
    """Leading side: the gallop's leading legs, the front foot put forward to graze (eat)."""

    def __post_init__(self) -> None:
        if self.gait not in GAITS:
            raise InputError(f"unknown gait {self.gait!r}; gaits are {', '.join(GAITS)}")
        if self.speed is None:
            self.speed = _SPEED[self.gait]
        for name in ("speed", "amplitude", "phase", "fps", "head_bob", "tail_swish"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise InputError(f"gait parameter {name} must be a number, got {value!r}") from None
            if not math.isfinite(value):
                raise InputError(f"gait parameter {name} must be finite, got {value}")
            setattr(self, name, value)
        if self.speed <= 0 or self.fps <= 0:
            raise InputError(f"gait speed and fps must be positive, got speed {self.speed}, fps {self.fps}")
        if self.amplitude < 0 or self.head_bob < 0 or self.tail_swish < 0:
            raise InputError("gait amplitude, head_bob and tail_swish must be >= 0")
        self.phase = self.phase % 1.0
        if self.lead not in ("left", "right"):
            raise InputError(f"gait lead must be 'left' or 'right', got {self.lead!r}")

    @classmethod
    def sample(cls, gait: str, seed: int, fps: float = 10.0) -> GaitParams:
        """Plausible random parameters for ``gait``, deterministic in ``seed``.

        Speed, amplitude, head bob and tail swish are uniform in per-gait ranges,
        the phase uniform in [0, 1), the lead side a coin flip.
        """
        if gait not in GAITS:
            raise InputError(f"unknown gait {gait!r}; gaits are {', '.join(GAITS)}")
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, GAITS.index(gait)])
        lo, hi = _SPEED_RANGE[gait]
        return cls(
            gait=gait,
            speed=float(rng.uniform(lo, hi)),
            amplitude=float(rng.uniform(*_AMPLITUDE_RANGE)),
            phase=float(rng.uniform(0.0, 1.0)),
            fps=float(fps),
            head_bob=float(rng.uniform(*_HEAD_BOB_RANGE)),
            tail_swish=float(rng.uniform(*_TAIL_SWISH_RANGE)),
            lead="left" if rng.uniform() < 0.5 else "right",
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> GaitParams:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown gait parameters {unknown}")
        return cls(**data)


@dataclass
class Motion:
    """A motion clip on the 20-bone skeleton.

    Attributes:
        rotations: (T, 20, 3) float32 Euler XYZ angles (radians) per bone, in the bone frames.
        root_rotation: (T, 3) float32 axis-angle root rotation (radians), about the world origin.
        root_translation: (T, 3) float32 root translation in the SPEC frame (after the rotation).
        gait: the gait's name (any string for a loaded clip).
        params: the parameters that generated it (None for a clip from elsewhere).
        fps: frames per second.
    """

    rotations: torch.Tensor
    root_rotation: torch.Tensor
    root_translation: torch.Tensor
    gait: str
    params: GaitParams | None = None
    fps: float = 10.0

    def __post_init__(self) -> None:
        self.rotations = torch.as_tensor(self.rotations, dtype=torch.float32)
        self.root_rotation = torch.as_tensor(self.root_rotation, dtype=torch.float32)
        self.root_translation = torch.as_tensor(self.root_translation, dtype=torch.float32)
        t = self.rotations.shape[0] if self.rotations.ndim == 3 else -1
        if self.rotations.ndim != 3 or self.rotations.shape[1:] != (NUM_BONES, 3):
            raise InputError(f"motion rotations must be (T, {NUM_BONES}, 3), got {tuple(self.rotations.shape)}")
        for name in ("root_rotation", "root_translation"):
            shape = tuple(getattr(self, name).shape)
            if shape != (t, 3):
                raise InputError(f"motion {name} must be ({t}, 3) to match {t} frames, got {shape}")
        self.fps = float(self.fps)

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def times(self) -> torch.Tensor:
        """(T,) seconds of each frame."""
        return torch.arange(self.num_frames, dtype=torch.float32) / self.fps

    def posed_vertices(self, instance) -> torch.Tensor:
        """(T, V, 3) vertices of an ``Instance`` posed with this motion."""
        return instance.pose(self.rotations, self.root_rotation, self.root_translation)


# ----------------------------------------------------------------------------- constraints

def within_constraints(rotations, tolerance: float = 1e-6) -> bool:
    """True when every angle of ``rotations`` (..., 20, 3) is finite and within :data:`ANGLE_LIMITS`
    (the saturated ``constrain_articulation`` map: |angle| <= 60 degrees; leg side and twist <= 18)."""
    r = torch.as_tensor(rotations, dtype=torch.float64)
    if r.ndim < 2 or tuple(r.shape[-2:]) != (NUM_BONES, 3):
        raise InputError(f"rotations must be (..., {NUM_BONES}, 3), got {tuple(r.shape)}")
    if not bool(torch.isfinite(r).all()):
        return False
    return bool((r.abs() <= ANGLE_LIMITS + tolerance).all())


# ----------------------------------------------------------------------------- skeleton geometry

# Rest joints (SPEC frame) of the built-in animal, seed 0, from ``build_skeleton``.
_NOMINAL_JOINTS = (
    (0.0, 0.363, 1.0), (0.0, 0.324, 0.746), (0.0, 0.286, 0.492), (0.0, 0.247, 0.237),
    (0.0, 0.208, -0.017), (0.0, 0.198, -0.263), (0.0, 0.187, -0.508), (0.0, 0.176, -0.754),
    (0.0, 0.165, -1.0),
    (0.177, -0.889, 0.382), (0.118, -0.497, 0.418), (0.059, -0.106, 0.455),
    (0.199, -0.89, -0.487), (0.133, -0.531, -0.494), (0.066, -0.172, -0.501),
    (-0.193, -0.889, -0.464), (-0.129, -0.531, -0.479), (-0.064, -0.172, -0.494),
    (-0.252, -0.889, 0.409), (-0.168, -0.497, 0.436), (-0.084, -0.106, 0.464),
)
_NOMINAL_ATTACHMENT = (2, 6, 6, 2)


def nominal_skeleton() -> Skeleton:
    """The built-in animal's (seed 0) skeleton, with this module's bone topology."""
    bones = [(1, 0), (2, 1), (3, 2), (4, 3), (7, 8), (6, 7), (5, 6), (4, 5)]
    parents = [1, 2, 3, -1, 5, 6, 7, -1]
    for leg, att in enumerate(_NOMINAL_ATTACHMENT):
        base = 9 + 3 * leg  # foot joint
        bones += [(base + 1, base), (base + 2, base + 1), (bones[att][1], base + 2)]
        parents += [mid_bone(leg), top_bone(leg), att]
    return Skeleton(joints=torch.tensor(_NOMINAL_JOINTS, dtype=torch.float64), bones=np.array(bones),
                    parents=np.array(parents), names=BONE_NAMES, leg_attachment=_NOMINAL_ATTACHMENT)


def _rot(angle: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Rotate sagittal points p (..., 2) = (z, y) about +x by ``angle`` (+ turns +z towards -y)."""
    c, s = np.cos(angle), np.sin(angle)
    z, y = p[..., 0], p[..., 1]
    return np.stack([z * c + y * s, -z * s + y * c], -1)


def _ang(v: np.ndarray) -> np.ndarray:
    """Sagittal angle of a direction (..., 2): 0 = straight down, positive towards -z."""
    return np.arctan2(-v[..., 0], -v[..., 1])


def _dir(phi: np.ndarray) -> np.ndarray:
    return np.stack([-np.sin(phi), -np.cos(phi)], -1)


class _Rig2D:
    """The skeleton's projection on the sagittal (z, y) plane."""

    def __init__(self, skeleton: Skeleton):
        if skeleton.num_bones != NUM_BONES or len(skeleton.leg_attachment) != 4:
            raise InputError(f"gaits need the 20-bone quadruped skeleton, got {skeleton.num_bones} bones")
        j = skeleton.joints.detach().cpu().numpy().astype(np.float64)
        self.joints = j[:, [2, 1]]  # (z, y)
        self.bones = skeleton.bones
        self.parents = skeleton.parents
        self.chains = [skeleton.chain(b) for b in range(NUM_BONES)]  # leaf first
        self.attachment = tuple(int(a) for a in skeleton.leg_attachment)
        heads, tails = self.joints[self.bones[:, 0]], self.joints[self.bones[:, 1]]
        self.heads = heads
        self.rest_angle = _ang(tails - heads)
        self.length = np.linalg.norm(tails - heads, axis=-1)  # projected lengths
        self.hip_joint = [int(self.bones[top_bone(leg), 0]) for leg in range(4)]
        self.foot_joint = [int(self.bones[foot_bone(leg), 1]) for leg in range(4)]
        self.foot_rest = self.joints[self.foot_joint]  # (4, 2)
        self.ground = float(self.foot_rest[:, 1].min())
        self.leg_length = np.array([self.length[[top_bone(leg), mid_bone(leg), foot_bone(leg)]].sum() for leg in range(4)])
        j3 = skeleton.joints.detach().cpu().numpy()
        self.leg_length_3d = np.linalg.norm(j3[self.foot_joint] - j3[self.hip_joint], axis=-1)

    def point(self, joint: int, bone: int, flex: np.ndarray, pitch: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """(T, 2) posed sagittal position of rest joint ``joint`` moving with ``bone``."""
        p = np.broadcast_to(self.joints[joint], flex.shape[:1] + (2,)).copy()
        for b in self.chains[bone]:
            h = self.heads[b]
            p = h + _rot(flex[:, b], p - h)
        return _rot(pitch, p) + trans

    def delta(self, bone: int, flex: np.ndarray, pitch: np.ndarray) -> np.ndarray:
        """(T,) world angle change of ``bone`` (root pitch + its and its ancestors' flexion)."""
        return pitch + sum(flex[:, b] for b in self.chains[bone])

    def hip(self, leg: int, flex, pitch, trans) -> np.ndarray:
        return self.point(self.hip_joint[leg], self.attachment[leg], flex, pitch, trans)

    def solve_leg(self, leg: int, foot: np.ndarray, flex: np.ndarray, pitch: np.ndarray, trans: np.ndarray) -> None:
        """Write the three flexions of ``leg`` into ``flex`` so that its foot reaches ``foot`` (T, 2).

        Planar three-bone inverse kinematics. The "Z" fold keeps the top and foot bones
        parallel and tilts the middle one the other way, so both leg joints bend by the same
        angle in opposite directions, the least bending for a given shortening (it is the
        two-bone triangle of top + foot and middle with the hip-foot distance as third side).
        The top bone takes ``_TOP_SHARE`` of the Z fold's tilt and a two-bone solve places the
        lower bones; where that would bend a joint past the constraint with the foot near the
        ground, the share grows towards the pure Z fold. The front legs fold with the elbow back and the carpus
        forwards (hoof tucked back), the hind legs with the stifle forwards and the hock back.
        A target out of reach gets a straight leg pointing at it.
        """
        top, mid, low = top_bone(leg), mid_bone(leg), foot_bone(leg)
        l1, l2, l3 = self.length[top], self.length[mid], self.length[low]
        hip = self.hip(leg, flex, pitch, trans)
        parent = self.delta(self.attachment[leg], flex, pitch)
        v = foot - hip
        psi = _ang(v)
        m = l1 + l3
        d = np.clip(np.linalg.norm(v, axis=-1), abs(m - l2) + 1e-9, (m + l2) * (1.0 - 1e-12))
        x = np.arccos(np.clip((d * d + m * m - l2 * l2) / (2.0 * d * m), -1.0, 1.0))
        fold = 1.0 if leg in FRONT else -1.0
        limit = _CLIP * float(ANGLE_LIMITS[top, 0])
        # a clipped joint leaves the foot short of its target: harmless for a foot high in
        # the swing, but near the ground it would sink, so there the fold is redistributed
        low_foot = foot[:, 1] < self.ground + _LOW_FOOT * self.leg_length[leg]
        best, best_excess = None, None
        for share in _TOP_SHARES:
            phi1 = psi + fold * share * x  # the top bone takes part of the Z fold's tilt
            knee = hip + l1 * _dir(phi1)
            w = foot - knee
            e = np.clip(np.linalg.norm(w, axis=-1), abs(l2 - l3) + 1e-9, (l2 + l3) * (1.0 - 1e-12))
            a = np.arccos(np.clip((e * e + l2 * l2 - l3 * l3) / (2.0 * e * l2), -1.0, 1.0))
            phi2 = _ang(w) - fold * a  # front: carpus ahead of the knee-foot line; hind: hock behind
            phi3 = _ang(foot - (knee + l2 * _dir(phi2)))
            d1 = phi1 - self.rest_angle[top]
            d2 = phi2 - self.rest_angle[mid]
            d3 = phi3 - self.rest_angle[low]
            cand = np.stack([_wrap(d1 - parent), _wrap(d2 - d1), _wrap(d3 - d2)], -1)
            excess = np.maximum(np.abs(cand).max(-1) - limit, 0.0)
            if best is None:
                best, best_excess = cand, excess
            else:  # near the ground, keep the smallest share within the limit (or the least excess)
                better = low_foot & (best_excess > 0) & (excess < best_excess - 1e-9)
                best = np.where(better[:, None], cand, best)
                best_excess = np.where(better, excess, best_excess)
        flex[:, top], flex[:, mid], flex[:, low] = best[:, 0], best[:, 1], best[:, 2]


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# ----------------------------------------------------------------------------- curves

def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _ramp(u: np.ndarray, a: float, b: float) -> np.ndarray:
    return _smoothstep((u - a) / (b - a))


def _bump(u: np.ndarray, centre: float, half_width: float) -> np.ndarray:
    """Smooth bump, 1 at ``centre``, 0 beyond ``half_width`` (phase distance on the circle)."""
    d = np.abs(((u - centre) + 0.5) % 1.0 - 0.5) / half_width
    return np.where(d < 1.0, 0.5 * (1.0 + np.cos(np.pi * np.clip(d, 0.0, 1.0))), 0.0)


_DEG = math.pi / 180.0

# Locomotion: touch-down phase of each leg (FL, BL, BR, FR), duty factor (stance fraction),
# stride length per cycle and swing foot lift (in leg lengths), vertical bounce (units,
# downward only), bounces per cycle, pitch, spine, head bob and tail amplitudes (degrees).
_LOCOMOTION = {
    # 4-beat lateral sequence: LH 0, LF 0.25, RH 0.5, RF 0.75
    "walk": dict(offsets=(0.25, 0.0, 0.5, 0.75), duty=0.65, stride=0.95, lift=0.07, bounce=0.012, bounces=2,
                 pitch=1.0, spine=1.5, head=4.0, head_base=-4.0, tail=3.0, tail_lift=0.0),
    # diagonal pairs: LF + RH, RF + LH
    "trot": dict(offsets=(0.0, 0.5, 0.0, 0.5), duty=0.42, stride=1.5, lift=0.09, bounce=0.03, bounces=2,
                 pitch=1.0, spine=2.0, head=2.5, head_base=-8.0, tail=4.0, tail_lift=8.0),
    # transverse gallop, right lead: LH 0, RH 0.12, LF 0.30, RF 0.42, then suspension
    "gallop": dict(offsets=(0.30, 0.0, 0.12, 0.42), duty=0.32, stride=2.4, lift=0.11, bounce=0.05, bounces=1,
                   pitch=5.0, spine=7.0, head=7.0, head_base=2.0, tail=5.0, tail_lift=18.0),
}


_REACH = 0.995  # stance legs stay this fraction of their length or shorter (slightly flexed)
# Share of the Z fold's tilt the top bone takes (1: top and foot bones parallel, the least
# bending; 0: top bone on the hip-foot line, so its flexion is the leg's protraction angle
# and diagonal legs' curves match). 0.3 keeps the trot's diagonal top-bone flexion curves
# correlated above 0.9 at little extra bending of the lower joints; where the lower joints
# would pass the constraint, the larger shares are tried in turn.
_TOP_SHARE = 0.3
_TOP_SHARES = (_TOP_SHARE, 0.5, 0.7, 0.85, 1.0)
_LOW_FOOT = 0.05  # (leg lengths) feet this close to the ground must not end below their target


def _locomotion(cfg: dict, p: GaitParams, u: np.ndarray, rig: _Rig2D, flex, side, trans, pitch) -> None:
    amp = p.amplitude
    L = float(rig.leg_length.mean())
    offsets = list(cfg["offsets"])
    if p.gait == "gallop" and p.lead == "left":
        offsets = [offsets[FR], offsets[BR], offsets[BL], offsets[FL]]
    duty = cfg["duty"]
    stride = cfg["stride"] * amp * L  # distance per cycle
    sweep = stride * duty  # stance foot travel relative to the body
    lift = cfg["lift"] * amp * L
    ph = 2.0 * math.pi * u
    # designed body motion: bounce (downward from the standing height) and pitch
    if cfg["bounces"] == 2:  # lowest at each mid-stance
        mid = duty / 2.0 + offsets[BL]
        bounce = -cfg["bounce"] * amp * 0.5 * (1.0 + np.cos(2.0 * (ph - 2 * math.pi * mid)))
        pitch[:] = cfg["pitch"] * amp * _DEG * np.sin(2.0 * math.pi * (u - offsets[FL]))
        sway = cfg["spine"] * amp * _DEG * np.sin(ph - 2 * math.pi * offsets[FL])
        flex[:, CHEST] += 0.5 * sway
        flex[:, BACK_ROOT] += 0.5 * sway
    else:  # gallop: highest in the suspension, nose up over the hind stance, down over the fore stance
        last_lift = max(offsets) + duty
        susp = 0.5 * (last_lift + 1.0)
        bounce = -cfg["bounce"] * amp * 0.5 * (1.0 - np.cos(ph - 2 * math.pi * susp))
        hind_mid = min(offsets[BL], offsets[BR]) + 0.5 * (abs(offsets[BL] - offsets[BR]) + duty)
        pitch[:] = -cfg["pitch"] * amp * _DEG * np.cos(ph - 2 * math.pi * hind_mid)
        arch = cfg["spine"] * amp * _DEG * np.cos(ph - 2 * math.pi * susp)  # + arched (gathered)
        flex[:, CHEST] += 0.6 * arch
        flex[:, WITHERS] += 0.4 * arch
        flex[:, BACK_ROOT] -= 0.6 * arch
        flex[:, LOINS] -= 0.4 * arch
    # head and neck: a base carriage plus a nod (twice per stride at walk and trot)
    nod = np.cos(cfg["bounces"] * (ph - 2 * math.pi * offsets[FL]))
    head = cfg["head"] * p.head_bob * amp * _DEG * nod
    flex[:, NECK] += cfg["head_base"] * _DEG + 0.6 * head
    flex[:, HEAD_TIP] += 0.4 * head
    # tail: lifted at speed, swishing side to side once per stride
    swish = cfg["tail"] * p.tail_swish * amp * _DEG * np.sin(ph)
    flex[:, TAIL_TIP] += cfg["tail_lift"] * _DEG + 0.3 * swish * np.cos(ph)
    flex[:, TAIL_BASE] += 0.5 * cfg["tail_lift"] * _DEG
    side[:, TAIL_TIP] += swish
    side[:, TAIL_BASE] += 0.5 * swish
    # foot targets in the body's moving frame: stance feet slide back (they are still on
    # the ground while the body moves forwards), swing feet arc forwards; centred under the hips
    feet, stance = [], []
    for leg in range(4):
        ul = (u - offsets[leg]) % 1.0
        on = ul < duty
        s = np.where(on, 0.0, (ul - duty) / (1.0 - duty))
        fwd = np.where(on, 0.5 - ul / duty, -0.5 + _smoothstep(s)) * sweep
        up = np.where(on, 0.0, lift * np.sin(np.pi * s) ** 1.5)
        centre = np.array([rig.joints[rig.hip_joint[leg], 0], rig.ground])
        feet.append(centre + np.stack([fwd, up], -1))
        stance.append(on)
    # body height: the designed bounce, but never higher than the stance legs reach
    trans[:, 0] = 0.0  # forward progress is added by the caller (kept out of the IK frame)
    trans[:, 1] = 0.0
    shift = {}
    for end, legs in (("front", FRONT), ("back", BACK)):
        allowed = np.full(len(u), np.inf)
        for leg in legs:
            hip = rig.hip(leg, flex, pitch, trans)
            reach = _REACH * rig.leg_length[leg]
            dz = hip[:, 0] - feet[leg][:, 0]
            top = feet[leg][:, 1] + np.sqrt(np.maximum(reach * reach - dz * dz, 0.0)) - hip[:, 1]
            allowed = np.where(stance[leg], np.minimum(allowed, top), allowed)
        rest_drop = rig.joints[rig.hip_joint[legs[0]], 1] - rig.ground - _REACH * rig.leg_length[legs[0]]
        shift[end] = np.minimum(bounce - max(rest_drop, 0.0), allowed)
    zf = rig.joints[rig.hip_joint[FL], 0]
    zb = rig.joints[rig.hip_joint[BL], 0]
    extra = np.arctan((shift["back"] - shift["front"]) / (zf - zb))  # nose down when the front is lower
    pitch += extra
    trans[:, 1] = shift["back"] + (shift["front"] - shift["back"]) * (0.0 - zb) / (zf - zb)
    for leg in range(4):
        rig.solve_leg(leg, feet[leg], flex, pitch, trans)


# Eat: the grazing key pose (degrees of flexion, tuned on the built-in animal: the lowest head
# that keeps every leg joint under about 53 degrees and looks like grazing): the neck bends down
# at the withers and the neck base, the head turns back a little so the muzzle points down; the
# front legs stand one forward, one back and fold to lower the chest. The head-side spine is
# short (the front legs hang from its middle, only two bones, about half a leg, remain for the
# neck and head), so the muzzle ends about half a leg above the ground, not on it.
_EAT = dict(withers=26.0, neck=54.0, head=-15.0, ahead=0.2, behind=-0.25)  # feet: leg lengths from the hip


def _eat(p: GaitParams, u: np.ndarray, rig: _Rig2D, flex, side, trans, pitch) -> None:
    amp, hb = p.amplitude, p.head_bob
    L = float(rig.leg_length.mean())
    ph = 2.0 * math.pi * u
    # head lowered (+ flexion bends the head-side spine down), nodding up a little now and then
    lower = 1.0 - 0.08 * min(amp * hb, 1.5) * 0.5 * (1.0 + np.sin(0.5 * ph))
    flex[:, WITHERS] += _EAT["withers"] * _DEG * lower
    flex[:, NECK] += _EAT["neck"] * _DEG * lower
    flex[:, HEAD_TIP] += _EAT["head"] * _DEG * lower + 3.0 * _DEG * amp * hb * np.sin(ph)  # chewing
    side[:, NECK] += 4.0 * _DEG * amp * hb * np.sin(0.5 * ph + 0.7)  # cropping side to side
    side[:, HEAD_TIP] += 3.0 * _DEG * amp * hb * np.sin(0.5 * ph + 0.7)
    # a slight weight shift; the hind legs stand, the tail swishes slowly
    trans[:, 0] = 0.01 * amp * L * np.sin(0.5 * ph)
    swish = 12.0 * _DEG * amp * p.tail_swish * np.sin(0.5 * ph)
    side[:, TAIL_TIP] += swish
    side[:, TAIL_BASE] += 0.4 * swish
    # feet planted: one front foot forward, the other back
    ahead = FR if p.lead == "right" else FL
    for leg in range(4):
        foot = np.broadcast_to(rig.foot_rest[leg], u.shape + (2,)).copy()
        if leg in FRONT:
            foot[:, 0] = rig.joints[rig.hip_joint[leg], 0] + (_EAT["ahead"] if leg == ahead else _EAT["behind"]) * L
        rig.solve_leg(leg, foot, flex, pitch, trans)


def _jump(p: GaitParams, u: np.ndarray, rig: _Rig2D, flex, side, trans, pitch) -> None:
    """A rear with a little hop on the hind legs (courbette), then landing on the front legs."""
    amp = p.amplitude
    L = float(rig.leg_length.mean())
    up = _ramp(u, 0.12, 0.42) * (1.0 - _ramp(u, 0.58, 0.86))  # 0 on the ground, 1 reared
    crouch = _bump(u, 0.1, 0.1) + 0.8 * _bump(u, 0.9, 0.08)  # gather before, absorb the landing
    hop = 0.05 * amp * L * _bump(u, 0.5, 0.08)  # hind feet leave the ground at the top
    peak = min(35.0 * amp, 45.0) * _DEG
    pitch[:] = -peak * up  # nose up
    # pivot about the hind hips, then lower for the crouch and lift for the hop
    pivot = rig.joints[[rig.hip_joint[leg] for leg in BACK]].mean(0)
    trans[:] = pivot - _rot(pitch, pivot)
    trans[:, 1] += -0.04 * L * crouch + hop
    # head down a little and tail up relative to the body (the body is pitched up)
    fold = up
    flex[:, NECK] += (14.0 * fold - 6.0 * crouch) * _DEG * p.head_bob
    flex[:, HEAD_TIP] += 8.0 * fold * _DEG * p.head_bob
    flex[:, CHEST] += 4.0 * fold * _DEG
    flex[:, TAIL_BASE] += 16.0 * fold * _DEG
    flex[:, TAIL_TIP] += 22.0 * fold * _DEG
    side[:, TAIL_TIP] += 10.0 * _DEG * p.tail_swish * np.sin(2.0 * math.pi * u)
    for leg in BACK:  # hind feet planted (but for the hop)
        foot = np.broadcast_to(rig.foot_rest[leg], u.shape + (2,)).copy()
        foot[:, 1] += hop
        rig.solve_leg(leg, foot, flex, pitch, trans)
    # front legs: standing (inverse kinematics to their feet) blended into the folded rear
    # pose (upper arm forwards, forearm hanging, cannon folded back), stretched forwards to land
    stagger = 0.06  # the two front legs do not move in perfect unison
    for leg in FRONT:
        foot = np.broadcast_to(rig.foot_rest[leg], u.shape + (2,)).copy()
        rig.solve_leg(leg, foot, flex, pitch, trans)
        du = stagger if (leg == FL) == (p.lead == "left") else 0.0
        f = _ramp(u - du, 0.12, 0.36) * (1.0 - _ramp(u - du, 0.62, 0.86))
        r = _bump(u - du, 0.72, 0.08)
        tuck = {
            top_bone(leg): (-12.0 * f - 14.0 * r) * amp,
            mid_bone(leg): (55.0 * f + 6.0 * r) * min(amp, 1.0),
            foot_bone(leg): 52.0 * f * min(amp, 1.0),
        }
        w = np.maximum(f, r)
        for b, angle in tuck.items():
            flex[:, b] = (1.0 - w) * flex[:, b] + w * angle * _DEG


def _idle(p: GaitParams, u: np.ndarray, rig: _Rig2D, flex, side, trans, pitch) -> np.ndarray:
    """Standing; returns the sideways (x) weight shift of the root."""
    amp = p.amplitude
    L = float(rig.leg_length.mean())
    ph = 2.0 * math.pi * u
    # weight shifts: the body sways sideways and a little forwards and back, feet planted
    shift_x = 0.022 * amp * np.sin(ph)
    shift_z = 0.018 * amp * np.sin(ph + 1.3)
    trans[:, 0] = shift_z
    trans[:, 1] = -0.003 * L - 0.004 * amp * (1.0 + np.cos(2.0 * ph))  # breathing / settling
    pitch[:] = 1.0 * _DEG * amp * np.sin(ph + 2.1)
    # head: looking around (side) and up / down
    hb = amp * p.head_bob
    flex[:, NECK] += (-3.0 + 7.0 * hb * np.sin(0.7 * ph + 0.4)) * _DEG
    flex[:, HEAD_TIP] += 5.0 * hb * np.sin(1.3 * ph + 1.1) * _DEG
    side[:, NECK] += 10.0 * hb * np.sin(0.5 * ph + 2.0) * _DEG
    side[:, HEAD_TIP] += 6.0 * hb * np.sin(0.9 * ph) * _DEG
    side[:, WITHERS] += 3.0 * hb * np.sin(0.5 * ph + 2.0) * _DEG
    # tail: swishing (a wave travelling to the tip) and flicking up now and then
    ts = amp * p.tail_swish
    side[:, TAIL_TIP] += 22.0 * ts * np.sin(3.0 * ph) * _DEG
    side[:, TAIL_BASE] += 9.0 * ts * np.sin(3.0 * ph + 0.9) * _DEG
    flex[:, TAIL_TIP] += 6.0 * ts * np.maximum(np.sin(1.5 * ph), 0.0) ** 2 * _DEG
    # feet stay on the ground; the legs lean against the sideways shift
    for leg in range(4):
        foot = np.broadcast_to(rig.foot_rest[leg], u.shape + (2,)).copy()
        rig.solve_leg(leg, foot, flex, pitch, trans)
        side[:, top_bone(leg)] += -np.arcsin(np.clip(shift_x / rig.leg_length_3d[leg], -1.0, 1.0))
    return shift_x


_GENERATORS = {"eat": _eat, "jump": _jump, "idle": _idle}


def generate_motion(params: GaitParams, frames: int, skeleton: Skeleton | None = None) -> Motion:
    """A ``frames``-long motion clip of ``params.gait`` at ``params.fps``.

    Args:
        params: the gait and its speed, amplitude, phase, ...
        frames: number of frames T (>= 1).
        skeleton: the animal's 20-bone skeleton, for its proportions (foot contact);
            None uses the built-in animal's (:func:`nominal_skeleton`).

    Returns:
        A :class:`Motion`: rotations (T, 20, 3), root_rotation (T, 3) axis-angle (pitch
        about x), root_translation (T, 3) (forward progress along +z for walk / trot /
        gallop, vertical bounce, the jump's rise), all float32.
    """
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise InputError(f"frames must be a positive integer, got {frames!r}")
    if not isinstance(params, GaitParams):
        raise InputError(f"params must be a GaitParams, got {type(params).__name__}")
    rig = _Rig2D(skeleton if skeleton is not None else nominal_skeleton())
    t = np.arange(int(frames), dtype=np.float64) / params.fps
    cycles = params.speed * t  # cycles since frame 0
    u = (params.phase + cycles) % 1.0
    flex = np.zeros((len(t), NUM_BONES))
    side = np.zeros((len(t), NUM_BONES))
    trans2 = np.zeros((len(t), 2))  # (z, y), IK frame (no forward progress)
    pitch = np.zeros(len(t))
    root_x = np.zeros(len(t))
    forward = np.zeros(len(t))
    if params.gait in LOCOMOTION:
        cfg = _LOCOMOTION[params.gait]
        _locomotion(cfg, params, u, rig, flex, side, trans2, pitch)
        forward = cfg["stride"] * params.amplitude * float(rig.leg_length.mean()) * cycles
    else:
        shift_x = _GENERATORS[params.gait](params, u, rig, flex, side, trans2, pitch)
        if shift_x is not None:  # idle's sideways weight shift
            root_x = shift_x
    rotations = np.zeros((len(t), NUM_BONES, 3))
    rotations[:, :, 0] = flex
    rotations[:, :, 1] = side
    limit = ANGLE_LIMITS.numpy() * _CLIP
    rotations = np.clip(rotations, -limit, limit)
    root_rotation = np.zeros((len(t), 3))
    root_rotation[:, 0] = pitch
    root_translation = np.stack([root_x, trans2[:, 1], trans2[:, 0] + forward], -1)
    return Motion(
        rotations=torch.from_numpy(rotations.astype(np.float32)),
        root_rotation=torch.from_numpy(root_rotation.astype(np.float32)),
        root_translation=torch.from_numpy(root_translation.astype(np.float32)),
        gait=params.gait,
        params=params,
        fps=params.fps,
    )


# ----------------------------------------------------------------------------- files

_ROTATION_CONVENTION = ("Euler XYZ angles in radians per bone (R = Rx @ Ry @ Rz) in the bone's rest frame: "
                        "0 flexion about the local x (world x made orthogonal to the bone), 1 side bending, "
                        "2 twist; see ponymitsuba.rig.rotations")
_ROOT_CONVENTION = ("root_rotation: axis-angle (radians) about the world origin, applied after the articulation; "
                    "root_translation: SPEC frame (y up, head +z, left +x), added after the rotation")


def save_motion(path: str | os.PathLike, motion: Motion) -> Path:
    """Write ``motion`` as JSON (the module docstring's format), atomically. Returns the path."""
    doc = {
        "format": MOTION_FORMAT,
        "version": MOTION_VERSION,
        "gait": motion.gait,
        "fps": float(motion.fps),
        "num_frames": motion.num_frames,
        "num_bones": NUM_BONES,
        "bone_names": list(BONE_NAMES),
        "rotation_convention": _ROTATION_CONVENTION,
        "root_convention": _ROOT_CONVENTION,
        "rotations": motion.rotations.detach().cpu().float().tolist(),
        "root_rotation": motion.root_rotation.detach().cpu().float().tolist(),
        "root_translation": motion.root_translation.detach().cpu().float().tolist(),
        "params": None if motion.params is None else motion.params.to_dict(),
    }
    path = Path(path)
    write_text_atomic(path, json.dumps(doc, separators=(",", ":")) + "\n")
    return path


def _array(doc: dict, key: str, path, trailing: tuple[int, ...]) -> np.ndarray:
    if key not in doc:
        raise InputError(f"motion file has no {key!r}", path)
    try:
        a = np.asarray(doc[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{key!r} is not a rectangular array of numbers (ragged frames or bones?)", path) from None
    if a.ndim != 1 + len(trailing) or a.shape[1:] != trailing:
        if key == "rotations" and a.ndim == 3 and a.shape[2] == 3:
            raise InputError(f"'rotations' has {a.shape[1]} bones per frame; the skeleton has {NUM_BONES}", path)
        want = "(T, " + ", ".join(map(str, trailing)) + ")"
        raise InputError(f"{key!r} must have shape {want}, got {a.shape}", path)
    if not np.isfinite(a).all():
        raise InputError(f"{key!r} contains NaN or infinity", path)
    return a


def load_motion(path: str | os.PathLike) -> Motion:
    """Read a motion written by :func:`save_motion`.

    Raises:
        InputError: naming the file, when it is missing or unreadable, not JSON, not a
        motion, has other than 20 bones, or its frame counts disagree.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("motion file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read motion file ({exc})", path) from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not a JSON motion file ({exc.msg} at line {exc.lineno} column {exc.colno})", path) from None
    if not isinstance(doc, dict) or doc.get("format") != MOTION_FORMAT:
        raise InputError(f"not a motion file (expected a JSON object with \"format\": \"{MOTION_FORMAT}\")", path)
    version = doc.get("version")
    if version != MOTION_VERSION:
        raise InputError(f"unsupported motion format version {version!r} (this reader knows {MOTION_VERSION})", path)
    bones = doc.get("num_bones", NUM_BONES)
    if bones != NUM_BONES:
        raise InputError(f"motion has {bones} bones; the skeleton has {NUM_BONES}", path)
    rotations = _array(doc, "rotations", path, (NUM_BONES, 3))
    names = doc.get("bone_names")
    if names is not None and (not isinstance(names, list) or tuple(names) != BONE_NAMES):
        raise InputError(f"'bone_names' do not match the skeleton's bone order ({', '.join(BONE_NAMES)})", path)
    root_rotation = _array(doc, "root_rotation", path, (3,))
    root_translation = _array(doc, "root_translation", path, (3,))
    counts = {"rotations": len(rotations), "root_rotation": len(root_rotation), "root_translation": len(root_translation)}
    if "num_frames" in doc:
        counts["num_frames"] = doc["num_frames"]
    if len(set(counts.values())) != 1:
        raise InputError("inconsistent frame counts: " + ", ".join(f"{k} {v}" for k, v in counts.items()), path)
    if len(rotations) == 0:
        raise InputError("motion has no frames", path)
    fps = doc.get("fps", 10.0)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0):
        raise InputError(f"'fps' must be a positive number, got {fps!r}", path)
    gait = doc.get("gait", "unknown")
    if not isinstance(gait, str):
        raise InputError(f"'gait' must be a string, got {gait!r}", path)
    params = doc.get("params")
    if params is not None:
        if not isinstance(params, dict):
            raise InputError("'params' must be an object or null", path)
        try:
            params = GaitParams.from_dict(params)
        except (InputError, TypeError) as exc:
            raise InputError(f"bad 'params': {getattr(exc, 'problem', exc)}", path) from None
    return Motion(
        rotations=torch.from_numpy(rotations.astype(np.float32)),
        root_rotation=torch.from_numpy(root_rotation.astype(np.float32)),
        root_translation=torch.from_numpy(root_translation.astype(np.float32)),
        gait=gait, params=params, fps=float(fps),
    )
