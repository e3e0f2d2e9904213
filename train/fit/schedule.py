"""The fit's schedule (the package docstring): headings, candidates, the finalists' coarse stage
and searches, the fine stage and the polish, restarts; and `fit_clip`, which runs it on a clip
and writes the outputs."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, replace
from enum import IntEnum
from functools import partial
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.backend import kernel_threads
from ponymitsuba.errors import InputError
from ponymitsuba.seeds import numbered_seed
from ponymitsuba.train.fit import searches
from ponymitsuba.train.fit.config import FitConfig
from ponymitsuba.train.fit.context import FitContext, Targets, clip_targets
from ponymitsuba.train.fit.model import ClipModel, camera_elevation_deg, depth_flipped_root, initial_albedo
from ponymitsuba.train.fit.objective import clip_loss, rgb_distance, score


class SeedStream(IntEnum):
    """The renderer's seed streams of one run of the fit (`numbered_seed(cfg.seed, stream)`).

    The Adam steps of a run take streams 1, 2, 3, ... in turn (`Optimiser`), so they pass
    through these numbers too; and the propagation and the restarts' scoring share stream 23.
    Both are kept: a fit on a fixed seed gives the same numbers as before (changing a stream
    changes every later step's samples)."""

    FINAL_RENDER = 0  # the written render (overlays, mask IoU)
    LIBRARY_MOTIONS = 5
    LEG_SWAPS = 7
    BONE_SEARCH = 11
    TAIL_ROOT = 13
    FINALIST_SCORE = 17
    POLISH_BONE_SEARCH = 19
    PROPAGATE = 23
    LEG_SIDES = 29
    RGB_CALIBRATION = 31
    DEPTH_TWIN = 37
    RESTART_SCORE = 23  # an alias of PROPAGATE (see the class docstring)


def run_seed(cfg: FitConfig, stream: int) -> int:
    """The renderer seed of `stream` (a `SeedStream` or a step number) in the run seeded `cfg.seed`."""
    return numbered_seed(cfg.seed, stream)


class PhaseClock:
    """Adds the seconds since the previous lap to `into[phase]` (the fit log's time per phase)."""

    def __init__(self, into: dict):
        self.into, self.last = into, time.perf_counter()

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.into[phase] = round(self.into.get(phase, 0.0) + now - self.last, 2)
        self.last = now


class Optimiser:
    """Adam steps of the stages of one run; counts steps so that every render gets its own seed."""

    def __init__(self, ctx: FitContext, bar):
        self.ctx, self.bar = ctx, bar
        self.calls = 0

    def run(self, model: ClipModel, params: list[dict] | torch.optim.Optimizer, steps: int, targets: Targets, articulate: bool, shade: bool) -> float:
        """`steps` Adam steps on `params` (parameter groups: a new Adam; an optimiser: it goes on
        with its moments); returns the mean loss of the last five."""
        optimiser = params if isinstance(params, torch.optim.Optimizer) else torch.optim.Adam(params, lr=self.ctx.cfg.lr)
        losses = []
        with kernel_threads(1 if self.ctx.cfg.deterministic else None):  # the steps' atomic sums in one order; the pool set once a run
            for _ in range(steps):
                optimiser.zero_grad()
                self.calls += 1
                loss, _ = clip_loss(self.ctx, model, targets, articulate, shade, run_seed(self.ctx.cfg, self.calls))
                loss.backward()
                optimiser.step()
                losses.append(float(loss.detach()))
                self.bar.update(1)
        # The last few steps' mean: one step's loss is noisy (sampled silhouettes).
        return float(np.mean(losses[-5:])) if losses else math.inf

    def settle_bones(self, model: ClipModel, bones: list[int], steps: int) -> None:
        """`steps` Adam steps (`lr` times `articulation_lr_scale`, the fine size, every term) on the
        articulation of `bones` alone, every other parameter held."""
        cfg = self.ctx.cfg
        held = torch.zeros_like(model.articulation)
        held[:, bones] = 1.0
        hook = model.articulation.register_hook(lambda grad: grad * held)
        try:
            self.run(model, torch.optim.Adam([model.articulation], lr=cfg.lr * cfg.articulation_lr_scale), steps, self.ctx.fine, True, self.ctx.shade)
        finally:
            hook.remove()


def heading_root(yaw: float, elevation_deg: float, world_to_camera: np.ndarray) -> torch.Tensor:
    """Axis-angle root rotation [3] of a heading: `yaw` (radians) about the animal's up axis, then
    turned about the camera's right axis, the animal's up towards the camera, as if the camera looked
    down on it by `elevation_deg` (for the fit's level camera, stage 1's `viewpoint_rotation` at
    azimuth -yaw). At 0 the plain yaw vector, as before the elevation (an axis-angle past pi is the
    same rotation, but Adam steps it differently)."""
    from scipy.spatial.transform import Rotation

    yaw_only = torch.tensor([0.0, float(yaw), 0.0])
    if float(elevation_deg) == 0.0:
        return yaw_only
    right = np.asarray(world_to_camera, dtype=np.float64)[0, :3]  # the camera's x axis, in world space
    tilt = Rotation.from_rotvec(right / np.linalg.norm(right) * math.radians(float(elevation_deg)))
    return torch.tensor((tilt * Rotation.from_rotvec(yaw_only.double().numpy())).as_rotvec(), dtype=torch.float32)


def stage_params(model: ClipModel, articulate: bool, shade: bool, cfg: FitConfig, lr: float | None = None,
                 articulation_lr_scale: float | None = None) -> list[dict]:
    """Adam parameter groups of a stage, at learning rate `lr` (default `cfg.lr`), the articulation's
    times `articulation_lr_scale` (default `cfg.articulation_lr_scale`)."""
    lr = cfg.lr if lr is None else float(lr)
    scale = cfg.articulation_lr_scale if articulation_lr_scale is None else float(articulation_lr_scale)
    groups = [{"params": [model.root_rotation, model.root_translation]}]
    if articulate:
        articulation = [model.articulation] + ([model.tail_bend_raw] if model.tail_bend_raw is not None else [])
        groups.append({"params": articulation, "lr": lr * scale})
        groups.append({"params": [p for p in (model.log_scale, *model.rig.parameters()) if p.requires_grad]})
    if shade:
        groups.append({"params": [model.light_direction, model.light_raw, model.albedo_raw]
                       + ([model.roughness_raw] if model.roughness_raw is not None else [])})
    return [{"lr": lr, **g} for g in groups if g["params"]]


def search_widths(cfg: FitConfig) -> tuple[int, int, int]:
    """(headings kept, candidates per heading (at most), finalists) of the schedule."""
    keep = max(1, min(cfg.candidates, cfg.hypotheses)) if cfg.candidates > 0 else 1
    per_heading = (2 if cfg.candidates > 0 else 1) * (cfg.library_motions if cfg.pose_library else 1)
    return keep, per_heading, min(max(1, cfg.coarse_candidates), keep * per_heading)


def finalist_reruns(cfg: FitConfig) -> int:
    """Reruns of the first finalist that the schedule makes (`FitConfig.finalist_reruns`, only with `finish_finalists`)."""
    return int(cfg.finalist_reruns) if cfg.finish_finalists else 0


def run_length(cfg: FitConfig) -> int:
    """Adam steps of one run of the schedule (the progress bar's unit)."""
    keep, per_heading, finalist_count = search_widths(cfg)
    finalist_count += finalist_reruns(cfg)
    raced = race_steps(cfg) if cfg.finish_finalists else 0
    fine = finalist_count * raced + cfg.fine_steps - raced + cfg.polish_steps
    fine += 2 * int(cfg.depth_twin_steps)  # `_Run.depth_twin`: the twin's steps and the fit's beside them
    fine += (len(searches.LEG_PAIRS) + 2) * int(cfg.leg_side_steps)  # `_Run.leg_sides`: a copy per pair, the winner's steps beside them and after
    return cfg.hypotheses * cfg.hypothesis_steps + (keep * per_heading * cfg.candidate_steps if cfg.candidates > 0 else 0) + finalist_count * cfg.coarse_steps + fine


def race_steps(cfg: FitConfig) -> int:
    """Fine steps every finalist gets before the choice (`FitConfig.fine_race_steps`; 0 there: the whole fine stage)."""
    return cfg.fine_steps if cfg.fine_race_steps <= 0 else min(int(cfg.fine_race_steps), cfg.fine_steps)


MOVES = ("tail_root", "bone_search", "leg_swaps", "propagated", "leg_sides", "depth_twin")
"""The discrete moves' entries of the fit log, one list each per finalist (the written one's in `search`)."""


def new_moves() -> dict[str, list]:
    return {name: [] for name in MOVES}


class FineStage:
    """One finalist's fine stage at full resolution and `fine_lr`: its Adam (kept between the
    race and the rest of the stage), the steps it has made and its scores along the way."""

    def __init__(self, run: _Run, model: ClipModel):
        self.run, self.model = run, model
        self.optimiser = torch.optim.Adam(stage_params(model, True, run.ctx.shade, run.cfg, lr=run.cfg.fine_lr))
        self.steps, self.scores = 0, []

    def step(self, steps: int) -> None:
        """`steps` more steps, the finalist scored every `fine_score_every` of them (the log's `fine_scores`)."""
        cfg, ctx = self.run.cfg, self.run.ctx
        end = self.steps + steps
        every = cfg.fine_score_every if cfg.fine_score_every > 0 else end
        while self.steps < end:
            chunk = min(every - self.steps % every, end - self.steps)
            self.run.steps.run(self.model, self.optimiser, chunk, ctx.fine, True, ctx.shade)
            self.steps += chunk
            if cfg.fine_score_every > 0 and (self.steps % every == 0 or self.steps == cfg.fine_steps):
                self.scores.append({"steps": self.steps, "loss": score(ctx, self.model, run_seed(cfg, SeedStream.FINALIST_SCORE))})
        self.run.clock.lap("fine")


class _Run:
    """One run of the schedule: its context, steps, log and clock."""

    def __init__(self, ctx: FitContext, bar):
        self.ctx, self.cfg = ctx, ctx.cfg
        self.steps = Optimiser(ctx, bar)
        self.log = {"headings": [], "candidates": [], "library_poses": [], "finalists": [], **new_moves(), "seconds": {}}
        self.clock = PhaseClock(self.log["seconds"])

    def new_model(self, root_rotation: torch.Tensor, root_translation: torch.Tensor) -> ClipModel:
        model = ClipModel(self.ctx.instance, self.ctx.frames, self.cfg.refine_rig, self.ctx.proportions, self.cfg.max_angle_deg,
                          roughness=self.cfg.pbr.roughness if self.cfg.fits_roughness else None, tail_strand=self.ctx.tail_strand,
                          tail_max_angle_deg=self.ctx.tail_max_angle_deg, symmetric_rig=self.cfg.symmetric_rig,
                          tail_bend_deg=self.cfg.tail_bend_deg, tail_bend_multiplier=self.cfg.tail_bend_multiplier)
        with torch.no_grad():
            model.root_rotation.copy_(root_rotation)
            model.root_translation.copy_(root_translation)
            model.albedo_raw.copy_(initial_albedo(self.ctx.fine))
        return model

    def search(self, phase: str, move, model: ClipModel, targets: Targets, stream: SeedStream):
        """One discrete move (a `searches` function) with its seed; its time goes to `phase`."""
        from ponymitsuba.render import release_scenes

        result = move(self.ctx, model, targets, run_seed(self.cfg, stream))
        release_scenes(self.ctx.frames)  # the search's large batch scenes would slow every later step
        self.clock.lap(phase)
        return result

    def headings(self) -> list[tuple[float, int, ClipModel]]:
        """Every initial yaw (seen from `heading_elevation_deg` above), fitted briefly (root pose, masks,
        coarse size); best first."""
        cfg, frames, headings = self.cfg, self.ctx.frames, []
        for h in range(cfg.hypotheses):
            root = heading_root(2.0 * math.pi * h / cfg.hypotheses, cfg.heading_elevation_deg, self.ctx.world_to_camera)
            model = self.new_model(root.expand(frames, 3), torch.zeros(frames, 3))
            loss = self.steps.run(model, stage_params(model, False, False, cfg), cfg.hypothesis_steps, self.ctx.coarse, False, False)
            headings.append((loss, h, model))
            self.log["headings"].append({"yaw_deg": 360.0 * h / cfg.hypotheses, "loss": loss})
        self.clock.lap("headings")
        headings.sort(key=lambda item: item[0])
        return headings

    def finalists(self, headings) -> list[tuple[int | None, ClipModel]]:
        """The best headings and their depth-flipped twins, each from its best library motions,
        fitted briefly with articulation and shading; the lowest-loss ones, each with its index in
        the log's `candidates` (None: no candidates stage)."""
        cfg, ctx, shade = self.cfg, self.ctx, self.ctx.shade
        keep, _, finalist_count = search_widths(cfg)
        if cfg.candidates <= 0:
            return [(None, headings[0][2])]
        tried = []
        for _, h, heading in headings[:keep]:
            for flipped in (False, True):
                root = depth_flipped_root(heading.root_rotation, ctx.world_to_camera) if flipped else heading.root_rotation.detach()
                motions = [(None, {"adopted": False})]
                if cfg.pose_library:
                    start = self.new_model(root, heading.root_translation.detach())  # rest articulation: what a motion must beat
                    best = partial(searches.library_motions, count=cfg.library_motions)
                    motions = self.search("pose_library", best, start, ctx.coarse, SeedStream.LIBRARY_MOTIONS) or motions
                for motion, info in motions:
                    candidate = self.new_model(root, heading.root_translation.detach())
                    if motion is not None:
                        with torch.no_grad():
                            candidate.articulation.copy_(motion)
                    self.log["library_poses"].append(info)
                    params = stage_params(candidate, True, shade, cfg, articulation_lr_scale=cfg.candidate_articulation_lr_scale)
                    loss = self.steps.run(candidate, params, cfg.candidate_steps, ctx.coarse, True, shade)
                    self.clock.lap("candidates")
                    self.log["candidates"].append({"yaw_deg": 360.0 * h / cfg.hypotheses, "depth_flipped": flipped, "motion": len(self.log["library_poses"]) - 1, "loss": loss})
                    tried.append((loss, len(tried), candidate))
        return [(index, candidate) for _, index, candidate in sorted(tried, key=lambda item: item[:2])[:finalist_count]]

    def calibrate_rgb(self, model: ClipModel) -> None:
        """Weigh the RGB loss of the rest of the run by the clip's own colour residual (`FitConfig.rgb_level`),
        measured on `model` (the best candidate); the log's `rgb_weight` says what was measured and chosen."""
        cfg = self.cfg
        if cfg.rgb_level is None or not self.ctx.shade:
            return
        residual = rgb_distance(self.ctx, model, run_seed(cfg, SeedStream.RGB_CALIBRATION))
        weight = cfg.calibrated_rgb_weight(residual)
        self.log["rgb_weight"] = {"residual": residual, "weight": weight}
        self.ctx = copy.copy(self.ctx)  # the same targets and meshes (`replace` would build the search mesh again)
        self.ctx.cfg = self.cfg = replace(cfg, rgb_weight=weight, rgb_level=None)
        self.steps.ctx = self.ctx
        self.clock.lap("candidates")

    def model_from(self, state: dict) -> ClipModel:
        """A new model with the state `state` (a `ClipModel.state_dict()`): a finalist rerun from the first
        finalist's start, a copy of the winner for the leg-side test."""
        model = self.new_model(state["root_rotation"], state["root_translation"])
        model.load_state_dict(state)
        return model

    def coarse(self, candidate: ClipModel, moves: dict) -> None:
        """The coarse stage in two halves, each followed by the discrete moves that are on."""
        cfg, ctx = self.cfg, self.ctx
        params = stage_params(candidate, True, ctx.shade, cfg)
        half = cfg.coarse_steps // 2
        for stage_steps in (half, cfg.coarse_steps - half):
            self.steps.run(candidate, params, stage_steps, ctx.coarse, True, ctx.shade)
            self.clock.lap("coarse")
            if cfg.tail_root_search and (not moves["tail_root"] or (cfg.strand_tail_side and ctx.tail_strand is not None)):
                moves["tail_root"].append(self.search("tail_root_search", searches.search_tail_root, candidate, ctx.fine, SeedStream.TAIL_ROOT))
            if cfg.bone_search:
                moves["bone_search"].append(self.search("bone_search", searches.search_bones, candidate, ctx.fine, SeedStream.BONE_SEARCH))
            if cfg.leg_swaps:
                moves["leg_swaps"].append(self.search("leg_swaps", searches.swap_legs_where_better, candidate, ctx.fine, SeedStream.LEG_SWAPS))
            if cfg.propagate_reach > 0:
                moves["propagated"].append(self.search("propagate", searches.propagate_parts, candidate, ctx.fine, SeedStream.PROPAGATE))

    def depth_twin(self, model: ClipModel, fine: FineStage, moves: dict) -> None:
        """The test of the finished `model`'s depth twin (`FitConfig.depth_twin_steps`): the twin
        (`searches.make_depth_twin`) fitted as many fine steps, with its own Adam, as `model` makes
        meanwhile (its fine stage's Adam); the lower score of the two, by one render, is kept in `model`."""
        cfg, ctx = self.cfg, self.ctx
        steps = int(cfg.depth_twin_steps)
        twin = self.model_from(model.state_dict())
        searches.make_depth_twin(ctx, model, twin)
        self.steps.run(twin, stage_params(twin, True, ctx.shade, cfg, lr=cfg.fine_lr), steps, ctx.fine, True, ctx.shade)
        self.steps.run(model, fine.optimiser, steps, ctx.fine, True, ctx.shade)
        entry = searches.keep_depth_side(ctx, model, twin, run_seed(cfg, SeedStream.DEPTH_TWIN))
        if entry["adopted"]:
            fine.optimiser = torch.optim.Adam(stage_params(model, True, ctx.shade, cfg, lr=cfg.fine_lr))  # the fit's moments were of its own side
        moves["depth_twin"].append({**entry, "steps": steps})
        self.clock.lap("depth_twin")  # both sides' steps and their scores

    def leg_sides(self, model: ClipModel, fine: FineStage, moves: dict) -> None:
        """The test of each leg pair's other side (`FitConfig.leg_side_steps`) on the finished `model`:
        a copy per pair with the pair exchanged, fitted as many fine steps as `model` makes meanwhile
        (its fine stage's Adam), each frame's side chosen by the shading (`searches.choose_leg_sides`),
        then as many steps again so the pair's new bones settle with the rest of the pose."""
        cfg, ctx = self.cfg, self.ctx
        steps = int(cfg.leg_side_steps)
        exchanged = {}
        for pair in searches.LEG_PAIRS:
            other = self.model_from(model.state_dict())
            with torch.no_grad():
                other.articulation.copy_(searches.mirrored_legs(model.articulation.detach(), (pair,)))
            if cfg.leg_side_settle == "pair":
                self.steps.settle_bones(other, searches.pair_bones(pair), steps)
            else:
                self.steps.run(other, stage_params(other, True, ctx.shade, cfg, lr=cfg.fine_lr), steps, ctx.fine, True, ctx.shade)
            exchanged[pair] = other
        self.clock.lap("leg_sides")
        fine.step(steps)
        moves["leg_sides"].append(self.search("leg_sides", partial(searches.choose_leg_sides, exchanged=exchanged), model, ctx.fine, SeedStream.LEG_SIDES))
        fine.step(steps)  # also when nothing was taken: the same steps in every run (the progress bar's count)

    def polish(self, candidate: ClipModel, moves: dict) -> None:
        """The optional polish after the fine stage: a bone search at the fine size, then `polish_steps` steps."""
        cfg, ctx = self.cfg, self.ctx
        if cfg.polish_steps > 0:
            if cfg.bone_search:
                moves["bone_search"].append(self.search("bone_search", searches.search_bones, candidate, ctx.fine, SeedStream.POLISH_BONE_SEARCH))
            params = stage_params(candidate, True, ctx.shade, cfg, lr=cfg.fine_lr)  # the fine stage's groups, a new Adam
            self.steps.run(candidate, params, cfg.polish_steps, ctx.fine, True, ctx.shade)
            self.clock.lap("polish")


def fit_once(ctx: FitContext, bar) -> tuple[ClipModel, dict]:
    """One run of the schedule (the package docstring) with `ctx.cfg.seed`; returns the fitted model and its log."""
    cfg = ctx.cfg
    torch.manual_seed(cfg.seed)
    run = _Run(ctx, bar)
    finished = []
    raced_whole = cfg.races_whole_fine_stage
    finalists = run.finalists(run.headings())
    run.calibrate_rgb(finalists[0][1])
    cfg = run.cfg
    reruns = finalist_reruns(cfg)
    first = {name: value.detach().clone() for name, value in finalists[0][1].state_dict().items()} if reruns else None
    for rank in range(len(finalists) + reruns):
        index, candidate = finalists[rank] if rank < len(finalists) else (finalists[0][0], run.model_from(first))
        moves = new_moves()
        run.coarse(candidate, moves)
        fine = FineStage(run, candidate)
        if cfg.finish_finalists:
            fine.step(race_steps(cfg))
            if raced_whole:
                run.polish(candidate, moves)
        loss = score(run.ctx, candidate, run_seed(cfg, SeedStream.FINALIST_SCORE))  # every finalist by the same render
        finished.append((loss, rank, candidate, moves, fine))
        run.log["finalists"].append({"candidate_rank": rank if rank < len(finalists) else 0, "candidate": index, "rerun": rank >= len(finalists),
                                     "loss": loss, "fine_steps": fine.steps})
    _, chosen, model, moves, fine = min(finished, key=lambda item: item[:2])
    if not raced_whole:  # the winner of the race (or, with finish_finalists off, of the coarse stage) goes on
        fine.step(cfg.fine_steps - fine.steps)
        run.polish(model, moves)
    if cfg.depth_twin_steps > 0:  # on the finished fit: its mirror through the image plane, settled, by the loss
        run.depth_twin(model, fine, moves)
    if cfg.leg_side_steps > 0:  # on the finished fit: each side settled from there compares by the shading
        run.leg_sides(model, fine, moves)
    run.log.update(moves)  # the searches' choices of the finalist that was written
    run.log["finalist"] = chosen
    run.log["camera_elevation_deg"] = [round(float(e), 2) for e in camera_elevation_deg(model.root_rotation, run.ctx.world_to_camera)]
    run.log["fine_scores"] = [entry[4].scores for entry in finished]  # per finalist (`fine_score_every`)
    return model, run.log


def crop_fov(frame_fov_deg: float | None, frames) -> float:
    """The horizontal field of view of the clip's crops (degrees), see `FitConfig.frame_fov_deg`."""
    from ponymitsuba.scenes.camera import DEFAULT_FOV_DEG

    if frame_fov_deg is None:
        return DEFAULT_FOV_DEG
    if not 0.0 < frame_fov_deg < 180.0:
        raise InputError(f"fit: frame_fov_deg must be in (0, 180), got {frame_fov_deg}")
    ratio = float(np.median([f.crop_box[2] / f.full_size[0] for f in frames]))
    return math.degrees(2.0 * math.atan(math.tan(math.radians(frame_fov_deg) / 2.0) * ratio))


def prepare_fit_instance(mesh: str, cfg: FitConfig):
    """The instance the fit poses for `mesh` (a path or 'builtin[:SEED]'; cleaned, decimated to
    about `cfg.fit_faces` when larger, rigged and skinned as the public code), and whether its
    proportions are fitted (`cfg.proportions`; None: for the built-in animal)."""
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


@dataclass
class FitInputs:
    """What a fit of one clip works from: its context, and the clip's frames as loaded (for the outputs)."""

    ctx: FitContext
    sequence: object
    """The clip (`data.clips.load_sequence`)."""
    indices: list[int]
    """The frames fitted (the first `FitConfig.frames`)."""
    frames: list
    """Those frames (`sequence.frame(i)`)."""


def fit_inputs(data: str | Path, mesh: str, cfg: FitConfig) -> FitInputs:
    """Load the clip in `data` and prepare the instance `mesh` (a path or 'builtin[:SEED]') for a fit with `cfg`."""
    from ponymitsuba.data.clips import ClipDataConfig, load_sequence
    from ponymitsuba.scenes.camera import Camera

    sequence = load_sequence(data, ClipDataConfig(resolution=cfg.resolution))
    indices = list(range(len(sequence)))[: cfg.frames]
    if not indices:
        raise InputError("no frames to fit", data)
    frames = [sequence.frame(i) for i in indices]
    instance, proportions = prepare_fit_instance(mesh, cfg)
    fov = crop_fov(cfg.frame_fov_deg, frames)
    world_to_camera = Camera(width=cfg.resolution, height=cfg.resolution).world_to_camera  # the same at every size
    ctx = FitContext(cfg, instance, fov, proportions, clip_targets(frames, cfg.resolution), clip_targets(frames, cfg.coarse_resolution), world_to_camera)
    return FitInputs(ctx, sequence, indices, frames)


def fit_clip(data: str | Path, mesh: str, out: str | Path, cfg: FitConfig | None = None, show_progress: bool = True) -> dict:
    """Fit the clip in `data` with the instance `mesh` (a path or 'builtin[:SEED]'); returns the metrics."""
    from ponymitsuba.dataset.jobs import progress_bar
    from ponymitsuba.train.fit.outputs import write_outputs

    cfg = cfg or FitConfig()
    cfg.validate()
    torch.manual_seed(cfg.seed)  # (each run of the schedule seeds again with its own)
    out = Path(out)
    inputs = fit_inputs(data, mesh, cfg)
    ctx = inputs.ctx
    started = time.perf_counter()
    runs, log_restarts = [], []
    with progress_bar(run_length(cfg) * cfg.restarts, "fit", disable=not show_progress, unit="step") as bar:
        for restart in range(cfg.restarts):
            run_started = time.perf_counter()
            candidate, run_log = fit_once(replace(ctx, cfg=replace(cfg, seed=cfg.seed + restart)), bar)
            loss = score(ctx, candidate, run_seed(cfg, SeedStream.RESTART_SCORE))  # every run by the same render
            runs.append((loss, restart, candidate, run_log))
            log_restarts.append({"seed": cfg.seed + restart, "loss": loss, "seconds": round(time.perf_counter() - run_started, 2)})
    _, chosen, model, log = min(runs, key=lambda item: item[:2])
    log["restarts"], log["restart"] = log_restarts, chosen
    with torch.no_grad():
        _, image = clip_loss(ctx, model, ctx.fine, True, ctx.shade, run_seed(cfg, SeedStream.FINAL_RENDER))
    seconds = time.perf_counter() - started
    return write_outputs(out, data, ctx, inputs.sequence, inputs.indices, inputs.frames, model, image, seconds, log)
