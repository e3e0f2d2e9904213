"""The fit's discrete moves: the gait library's motions as starts, the left/right leg exchange,
the grid search of bone groups, the tail pivot's search and the propagation of parts between
frames. Each scores its candidate poses of the whole clip by the image loss (`frame_costs`) and
keeps what lowers it, where gradient descent could not get: a leg pair exchanged, or a part
that casts no silhouette edge near its target, gets no gradient towards the right pose."""

from __future__ import annotations

import math

import numpy as np
import torch

from ponymitsuba.rig.skeleton import (
    BACK_LEFT,
    BACK_RIGHT,
    BACK_ROOT,
    FRONT_LEFT,
    FRONT_RIGHT,
    LEG_BONES,
    LEG_NAMES,
    LOINS,
    NUM_SPINE_BONES,
    TAIL_BASE,
    TAIL_TIP,
    foot_bone,
    leg_bones,
    mid_bone,
    top_bone,
)
from ponymitsuba.rig.tail import HANGING_TAIL_DROP, is_hanging_tail
from ponymitsuba.train.fit.context import FitContext, Targets
from ponymitsuba.train.fit.model import ClipModel, depth_flipped_root
from ponymitsuba.train.fit.objective import frame_costs, score

# --------------------------------------------------------------------------- leg exchange

LEG_PAIRS = {"front": (FRONT_LEFT, FRONT_RIGHT), "back": (BACK_LEFT, BACK_RIGHT)}
"""The left and right leg (indices into `LEG_NAMES`) of each pair that `mirrored_legs` exchanges."""


def pair_bones(pair: str) -> list[int]:
    """The six bones (indices) of the left and right leg of `LEG_PAIRS[pair]`."""
    return [bone for leg in LEG_PAIRS[pair] for bone in leg_bones(leg)]


LEG_SWAPS: tuple[tuple[str, ...], ...] = ((), ("front",), ("back",), ("front", "back"))
"""The exchanges `swap_legs_where_better` tries per frame (the first: none)."""


MIRROR_SIGN = torch.tensor([1.0, -1.0, -1.0])
"""A bone's (flexion, side, twist) mirrored through the animal's left-right plane (`mirrored_legs`)."""


def mirrored_legs(raw: torch.Tensor, pairs: tuple[str, ...]) -> torch.Tensor:
    """Raw articulation [..., 20, 3] with the left and right legs of `pairs` exchanged and mirrored.

    Mirroring a bone through the animal's left-right plane (x -> -x) maps its local rotation R
    to D R D, D = diag(-1, 1, 1), for the public code's bone frames (right = world x made
    orthogonal, forward along the bone): flexion (x) is kept, side (y) and twist (z) change sign.
    The constraint map is odd, so the raw values mirror the same way.
    """
    out = raw.clone()
    sign = MIRROR_SIGN.to(raw.dtype)
    for name in pairs:
        a, b = (foot_bone(leg) for leg in LEG_PAIRS[name])
        out[..., a : a + 3, :] = raw[..., b : b + 3, :] * sign
        out[..., b : b + 3, :] = raw[..., a : a + 3, :] * sign
    return out


def mirrored_pose(raw: torch.Tensor) -> torch.Tensor:
    """Raw articulation [..., 20, 3] of the whole animal mirrored through its left-right plane: every
    leg pair exchanged (`mirrored_legs`), every spine bone's side and twist negated."""
    out = mirrored_legs(raw, tuple(LEG_PAIRS))
    out[..., :NUM_SPINE_BONES, :] = raw[..., :NUM_SPINE_BONES, :] * MIRROR_SIGN.to(raw.dtype)
    return out


