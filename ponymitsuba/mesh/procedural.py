"""The built-in animal: a procedural, horse-like quadruped.

The shape is a signed distance field (SDF) built as a smooth union
(polynomial smooth-min) of round cones, capsules, ellipsoids and rounded
cylinders, sampled on a grid, turned into a closed surface by marching cubes,
reduced to about ``target_faces`` triangles by pymeshlab's quadric edge
collapse and brought into the SPEC frame with :func:`normalise`.

Construction frame (already the SPEC frame up to scale and centring):
y up, the body along z with the head towards +z, x to the animal's left.
The hooves stand on y = 0 and are the lowest points of the animal; the head
and the tail always stay well above them.

The result is one connected, watertight, two-manifold triangle mesh with
outward-facing triangles (positive signed volume).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from ponymitsuba.errors import InputError, MeshError
from ponymitsuba.mesh.meshlab import decimate, taubin_smooth
from ponymitsuba.mesh.normalise import normalise
from ponymitsuba.mesh.types import TriMesh

__all__ = ["QuadrupedParams", "make_quadruped"]


# (low, high) of the uniform draw in QuadrupedParams.sample, per field.
_SAMPLE_RANGES: dict[str, tuple[float, float]] = {
    "body_length": (0.90, 1.10),
    "body_girth": (0.36, 0.46),
    "leg_length": (0.50, 0.64),
    "leg_thickness": (0.050, 0.066),
    "neck_length": (0.40, 0.55),
    "neck_angle": (42.0, 64.0),
    "head_length": (0.32, 0.42),
    "head_size": (0.082, 0.102),
    "head_pitch": (35.0, 58.0),
    "ear_size": (0.085, 0.110),
    "tail_length": (0.30, 0.48),
    "tail_droop": (90.0, 125.0),
    "hoof_size": (0.044, 0.054),
}

# Hard limits checked by QuadrupedParams.validate (inclusive).
_ANGLE_LIMITS: dict[str, tuple[float, float]] = {
    "neck_angle": (10.0, 85.0),
    "head_pitch": (0.0, 80.0),
    "tail_droop": (0.0, 150.0),
}


@dataclass
class QuadrupedParams:
    """Proportions of the procedural horse-like quadruped.

    Lengths are in construction units (a horse's torso is about 1 long);
    the final mesh is rescaled so that its bounding box's longest side is 2,
    so only ratios matter. Angles are in degrees.
    """

    body_length: float = 1.0
    """Torso length, chest to buttock, along z."""

    body_girth: float = 0.42
    """Torso depth (diameter of the barrel, top of the back to the belly)."""

    leg_length: float = 0.56
    """Ground to belly: the height of the torso's underside above the hooves' soles."""

    leg_thickness: float = 0.058
    """Radius of the upper leg (forearm / gaskin); the cannon below is about half of it."""

    neck_length: float = 0.48
    """Length of the neck, from its base in the chest to the poll (top of the head)."""

    neck_angle: float = 53.0
    """Elevation of the neck above the horizontal, in degrees (10..85)."""

    head_length: float = 0.37
    """Length of the head from the poll to the muzzle."""

    head_size: float = 0.092
    """Radius of the head at the jowl; the muzzle and the neck top scale with it."""

    head_pitch: float = 45.0
    """How far the head points down below the horizontal, in degrees (0..80)."""

    ear_size: float = 0.095
    """Length of each of the two ears."""

    tail_length: float = 0.40
    """Length of the tail along its curve."""

    tail_droop: float = 108.0
    """Total downward bend of the tail along its length, in degrees (0..150)."""

    hoof_size: float = 0.049
    """Radius of each hoof; its height is about 1.1 times this."""

    resolution: int = 128
    """Grid cells along the longest side of the animal for the implicit surface (40..400)."""

    target_faces: int = 5000
    """Face count after quadric decimation (at least 500)."""

    # ------------------------------------------------------------------ API
    @classmethod
    def sample(cls, seed: int = 0) -> QuadrupedParams:
        """A random plausible variation around a horse: every proportion uniform
        in a sane range (redrawn in the rare case the layout checks of
        :func:`make_quadruped` would refuse it). Deterministic in ``seed``;
        ``resolution`` and ``target_faces`` keep their defaults."""
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9E3779B9]))
        for _ in range(1000):  # rejection: the few draws with a too lopsided layout are redrawn
            values = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in _SAMPLE_RANGES.items()}
            params = cls(**values)
            try:
                params.validate()
                _check_layout(params, *_build_parts(params))
            except InputError:
                continue
            return params
        raise AssertionError("QuadrupedParams.sample: no admissible draw")  # pragma: no cover

    def validate(self) -> None:
        """Raise :class:`InputError` (a ValueError) naming the first bad field."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise InputError(f"QuadrupedParams.{f.name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise InputError(f"QuadrupedParams.{f.name} must be finite, got {value!r}")
        for name in _SAMPLE_RANGES:
            value = float(getattr(self, name))
            if name in _ANGLE_LIMITS:
                lo, hi = _ANGLE_LIMITS[name]
                if not lo <= value <= hi:
                    raise InputError(
                        f"QuadrupedParams.{name} must be between {lo:g} and {hi:g} degrees, got {value:g}")
            elif value <= 0:
                raise InputError(f"QuadrupedParams.{name} must be positive, got {value:g}")
        if int(self.resolution) != self.resolution or not 40 <= self.resolution <= 400:
            raise InputError(f"QuadrupedParams.resolution must be an integer in 40..400, got {self.resolution!r}")
        if int(self.target_faces) != self.target_faces or self.target_faces < 500:
            raise InputError(f"QuadrupedParams.target_faces must be an integer >= 500, got {self.target_faces!r}")
        if self.body_girth >= self.body_length:
            raise InputError(
                f"QuadrupedParams.body_girth ({self.body_girth:g}) must be smaller than "
                f"body_length ({self.body_length:g})")
        if self.leg_thickness >= 0.45 * self.body_girth:
            raise InputError(
                f"QuadrupedParams.leg_thickness ({self.leg_thickness:g}) must be below 0.45 * body_girth "
                f"({0.45 * self.body_girth:g}) so that the legs stay apart")
        if self.hoof_size < 0.5 * self.leg_thickness or self.hoof_size > 0.4 * self.body_girth:
            raise InputError(
                f"QuadrupedParams.hoof_size ({self.hoof_size:g}) must be between 0.5 * leg_thickness "
                f"({0.5 * self.leg_thickness:g}) and 0.4 * body_girth ({0.4 * self.body_girth:g})")
        if self.hoof_size * 1.1 >= 0.5 * self.leg_length:
            raise InputError(
                f"QuadrupedParams.hoof_size ({self.hoof_size:g}) is too large for leg_length "
                f"({self.leg_length:g})")

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------- SDF bits
def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (quadratic), blending over a band of width k."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (0.25 * k)


class _Grid:
    """Sample points as three broadcastable coordinate arrays."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, step: float):
        self.step = step
        self.axes = [np.arange(lo[i], hi[i] + 0.5 * step, step) for i in range(3)]
        self.shape = tuple(len(a) for a in self.axes)
        self.origin = np.array([a[0] for a in self.axes])
        self._set(self.axes)

    def _set(self, axes) -> None:
        self.x = axes[0][:, None, None]
        self.y = axes[1][None, :, None]
        self.z = axes[2][None, None, :]

    def window(self, lo: np.ndarray, hi: np.ndarray) -> tuple[tuple[slice, ...], _Grid]:
        """Index slices of the points inside [lo, hi] and a grid over just those."""
        sl = []
        for i in range(3):
            a = int(np.searchsorted(self.axes[i], lo[i], side="left"))
            b = int(np.searchsorted(self.axes[i], hi[i], side="right"))
            sl.append(slice(a, max(a, b)))
        sub = object.__new__(_Grid)
        sub.step = self.step
        sub.axes = [self.axes[i][sl[i]] for i in range(3)]
        sub.shape = tuple(len(a) for a in sub.axes)
        sub.origin = None
        sub._set(sub.axes)
        return tuple(sl), sub


def _round_cone(g: _Grid, a, b, r1: float, r2: float) -> np.ndarray:
    """Exact SDF of the convex hull of two spheres (a, r1) and (b, r2) (iq)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    px, py, pz = g.x - a[0], g.y - a[1], g.z - a[2]
    y = px * ba[0] + py * ba[1] + pz * ba[2]
    z = y - l2
    qx, qy, qz = px * l2 - ba[0] * y, py * l2 - ba[1] * y, pz * l2 - ba[2] * y
    x2 = qx * qx + qy * qy + qz * qz
    y2 = y * y * l2
    z2 = z * z * l2
    k = math.copysign(1.0, rr) * rr * rr * x2
    d_mid = (np.sqrt(np.maximum(x2 * a2 * il2, 0.0)) + y * rr) * il2 - r1
    d_end_b = np.sqrt(x2 + z2) * il2 - r2
    d_end_a = np.sqrt(x2 + y2) * il2 - r1
    return np.where(np.sign(z) * a2 * z2 > k, d_end_b, np.where(np.sign(y) * a2 * y2 < k, d_end_a, d_mid))


def _ellipsoid(g: _Grid, c, r) -> np.ndarray:
    """Approximate (bound-like) SDF of an axis-aligned ellipsoid (iq)."""
    px, py, pz = g.x - c[0], g.y - c[1], g.z - c[2]
    k0 = np.sqrt((px / r[0]) ** 2 + (py / r[1]) ** 2 + (pz / r[2]) ** 2)
    k1 = np.sqrt((px / r[0] ** 2) ** 2 + (py / r[1] ** 2) ** 2 + (pz / r[2] ** 2) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _hoof(g: _Grid, cx: float, cz: float, radius: float, height: float, rounding: float) -> np.ndarray:
    """Vertical rounded cylinder standing on y = 0 (flat sole)."""
    dr = np.sqrt((g.x - cx) ** 2 + (g.z - cz) ** 2) - (radius - rounding)
    dy = np.abs(g.y - 0.5 * height) - (0.5 * height - rounding)
    inside = np.minimum(np.maximum(dr, dy), 0.0)
    outside = np.sqrt(np.maximum(dr, 0.0) ** 2 + np.maximum(dy, 0.0) ** 2)
    return inside + outside - rounding


@dataclass
class _Part:
    kind: str  # "cone" | "ellipsoid" | "hoof"
    args: tuple
    blend: float  # smooth-min k when joined to what came before
    lo: np.ndarray  # axis-aligned bounds of the part
    hi: np.ndarray


def _cone(a, b, r1, r2, blend) -> _Part:
    a, b = np.asarray(a, float), np.asarray(b, float)
    r = max(r1, r2)
    return _Part("cone", (a, b, r1, r2), blend, np.minimum(a, b) - r, np.maximum(a, b) + r)


def _ell(c, r, blend) -> _Part:
    c, r = np.asarray(c, float), np.asarray(r, float)
    return _Part("ellipsoid", (c, r), blend, c - r, c + r)


def _hoof_part(cx, cz, radius, height, rounding, blend) -> _Part:
    return _Part("hoof", (cx, cz, radius, height, rounding), blend,
                 np.array([cx - radius, 0.0, cz - radius]), np.array([cx + radius, height, cz + radius]))


def _dir(elevation_deg: float, forward: float = 1.0) -> np.ndarray:
    """Unit vector in the yz-plane, `elevation_deg` above the horizontal,
    pointing to +z (forward=1) or -z (forward=-1)."""
    t = math.radians(elevation_deg)
    return np.array([0.0, math.sin(t), forward * math.cos(t)])


def _build_parts(p: QuadrupedParams) -> tuple[list[_Part], dict]:
    """The primitives of the animal and a few landmarks (hoof centres, nose, tail tip)."""
    parts: list[_Part] = []
    L, r = p.body_length, 0.5 * p.body_girth
    yb = p.leg_length + r  # torso axis height
    half = 0.5 * L - r  # half-length of the torso capsule's segment
    width = 0.82  # torso x radius relative to r (horses are narrower than deep)

    # Torso: barrel, chest and rump as ellipsoids smoothly joined.
    parts.append(_ell((0.0, yb, 0.0), (width * r, r, 0.5 * L), 0.0))
    parts.append(_ell((0.0, yb + 0.05 * r, half), (width * r * 0.95, r * 0.98, r * 1.05), 0.10))
    parts.append(_ell((0.0, yb + 0.08 * r, -half), (width * r * 1.02, r * 1.0, r * 1.05), 0.10))

    # Neck: from inside the chest up and forward to the poll.
    neck_base = np.array([0.0, yb + 0.3 * r, half + 0.3 * r])
    poll = neck_base + p.neck_length * _dir(p.neck_angle)
    parts.append(_cone(neck_base, poll, 0.62 * r, 0.8 * p.head_size, 0.10))

    # Head: poll -> muzzle, pointing forward and down; jowl and muzzle.
    first_head = len(parts)
    head_dir = _dir(-p.head_pitch)
    muzzle = poll + p.head_length * head_dir
    parts.append(_cone(poll, muzzle, p.head_size, 0.62 * p.head_size, 0.06))
    down = np.array([0.0, -head_dir[2], head_dir[1]])  # head's "down" (perpendicular, towards the jaw)
    down = -down if down[1] > 0 else down
    jowl = poll + 0.25 * p.head_length * head_dir + 0.35 * p.head_size * down
    parts.append(_ell(jowl, (0.85 * p.head_size, 0.9 * p.head_size, 0.9 * p.head_size), 0.05))
    muzzle_r = 0.68 * p.head_size
    parts.append(_ell(muzzle, (0.9 * muzzle_r, muzzle_r, muzzle_r), 0.04))
    nose = muzzle + muzzle_r * head_dir
    head_parts = list(range(first_head, len(parts)))

    # Ears: two small cones on top of the poll, up and slightly back.
    up = -down
    ear_r = max(0.28 * p.ear_size, 0.018)
    for side in (-1.0, 1.0):
        base = poll + np.array([side * 0.55 * p.head_size, 0.0, 0.0]) + 0.45 * p.head_size * up \
            - 0.2 * p.head_size * head_dir
        tip_dir = 0.9 * np.array([0.0, 1.0, 0.0]) - 0.35 * np.array([0.0, 0.0, 1.0]) \
            + np.array([side * 0.25, 0.0, 0.0])
        tip_dir /= np.linalg.norm(tip_dir)
        parts.append(_cone(base, base + p.ear_size * tip_dir, ear_r, 0.35 * ear_r, 0.02))

    # Legs with hooves. Front legs at z > 0, hind legs at z < 0; x > 0 is the left side.
    t = p.leg_thickness
    cannon = 0.55 * t
    hoof_h = 1.1 * p.hoof_size
    x_top = max(width * r - 0.8 * t, t + 0.02)  # legs start inside the torso's flank ...
    x_foot = max(0.78 * r + 0.2 * t, x_top)  # ... and stand slightly wider apart
    sole_rounding = 0.4 * p.hoof_size
    zf, zh = half + 0.35 * r, -half - 0.05 * r
    hooves = []
    for side in (-1.0, 1.0):
        xt, xf = side * x_top, side * x_foot
        xk = xt + 0.8 * (xf - xt)  # knee / hock
        # Front: shoulder -> knee -> fetlock (nearly straight).
        shoulder = (xt, yb, zf - 0.1 * r)
        knee = (xk, 0.45 * p.leg_length + hoof_h, zf + 0.02)
        fetlock = (xf, hoof_h + 0.2 * p.hoof_size, zf)
        parts.append(_cone(shoulder, knee, 1.15 * t, 0.7 * t, 0.08))
        parts.append(_cone(knee, fetlock, 0.7 * t, cannon, 0.03))
        parts.append(_hoof_part(xf, zf + 0.1 * p.hoof_size, p.hoof_size, hoof_h, sole_rounding, 0.02))
        hooves.append(("front", side, np.array([xf, 0.0, zf + 0.1 * p.hoof_size])))
        # Hind: hip -> hock (back) -> fetlock (forward again).
        hip = (xt, yb + 0.2 * r, zh - 0.05 * r)
        hock = (xk, 0.42 * p.leg_length + hoof_h, zh - 0.12 * p.leg_length)
        fetlock = (xf, hoof_h + 0.2 * p.hoof_size, zh)
        parts.append(_cone(hip, hock, 1.45 * t, 0.65 * t, 0.09))
        parts.append(_cone(hock, fetlock, 0.65 * t, cannon, 0.03))
        parts.append(_hoof_part(xf, zh + 0.1 * p.hoof_size, p.hoof_size, hoof_h, sole_rounding, 0.02))
        hooves.append(("hind", side, np.array([xf, 0.0, zh + 0.1 * p.hoof_size])))

    # Tail: a chain of round cones from the top of the rump, bending down.
    n_seg = 6
    root = np.array([0.0, yb + 0.62 * r, -0.5 * L + 0.3 * r])
    rad = [0.05 * (p.body_girth / 0.42), 0.034]
    point = root
    seg = p.tail_length / n_seg
    for i in range(n_seg):
        elev = 15.0 - p.tail_droop * (i + 0.5) / n_seg
        nxt = point + seg * _dir(elev, forward=-1.0)
        ra = rad[0] + (rad[1] - rad[0]) * i / n_seg
        rb = rad[0] + (rad[1] - rad[0]) * (i + 1) / n_seg
        parts.append(_cone(point, nxt, ra, rb, 0.04 if i == 0 else 0.01))
        point = nxt
    tail_tip = point

    marks = {"hooves": hooves, "head_parts": head_parts, "nose": nose, "tail_tip": tail_tip, "tail_radius": rad[1],
             "hoof_height": hoof_h, "sole_radius": p.hoof_size - sole_rounding, "torso_bottom": p.leg_length}
    return parts, marks


def _check_layout(p: QuadrupedParams, parts: list[_Part], marks: dict) -> None:
    """Refuse proportions that would break the SPEC's layout assumptions:
    hooves lowest and one per xz-quadrant, head and tail clear of the ground."""
    lo = np.min([q.lo for q in parts], axis=0)
    hi = np.max([q.hi for q in parts], axis=0)
    centre = 0.5 * (lo + hi)
    for kind, side, c in marks["hooves"]:
        margin = abs(c[2] - centre[2]) - p.hoof_size
        if margin < 0.04 * (hi[2] - lo[2]):
            raise InputError(
                f"QuadrupedParams give a {kind} hoof too close to the middle of the body along z "
                f"(margin {margin:.3f}); shorten the neck/head or the tail, or lengthen the body")
    ground_clearance = 0.25 * p.leg_length
    low_tail = marks["tail_tip"][1] - marks["tail_radius"]
    if low_tail < ground_clearance:
        raise InputError(
            f"QuadrupedParams give a tail that hangs down to y={low_tail:.3f}, too near the ground "
            f"(needs >= {ground_clearance:.3f}); reduce tail_length or tail_droop")
    head_low = min(parts[i].lo[1] for i in marks["head_parts"])
    if head_low < ground_clearance:
        raise InputError(
            f"QuadrupedParams put the head as low as y={head_low:.3f}, too near the ground "
            f"(needs >= {ground_clearance:.3f}); raise neck_angle, lower head_pitch or shorten the head")
    body_front = 0.5 * p.body_length
    if marks["nose"][2] < body_front + 0.05:
        raise InputError(
            f"QuadrupedParams put the nose (z={marks['nose'][2]:.3f}) barely ahead of the chest "
            f"(z={body_front:.3f}); lower neck_angle or lengthen the head")
    # The soles' flat parts, after scaling to the SPEC frame, must stay clearly apart
    # left to right, so that each quadrant's lowest vertex is on its own hoof.
    scale = 2.0 / float((hi - lo).max())
    xs = [c[0] for _, _, c in marks["hooves"]]
    gap = scale * (min(abs(x) for x in xs) - marks["sole_radius"]) * 2.0
    if gap < 0.22:
        raise InputError(
            f"QuadrupedParams put the left and right hooves too close together ({gap:.3f} apart after "
            f"normalisation, needs >= 0.22); increase body_girth or reduce leg_thickness")


def _part_sdf(q: _Part, g: _Grid) -> np.ndarray:
    if q.kind == "cone":
        return _round_cone(g, *q.args)
    if q.kind == "ellipsoid":
        return _ellipsoid(g, *q.args)
    return _hoof(g, *q.args)


def _evaluate(parts: list[_Part], g: _Grid) -> np.ndarray:
    """Smooth union of the parts on the grid.

    Each part after the first is evaluated only in its bounding box grown by a
    margin m = 1.5 * blend + 4 voxels. Outside it the part's distance is >= m,
    so leaving it out changes the union only where the union is already
    > m - 1.25 * blend > 0: far from the surface, never its sign.
    """
    d = np.array(np.broadcast_to(_part_sdf(parts[0], g), g.shape), dtype=np.float64)
    for q in parts[1:]:
        m = 1.5 * q.blend + 4.0 * g.step
        sl, sub = g.window(q.lo - m, q.hi + m)
        if 0 in sub.shape:
            continue
        d[sl] = _smin(d[sl], _part_sdf(q, sub), q.blend)
    return d


def _largest_component(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(v)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    ncomp, labels = connected_components(graph, directed=False)
    if ncomp == 1:
        return v, f
    face_label = labels[f[:, 0]]
    keep_label = np.bincount(face_label).argmax()
    f = f[face_label == keep_label]
    used = np.unique(f)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _topology_ok(measures: dict) -> bool:
    """True for pymeshlab topological measures of one closed two-manifold piece."""
    return (measures["boundary_edges"] == 0 and measures["non_two_manifold_edges"] == 0
            and measures["non_two_manifold_vertices"] == 0 and measures["connected_components_number"] == 1)


def _decimate(v: np.ndarray, f: np.ndarray, target: int, smooth_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge collapse to about `target` faces plus a few Taubin steps.

    The result is checked to be one closed two-manifold piece; should a
    collapse ever break that, a slightly larger target is tried before giving up.
    """
    import pymeshlab

    bad: dict = {}
    for attempt_target in (target, int(target * 1.03) + 1, int(target * 1.07) + 1):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
        if len(f) > attempt_target:
            decimate(ms, targetfacenum=int(attempt_target), preservetopology=True, preservenormal=True,
                     optimalplacement=True, qualitythr=0.5, autoclean=True)
        if smooth_steps:
            taubin_smooth(ms, stepsmoothnum=int(smooth_steps))
        measures = ms.get_topological_measures()
        if _topology_ok(measures):
            m = ms.current_mesh()
            return np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)
        bad = {k: measures[k] for k in ("boundary_edges", "non_two_manifold_edges",
                                        "non_two_manifold_vertices", "connected_components_number")}
    raise MeshError(f"decimation broke the surface's topology: {bad}", "procedural:quadruped")


def make_quadruped(seed: int = 0, params: QuadrupedParams | None = None) -> TriMesh:
    """The built-in horse-like animal as a watertight, manifold TriMesh in the
    SPEC frame (y up, head towards +z, bbox centred with longest side 2).

    ``params`` None draws ``QuadrupedParams.sample(seed)``; the seed is the
    only source of randomness, and with explicit ``params`` nothing is random.
    The same seed and params always give identical arrays. Raises
    :class:`InputError` (a ValueError) for invalid params or proportions that
    would break the layout (hooves lowest, one per xz-quadrant).
    """
    from skimage.measure import marching_cubes

    explicit = params
    if params is None:
        params = QuadrupedParams.sample(seed)
    params.validate()
    parts, marks = _build_parts(params)
    _check_layout(params, parts, marks)

    lo = np.min([q.lo for q in parts], axis=0)
    hi = np.max([q.hi for q in parts], axis=0)
    step = float((hi - lo).max()) / int(params.resolution)
    pad = 3 * step
    lo[1] = 0.0  # nothing is below the soles
    grid = _Grid(lo - pad, hi + pad, step)
    sdf = _evaluate(parts, grid)
    sdf[sdf == 0.0] = 1e-9 * step  # no vertex exactly on a grid point: no zero-length edges
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(step, step, step),
                                        method="lewiner", allow_degenerate=False)
    verts = verts.astype(np.float64) + grid.origin
    faces = faces.astype(np.int64)
    verts, faces = _largest_component(verts, faces)
    if _signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()

    verts, faces = _decimate(verts, faces, int(params.target_faces), smooth_steps=3)
    if _signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    name = f"procedural:quadruped(seed={int(seed)})" if explicit is None else "procedural:quadruped(params)"
    mesh = TriMesh(verts, faces, name=name)
    mesh, _ = normalise(mesh)
    return mesh
