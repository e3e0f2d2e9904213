"""`ponymitsuba fit`: test-time optimisation of one clip through the Mitsuba losses.

Per frame it optimises the root pose and the bone rotations (through the
SPEC constraint map); per clip the light (direction, ambient, diffuse), the
albedo, the rig refinement (joint offsets, skinning temperature) and, for
the built-in animal, its proportions (a scale per body axis). Losses (SPEC
section 5): mask L2, the two-sided inverse distance transform, RGB L1 on the
intersection of the eroded masks (Mitsuba's Lambertian shading), temporal
smoothness of the root pose and of the articulation velocities, and the
articulation / rig regularisers. It works in crop space: every crop is seen
by the SPEC camera (fov 25, distance 10) as in the public code, and the crop
box maps the result back to the full frame.

Schedule, and why:
1. headings: `hypotheses` initial yaws (the public code uses 4 quadrants),
   each fitted briefly (root pose only, mask losses, coarse resolution);
2. candidates: the `candidates` best headings and each one's depth-flipped
   twin (the pose mirrored through the plane facing the camera: for a
   left-right symmetric animal it casts the same orthographic silhouette,
   with the legs' sides swapped, so the masks alone can barely tell them
   apart), each started from its `library_motions` best-matching gait library
   motions. Each gets a short articulated fit with shading (perspective,
   occlusion order and shading separate the twins);
3. the `coarse_candidates` lowest-loss candidates' coarse fits (with the discrete moves
   halfway and at the end: tail pivot, bone grid search, leg exchange, propagation of parts
   between frames), then each one's fine fit at full resolution and a lower learning rate
   (`fine_lr`); the lowest loss after it is written (`finish_finalists`; off: only the lowest
   loss after the coarse stage is finished). The start decides the basin, and the loss after
   the fine fit tells good basins from bad ones best, so several starts go this far;
4. optionally, a last bone search from the fine fit's settled pose and a polish (`polish_steps`).

`restarts` runs the whole schedule that many times with other seeds and
writes the run whose final image loss (one shared scoring render) is lowest.

Writes under --out: poses.json (per frame: root pose, bone rotations, and a
3x4 `projection` from the posed mesh's homogeneous coordinates to
full-frame pixels, u right, v down), meshes/<frame:07d>.ply (the input mesh
posed, with its vertex count and order), overlays/<frame:07d>.png (the fit
shaded over the full frame, the target mask's outline in green) and
overlays.mp4, metrics.json (mask IoU per frame; with the clip's ground
truth, the independent `fit_score` figures: mask IoU of the written meshes
and PCK@0.1 of the landmarks).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic


@dataclass
class FitConfig:
    """How to fit one clip."""

    resolution: int = 128
    """Crop size of the fine stage (pixels)."""
    coarse_resolution: int = 64
    """Crop size of the heading, candidate and coarse stages."""
    frame_fov_deg: float | None = 25.0
    """Horizontal field of view of the original frames (the camera that filmed the clip). A crop
    of side s of a frame W pixels wide then spans 2 atan(tan(fov / 2) s / W); the clip's crops are
    rendered with their median span. None: the public code's convention, every crop seen with
    the SPEC's 25 degrees whatever its size (wrong perspective for small crops)."""
    fit_faces: int | None = 5000
    """Decimate a larger instance mesh to about this many faces for fitting (the input mesh is
    still the one posed and written); None fits the cleaned mesh as it is."""
    hypotheses: int = 8
    """Initial yaws tried, evenly spaced over 360 degrees."""
    hypothesis_steps: int = 20
    """Root-only steps per heading."""
    candidates: int = 2
    """Best headings kept; each is tried with its depth-flipped twin (0: keep the best heading only)."""
    candidate_steps: int = 40
    """Articulated steps per candidate."""
    coarse_steps: int = 80
    """Adam steps of the coarse stage."""
    coarse_candidates: int = 3
    """Candidates (the best after their brief fits) that each go through the coarse stage and its
    searches (about 75 s each on the horse clip); the one with the lowest loss at their end goes
    on to the fine stage. Which basin a fit ends in is decided by its start: three coarse stages
    from copies of one candidate ended at about the same loss (0.375-0.419 in one run, 0.406-0.419
    in another) and both fits missed, while the loss at the end of the coarse stage mostly tells a
    good outcome from a bad one (0.345 and 0.349 in the two of eight single-candidate runs that met
    both 0.85s, 0.392-0.469 in the others). With 3, the start that went on was not the first-ranked
    one in 3 of 5 runs."""
    library_motions: int = 2
    """Gait library motions tried per start (heading and twin), the best-matching first: each is
    its own candidate (`_library_motions`). With 3 coarse candidates, the horse clip's fit reached
    IoU 0.851-0.891 and PCK 0.820-0.910 in five runs (both >= 0.85 in three) against IoU
    0.831-0.878 (>= 0.85 in 3 of 8) and PCK 0.764-0.910 with 1 motion and 1 coarse candidate,
    for about 160 s more (341-385 s a run)."""
    pose_library: bool = True
    """Start each candidate from the gait library's motion (walk, trot or gallop, either lead, a
    phase and a phase rate) that matches the clip best, when it beats the rest pose."""
    leg_swaps: bool = True
    """Halfway through and at the end of the coarse stage, try exchanging the left and right
    legs (front pair, back pair) per frame and keep what lowers the loss (see `mirrored_legs`)."""
    propagate_reach: int = 3
    """Halfway through and at the end of the coarse stage, try in every frame each part's angles
    (the tail, each leg: all its bones and axes) from the frames up to this many away, and keep
    the clip-level choice where it lowers the loss (`_propagate_parts`): a part that went astray
    in a few frames while its neighbours found it gets their pose back. 0: off."""
    bone_search: bool = True
    """Halfway through and at the end of the coarse stage, search the tail's and each leg's
    angles on a grid in every frame (`BONE_SEARCH_GROUPS`) and keep the clip-level choice
    (`search_smoothness`) where it lowers the loss: parts that cast no silhouette edge near
    their target get no gradient from the masks."""
    search_smoothness: float = 0.1
    """Weight of the squared change between frames of the searched angles (radians) when the grid
    search chooses them, over the whole clip by dynamic programming (`smooth_choice`); 0: each
    frame on its own. A part the frame's image cannot place (a leg behind another) then follows
    its neighbours."""
    tail_root_search: bool = True
    """Halfway through the coarse stage, try moving the tail bone's pivot (a clip-wide change of
    the rig, see `_TAIL_ROOT_OFFSETS`) and keep the place whose best tail angles lower the loss.
    (Searching again at the end of the coarse stage moved nothing in its one measured run.)"""
    fine_steps: int = 120
    """Adam steps of the fine stage."""
    polish_steps: int = 0
    """After the fine stage, search the bone groups once more at the fine size (when `bone_search`
    is on) and polish the fit with this many steps at `fine_lr` (0: neither). Off by default: on
    one horse run's final pose it helped (IoU 0.871 -> 0.892, PCK 0.837 -> 0.899), on another it
    changed nothing, and two full runs with 40 steps (0.843 / 0.798, 0.827 / 0.730) did no better
    than runs without it, for about 55 s more."""
    finish_finalists: bool = True
    """Run the fine stage (and polish) on every finalist and write the one with the lowest loss
    after it; off: only the finalist with the lowest loss at the end of the coarse stage gets
    it. The fine stage then runs `coarse_candidates` times (about 60 s more on the horse clip),
    but the loss after it tells the basins apart far better: in five horse runs the lowest
    loss of the finished finalists had the best IoU each time and the best PCK or one within
    0.006 of it (0.854-0.955; the others 0.680-0.899), and in three of the first four the
    coarse-stage choice had taken another finalist."""
    lr: float = 0.03
    """Adam learning rate (radians / mesh units / raw values) of the search and the coarse stage."""
    fine_lr: float = 0.01
    """Adam learning rate of the fine stage (its articulation's too, times `articulation_lr_scale`).
    The search's rate is a random walk there: started from the 3D oracle's pose and rig (IoU
    0.872, PCK 1.0 on the horse clip; the rig held), 120 fine steps at 0.03 raised the loss from
    0.666 to 0.688 and took the fit to 0.851 / 0.893; at 0.01 the loss fell to 0.586 and the fit
    rose to 0.907 / 1.0 (at 0.03 with the articulation at x1: 0.905 / 1.0)."""
    articulation_lr_scale: float = 10.0
    """Learning-rate factor of the bone rotations' raw values: the constraint map scales them by
    0.1 before its tanh (it was made for network outputs), so at the base rate a leg could swing
    by under 0.2 degrees a step."""
    mask_weight: float = 10.0
    """Mask L2 (SPEC section 5)."""
    dt_weight: float = 100.0
    """Inverse distance transform, both sides (predicted outside, missed inside)."""
    rgb_weight: float = 1.0
    """Weight of the RGB loss, by default L1 on the intersection of the eroded masks (0: mask-only fit, no light
    or albedo)."""
    rgb_kind: str = "l1"
    """Distance of the RGB loss (`losses.image_loss`): "l1", "l2", "charbonnier", "ssim", "ms_ssim" or "gradient"."""
    rgb_space: str = "linear"
    """Colour space of the RGB loss: "linear" or "srgb"."""
    rgb_region: str = "mask"
    """Pixels of the RGB loss: "mask" (where both the target and the render (coverage > 0.5), each eroded by a
    pixel, are solid; mean over those pixels) or "full" (the whole crop, render and target over black)."""
    smooth_weight: float = 1.0
    """Temporal smoothness of the root pose and of the articulation velocities."""
    max_angle_deg: float = 90.0
    """Range of every bone angle in the constraint map (`constrain_articulation`; the legs' side
    and twist angles get 0.3 of it). The public code's 60 degrees suit network outputs; a
    galloping horse's legs and tail swing further."""
    articulation_weight: float = 0.1
    """mean(xi^2) regulariser of the bone rotations."""
    rig_weight: float = 1.0
    """Regulariser of the joint offsets (mean squared offset from the heuristic joints). At 10
    (the previous default) the horse's 3D-oracle rig cost 0.42, more than a fit's whole loss,
    while its image losses (0.150, the rig held) were far below a fit's (~0.23): the weight kept
    the fit from refining the heuristic rig. At 1 (with `propagate_reach`), five horse runs:
    IoU 0.871-0.888 (mean 0.880, against 0.868 at 10), PCK mean 0.866 (0.854)."""
    refine_rig: bool = True
    """Optimise joint offsets and skinning temperature."""
    proportions: bool | None = None
    """Optimise a scale per body axis of the instance; None: only for the built-in animal."""
    frames: int | None = None
    """Fit the first N frames of the clip (None: all)."""
    seed: int = 0
    """Seed of the renderer's samples."""
    restarts: int = 1
    """Independent runs of the whole schedule (run r with seed `seed + r`); the one with the lowest
    image loss, every run scored by the same render at the fine size, is written."""
    video_fps: float = 10.0
    """Frame rate of overlays.mp4."""

    def validate(self) -> None:
        for name in ("resolution", "coarse_resolution", "hypotheses", "restarts"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"fit: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("hypothesis_steps", "candidates", "candidate_steps", "coarse_steps", "fine_steps", "polish_steps", "coarse_candidates", "propagate_reach"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"fit: {name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "fine_lr"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise InputError(f"fit: {name} must be positive, got {getattr(self, name)}")
        if int(self.library_motions) < 1:
            raise InputError(f"fit: library_motions must be >= 1, got {self.library_motions}")
        if not 0.0 < self.max_angle_deg < 180.0:
            raise InputError(f"fit: max_angle_deg must be in (0, 180), got {self.max_angle_deg}")
        self.image_loss_settings()

    def image_loss_settings(self):
        """The RGB loss's `losses.ImageLossSettings` (raises `InputError` naming an unknown kind, space or region)."""
        from ponymitsuba.losses import ImageLossSettings

        return ImageLossSettings(kind=self.rgb_kind, space=self.rgb_space, region=self.rgb_region, normalise="region").validate("fit")


# --------------------------------------------------------------------------- targets


@dataclass
class _Targets:
    masks: torch.Tensor  # [T, R, R]
    dts: torch.Tensor  # [T, 2, R, R]: outside distance, inside distance (/ R)
    images: torch.Tensor  # [T, R, R, 3] linear RGB
    resolution: int


def _targets(frames, resolution: int) -> _Targets:
    def resize(x: torch.Tensor) -> torch.Tensor:  # [T, C, R0, R0] -> [T, C, R, R]
        return x if x.shape[-1] == resolution else torch.nn.functional.interpolate(x, size=(resolution, resolution), mode="area")

    masks = resize(torch.tensor(np.stack([f.mask for f in frames]))[:, None])[:, 0]
    dts = resize(torch.tensor(np.stack([np.stack([f.dt, f.dt_inside]) for f in frames])))
    images = resize(torch.tensor(np.stack([f.image for f in frames])).permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
    return _Targets(masks.float(), dts.float(), images.contiguous().float(), resolution)


# --------------------------------------------------------------------------- model


class _ClipModel(torch.nn.Module):
    """Every parameter of one clip's fit."""

    def __init__(self, instance, frames: int, refine: bool, proportions: bool, max_angle_deg: float = 60.0):
        from ponymitsuba.rig.refine import RigRefinement

        super().__init__()
        self.instance = instance
        self.max_angle_deg = float(max_angle_deg)
        self.root_rotation = torch.nn.Parameter(torch.zeros(frames, 3))  # axis-angle
        self.root_translation = torch.nn.Parameter(torch.zeros(frames, 3))
        self.articulation = torch.nn.Parameter(torch.zeros(frames, instance.skeleton.num_bones, 3))  # raw, constraint map
        self.rig = RigRefinement(instance.skeleton, mode="public", learn_temperature=refine)
        self.rig.joint_offsets.requires_grad_(refine)
        self.log_scale = torch.nn.Parameter(torch.zeros(3), requires_grad=proportions)
        self.light_direction = torch.nn.Parameter(torch.tensor([0.3, 0.8, 0.5]))  # towards the light, world
        self.light_raw = torch.nn.Parameter(torch.tensor([0.0, 0.0]))  # ambient, diffuse before their range maps
        self.albedo_raw = torch.nn.Parameter(torch.zeros(3))

    def to_angles(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw articulation [..., 20, 3] -> Euler angles through the constraint map (this fit's range)."""
        from ponymitsuba.rig.rotations import constrain_articulation

        return constrain_articulation(raw, max_angle_deg=self.max_angle_deg)

    def to_raw(self, angles: torch.Tensor) -> torch.Tensor:
        """Inverse of `to_angles` (angles clipped just inside the range)."""
        from ponymitsuba.rig.rotations import unconstrain_articulation

        return unconstrain_articulation(angles, max_angle_deg=self.max_angle_deg)

    def rotations(self) -> torch.Tensor:
        return self.to_angles(self.articulation)

    def lights(self):
        from ponymitsuba.render import Lights

        ambient = torch.sigmoid(self.light_raw[0])  # [0, 1], SPEC section 5
        diffuse = 0.5 + 0.5 * torch.sigmoid(self.light_raw[1])  # [0.5, 1]
        return Lights(direction=self.light_direction, ambient=ambient, diffuse=diffuse)

    def albedo(self) -> torch.Tensor:
        return torch.sigmoid(self.albedo_raw)

    def vertices(self, rest: torch.Tensor, weights: torch.Tensor | None = None, rotations: torch.Tensor | None = None) -> torch.Tensor:
        """Posed vertices [T, V, 3] of `rest` [V, 3] (weights [V, B] default: the rig's, of `rest`)."""
        from ponymitsuba.rig.skinning import pose

        scale = self.log_scale.exp()
        if weights is None:
            weights = self.rig.weights(rest)
        rotations = self.rotations() if rotations is None else rotations
        return pose(rest * scale, self.instance.skeleton, rotations, self.root_rotation, self.root_translation,
                    weights=weights, joints=self.rig.joints() * scale, root_format="axis_angle")


def _depth_flipped_root(root_rotation: torch.Tensor, world_to_camera: np.ndarray) -> torch.Tensor:
    """Axis-angle root rotations [T, 3] mirrored through the camera's image plane (see the module docstring).

    In camera space the pose R becomes F R M, with F = diag(1, 1, -1) (depth) and M = diag(-1, 1, 1)
    (the animal's left-right axis x): two reflections, so a rotation again.
    """
    from scipy.spatial.transform import Rotation

    camera = world_to_camera[:3, :3]
    flip = camera.T @ np.diag([1.0, 1.0, -1.0]) @ camera
    mirror = np.diag([-1.0, 1.0, 1.0])
    matrices = Rotation.from_rotvec(root_rotation.detach().double().numpy()).as_matrix()
    flipped = np.einsum("ij,tjk,kl->til", flip, matrices, mirror)
    return torch.tensor(Rotation.from_matrix(flipped).as_rotvec(), dtype=root_rotation.dtype)


# --------------------------------------------------------------------------- losses


def _erode(mask: torch.Tensor) -> torch.Tensor:
    """[T, R, R] binary -> eroded by one pixel (3 x 3)."""
    return -torch.nn.functional.max_pool2d(-mask[:, None], 3, stride=1, padding=1)[:, 0]


def _render(model, vertices, faces, w2c, fov: float, resolution: int, shade: bool, seed: int, spp: int = 4) -> torch.Tensor:
    from ponymitsuba.render import RenderSettings, render

    settings = RenderSettings(mode="shading" if shade else "mask", width=resolution, height=resolution, fov_deg=fov, seed=seed, spp=spp)
    return render(vertices, faces, w2c.expand(vertices.shape[0], 4, 4), lights=model.lights(), albedo=model.albedo(), settings=settings)


def _image_terms(image: torch.Tensor, targets: _Targets, cfg: FitConfig, shade: bool) -> tuple[torch.Tensor, dict]:
    """Per-frame image loss [T] of renders [T, R, R, 4] (mask, two-sided DT, RGB), and its terms."""
    predicted = image[..., 3]  # [T, R, R]
    terms = {
        "mask": ((predicted - targets.masks) ** 2).mean((1, 2)),
        "dt": (predicted * targets.dts[:, 0] + (1.0 - predicted) * targets.dts[:, 1]).mean((1, 2)),
    }
    per_frame = cfg.mask_weight * terms["mask"] + cfg.dt_weight * terms["dt"]
    if shade:
        from ponymitsuba.losses import image_loss

        overlap = _erode(targets.masks) * _erode((predicted.detach() > 0.5).float())  # colour only where both are solid
        terms["rgb"] = image_loss(image[..., :3].permute(0, 3, 1, 2), targets.images.permute(0, 3, 1, 2), predicted,
                                  targets.masks, cfg.image_loss_settings(), weight=overlap)
        per_frame = per_frame + cfg.rgb_weight * terms["rgb"]
    return per_frame, terms


def _loss(model, rest, faces, w2c, fov: float, targets: _Targets, cfg: FitConfig, articulate: bool, shade: bool, seed: int):
    vertices = model.vertices(rest)
    frames = vertices.shape[0]
    image = _render(model, vertices, faces, w2c, fov, targets.resolution, shade, seed)
    per_frame, terms = _image_terms(image, targets, cfg, shade)
    loss = per_frame.mean()
    if frames > 1:
        loss = loss + cfg.smooth_weight * ((model.root_rotation[1:] - model.root_rotation[:-1]) ** 2).mean()
        loss = loss + cfg.smooth_weight * ((model.root_translation[1:] - model.root_translation[:-1]) ** 2).mean()
    if articulate:
        rotations = model.rotations()
        if frames > 2:
            velocity = rotations[1:] - rotations[:-1]
            loss = loss + cfg.smooth_weight * ((velocity[1:] - velocity[:-1]) ** 2).mean()
        loss = loss + cfg.articulation_weight * (rotations ** 2).mean() + cfg.rig_weight * model.rig.regulariser()
    if not torch.isfinite(loss):
        raise FloatingPointError(f"the fitting loss became NaN or Inf ({ {k: v.tolist() for k, v in terms.items()} })")
    return loss, image.detach()


# Left/right leg pairs (public bone order: legs FL, BL, BR, FR, three bones each, from bone 8).
_LEG_PAIRS = {"front": (8, 17), "back": (11, 14)}


def mirrored_legs(raw: torch.Tensor, pairs: tuple[str, ...]) -> torch.Tensor:
    """Raw articulation [..., 20, 3] with the left and right legs of `pairs` exchanged and mirrored.

    Mirroring a bone through the animal's left-right plane (x -> -x) maps its local rotation R
    to D R D, D = diag(-1, 1, 1), for the public code's bone frames (right = world x made
    orthogonal, forward along the bone): flexion (x) is kept, side (y) and twist (z) change sign.
    The constraint map is odd, so the raw values mirror the same way.
    """
    out = raw.clone()
    sign = torch.tensor([1.0, -1.0, -1.0], dtype=raw.dtype)
    for name in pairs:
        a, b = _LEG_PAIRS[name]
        out[..., a : a + 3, :] = raw[..., b : b + 3, :] * sign
        out[..., b : b + 3, :] = raw[..., a : a + 3, :] * sign
    return out


_LEG_SWAPS: tuple[tuple[str, ...], ...] = ((), ("front",), ("back",), ("front", "back"))


@torch.no_grad()
def _swap_legs_where_better(model, rest, faces, w2c, fov, targets: _Targets, cfg: FitConfig, shade: bool, seed: int) -> list[int]:
    """Per frame, try the four left/right exchanges of the front and back legs; keep the best.

    A leg pair exchanged this way casts nearly the same silhouette, so gradient descent never
    crosses from one to the other; the RGB term and perspective tell them apart. Returns the
    chosen exchange per frame (an index into `_LEG_SWAPS`)."""
    raw = model.articulation.detach()
    variants = torch.stack([mirrored_legs(raw, swap) for swap in _LEG_SWAPS])  # [S, T, 20, 3]
    frames = raw.shape[0]
    choice = _frame_costs(model, rest, faces, w2c, fov, targets, cfg, shade, seed, variants, chunk=len(_LEG_SWAPS)).argmin(0)  # [T]
    model.articulation.copy_(variants[choice, torch.arange(frames)])
    return choice.tolist()


# Grid searches over the angles (degrees) of bone groups that gradient descent
# cannot move into place: a part of the silhouette hidden inside the rest of the animal (a
# tail hanging in front of the hind legs) or a limb far from the part of the mask it should
# cover casts no silhouette edge near its target, so the mask losses give it no gradient.
# Each group is searched on a grid with every other bone held fixed; a group lists
# (bone, axis, angles): axis 0 flexion, 1 side (see `constrain_articulation`).
_TAIL_FLEX = (-50.0, -30.0, -10.0, 10.0, 30.0, 50.0)
_TAIL_TIP_FLEX = (-85.0, -60.0, -35.0, -10.0, 10.0, 35.0, 60.0, 85.0)  # clipped to the fit's range
_TAIL_SIDE = (-40.0, -15.0, 15.0, 40.0)
_HIP_GRID = (-50.0, -35.0, -20.0, -5.0, 10.0, 25.0, 40.0)
_KNEE_GRID = (-50.0, -25.0, 0.0, 25.0, 50.0)
BONE_SEARCH_GROUPS: tuple[tuple[str, tuple[tuple[int, int, tuple[float, ...]], ...]], ...] = (
    ("tail", ((5, 0, _TAIL_FLEX), (5, 1, (0.0,) + _TAIL_SIDE), (4, 0, _TAIL_TIP_FLEX))),
    ("front_left", ((10, 0, _HIP_GRID), (9, 0, _KNEE_GRID))),
    ("front_right", ((19, 0, _HIP_GRID), (18, 0, _KNEE_GRID))),
    ("back_left", ((13, 0, _HIP_GRID), (12, 0, _KNEE_GRID))),
    ("back_right", ((16, 0, _HIP_GRID), (15, 0, _KNEE_GRID))),
)
_SEARCH_SPP = 1  # ranking candidates needs no smooth image


def _frame_costs(model, rest, faces, w2c, fov, targets: _Targets, cfg: FitConfig, shade: bool, seed: int, candidates: torch.Tensor, chunk: int = 8, spp: int = 4) -> torch.Tensor:
    """Image loss [C, T] of every frame of the clip posed with each raw articulation of `candidates` [C, T, 20, 3]."""
    frames = candidates.shape[1]
    weights = model.rig.weights(rest)
    costs = []
    for start in range(0, len(candidates), chunk):
        raw = candidates[start : start + chunk]
        vertices = torch.cat([model.vertices(rest, weights=weights, rotations=model.to_angles(r)) for r in raw])
        image = _render(model, vertices, faces, w2c, fov, targets.resolution, shade, seed, spp=spp)
        stacked = _Targets(*(x.repeat((len(raw),) + (1,) * (x.ndim - 1)) for x in (targets.masks, targets.dts, targets.images)), targets.resolution)
        costs.append(_image_terms(image, stacked, cfg, shade)[0].reshape(len(raw), frames))
    return torch.cat(costs)


def _grid_candidates(model, entries) -> tuple[torch.Tensor, torch.Tensor]:
    """The current raw articulation followed by every grid combination of `entries` ((bone, axis,
    angles in degrees), ...) set in every frame: raw [1 + C, T, 20, 3] and the combinations [C, G] (degrees)."""
    current = model.articulation.detach()
    angles = model.to_angles(current)  # [T, 20, 3]
    combos = torch.cartesian_prod(*[torch.tensor(grid) for _, _, grid in entries]).reshape(-1, len(entries))
    variants = angles.expand(len(combos), *angles.shape).clone()  # [C, T, 20, 3]
    for k, (bone, axis, _) in enumerate(entries):
        variants[:, :, bone, axis] = torch.deg2rad(combos[:, k])[:, None]
    return torch.cat([current[None], model.to_raw(variants)]), combos


@torch.no_grad()
def _search_bones(model, rest, faces, w2c, fov, targets: _Targets, cfg: FitConfig, shade: bool, seed: int) -> dict:
    """Per group of `BONE_SEARCH_GROUPS` in turn, score every grid combination of the group's
    angles in every frame (the current pose competes too) and choose one per frame over the
    clip (`smooth_choice`). Returns, per group, how many frames changed."""
    frames = model.articulation.shape[0]
    changed = {}
    for name, entries in BONE_SEARCH_GROUPS:
        angles = model.to_angles(model.articulation.detach())  # [T, 20, 3]
        candidates, combos = _grid_candidates(model, entries)
        costs = _frame_costs(model, rest, faces, w2c, fov, targets, cfg, shade, seed, candidates, spp=_SEARCH_SPP)  # [1 + C, T]
        searched = torch.stack([angles[:, bone, axis] for bone, axis, _ in entries], -1)  # [T, G] current, radians
        values = torch.cat([searched[None], torch.deg2rad(combos)[:, None].expand(-1, frames, -1)])  # [1 + C, T, G]
        choice = smooth_choice(costs, values, cfg.search_smoothness)
        model.articulation.copy_(candidates[choice, torch.arange(frames)])
        changed[name] = int((choice > 0).sum())
    return changed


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


# The heuristic skeleton runs the back half of its spine straight from the body's centre to
# its rear-most point; for a hanging tail that is the tail's tip, so the last bone pivots
# inside the thigh and cannot raise the tail. Candidate places of that pivot (rest units:
# +y up, -z back), each tried with a grid of the last bone's angles.
_TAIL_BONE = 4
_TAIL_ROOT_OFFSETS = tuple((0.0, dy, dz) for dy in (0.15, 0.3, 0.45) for dz in (0.0, -0.1))
# A rear-most point this far (rest units; the longest side is 2) below the back's middle
# joint is the tip of a hanging tail: the pivot must move, so the heuristic one does not compete.
# Measured: the horse gallop's rest mesh 0.63, the built-in animal 0.05-0.26. On the horse clip
# the search kept the heuristic pivot in 4 of 7 runs by a margin of noise, and those runs left
# the tail down in 7-9 of 10 frames (1-3 in the runs that moved it; 2 and 6 in the two runs
# with this rule, which moved it by the smallest offset).
_HANGING_TAIL_DROP = 0.4
_BACK_MIDDLE_BONE = 7


@torch.no_grad()
def _search_tail_root(model, rest, faces, w2c, fov, targets: _Targets, cfg: FitConfig, shade: bool, seed: int) -> dict:
    """Move the tail bone's rest pivot (a clip-wide change of the rig) to the place, the heuristic
    joint or that joint moved by one of `_TAIL_ROOT_OFFSETS`, whose best per-frame tail angles
    give the lowest clip loss, if that beats the current rig as it is (a hanging tail's
    heuristic pivot does not compete, see `_HANGING_TAIL_DROP`). Returns the chosen offset
    from the heuristic joint (None: kept) and the losses."""
    frames = model.articulation.shape[0]
    skeleton = model.instance.skeleton
    joint = int(skeleton.bones[_TAIL_BONE][0])
    base = model.rig.base_joints.clone()
    heuristic = skeleton.joints[joint].to(base.dtype)
    back_height = float(skeleton.joints[int(skeleton.bones[_BACK_MIDDLE_BONE][0]), 1])
    hanging = back_height - float(skeleton.joints[int(skeleton.bones[_TAIL_BONE][1]), 1]) > _HANGING_TAIL_DROP
    current = model.articulation.detach()
    candidates, _ = _grid_candidates(model, ((_TAIL_BONE, 0, _TAIL_TIP_FLEX), (_TAIL_BONE, 1, (0.0,) + _TAIL_SIDE)))  # [1 + C, T, 20, 3]
    kept = float(_frame_costs(model, rest, faces, w2c, fov, targets, cfg, shade, seed, current[None], spp=_SEARCH_SPP).sum())
    at_heuristic = torch.allclose(base[joint], heuristic, atol=1e-6)
    best = (math.inf if hanging and at_heuristic else kept, None, None)
    for offset in ((0.0, 0.0, 0.0),) + _TAIL_ROOT_OFFSETS:
        pivot = heuristic + torch.tensor(offset, dtype=base.dtype)
        if torch.allclose(pivot, base[joint], atol=1e-6):
            continue  # the current rig: `kept` already
        model.rig.base_joints.copy_(base)
        model.rig.base_joints[joint] = pivot
        costs, choice = _frame_costs(model, rest, faces, w2c, fov, targets, cfg, shade, seed, candidates, spp=_SEARCH_SPP).min(0)
        if float(costs.sum()) < best[0]:
            best = (float(costs.sum()), offset, candidates[choice, torch.arange(frames)])
    model.rig.base_joints.copy_(base)
    if best[1] is not None:
        model.rig.base_joints[joint] = heuristic + torch.tensor(best[1], dtype=base.dtype)
        model.articulation.copy_(best[2])
    return {"offset": best[1], "loss": best[0] / frames, "kept_loss": kept / frames, "hanging_tail": hanging}


# Parts whose pose `_propagate_parts` copies between frames (bones, public order): the tail and
# the back spine it hangs from, and each leg's three bones.
PROPAGATED_PARTS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("tail", (4, 5, 6, 7)),
    ("front_left", (8, 9, 10)),
    ("back_left", (11, 12, 13)),
    ("back_right", (14, 15, 16)),
    ("front_right", (17, 18, 19)),
)
_PROPAGATE_SPP = 4  # few candidates: afford the smoother image (1 sample per pixel biases long silhouettes)


@torch.no_grad()
def _propagate_parts(model, rest, faces, w2c, fov, targets: _Targets, cfg: FitConfig, shade: bool, seed: int) -> dict:
    """Per part of `PROPAGATED_PARTS` in turn, score in every frame t the part's raw angles from
    frames t - reach .. t + reach (the current pose among them; every other bone held) and choose
    one per frame over the clip (`smooth_choice`). The grid searches only move chosen angles on a
    grid; this move carries a whole part (twist included) from frames that got it right into the
    few that did not. Returns, per part, how many frames took another frame's angles."""
    frames = model.articulation.shape[0]
    reach = min(cfg.propagate_reach, frames - 1)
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
        costs = _frame_costs(model, rest, faces, w2c, fov, targets, cfg, shade, seed, candidates, spp=_PROPAGATE_SPP)  # [C, T]
        costs[clamped] = math.inf
        values = model.to_angles(candidates)[:, :, bones].flatten(2)  # [C, T, 3 * bones]
        choice = smooth_choice(costs, values, cfg.search_smoothness)
        model.articulation.copy_(candidates[choice, index])
        changed[name] = int((choice > 0).sum())
    return changed


class _PhaseClock:
    """Adds the seconds since the previous lap to `into[phase]` (the fit log's time per phase)."""

    def __init__(self, into: dict):
        self.into, self.last = into, time.perf_counter()

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.into[phase] = round(self.into.get(phase, 0.0) + now - self.last, 2)
        self.last = now


class _Optimiser:
    """Adam steps of one stage; counts steps so that every render gets its own seed."""

    def __init__(self, rest, faces, w2c, fov: float, cfg: FitConfig, bar):
        self.rest, self.faces, self.w2c, self.fov, self.cfg, self.bar = rest, faces, w2c, fov, cfg, bar
        self.calls = 0

    def run(self, model, params, steps, targets, articulate, shade) -> float:
        optimiser = torch.optim.Adam(params, lr=self.cfg.lr)
        losses = []
        for _ in range(steps):
            optimiser.zero_grad()
            self.calls += 1
            loss, _ = _loss(model, self.rest, self.faces, self.w2c, self.fov, targets, self.cfg, articulate, shade, self.cfg.seed * 100003 + self.calls)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
            self.bar.update(1)
        # The last few steps' mean: one step's loss is noisy (sampled silhouettes).
        return float(np.mean(losses[-5:])) if losses else math.inf


def _stage_params(model, articulate: bool, shade: bool, cfg: FitConfig, lr: float | None = None) -> list[dict]:
    """Adam parameter groups of a stage, at learning rate `lr` (default `cfg.lr`)."""
    lr = cfg.lr if lr is None else float(lr)
    groups = [{"params": [model.root_rotation, model.root_translation]}]
    if articulate:
        groups.append({"params": [model.articulation], "lr": lr * cfg.articulation_lr_scale})
        groups.append({"params": [p for p in (model.log_scale, *model.rig.parameters()) if p.requires_grad]})
    if shade:
        groups.append({"params": [model.light_direction, model.light_raw, model.albedo_raw]})
    return [{"lr": lr, **g} for g in groups if g["params"]]


def _initial_albedo(targets: _Targets) -> torch.Tensor:
    """Raw albedo whose sigmoid is the mean target colour inside the mask, brightened for the shading."""
    inside = targets.masks > 0.5
    colour = targets.images[inside].mean(0) / 0.8 if inside.any() else torch.full((3,), 0.5)
    colour = colour.clamp(0.02, 0.98)
    return torch.log(colour / (1.0 - colour))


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
def _library_motions(model, rest, faces, w2c, fov, targets: _Targets, cfg: FitConfig, shade: bool, seed: int, count: int = 1, chunk: int = 12) -> list[tuple[torch.Tensor, dict]]:
    """The gait library's motions that match the clip best and beat the current articulation, at
    most `count`, best first: (raw articulation [T, 20, 3], what it is). A motion is a gait, a lead,
    a phase at frame 0 and a phase step per frame (the cycle run forwards or backwards at up to
    3/24 of a cycle per frame), so the legs start in a temporally coherent pose near the right
    basin (legs far from their pose sit in another one). Motions of one gait and lead differ in
    their phase or its step."""
    frames = model.articulation.shape[0]
    library = model.to_raw(pose_library(model.instance.skeleton))  # [G, L, P, 20, 3] raw
    flat = library.reshape(-1, *library.shape[-2:])
    current = model.articulation.detach()
    candidates = torch.cat([current[None], flat[:, None].expand(-1, *current.shape)])  # [1 + poses, T, 20, 3]
    costs = _frame_costs(model, rest, faces, w2c, fov, targets, cfg, shade, seed, candidates, chunk=chunk)  # per pose: [T] image loss
    keep_cost, pose_costs = float(costs[0].sum()), costs[1:].reshape(*library.shape[:3], frames)  # [G, L, P, T]
    phases = library.shape[2]
    t = torch.arange(frames)
    phase_steps, phase0s = torch.arange(-3, 4), torch.arange(phases)
    index = (phase0s[None, :, None] + phase_steps[:, None, None] * t) % phases  # [S, P, T]: each motion's phase per frame
    totals = pose_costs[:, :, index, t].sum(-1)  # [G, L, S, P]
    motions = []
    for flat in torch.argsort(totals.flatten())[: max(1, count)].tolist():
        g, lead, s, phase0 = np.unravel_index(flat, totals.shape)
        value = float(totals[g, lead, s, phase0])
        if value >= keep_cost:
            break
        info = {"adopted": True, "gait": LIBRARY_GAITS[g], "lead": LIBRARY_LEADS[lead], "phase0": int(phase0) / phases,
                "phase_step": int(phase_steps[s]) / phases, "loss": value / frames, "rest_loss": keep_cost / frames}
        motions.append((library[g, lead, index[s, phase0]], info))
    return motions


# --------------------------------------------------------------------------- driver


def crop_fov(frame_fov_deg: float | None, frames) -> float:
    """The horizontal field of view of the clip's crops (degrees), see `FitConfig.frame_fov_deg`."""
    from ponymitsuba.scenes.camera import DEFAULT_FOV_DEG

    if frame_fov_deg is None:
        return DEFAULT_FOV_DEG
    if not 0.0 < frame_fov_deg < 180.0:
        raise InputError(f"fit: frame_fov_deg must be in (0, 180), got {frame_fov_deg}")
    ratio = float(np.median([f.crop_box[2] / f.full_size[0] for f in frames]))
    return math.degrees(2.0 * math.atan(math.tan(math.radians(frame_fov_deg) / 2.0) * ratio))


def _prepare(mesh: str, cfg: FitConfig):
    from ponymitsuba.instance import builtin_seed, prepare_instance
    from ponymitsuba.mesh.clean import CleanOptions

    builtin = builtin_seed(mesh) is not None
    options = None
    if not builtin and cfg.fit_faces:
        from ponymitsuba.instance import _load_source

        if _load_source(mesh).num_faces > cfg.fit_faces:
            options = CleanOptions(target_faces=int(cfg.fit_faces))
    instance = prepare_instance(mesh, options, skinning="public")
    proportions = builtin if cfg.proportions is None else bool(cfg.proportions)
    return instance, proportions


def _search_widths(cfg: FitConfig) -> tuple[int, int, int]:
    """(headings kept, candidates per heading (at most), finalists) of the schedule."""
    keep = max(1, min(cfg.candidates, cfg.hypotheses)) if cfg.candidates > 0 else 1
    per_heading = (2 if cfg.candidates > 0 else 1) * (cfg.library_motions if cfg.pose_library else 1)
    return keep, per_heading, min(max(1, cfg.coarse_candidates), keep * per_heading)


def _run_length(cfg: FitConfig) -> int:
    """Adam steps of one run of the schedule (the progress bar's unit)."""
    keep, per_heading, finalist_count = _search_widths(cfg)
    return cfg.hypotheses * cfg.hypothesis_steps + (keep * per_heading * cfg.candidate_steps if cfg.candidates > 0 else 0) + finalist_count * cfg.coarse_steps + (finalist_count if cfg.finish_finalists else 1) * (cfg.fine_steps + cfg.polish_steps)


@dataclass
class _Problem:
    """What every run of the schedule on one clip shares."""

    instance: object
    proportions: bool
    rest: torch.Tensor  # [V, 3]
    faces: torch.Tensor  # [F, 3]
    world_to_camera: np.ndarray  # [4, 4]
    fov: float
    fine: _Targets
    coarse: _Targets

    @property
    def frames(self) -> int:
        return int(self.fine.masks.shape[0])

    @property
    def w2c(self) -> torch.Tensor:
        return torch.tensor(self.world_to_camera, dtype=torch.float32)

    @torch.no_grad()
    def score(self, model: _ClipModel, cfg: FitConfig, seed: int) -> float:
        """The loss of `model` at the fine size, by one render with `seed` (models compared
        by the same seed see the same samples)."""
        return float(_loss(model, self.rest, self.faces, self.w2c, self.fov, self.fine, cfg, True, cfg.rgb_weight > 0, seed)[0])


def _fit_once(problem: _Problem, cfg: FitConfig, bar) -> tuple[_ClipModel, dict]:
    """One run of the schedule (module docstring) with `cfg.seed`; returns the fitted model and its log."""
    from ponymitsuba.render import release_scenes

    instance, proportions, rest, faces, fov = problem.instance, problem.proportions, problem.rest, problem.faces, problem.fov
    fine, coarse, world_to_camera = problem.fine, problem.coarse, problem.world_to_camera
    w2c = problem.w2c
    indices = range(problem.frames)
    shade = cfg.rgb_weight > 0
    keep, _, finalist_count = _search_widths(cfg)
    torch.manual_seed(cfg.seed)

    def new_model(root_rotation: torch.Tensor, root_translation: torch.Tensor) -> _ClipModel:
        model = _ClipModel(instance, len(indices), cfg.refine_rig, proportions, cfg.max_angle_deg)
        with torch.no_grad():
            model.root_rotation.copy_(root_rotation)
            model.root_translation.copy_(root_translation)
            model.albedo_raw.copy_(_initial_albedo(fine))
        return model

    log = {"headings": [], "candidates": [], "library_poses": [], "finalists": [], "tail_root": [], "bone_search": [], "leg_swaps": [], "propagated": [], "seconds": {}}
    clock = _PhaseClock(log["seconds"])

    def searched(phase: str) -> None:
        release_scenes(len(indices))  # the search's large batch scenes would slow every later step
        clock.lap(phase)

    steps = _Optimiser(rest, faces, w2c, fov, cfg, bar)
    headings = []
    for h in range(cfg.hypotheses):
        yaw = torch.zeros(len(indices), 3)
        yaw[:, 1] = 2.0 * math.pi * h / cfg.hypotheses
        model = new_model(yaw, torch.zeros(len(indices), 3))
        loss = steps.run(model, _stage_params(model, False, False, cfg), cfg.hypothesis_steps, coarse, False, False)
        headings.append((loss, h, model))
        log["headings"].append({"yaw_deg": 360.0 * h / cfg.hypotheses, "loss": loss})
    clock.lap("headings")
    headings.sort(key=lambda item: item[0])
    model = headings[0][2]
    finalists = [model]
    if cfg.candidates > 0:
        tried = []
        for _, h, heading in headings[:keep]:
            for flipped in (False, True):
                root = _depth_flipped_root(heading.root_rotation, world_to_camera) if flipped else heading.root_rotation.detach()
                motions = [(None, {"adopted": False})]
                if cfg.pose_library:
                    start = new_model(root, heading.root_translation.detach())  # rest articulation: what a motion must beat
                    motions = _library_motions(start, rest, faces, w2c, fov, coarse, cfg, shade, cfg.seed * 100003 + 5, cfg.library_motions) or motions
                    searched("pose_library")
                for motion, info in motions:
                    candidate = new_model(root, heading.root_translation.detach())
                    if motion is not None:
                        with torch.no_grad():
                            candidate.articulation.copy_(motion)
                    log["library_poses"].append(info)
                    loss = steps.run(candidate, _stage_params(candidate, True, shade, cfg), cfg.candidate_steps, coarse, True, shade)
                    clock.lap("candidates")
                    log["candidates"].append({"yaw_deg": 360.0 * h / cfg.hypotheses, "depth_flipped": flipped, "motion": len(log["library_poses"]) - 1, "loss": loss})
                    tried.append((loss, len(tried), candidate))
        finalists = [candidate for _, _, candidate in sorted(tried, key=lambda item: item[:2])[:finalist_count]]

    def finish(candidate: _ClipModel, moves: dict) -> None:
        """The fine stage at full resolution, then the optional polish."""
        params = _stage_params(candidate, True, shade, cfg, lr=cfg.fine_lr)
        steps.run(candidate, params, cfg.fine_steps, fine, True, shade)
        clock.lap("fine")
        if cfg.polish_steps > 0:
            if cfg.bone_search:
                moves["bone_search"].append(_search_bones(candidate, rest, faces, w2c, fov, fine, cfg, shade, cfg.seed * 100003 + 19))
                searched("bone_search")
            steps.run(candidate, params, cfg.polish_steps, fine, True, shade)  # the fine stage's groups (each run starts a new Adam)
            clock.lap("polish")

    finished = []
    for rank, candidate in enumerate(finalists):
        moves = {"tail_root": [], "bone_search": [], "leg_swaps": [], "propagated": []}
        params = _stage_params(candidate, True, shade, cfg)
        half = cfg.coarse_steps // 2
        for stage_steps in (half, cfg.coarse_steps - half):
            steps.run(candidate, params, stage_steps, coarse, True, shade)
            clock.lap("coarse")
            if cfg.tail_root_search and not moves["tail_root"]:
                moves["tail_root"].append(_search_tail_root(candidate, rest, faces, w2c, fov, fine, cfg, shade, cfg.seed * 100003 + 13))
                searched("tail_root_search")
            if cfg.bone_search:
                moves["bone_search"].append(_search_bones(candidate, rest, faces, w2c, fov, fine, cfg, shade, cfg.seed * 100003 + 11))
                searched("bone_search")
            if cfg.leg_swaps:
                moves["leg_swaps"].append(_swap_legs_where_better(candidate, rest, faces, w2c, fov, fine, cfg, shade, cfg.seed * 100003 + 7))
                searched("leg_swaps")
            if cfg.propagate_reach > 0:
                moves["propagated"].append(_propagate_parts(candidate, rest, faces, w2c, fov, fine, cfg, shade, cfg.seed * 100003 + 23))
                searched("propagate")
        if cfg.finish_finalists:
            finish(candidate, moves)
        loss = problem.score(candidate, cfg, cfg.seed * 100003 + 17)  # every finalist by the same render
        finished.append((loss, rank, candidate, moves))
        log["finalists"].append({"candidate_rank": rank, "loss": loss})
    _, chosen, model, moves = min(finished, key=lambda item: item[:2])
    if not cfg.finish_finalists:
        finish(model, moves)
    log.update(moves)  # the searches' choices of the finalist that was written
    log["finalist"] = chosen
    return model, log


def fit_clip(data: str | Path, mesh: str, out: str | Path, cfg: FitConfig | None = None, show_progress: bool = True) -> dict:
    """Fit the clip in `data` with the instance `mesh` (a path or 'builtin[:SEED]'); returns the metrics."""
    from ponymitsuba.data.clips import ClipDataConfig, load_sequence
    from ponymitsuba.dataset.jobs import progress_bar
    from ponymitsuba.scenes.camera import Camera

    cfg = cfg or FitConfig()
    cfg.validate()
    torch.manual_seed(cfg.seed)  # (each run of the schedule seeds again with its own)
    out = Path(out)
    sequence = load_sequence(data, ClipDataConfig(resolution=cfg.resolution))
    indices = list(range(len(sequence)))[: cfg.frames]
    if not indices:
        raise InputError("no frames to fit", data)
    frames = [sequence.frame(i) for i in indices]
    instance, proportions = _prepare(mesh, cfg)
    rest = instance.rest_vertices
    faces = torch.as_tensor(instance.mesh.faces)
    fov = crop_fov(cfg.frame_fov_deg, frames)
    world_to_camera = Camera(width=cfg.resolution, height=cfg.resolution).world_to_camera  # the same at every size
    fine = _targets(frames, cfg.resolution)
    problem = _Problem(instance, proportions, rest, faces, world_to_camera, fov, fine, _targets(frames, cfg.coarse_resolution))
    started = time.perf_counter()
    runs, log_restarts = [], []
    with progress_bar(_run_length(cfg) * cfg.restarts, "fit", disable=not show_progress, unit="step") as bar:
        for restart in range(cfg.restarts):
            run_started = time.perf_counter()
            candidate, run_log = _fit_once(problem, replace(cfg, seed=cfg.seed + restart), bar)
            loss = problem.score(candidate, cfg, cfg.seed * 100003 + 23)  # every run by the same render
            runs.append((loss, restart, candidate, run_log))
            log_restarts.append({"seed": cfg.seed + restart, "loss": loss, "seconds": round(time.perf_counter() - run_started, 2)})
    _, chosen, model, log = min(runs, key=lambda item: item[:2])
    log["restarts"], log["restart"] = log_restarts, chosen
    with torch.no_grad():
        _, image = _loss(model, rest, faces, problem.w2c, fov, fine, cfg, True, cfg.rgb_weight > 0, cfg.seed * 100003)
    seconds = time.perf_counter() - started
    return _write_outputs(out, data, cfg, fov, sequence, indices, frames, instance, model, fine, image, seconds, log)


# --------------------------------------------------------------------------- outputs


def _full_frame_overlay(frame, rendered: np.ndarray, resolution: int) -> np.ndarray:
    """The frame (full size, linear) with the crop-space render [R, R, 4] composited where it lies,
    and the target mask's outline; sRGB uint8 [H, W, 3] (the crop alone when only a crop is on disk)."""
    from PIL import Image
    from scipy import ndimage

    from ponymitsuba.io.images import linear_to_srgb8, srgb8_to_linear

    full = np.asarray(Image.open(frame.path).convert("RGB"))
    if (full.shape[1], full.shape[0]) != tuple(frame.full_size):
        # The rgb file is a crop of a frame we do not have (the public code's layout): picture the crop.
        alpha = np.clip(rendered[..., 3:4], 0.0, 1.0)
        return linear_to_srgb8(np.clip(frame.image * (1.0 - 0.85 * alpha) + 0.85 * rendered[..., :3], 0.0, 1.0))
    x0, y0, side = (float(v) for v in frame.crop_box)
    width, height = full.shape[1], full.shape[0]
    # Resample the crop render into the frame: full-frame pixel (x, y) sees crop point ((x - x0) R / side, ...).
    ys, xs = np.mgrid[0:height, 0:width]
    u = (xs + 0.5 - x0) * resolution / side - 0.5
    v = (ys + 0.5 - y0) * resolution / side - 0.5
    channels = [ndimage.map_coordinates(rendered[..., c], [v, u], order=1, mode="constant", cval=0.0) for c in range(4)]
    colour, alpha = np.stack(channels[:3], -1), np.clip(channels[3], 0.0, 1.0)[..., None]
    linear = srgb8_to_linear(full) * (1.0 - 0.85 * alpha) + 0.85 * colour  # premultiplied render
    out = linear_to_srgb8(np.clip(linear, 0.0, 1.0))
    if frame.mask_path is not None:
        mask = np.asarray(Image.open(frame.mask_path).convert("L").resize((width, height), Image.Resampling.NEAREST)) >= 128
        outline = mask & ~ndimage.binary_erosion(mask, iterations=2)
        out[outline] = (40, 230, 40)
    return out


def _write_outputs(out: Path, data, cfg: FitConfig, fov: float, sequence, indices, frames, instance, model, fine: _Targets, image, seconds: float, log: dict) -> dict:
    from ponymitsuba.io.images import write_png_u8
    from ponymitsuba.io.video import write_mp4
    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.metrics import mask_iou
    from ponymitsuba.scenes.camera import Camera

    camera = Camera(width=cfg.resolution, height=cfg.resolution, fov_deg=fov)
    K_crop = camera.intrinsics
    with torch.no_grad():
        rotations = model.rotations()
        weights_input = instance.clean.transfer_to_input(model.rig.weights(instance.rest_vertices))
        rest_input = torch.as_tensor(instance.similarity.apply(instance.input_mesh.vertices), dtype=torch.float32)
        posed_input = model.vertices(rest_input, weights=weights_input, rotations=rotations)
    records, pictures = [], []
    for t, index in enumerate(indices):
        number = int(sequence.indices[index])
        x0, y0, side = frames[t].crop_box
        scale = side / cfg.resolution
        crop_to_full = np.array([[scale, 0.0, x0], [0.0, scale, y0], [0.0, 0.0, 1.0]])
        projection = crop_to_full @ K_crop @ camera.world_to_camera[:3, :]
        records.append({
            "frame": number,
            "root_pose": {"axis_angle": model.root_rotation[t].tolist(), "translation": model.root_translation[t].tolist()},
            "bone_rotations_euler_xyz": rotations[t].tolist(),
            "projection": projection.tolist(),
            "crop_box": [float(x0), float(y0), float(side)],
            "full_size": [int(s) for s in frames[t].full_size],
        })
        save_mesh(out / "meshes" / f"{number:07d}.ply", TriMesh(posed_input[t].double().numpy(), instance.input_mesh.faces))
        picture = _full_frame_overlay(frames[t], image[t].numpy(), cfg.resolution)
        write_png_u8(out / "overlays" / f"{number:07d}.png", picture)
        pictures.append(picture)
    with torch.no_grad():
        lights, temperature, albedo, scale = model.lights(), float(model.rig.temperature()), model.albedo().tolist(), model.log_scale.exp().tolist()
        joints = (model.rig.joints() * model.log_scale.exp()).tolist()
    clip = {
        "crop_fov_deg": fov,
        "light": {"direction": (lights.direction / lights.direction.norm()).tolist(), "ambient": float(lights.ambient), "diffuse": float(lights.diffuse)},
        "albedo": albedo,
        "scale": scale,
        "skinning_temperature": temperature,
        "rest_joints": joints,  # the fitted rig's joints (rest units, after refinement and the tail-pivot search)
    }
    write_text_atomic(out / "poses.json", json.dumps({"config": asdict(cfg), "mesh": instance.input_mesh.name, "clip": clip, "frames": records}, indent=1))
    write_mp4(out / "overlays.mp4", pictures, fps=cfg.video_fps)
    ious = [mask_iou(image[t, ..., 3].numpy(), fine.masks[t].numpy()) for t in range(len(indices))]
    metrics = {"mask_iou": float(np.mean(ious)), "mask_iou_per_frame": ious, "seconds": seconds, "frames": len(indices), "search": log}
    if (Path(data) / "ground_truth.json").exists():
        from ponymitsuba.fit_score import score_fit

        try:
            metrics["from_files"] = score_fit(out, data)
        except InputError as err:  # e.g. ground truth of another mesh: its landmarks index other vertices
            metrics["from_files"] = {"not_scored": str(err)}
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=1))
    return metrics