@torch.no_grad()
def make_depth_twin(ctx: FitContext, model: ClipModel, twin: ClipModel) -> None:
    """Pose `twin` (a copy of `model`) as `model` mirrored through the plane facing the camera: the
    root as the heading stage's twin (`depth_flipped_root`), the articulation mirrored
    (`mirrored_pose`), each frame's translation moved so that the posed centroids coincide. For a
    left-right symmetric animal under an orthographic camera this is the same silhouette with the
    other side shown and the legs' sides exchanged; the light is kept, so a depth-symmetric limb
    (a tube) is lit alike on its visible side in both."""
    twin.root_rotation.copy_(depth_flipped_root(model.root_rotation, ctx.world_to_camera))
    twin.articulation.copy_(mirrored_pose(model.articulation.detach()))
    if model.tail_bend_raw is not None:  # the strand's bend: its flexion kept, its side the other way
        twin.tail_bend_raw.copy_(model.tail_bend_raw * torch.tensor([1.0, -1.0]))
    twin.root_translation.add_(model.vertices(ctx.rest).mean(1) - twin.vertices(ctx.rest).mean(1))


@torch.no_grad()
def keep_depth_side(ctx: FitContext, model: ClipModel, twin: ClipModel, seed: int) -> dict:
    """Score `model` and its depth twin `twin` (`make_depth_twin`, both settled) by one render with
    `seed` (`objective.score`); where the twin's loss is lower, `model` takes the twin's state.
    Returns the log entry: both losses and whether the twin was adopted."""
    own_loss, twin_loss = score(ctx, model, seed), score(ctx, twin, seed)
    adopted = twin_loss < own_loss
    if adopted:
        model.load_state_dict(twin.state_dict())
    return {"loss": own_loss, "twin_loss": twin_loss, "adopted": adopted}


@torch.no_grad()
def swap_legs_where_better(ctx: FitContext, model: ClipModel, targets: Targets, seed: int) -> list[int]:
    """Per frame, try the four left/right exchanges of the front and back legs; keep the best.

    A leg pair exchanged this way casts nearly the same silhouette, so gradient descent never
    crosses from one to the other; the RGB term and perspective tell them apart. Returns the
    chosen exchange per frame (an index into `LEG_SWAPS`); with `leg_swap_smoothness` the choice
    is made over the clip, so that the legs' angles change little between frames."""
    raw = model.articulation.detach()
    variants = torch.stack([mirrored_legs(raw, swap) for swap in LEG_SWAPS])  # [S, T, 20, 3]
    frames = raw.shape[0]
    costs = frame_costs(ctx, model, targets, seed, variants, chunk=len(LEG_SWAPS))  # [S, T]
    leg_angles = model.to_angles(variants)[:, :, list(LEG_BONES)].flatten(2)  # [S, T, 12 * 3]
    choice = smooth_choice(costs, leg_angles, ctx.cfg.leg_swap_smoothness)  # [T]
    model.articulation.copy_(variants[choice, torch.arange(frames)])
    return choice.tolist()


_SIDE_SPP = 16  # the sides differ by a few edge pixels: a smooth image, not a quick ranking


def shading_costs(ctx: FitContext, model: ClipModel, targets: Targets, seed: int) -> torch.Tensor:
    """[T] per frame, how far the model's shaded render is from the frame's colours: `losses.image_loss`
    of kind `FitConfig.leg_side_kind` (linear colours) on the solid overlap of render and target; kind
    "cost": the frame's whole search cost (`frame_costs`)."""
    from ponymitsuba.losses import ImageLossSettings
    from ponymitsuba.train.fit.objective import colour_distance, render_clip

    if ctx.cfg.leg_side_kind == "cost":
        return frame_costs(ctx, model, targets, seed, model.articulation.detach()[None], spp=_SIDE_SPP)[0]
    image = render_clip(ctx, model, model.vertices(ctx.rest), targets.resolution, True, seed, spp=_SIDE_SPP)  # [T, R, R, 4]
    settings = ImageLossSettings(kind=ctx.cfg.leg_side_kind, space="linear", region="mask", normalise="region")
    return colour_distance(image, targets, settings)


@torch.no_grad()
def choose_leg_sides(ctx: FitContext, model: ClipModel, targets: Targets, seed: int, exchanged: dict[str, ClipModel]) -> dict[str, dict]:
    """Per leg pair, the side of each frame: `model`'s own (0) or that of `exchanged[pair]` (1), the
    model with the pair's legs exchanged and then fitted as long as `model` since (`leg_side_steps`).
    Chosen over the clip by the frames' shading distances (`shading_costs`) plus
    `leg_side_switch_cost` per change of side (`smooth_choice`); the chosen frames take the
    exchanged model's angles of the pair's six bones, unless their shading gain is within the
    render's noise: it must exceed `leg_side_significance` times the spread of the distance between
    two renders of the same pose (another seed), over as many frames. Returns per pair the choice
    per frame ("choice", all 0 when refused), the shading distances it was made by ("own",
    "exchanged"), the chosen frames' gain and what it had to exceed ("gain", "needed")."""
    from ponymitsuba.seeds import derive_seed

    own = shading_costs(ctx, model, targets, seed)  # [T], before any pair is taken: each copy differs from it by its own pair alone
    spread = (shading_costs(ctx, model, targets, derive_seed(seed, "leg_side_noise")) - own).square().mean()  # [] per frame
    frames = own.shape[0]
    sides = torch.eye(2, dtype=own.dtype)[:, None].expand(2, frames, 2)  # a change of side: squared distance 2
    chosen = {}
    for pair, other in exchanged.items():
        costs = torch.stack([own, shading_costs(ctx, other, targets, seed)])  # [2, T]
        choice = smooth_choice(costs, sides, ctx.cfg.leg_side_switch_cost / 2.0)  # [T]
        taken = choice.bool()
        gain = float((costs[0] - costs[1])[taken].sum())
        needed = ctx.cfg.leg_side_significance * math.sqrt(int(taken.sum()) * float(spread))
        if gain <= needed:  # (nothing taken: gain 0, needed 0)
            choice = torch.zeros_like(choice)
        bones = pair_bones(pair)
        frames_taken = choice.nonzero().flatten()
        for bone in bones:
            model.articulation[frames_taken, bone] = other.articulation[frames_taken, bone]
        chosen[pair] = {"choice": choice.tolist(), "own": costs[0].tolist(), "exchanged": costs[1].tolist(), "gain": gain, "needed": needed}
    return chosen


# --------------------------------------------------------------------------- grid search of bone groups

# Grid searches over the angles (degrees) of bone groups that gradient descent
# cannot move into place: a part of the silhouette hidden inside the rest of the animal (a
# tail hanging in front of the hind legs) or a limb far from the part of the mask it should
# cover casts no silhouette edge near its target, so the mask losses give it no gradient.
# Each group is searched on a grid with every other bone held fixed; a group lists
# (bone, axis, angles): axis 0 flexion, 1 side (see `constrain_articulation`).
_TAIL_FLEX = (-50.0, -30.0, -10.0, 10.0, 30.0, 50.0)
_TAIL_TIP_FLEX = (-85.0, -60.0, -35.0, -10.0, 10.0, 35.0, 60.0, 85.0)  # clipped to the fit's range; widened by `tail_tip_grid`
_TAIL_SIDE = (-40.0, -15.0, 15.0, 40.0)
_HIP_GRID = (-50.0, -35.0, -20.0, -5.0, 10.0, 25.0, 40.0)
_KNEE_GRID = (-50.0, -25.0, 0.0, 25.0, 50.0)
_FOOT_GRID = (-25.0, 0.0, 25.0, 50.0, 75.0)  # the lowest joint bends one way (hoof tucked back) far more than the other
_LEG_SEARCH_ORDER = (FRONT_LEFT, FRONT_RIGHT, BACK_LEFT, BACK_RIGHT)
LEG_GRIDS: dict[str, tuple[tuple[str, tuple[tuple[int, int, tuple[float, ...]], ...]], ...]] = {
    "top_mid": tuple((LEG_NAMES[leg], ((top_bone(leg), 0, _HIP_GRID), (mid_bone(leg), 0, _KNEE_GRID))) for leg in _LEG_SEARCH_ORDER),
    "mid_foot": tuple((LEG_NAMES[leg], ((mid_bone(leg), 0, _HIP_GRID), (foot_bone(leg), 0, _FOOT_GRID))) for leg in _LEG_SEARCH_ORDER),
}
LEG_GRIDS["both"] = LEG_GRIDS["top_mid"] + tuple((f"{name}_lower", entries) for name, entries in LEG_GRIDS["mid_foot"])
"""Each leg's grid group (`FitConfig.leg_grid`), 7 x 5 poses a frame: the flexion of its top and middle
bones, or of its middle and foot bones ("both": the first for every leg, then the second, named
`<leg>_lower`). The heuristic skeleton splits the line from the spine to
the foot in three, so a foreleg's top bone runs inside the chest from the withers: turning it
swings the shoulder's flesh with the leg, and the visible leg bends at the other two (the 3D fit
of the real gallop: top bones -13..8 degrees, middle -46..27, foot -22..77)."""
_TAIL_GROUPS = (("tail", ((TAIL_BASE, 0, _TAIL_FLEX), (TAIL_BASE, 1, (0.0,) + _TAIL_SIDE), (TAIL_TIP, 0, _TAIL_TIP_FLEX))),)
_SPLIT_TAIL_GROUPS = (
    ("tail", ((TAIL_BASE, 0, _TAIL_FLEX), (TAIL_TIP, 0, _TAIL_TIP_FLEX))),
    ("tail_side", ((TAIL_BASE, 1, (0.0,) + _TAIL_SIDE),)),
)
BONE_SEARCH_GROUPS: tuple[tuple[str, tuple[tuple[int, int, tuple[float, ...]], ...]], ...] = _TAIL_GROUPS + LEG_GRIDS["top_mid"]
"""The groups of `search_bones` (`FitConfig.split_tail_search` off): the tail's three angles on one
grid (6 x 5 x 8 = 240 poses a frame), then each leg's hip and knee (7 x 5)."""
SPLIT_TAIL_BONE_SEARCH_GROUPS: tuple[tuple[str, tuple[tuple[int, int, tuple[float, ...]], ...]], ...] = _SPLIT_TAIL_GROUPS + LEG_GRIDS["top_mid"]
"""The groups with `FitConfig.split_tail_search`: the tail's two flexions (6 x 8), then its side
angle (5) given them: 53 poses a frame instead of 240 (the tail is 1 of the 20 landmarks and was
a quarter of the fit's time)."""


def tail_tip_grid(range_deg: float) -> tuple[float, ...]:
    """The tail bone's flexion grid (degrees) for a flexion range of `range_deg`: `_TAIL_TIP_FLEX`, and past
    85 degrees steps of 25 up to 5 short of the range."""
    wider = tuple(float(a) for a in np.arange(110.0, range_deg - 5.0 + 1e-6, 25.0))
    return tuple(-a for a in reversed(wider)) + _TAIL_TIP_FLEX + wider


def _with_tail_tip_grid(groups, grid: tuple[float, ...]):
    return tuple((name, tuple((bone, axis, grid if (bone, axis) == (TAIL_TIP, 0) else angles) for bone, axis, angles in entries)) for name, entries in groups)


def bone_search_groups(split_tail: bool, tail_range_deg: float = 90.0, leg_grid: str = "top_mid"):
    """`SPLIT_TAIL_BONE_SEARCH_GROUPS` or `BONE_SEARCH_GROUPS`, the tail bone's flexion on `tail_tip_grid(tail_range_deg)`,
    the legs' groups `LEG_GRIDS[leg_grid]`."""
    groups = (_SPLIT_TAIL_GROUPS if split_tail else _TAIL_GROUPS) + LEG_GRIDS[leg_grid]
    return _with_tail_tip_grid(groups, tail_tip_grid(tail_range_deg))


_SEARCH_SPP = 1  # ranking candidates needs no smooth image


def grid_candidates(model: ClipModel, entries) -> tuple[torch.Tensor, torch.Tensor]:
    """The current raw articulation followed by every grid combination of `entries` ((bone, axis,
    angles in degrees), ...) set in every frame: raw [1 + C, T, 20, 3] and the combinations [C, G] (degrees)."""
    current = model.articulation.detach()
    angles = model.to_angles(current)  # [T, 20, 3]
    combos = torch.cartesian_prod(*[torch.tensor(grid) for _, _, grid in entries]).reshape(-1, len(entries))
    variants = angles.expand(len(combos), *angles.shape).clone()  # [C, T, 20, 3]
    for k, (bone, axis, _) in enumerate(entries):
        variants[:, :, bone, axis] = torch.deg2rad(combos[:, k])[:, None]
    return torch.cat([current[None], model.to_raw(variants)]), combos


def smooth_choice(costs: torch.Tensor, values: torch.Tensor, weight: float) -> torch.Tensor:
    """Candidate per frame [T] minimising sum_t costs[c_t, t] + weight sum_t |values[c_t+1, t+1] -
    values[c_t, t]|^2 (costs [C, T], values [C, T, G]), by dynamic programming over the clip;
    weight 0 picks each frame's cheapest candidate."""
    if weight <= 0 or costs.shape[1] < 2:
        return costs.argmin(0)
    frames = costs.shape[1]
    total = costs[:, 0].double()  # [C] best cost of a path ending in each candidate
    back = []
    for t in range(1, frames):
        jump = torch.cdist(values[:, t - 1].double(), values[:, t].double()) ** 2  # [C prev, C next]
        best, arg = (total[:, None] + weight * jump).min(0)
        back.append(arg)
        total = best + costs[:, t].double()
    choice = [int(total.argmin())]
    for arg in reversed(back):
        choice.append(int(arg[choice[-1]]))
    return torch.tensor(choice[::-1])


def _choose_per_frame(ctx: FitContext, model: ClipModel, candidates: torch.Tensor, costs: torch.Tensor, values: torch.Tensor) -> int:
    """Set the articulation to each frame's candidate of the clip-level choice (`smooth_choice`);
    returns how many frames took another candidate than the first (the current pose)."""
    frames = candidates.shape[1]
    choice = smooth_choice(costs, values, ctx.cfg.search_smoothness)
    model.articulation.copy_(candidates[choice, torch.arange(frames)])
    return int((choice > 0).sum())


@torch.no_grad()
def search_bones(ctx: FitContext, model: ClipModel, targets: Targets, seed: int) -> dict:
    """Per group of `bone_search_groups` (`FitConfig.split_tail_search`) in turn, score every grid combination of the group's
    angles in every frame (the current pose competes too) and choose one per frame over the
    clip (`smooth_choice`). Returns, per group, how many frames changed."""
    frames = model.articulation.shape[0]
    changed = {}
    for name, entries in bone_search_groups(ctx.cfg.split_tail_search, model.tail_max_angle_deg, ctx.cfg.leg_grid):
        angles = model.to_angles(model.articulation.detach())  # [T, 20, 3]
        candidates, combos = grid_candidates(model, entries)
        costs = frame_costs(ctx, model, targets, seed, candidates, spp=_SEARCH_SPP)  # [1 + C, T]
        searched = torch.stack([angles[:, bone, axis] for bone, axis, _ in entries], -1)  # [T, G] current, radians
        values = torch.cat([searched[None], torch.deg2rad(combos)[:, None].expand(-1, frames, -1)])  # [1 + C, T, G]
        changed[name] = _choose_per_frame(ctx, model, candidates, costs, values)
    return changed


# --------------------------------------------------------------------------- the tail's pivot

# The heuristic skeleton runs the back half of its spine straight from the body's centre to
# its rear-most point; for a hanging tail that is the tail's tip, so the last bone pivots
# inside the thigh and cannot raise the tail. Candidate places of that pivot (rest units:
# +y up, -z back), each tried with a grid of the last bone's angles.
TAIL_BONE = TAIL_TIP
TAIL_ROOT_OFFSETS = tuple((0.0, dy, dz) for dy in (0.15, 0.3, 0.45) for dz in (0.0, -0.1))


@torch.no_grad()
def search_tail_root(ctx: FitContext, model: ClipModel, targets: Targets, seed: int, hanging_drop: float = HANGING_TAIL_DROP) -> dict:
    """Move the tail bone's rest pivot (a clip-wide change of the rig) to the place, the heuristic
    joint or that joint moved by one of `TAIL_ROOT_OFFSETS`, whose best per-frame tail angles
    (flexion and side; flexion alone with `FitConfig.split_tail_search`: the bone search that
    follows searches the side) give the lowest clip loss, if that beats the current rig as it is (a hanging tail's
    heuristic pivot does not compete: the tail bone's end more than `hanging_drop` below the
    back's middle, see `HANGING_TAIL_DROP`). With a tail strand bound (`FitConfig.tail_strand`) the
    pivot stays at the strand's attachment and only the per-frame flexions (with
    `FitConfig.strand_tail_side`, flexion and side) are searched there.
    Returns the chosen offset from the heuristic joint (None: kept) and the losses."""
    frames = model.articulation.shape[0]
    skeleton = model.instance.skeleton
    joint = int(skeleton.bones[TAIL_BONE][0])
    base = model.rig.base_joints.clone()
    heuristic = skeleton.joints[joint].to(base.dtype)
    hanging = is_hanging_tail(skeleton, hanging_drop)  # the pivot must move (docs/experiments/2026-12-17-fit-package.md)
    current = model.articulation.detach()
    flex = tail_tip_grid(model.tail_max_angle_deg)
    with_side = not ctx.cfg.split_tail_search or (model.tail_strand is not None and ctx.cfg.strand_tail_side)
    grid = ((TAIL_BONE, 0, flex), (TAIL_BONE, 1, (0.0,) + _TAIL_SIDE)) if with_side else ((TAIL_BONE, 0, flex),)
    candidates, _ = grid_candidates(model, grid)  # [1 + C, T, 20, 3]
    if model.tail_strand is not None:
        # The strand's attachment is where the tail leaves the body, measured on the mesh: a pivot
        # elsewhere turns the strand about a point off its root. Only the angles are searched there;
        # the candidates' first row is the current pose, so its cost is the one kept.
        all_costs = frame_costs(ctx, model, targets, seed, candidates, spp=_SEARCH_SPP)  # [1 + C, T]
        kept = float(all_costs[0].sum())
        bend = None if model.tail_bend_raw is None or not ctx.cfg.tail_straight_search else model.tail_bend_raw.detach().clone()
        if bend is not None:
            # A bend curled into the body hides the strand from every pivot angle (near60 seed 1 ended
            # at +-90 degrees, the tail lost): the same grid with the strand straight competes per frame.
            model.tail_bend_raw.zero_()
            all_costs = torch.cat([all_costs, frame_costs(ctx, model, targets, seed, candidates, spp=_SEARCH_SPP)])  # [2 (1 + C), T]
            model.tail_bend_raw.copy_(bend)
        costs, choice = all_costs.min(0)
        best = float(costs.sum())
        moved = best < kept
        straightened = 0
        if moved:
            straight = choice >= len(candidates)
            model.articulation.copy_(candidates[choice % len(candidates), torch.arange(frames)])
            if bend is not None:
                model.tail_bend_raw[straight] = 0.0
            straightened = int(straight.sum())
        return {"offset": None, "loss": best / frames, "kept_loss": kept / frames,
                "hanging_tail": hanging, "strand": True, "angles_moved": moved, "straightened": straightened}
    kept = float(frame_costs(ctx, model, targets, seed, current[None], spp=_SEARCH_SPP).sum())
    at_heuristic = torch.allclose(base[joint], heuristic, atol=1e-6)
    best = (math.inf if hanging and at_heuristic else kept, None, None)
    for offset in ((0.0, 0.0, 0.0),) + TAIL_ROOT_OFFSETS:
        pivot = heuristic + torch.tensor(offset, dtype=base.dtype)
        if torch.allclose(pivot, base[joint], atol=1e-6):
            continue  # the current rig: `kept` already
        model.rig.base_joints.copy_(base)
        model.rig.base_joints[joint] = pivot
        costs, choice = frame_costs(ctx, model, targets, seed, candidates, spp=_SEARCH_SPP).min(0)
        if float(costs.sum()) < best[0]:
            best = (float(costs.sum()), offset, candidates[choice, torch.arange(frames)])
    model.rig.base_joints.copy_(base)
    if best[1] is not None:
        model.rig.base_joints[joint] = heuristic + torch.tensor(best[1], dtype=base.dtype)
        model.articulation.copy_(best[2])
    return {"offset": best[1], "loss": best[0] / frames, "kept_loss": kept / frames, "hanging_tail": hanging}


# --------------------------------------------------------------------------- propagation between frames

PROPAGATED_PARTS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("tail", (TAIL_TIP, TAIL_BASE, LOINS, BACK_ROOT)),
) + tuple((LEG_NAMES[leg], leg_bones(leg)) for leg in range(len(LEG_NAMES)))
"""Parts whose pose `propagate_parts` copies between frames: the tail and the back spine it hangs
from, and each leg's three bones."""
_PROPAGATE_SPP = 4  # few candidates: afford the smoother image (1 sample per pixel biases long silhouettes)


@torch.no_grad()
def propagate_parts(ctx: FitContext, model: ClipModel, targets: Targets, seed: int) -> dict:
    """Per part of `PROPAGATED_PARTS` in turn, score in every frame t the part's raw angles from
    frames t - reach .. t + reach (the current pose among them; every other bone held) and choose
    one per frame over the clip (`smooth_choice`). The grid searches only move chosen angles on a
    grid; this move carries a whole part (twist included) from frames that got it right into the
    few that did not. Returns, per part, how many frames took another frame's angles."""
    frames = model.articulation.shape[0]
    reach = min(ctx.cfg.propagate_reach, frames - 1)
    offsets = [0] + [o for k in range(1, reach + 1) for o in (-k, k)]
    index = torch.arange(frames)
    sources = torch.stack([(index + o).clamp(0, frames - 1) for o in offsets])  # [C, T] frame whose part each candidate takes
    clamped = (sources == index) & (torch.arange(len(offsets)) > 0)[:, None]  # at the clip's ends: copies of the current pose
    changed = {}
    for name, part in PROPAGATED_PARTS:
        bones = list(part)
        current = model.articulation.detach()
        candidates = current.expand(len(offsets), *current.shape).clone()  # [C, T, 20, 3]
        candidates[:, :, bones] = current[sources][:, :, bones]
        costs = frame_costs(ctx, model, targets, seed, candidates, spp=_PROPAGATE_SPP)  # [C, T]
        costs[clamped] = math.inf
        values = model.to_angles(candidates)[:, :, bones].flatten(2)  # [C, T, 3 * bones]
        changed[name] = _choose_per_frame(ctx, model, candidates, costs, values)
    return changed


# --------------------------------------------------------------------------- the gait library

LIBRARY_GAITS = ("walk", "trot", "gallop")
LIBRARY_LEADS = ("right", "left")


def pose_library(skeleton, phases: int = 24) -> torch.Tensor:
    """Euler angles [G, L, phases, 20, 3] of the gait library (G = walk, trot, gallop; L = both
    leads) at `phases` evenly spaced phases of their cycles, posed for `skeleton`'s proportions."""
    from ponymitsuba.data.gaits import GaitParams, generate_motion

    poses = [[[generate_motion(GaitParams(gait=gait, phase=k / phases, lead=lead), 1, skeleton).rotations[0] for k in range(phases)]
              for lead in LIBRARY_LEADS] for gait in LIBRARY_GAITS]
    return torch.stack([torch.stack([torch.stack(p) for p in lead]) for lead in poses]).float()


@torch.no_grad()
def library_motions(ctx: FitContext, model: ClipModel, targets: Targets, seed: int, count: int = 1, chunk: int = 12) -> list[tuple[torch.Tensor, dict]]:
    """The gait library's motions that match the clip best and beat the current articulation, at
    most `count`, best first: (raw articulation [T, 20, 3], what it is). A motion is a gait, a lead,
    a phase at frame 0 and a phase step per frame (the cycle run forwards or backwards at up to
    `FitConfig.library_max_step` cycles a frame, in whole phases of `library_phases`), so the legs
    start in a temporally coherent pose near the right basin (legs far from their pose sit in
    another one). Motions of one gait and lead differ in their phase or its step; a gait whose two
    leads pose alike is offered once, as its right lead."""
    frames = model.articulation.shape[0]
    library = model.to_raw(pose_library(model.instance.skeleton, int(ctx.cfg.library_phases)))  # [G, L, P, 20, 3] raw
    # A gait whose lead changes nothing (the walk, the trot) would offer each of its motions twice: one
    # candidate slot of `FitConfig.library_motions` spent on a copy, and a third of the scoring.
    distinct = [(g, lead) for g in range(library.shape[0]) for lead in range(library.shape[1])
                if not any(torch.equal(library[g, lead], library[g, other]) for other in range(lead))]
    poses = torch.stack([library[g, lead] for g, lead in distinct])  # [D, P, 20, 3]
    flat = poses.reshape(-1, *poses.shape[-2:])
    current = model.articulation.detach()
    candidates = torch.cat([current[None], flat[:, None].expand(-1, *current.shape)])  # [1 + poses, T, 20, 3]
    costs = frame_costs(ctx, model, targets, seed, candidates, chunk=chunk)  # per pose: [T] image loss
    keep_cost, pose_costs = float(costs[0].sum()), costs[1:].reshape(*poses.shape[:2], frames)  # [D, P, T]
    phases = poses.shape[1]
    t = torch.arange(frames)
    fastest = int(math.floor(float(ctx.cfg.library_max_step) * phases + 1e-9))  # whole phases a frame
    phase_steps, phase0s = torch.arange(-fastest, fastest + 1), torch.arange(phases)
    index = (phase0s[None, :, None] + phase_steps[:, None, None] * t) % phases  # [S, P, T]: each motion's phase per frame
    totals = pose_costs[:, index, t].sum(-1)  # [D, S, P]
    motions = []
    for ranked in torch.argsort(totals.flatten())[: max(1, count)].tolist():
        d, s, phase0 = np.unravel_index(ranked, totals.shape)
        value = float(totals[d, s, phase0])
        if value >= keep_cost:
            break
        g, lead = distinct[d]
        info = {"adopted": True, "gait": LIBRARY_GAITS[g], "lead": LIBRARY_LEADS[lead], "phase0": int(phase0) / phases,
                "phase_step": int(phase_steps[s]) / phases, "loss": value / frames, "rest_loss": keep_cost / frames}
        motions.append((poses[d, index[s, phase0]], info))
    return motions
