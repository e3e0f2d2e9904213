"""Stage 1: the per-frame reconstruction model (SPEC section 6; MagicPony-like, the teacher).

One step: a batch of clips (K frames each) -> `PerFrameModel` (encoder,
viewpoint hypotheses, light, albedo, per-clip shape deformation, bone
features -> articulation, skinning) -> Mitsuba renders the chosen hypothesis
of every frame in "shading" mode (colour for the RGB loss, soft alpha for the
mask losses) with the SPEC crop camera -> the losses of SPEC section 5 plus
temporal smoothness over each clip.

Viewpoint hypotheses (`HypothesisConfig`; the public code's iteration
counts scaled to CPU-sized runs):

* `mode="sample"` (the public code): one hypothesis per frame is rendered:
  a balanced random one (every hypothesis gets F/H frames), or, from
  `best_start` on and for a growing fraction of the frames, the one with the
  lowest predicted loss. Its losses are weighted by H times its probability
  softmax(-predicted_loss / T) (detached; uniform during the first
  `uniform_steps`), so that hypotheses the head has learnt are wrong barely
  train, and the head regresses the rendered loss
  (`losses.hypothesis_score_loss`).
* `mode="all"`: every hypothesis of every frame is rendered (H times the
  rendering cost) and the loss is the probability-weighted sum over them.
* `mode="proxy"` (ours; the quick preset): every hypothesis of every frame is
  scored without rendering by `losses.silhouette_chamfer` (its projected
  vertices against the target mask); Mitsuba renders the best-scoring one,
  the chamfer (weight `losses.proxy`) trains the hypotheses Mitsuba does not
  render, and -predicted_loss learns to classify the best one. Only the
  batch's first `render_clips` clips are rendered; the others train through
  the chamfer alone, which costs milliseconds where Mitsuba's backward pass
  costs about a second per 10-frame clip on a CPU.

At evaluation the hypothesis with the lowest predicted loss is rendered,
after `refine.steps` steps of the renderer-free silhouette refinement of
`model.refine` when that is > 0 (the quick preset: 100); `evaluate` reports
the IoU with it (``mask_iou``) and without it (``mask_iou_network``).

Data: `build_datasets(DIR)` reads the clip folders of DIR/clips (a `render
dataset` folder) or of DIR itself, holds out the last `data.heldout_clips`
of them (sorted by name), and keeps the decoded clips in memory. Random
horizontal flips are drawn per clip from the step's render seed, so a step
is a deterministic function of (model, batch, render_seed).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ponymitsuba import losses as L
from ponymitsuba.errors import InputError
from ponymitsuba.model.articulation import ArticulationConfig
from ponymitsuba.model.deformation import DeformationConfig
from ponymitsuba.model.encoder import EncoderConfig, srgb_encode
from ponymitsuba.model.heads import AlbedoConfig, ViewpointConfig
from ponymitsuba.model.per_frame import PerFrameModel, PerFrameModelConfig
from ponymitsuba.model.refine import SilhouetteRefineConfig
from ponymitsuba.scenes.pbr import PbrOptions
from ponymitsuba.train.task import (
    ExperimentConfig,
    StepOutput,
    TrainerConfig,
    TrainTask,
    register_preset,
    register_task,
)

__all__ = [
    "HypothesisConfig",
    "Stage1Config",
    "Stage1DataConfig",
    "Stage1LossConfig",
    "Stage1RenderConfig",
    "Stage1Task",
    "full_preset",
    "quick_preset",
]


# --------------------------------------------------------------------------- configuration


@dataclass
class Stage1DataConfig:
    """Which clips, how they are cropped, and the held-out split."""

    clips_subdir: str = "clips"
    """Clip folders are read from DATA/<clips_subdir> when it exists (a `render dataset` folder), else from DATA."""

    resolution: int = 128
    """R: crop side in pixels (the model's input and the render size)."""

    clip_length: int = 10
    """K: frames per clip (the public code: 10)."""

    margin: float = 0.2
    """Crop margin around the mask box (`ClipDataConfig.margin`); the model's nominal depth follows it."""

    heldout_clips: int = 8
    """The last this many clip folders (sorted by name) are held out for evaluation (0: none)."""

    max_train_clips: int | None = None
    """Use at most this many training folders (None: all others)."""

    flip: float = 0.5
    """Probability of a horizontal flip of a clip at each step (drawn from the step's render seed)."""

    cache: bool = True
    """Decode every clip once and keep it in memory (48 clips x 10 frames at 128 px: about 60 MB)."""


@dataclass
class Stage1RenderConfig:
    """How Mitsuba renders the training frames."""

    mode: str = "shading"
    """"shading" (mask + Lambertian colour: trains light and albedo), "pbr" (physically based: shadows,
    sky, the BSDF of `pbr`, frame by frame through Mitsuba's projective integrators; trains the
    predicted light (direction, ambient as the sky's radiance, diffuse as the sun's intensity) and
    albedo; many times slower a step, docs/rendering.md) or "mask" (no RGB loss)."""

    pbr: PbrOptions = field(default_factory=PbrOptions)
    """Options of the "pbr" mode (`scenes.pbr.PbrOptions`), e.g. `--set render.pbr.integrator=direct_projective`;
    unused in the other modes. The BSDF's parameters are the options' (not learnt in stage 1)."""

    spp: int = 4
    """Samples per pixel of the primal image."""

    spp_grad: int = 4
    """Samples per pixel of the interior derivative."""

    silhouette_samples: int = 4096
    """Silhouette samples per frame for the visibility derivative."""

    eval_seed: int = 0
    """Render seed of evaluation (fixed, so that evaluations are comparable)."""


@dataclass
class HypothesisConfig:
    """Training of the viewpoint hypotheses (the public code's schedule, in steps)."""

    mode: str = "sample"
    """"sample": render one hypothesis per frame, chosen as the public code does; "all": render every hypothesis
    (H x the rendering cost); "proxy": render the hypothesis with the lowest `losses.silhouette_chamfer` (ours: every
    hypothesis is scored without rendering it, and the predicted losses regress that score)."""

    proxy_points: int = 400
    """Proxy mode: mesh vertices (evenly sub-sampled) projected per hypothesis."""

    proxy_targets: int = 256
    """Proxy mode: target-mask pixels sampled per frame (from the step's render seed)."""

    explore: float = 0.0
    """Proxy mode: fraction of frames that render a random hypothesis instead of the best-scoring one."""

    render_clips: int | None = None
    """Proxy mode: render only the batch's first this many clips through Mitsuba; the others train through the
    proxy score alone (more clips per step for the viewpoint at little cost). None: render every clip."""

    score_target: str = "classify"
    """Proxy mode: "classify" trains -predicted_loss as the logits of which hypothesis scores best (cross-entropy);
    "regress" regresses each predicted loss to its proxy score (as the public code regresses rendered losses)."""

    uniform_steps: int = 300
    """Loss weights use uniform probabilities up to this step, then blend to the learnt ones over as many steps
    (public code: 2000)."""

    best_start: int = 500
    """From this step a growing fraction of frames renders its best hypothesis instead of a random one (public: 6000)."""

    best_ramp: int = 500
    """Steps over which that fraction grows from 0 to best_fraction (public: 2000)."""

    best_fraction: float = 0.8
    """Largest fraction of frames that render their best hypothesis (public: 0.8)."""

    temperature_steps: float = 100.0
    """Probability temperature T = 1 / clip(step / temperature_steps, 1, 100) (public: 1000)."""


@dataclass
class Stage1LossConfig:
    """Loss weights (SPEC section 5; the public code's values) and options."""

    mask: float = L.DEFAULT_WEIGHTS["mask"]
    """Mask L2."""

    mask_inv_dt: float = L.DEFAULT_WEIGHTS["mask_inv_dt"]
    """(1 - M_pred) x interior DT of the target (missing coverage deep inside the target)."""

    mask_dt: float = L.DEFAULT_WEIGHTS["mask_dt"]
    """M_pred x exterior DT of the target (coverage far outside it; the public code: 0)."""

    rgb: float = L.DEFAULT_WEIGHTS["rgb"]
    """Weight of the RGB loss (by default L1 on the intersection of the eroded masks)."""

    rgb_kind: str = "l1"
    """Distance of the RGB loss (`losses.image_loss`): "l1", "l2", "charbonnier", "ssim", "ms_ssim" or "gradient"."""

    rgb_space: str = "linear"
    """Colour space of the RGB loss: "linear" or "srgb"."""

    rgb_region: str = "mask"
    """Pixels of the RGB loss: "mask" (the eroded intersection of the predicted and target masks, mean over the whole
    crop as the public code) or "full" (the whole crop, render and target both composited over black)."""

    erode: int = 1
    """Erosion (pixels) of the mask intersection for the RGB loss."""

    def image_loss_settings(self) -> L.ImageLossSettings:
        """The RGB loss's `losses.ImageLossSettings` (raises `InputError` naming an unknown kind, space or region)."""
        return L.ImageLossSettings(kind=self.rgb_kind, space=self.rgb_space, region=self.rgb_region, erode=int(self.erode),
                                   normalise="image").validate("losses")

    articulation_smooth: float = L.DEFAULT_WEIGHTS["articulation_smooth"]
    """MSE of consecutive articulation velocities over each clip."""

    articulation_reg: float = L.DEFAULT_WEIGHTS["articulation_reg"]
    """mean(xi^2) of the bone angles."""

    deformation_reg: float = L.DEFAULT_WEIGHTS["deformation_reg"]
    """mean(dV^2) of the shape offsets."""

    hypothesis_score: float = 1.0
    """Regression of each rendered hypothesis' predicted loss to its loss (public: logit_loss_weight 1)."""

    proxy: float = 0.0
    """Proxy mode: weight of the mean silhouette chamfer of every hypothesis of every frame (the only loss of the
    hypotheses and clips that Mitsuba does not render)."""


@dataclass
class Stage1Config(ExperimentConfig):
    """Stage 1: the per-frame model trained through Mitsuba on clips."""

    stage: str = "stage1"
    """Registry key of the task."""

    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    """The training loop."""

    data: Stage1DataConfig = field(default_factory=Stage1DataConfig)
    """Clips and the held-out split."""

    model: PerFrameModelConfig = field(default_factory=PerFrameModelConfig)
    """The per-frame model."""

    render: Stage1RenderConfig = field(default_factory=Stage1RenderConfig)
    """Mitsuba settings."""

    hypotheses: HypothesisConfig = field(default_factory=HypothesisConfig)
    """Training of the viewpoint hypotheses."""

    losses: Stage1LossConfig = field(default_factory=Stage1LossConfig)
    """Loss weights."""

    refine: SilhouetteRefineConfig = field(default_factory=SilhouetteRefineConfig)
    """Prediction (evaluation): per-frame refinement of the chosen hypothesis by the silhouette chamfer against the
    frame's mask (`model.refine`; steps 0: the network's pose as it is). Training does not use it."""

    torch_threads: int | None = 1
    """torch intra-op threads set when the task is built (None: leave torch's setting). On a shared 2-core CPU one
    thread is 5-20x faster for these small networks: OpenMP threads spin-wait for a busy core. Mitsuba keeps its own
    thread pool."""


# --------------------------------------------------------------------------- data


class _ClipSet(torch.utils.data.Dataset):
    """A `ClipDataset` whose items carry the interior distance transform (and, optionally, decoded once).

    Items: the `ClipDataset` keys, with ``dts_inside`` [K, 1, R, R] (mask pixels' distance to the background / R)
    computed by `losses.interior_distance_transform` where the loader does not give it.
    """

    def __init__(self, clips, cache: bool):
        self.clips = clips
        self.folders = [s.folder for s in clips.sequences]
        self._cache = [self._load(i) for i in range(len(clips))] if cache else None

    def _load(self, index: int) -> dict:
        item = self.clips[index]
        if "dts_inside" not in item:
            item["dts_inside"] = L.interior_distance_transform(item["masks"])
        return item

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> dict:
        if self._cache is None:
            return self._load(index)
        return dict(self._cache[index])


def _clip_folders(data_dir: Path, cfg: Stage1DataConfig) -> list[Path]:
    from ponymitsuba.data.clips import sequence_folders

    root = data_dir / cfg.clips_subdir if (data_dir / cfg.clips_subdir).is_dir() else data_dir
    return sequence_folders(root)


def split_clip_folders(data_dir: Path, cfg) -> tuple[list[Path], list[Path]]:
    """(training, held-out) clip folders of DATA: the last `cfg.heldout_clips` (sorted by name) held out, at most
    `cfg.max_train_clips` of the others (a data config with clips_subdir, heldout_clips and max_train_clips)."""
    folders = _clip_folders(Path(data_dir), cfg)
    heldout = folders[len(folders) - cfg.heldout_clips:] if cfg.heldout_clips > 0 else []
    train = folders[: len(folders) - len(heldout)]
    if cfg.max_train_clips is not None:
        train = train[: cfg.max_train_clips]
    if not train:
        raise InputError(f"no training clips: {len(folders)} clip folders, {cfg.heldout_clips} held out", data_dir)
    return train, heldout


def _pixels(batch_tensor: torch.Tensor) -> torch.Tensor:
    """[N, K, C, R, R] -> [N K, C, R, R]."""
    return batch_tensor.reshape((-1,) + batch_tensor.shape[2:])


# --------------------------------------------------------------------------- the task


def _core(model: torch.nn.Module) -> PerFrameModel:
    """The PerFrameModel inside a DDP wrapper (for its buffers; the forward goes through the wrapper)."""
    return getattr(model, "module", model)


class Stage1Task(TrainTask):
    """The stage-1 `TrainTask`: model, clips, and the rendering losses of one step."""

    config: Stage1Config

    def __init__(self, config: Stage1Config):
        super().__init__(config)
        if config.torch_threads:
            torch.set_num_threads(int(config.torch_threads))
        if config.hypotheses.mode not in ("sample", "all", "proxy"):
            raise InputError(f"hypotheses.mode must be 'sample', 'all' or 'proxy', got {config.hypotheses.mode!r}")
        if config.render.mode not in ("shading", "pbr", "mask"):
            raise InputError(f"render.mode must be 'shading', 'pbr' or 'mask' for training, got {config.render.mode!r}")
        if config.render.mode == "pbr":
            config.render.pbr.validate()
        if config.hypotheses.render_clips is not None and (config.hypotheses.mode != "proxy" or config.hypotheses.render_clips < 1):
            raise InputError("hypotheses.render_clips needs hypotheses.mode 'proxy' and a value >= 1 (the other modes render every clip)")
        if config.hypotheses.score_target not in ("classify", "regress"):
            raise InputError(f"hypotheses.score_target must be 'classify' or 'regress', got {config.hypotheses.score_target!r}")
        config.losses.image_loss_settings()  # raises on an unknown rgb_kind, rgb_space or rgb_region
        config.refine.validate()
        self._instance = None

    # ----------------------------------------------------------------- building

    def instance(self):
        """The animal of the model (prepared once per task)."""
        if self._instance is None:
            from ponymitsuba.instance import prepare_instance

            self._instance = prepare_instance(self.config.model.instance, skinning=self.config.model.skinning)
        return self._instance

    def build_model(self) -> PerFrameModel:
        cfg = self.config
        model_cfg = dataclasses.replace(cfg.model, crop_margin=cfg.data.margin)  # the nominal depth must match the crops
        return PerFrameModel(model_cfg, cfg.data.resolution, self.instance())

    def build_datasets(self, data_dir: Path):
        from ponymitsuba.data.clips import ClipDataConfig, ClipDataset

        cfg = self.config.data
        train, heldout = split_clip_folders(Path(data_dir), cfg)
        clip_cfg = ClipDataConfig(resolution=cfg.resolution, margin=cfg.margin, clip_length=cfg.clip_length)
        train_set = _ClipSet(ClipDataset(train, clip_cfg), cfg.cache)
        heldout_set = _ClipSet(ClipDataset(heldout, clip_cfg), cfg.cache) if heldout else None
        return train_set, heldout_set

    # ----------------------------------------------------------------- one step

    def _render(self, vertices, faces, cameras, lights, albedo, settings):
        """Mitsuba, through the bridge (one method, so that the training benchmark can time it)."""
        from ponymitsuba.render import render

        return render(vertices, faces, cameras, lights, albedo, settings)

    def _settings(self, seed: int, mode: str | None = None):
        from ponymitsuba.render import RenderSettings

        r, res = self.config.render, self.config.data.resolution
        mode = mode or r.mode
        extra = {"pbr": r.pbr} if mode == "pbr" else {}  # (the other modes' settings as before)
        return RenderSettings(width=res, height=res, mode=mode, spp=r.spp, spp_grad=r.spp_grad,
                              silhouette_samples=r.silhouette_samples, seed=int(seed), **extra)

    def _probabilities(self, predicted_loss: torch.Tensor, step: int) -> torch.Tensor:
        """[F, H] hypothesis probabilities (detached): softmax(-predicted / T), blended from uniform early on."""
        hyp = self.config.hypotheses
        temperature = 1.0 / float(np.clip(step / max(hyp.temperature_steps, 1e-9), 1.0, 100.0))
        learnt = torch.softmax(-predicted_loss.detach() / temperature, dim=1)
        uniform_weight = float(np.clip(1.0 - (step - hyp.uniform_steps) / max(hyp.uniform_steps, 1), 0.0, 1.0))
        return uniform_weight / predicted_loss.shape[1] + (1.0 - uniform_weight) * learnt

    def _choose(self, probabilities: torch.Tensor, step: int, generator: torch.Generator) -> torch.Tensor:
        """[F, S] hypothesis indices to render: S = 1 (sample mode) or H (all)."""
        frames, hypotheses = probabilities.shape
        if self.config.hypotheses.mode == "all":
            return torch.arange(hypotheses).expand(frames, hypotheses)
        hyp = self.config.hypotheses
        balanced = torch.randperm(frames, generator=generator) % hypotheses  # every hypothesis gets F/H frames
        best_fraction = float(np.clip((step - hyp.best_start) / max(hyp.best_ramp, 1), 0.0, hyp.best_fraction))
        use_best = torch.randperm(frames, generator=generator).float() / frames < best_fraction
        index = torch.where(use_best, probabilities.argmax(1), balanced)
        return index[:, None]

    def _proxy_scores(self, core: PerFrameModel, out: dict, batch: dict, generator: torch.Generator) -> torch.Tensor:
        """[F, H] `losses.silhouette_chamfer` of every hypothesis against the frame's target mask."""
        from ponymitsuba.model.articulation import project_to_pixels

        hyp, res = self.config.hypotheses, self.config.data.resolution
        count = out["rest_vertices"].shape[1]
        vertex_index = torch.arange(0, count, max(1, count // max(hyp.proxy_points, 1)))  # evenly sub-sampled
        points_cam = core._to_camera(core.posed_vertices(out, None, vertex_index))  # [F, H, P, 3]

        points_uv = project_to_pixels(points_cam, core.focal_px, res, res)
        masks = _pixels(batch["masks"])[:, 0]  # [F, R, R]
        picks = torch.multinomial(masks.flatten(1) + 1e-12, hyp.proxy_targets, replacement=True, generator=generator)  # [F, M]
        target_uv = torch.stack([picks % res, picks // res], -1).to(points_uv.dtype) + 0.5
        return L.silhouette_chamfer(points_uv, target_uv, _pixels(batch["dts"])[:, 0], res)

    def _flip(self, batch: dict, generator: torch.Generator) -> dict:
        """Mirror whole clips left-right with probability data.flip (a mirrored animal is an animal)."""
        clips = batch["images"].shape[0]
        flips = torch.rand(clips, generator=generator) < self.config.data.flip
        if not flips.any():
            return batch
        out = dict(batch)
        for key in ("images", "masks", "dts", "dts_inside"):
            if key in batch:
                value = batch[key]
                out[key] = torch.where(flips.view(-1, 1, 1, 1, 1), value.flip(-1), value)
        return out

    def _targets(self, batch: dict):
        masks = _pixels(batch["masks"])[:, 0]  # [F, R, R]
        interior = batch["dts_inside"] if "dts_inside" in batch else L.interior_distance_transform(batch["masks"])
        return _pixels(batch["images"]), masks, _pixels(interior)[:, 0], _pixels(batch["dts"])[:, 0]

    def _frame_losses(self, rendered, images, masks, interior_dt, exterior_dt) -> dict[str, torch.Tensor]:
        """Per-frame reconstruction terms, each [F S] (rendered [F S, R, R, 4]; targets repeated to match)."""
        cfg = self.config.losses
        pred_mask = rendered[..., 3]
        terms = {
            "mask": L.mask_l2(pred_mask, masks),
            "mask_inv_dt": L.mask_inverse_dt(pred_mask, interior_dt),
        }
        if cfg.mask_dt > 0:
            terms["mask_dt"] = L.mask_dt(pred_mask, exterior_dt)
        if self.config.render.mode in ("shading", "pbr") and cfg.rgb > 0:
            pred_rgb = rendered[..., :3].permute(0, 3, 1, 2)  # premultiplied; ~straight on the eroded intersection
            terms["rgb"] = L.image_loss(pred_rgb, images, pred_mask, masks, cfg.image_loss_settings())
        return terms

    def step(self, model, batch, step, render_seed, want_images) -> StepOutput:
        from ponymitsuba.render import Lights

        core, cfg = _core(model), self.config
        generator = torch.Generator().manual_seed(int(render_seed))
        if cfg.data.flip > 0:
            batch = self._flip(batch, generator)
        clips, frames_per_clip = batch["images"].shape[:2]
        out = model(batch["images"], batch["masks"] if core.uses_masks else None)
        frames, hypotheses = out["predicted_loss"].shape
        render_clips = clips if cfg.hypotheses.render_clips is None else min(cfg.hypotheses.render_clips, clips)
        rendered_frames = render_clips * frames_per_clip  # the batch's first clips go through Mitsuba

        proxy = None
        if cfg.hypotheses.mode == "proxy":
            # score every hypothesis of every frame without rendering it; render the best (or, exploring, a random one)
            proxy = self._proxy_scores(core, out, batch, generator)  # [F, H]
            probabilities = torch.softmax(-out["predicted_loss"].detach(), dim=1)
            chosen = proxy.detach().argmin(1)
            explore = torch.rand(frames, generator=generator) < cfg.hypotheses.explore
            chosen = torch.where(explore, torch.randint(hypotheses, (frames,), generator=generator), chosen)[:, None]  # [F, 1]
            weights = torch.ones(rendered_frames, 1)
        else:
            probabilities = self._probabilities(out["predicted_loss"], step)  # [F, H]
            chosen = self._choose(probabilities, step, generator)  # [F, S]
            weights = probabilities.gather(1, chosen) * (hypotheses if chosen.shape[1] == 1 else 1.0)  # [F, S]
        per_frame_renders = chosen.shape[1]

        def pick(key):  # [F, H, ...] -> [F, S, ...] of the chosen hypotheses
            value = out[key]
            index = chosen.view(frames, per_frame_renders, *([1] * (value.dim() - 2))).expand(-1, -1, *value.shape[2:])
            return value.gather(1, index)

        def for_render(t):  # per frame [F, ...] -> per rendered image [F_r S, ...]
            return t[:rendered_frames].repeat_interleave(per_frame_renders, 0)

        rendered_out = {k: out[k][:rendered_frames] for k in ("bone_transforms", "rotation", "translation", "rest_vertices")}
        vertices = core.posed_vertices(rendered_out, chosen[:rendered_frames]).flatten(0, 1)  # [F_r S, V, 3]
        lights = Lights(for_render(out["light_direction"]), for_render(out["ambient"]), for_render(out["diffuse"]))
        cameras = core.world_to_camera.expand(vertices.shape[0], 4, 4)
        rendered = self._render(vertices, core.faces, cameras, lights, for_render(out["albedo"]), self._settings(render_seed))

        images, masks, interior_dt, exterior_dt = (for_render(t) for t in self._targets(batch))
        terms = self._frame_losses(rendered, images, masks, interior_dt, exterior_dt)
        weights_of = {"mask": cfg.losses.mask, "mask_inv_dt": cfg.losses.mask_inv_dt, "mask_dt": cfg.losses.mask_dt, "rgb": cfg.losses.rgb}
        per_frame = sum(weights_of[name] * value for name, value in terms.items()).view(rendered_frames, per_frame_renders)  # [F_r, S]
        reconstruction = (weights.to(per_frame.dtype) * per_frame).sum(1).mean()
        if proxy is None:  # the public code: each rendered hypothesis' predicted loss regresses its loss
            score = L.hypothesis_score_loss(out["predicted_loss"].gather(1, chosen), per_frame)
        elif cfg.hypotheses.score_target == "classify":  # which hypothesis scores best, for every frame of the batch
            score = torch.nn.functional.cross_entropy(-out["predicted_loss"], proxy.detach().argmin(1))
        else:
            score = L.hypothesis_score_loss(out["predicted_loss"], proxy)

        angles = pick("angles")  # [F, S, B, 3]
        regularisers = {
            "articulation_smooth": L.articulation_smoothness(angles.reshape(clips, frames_per_clip, -1)),
            "articulation_reg": L.articulation_regulariser(angles),
            "deformation_reg": L.deformation_regulariser(out["offsets"]),
        }
        total = reconstruction + cfg.losses.hypothesis_score * score
        if proxy is not None and cfg.losses.proxy > 0:
            # the chamfer trains every hypothesis, above all those Mitsuba does not render (the others and the other clips)
            total = total + cfg.losses.proxy * proxy.mean()
        for name, value in regularisers.items():
            total = total + getattr(cfg.losses, name) * value
        if not torch.isfinite(total):
            raise FloatingPointError(f"stage-1 loss is {float(total)} at step {step}")

        with torch.no_grad():
            pred_mask = rendered[..., 3].view(rendered_frames, per_frame_renders, *masks.shape[-2:])[:, 0] >= 0.5
            target = _pixels(batch["masks"])[:rendered_frames, 0] >= 0.5
            iou = ((pred_mask & target).flatten(1).sum(1).float() / (pred_mask | target).flatten(1).sum(1).float().clamp_min(1.0)).mean()
            scalars = {f"loss_{name}": float(value.detach().mean()) for name, value in terms.items()}
            scalars.update({f"loss_{name}": float(value.detach()) for name, value in regularisers.items()})
            scalars.update(
                loss=float(total.detach()),
                loss_reconstruction=float(reconstruction.detach()),
                loss_hypothesis_score=float(score.detach()),
                mask_iou=float(iou),
                best_hypothesis_probability=float(probabilities.max(1).values.mean()),
                elevation_deg=float(torch.rad2deg(pick("elevation")).mean()),
                deformation_rms=float(out["offsets"].detach().pow(2).mean().sqrt()),
            )
            if proxy is not None:
                scalars.update(proxy_chosen=float(proxy.detach().gather(1, chosen).mean()), proxy_mean=float(proxy.detach().mean()),
                               hypothesis_agreement=float((out["predicted_loss"].argmin(1) == proxy.argmin(1)).float().mean()))
        images_out = self._step_images(batch, rendered.detach(), per_frame_renders) if want_images else {}
        return StepOutput(total, scalars, images_out)

    # ----------------------------------------------------------------- pictures and evaluation

    @staticmethod
    def _step_images(batch: dict, rendered: torch.Tensor, per_frame: int) -> dict[str, torch.Tensor]:
        """'stage1': [3, 3R, nR] sRGB: input frames | the render over the input | masks (red: predicted, green: target)."""
        shown = min(4, batch["images"].shape[1])
        inputs = batch["images"][0, :shown]  # [n, 3, R, R] linear
        render0 = rendered.view(-1, per_frame, *rendered.shape[1:])[:shown, 0].permute(0, 3, 1, 2)  # [n, 4, R, R]
        alpha = render0[:, 3:4]
        overlay = render0[:, :3] + (1.0 - alpha) * inputs
        target = batch["masks"][0, :shown]  # [n, 1, R, R]
        masks = torch.cat([alpha, target, torch.zeros_like(target)], 1)
        rows = [srgb_encode(inputs), srgb_encode(overlay), masks.clamp(0, 1)]
        grid = torch.cat([torch.cat(list(row), -1) for row in rows], -2)  # [3, 3R, nR]
        return {"stage1": grid.float().clamp(0.0, 1.0)}

    def predict_vertices(self, model, batch: dict, refine: bool = True) -> torch.Tensor:
        """The posed mesh of each frame's best-scored hypothesis, [N K, V, 3] world space (no gradient).

        batch: "images" [N, K, 3, R, R] (and "masks" [N, K, 1, R, R]: needed by a model that takes them and by the
        refinement; "dts" [N, K, 1, R, R] is computed from the masks where absent). With `refine` and
        `refine.steps` > 0 the hypotheses are refined against the masks (`model.refine`)."""
        out, best = self._best_hypotheses(model, batch)
        if refine and self.config.refine.steps > 0:
            return self._refined_vertices(model, batch, out, best)
        return _core(model).posed_vertices(out, best[:, None])[:, 0]

    def _best_hypotheses(self, model, batch: dict) -> tuple[dict, torch.Tensor]:
        """The forward's output (no gradient) and each frame's best-scored hypothesis [N K]."""
        core, masks = _core(model), batch.get("masks")
        if getattr(core, "uses_masks", False) and masks is None:
            raise InputError("this model takes the frames' masks as input (model.encoder.input 'image+mask')")
        with torch.no_grad():
            out = model(batch["images"], masks if getattr(core, "uses_masks", False) else None)
        return out, out["predicted_loss"].argmin(1)

    def _refined_vertices(self, model, batch: dict, out: dict, best: torch.Tensor) -> torch.Tensor:
        """[N K, V, 3]: the best hypotheses of `out` refined against the batch's masks (`model.refine`)."""
        from ponymitsuba.model.refine import refine_chosen_hypothesis

        core, masks = _core(model), batch.get("masks")
        if masks is None:
            raise InputError("refine.steps > 0 needs the frames' masks (set refine.steps=0 to predict without them)")
        dts = batch["dts"] if "dts" in batch else L.exterior_distance_transform(masks)
        refined = refine_chosen_hypothesis(core, out, best, _pixels(masks)[:, 0], _pixels(dts)[:, 0], self.config.refine,
                                           frames_per_clip=batch["images"].shape[1])
        return core.posed_vertices(refined, torch.zeros_like(best)[:, None])[:, 0]

    def render_masks(self, model, vertices: torch.Tensor, seed: int | None = None) -> torch.Tensor:
        """[F, V, 3] posed meshes -> [F, R, R] soft masks through Mitsuba (no gradient; the eval seed by default)."""
        core = _core(model)
        cameras = core.world_to_camera.expand(vertices.shape[0], 4, 4)
        seed = self.config.render.eval_seed if seed is None else seed
        with torch.no_grad():
            rendered = self._render(vertices, core.faces, cameras, None, None, self._settings(seed, mode="mask"))
        return rendered[..., 3]

    def predict_masks(self, model, images: torch.Tensor, masks: torch.Tensor | None = None, seed: int | None = None,
                      refine: bool = True) -> torch.Tensor:
        """[N, K, 3, R, R] (and the masks [N, K, 1, R, R]) -> [N K, R, R] soft masks of each frame's best
        hypothesis (refined when `refine` and refine.steps > 0; no gradient)."""
        batch = {"images": images} if masks is None else {"images": images, "masks": masks}
        return self.render_masks(model, self.predict_vertices(model, batch, refine), seed)

    def evaluate(self, model, dataset) -> dict[str, float]:
        """Mean mask IoU (SPEC section 7, binarised at 0.5) over every frame of the held-out clips.

        A model with an 'image+mask' encoder gets each frame's mask as an input, as it gets the crop chosen
        from it; the IoU then measures how well the 3D reconstruction explains that silhouette. With
        refine.steps > 0, ``mask_iou`` is that of the refined prediction and ``mask_iou_network`` that of the
        network's own."""
        from ponymitsuba.metrics import mask_iou

        refining = self.config.refine.steps > 0
        was_training = model.training
        model.eval()
        ious: dict[str, list[float]] = {"mask_iou": [], "mask_iou_network": []}
        try:
            for index in range(len(dataset)):
                item = dataset[index]
                batch = {k: item[k][None] for k in ("images", "masks", "dts") if k in item}
                out, best = self._best_hypotheses(model, batch)  # one forward for both predictions (no gradient)
                network = self.render_masks(model, _core(model).posed_vertices(out, best[:, None])[:, 0])
                predictions = {"mask_iou_network": network}
                predictions["mask_iou"] = self.render_masks(model, self._refined_vertices(model, batch, out, best)) if refining else network
                for name, predicted in predictions.items():
                    ious[name] += [mask_iou(predicted[t], item["masks"][t, 0]) for t in range(predicted.shape[0])]
        finally:
            model.train(was_training)
        if not ious["mask_iou"]:
            warnings.warn("evaluate: the held-out set has no frames", stacklevel=2)
            return {}
        result = {"mask_iou": float(np.mean(ious["mask_iou"])), "frames": float(len(ious["mask_iou"]))}
        if refining:
            result["mask_iou_network"] = float(np.mean(ious["mask_iou_network"]))
        return result


# --------------------------------------------------------------------------- presets


def quick_preset() -> Stage1Config:
    """CPU minutes (1,000 steps: under 30 minutes on 2 cores): Mitsuba renders 1 clip x 10 frames per step at 128 px
    (shading), 3 more clips per step train the viewpoint hypotheses through the renderer-free proxy; the small conv
    encoder sees image and mask; predictions are refined by 100 silhouette-chamfer steps (pose, bones, clip scale)."""
    return Stage1Config(
        trainer=TrainerConfig(steps=1000, lr=1e-3, batch_clips=4, log_every=10, image_every=200, checkpoint_every=250, eval_every=500, seed=0,
                              max_bad_steps=10),
        data=Stage1DataConfig(resolution=128, clip_length=10, heldout_clips=8),
        model=PerFrameModelConfig(
            encoder=EncoderConfig(kind="conv", input="image+mask", feature_dim=64, global_dim=128, conv_channels=[16, 32, 64, 128]),
            viewpoint=ViewpointConfig(hypotheses=4, hidden=128, roll_range_deg=10.0),
            articulation=ArticulationConfig(harmonics=8, pe_dim=64, hidden=128, layers=3),
            deformation=DeformationConfig(hidden=64, layers=3, condition_dim=32, harmonics=4),
            albedo=AlbedoConfig(mode="uniform", hidden=64),
        ),
        render=Stage1RenderConfig(spp=4, spp_grad=4, silhouette_samples=4096),
        hypotheses=HypothesisConfig(mode="proxy", render_clips=1, score_target="classify"),
        losses=Stage1LossConfig(proxy=20.0),
        refine=SilhouetteRefineConfig(steps=100, targets=1024, scale=True),
    )


def full_preset() -> Stage1Config:
    """The public code's sizes: 256 px, DINO ViT-S/8 features (frozen; set model.encoder.weights to a local
    dino_deitsmall8_pretrain.pth), 640-d bone features (256 local + 256 global + 128 position), 1 clip x 10
    frames per step, the public hypothesis schedule."""
    return Stage1Config(
        trainer=TrainerConfig(steps=280_000, lr=1e-4, batch_clips=1, log_every=50, image_every=1000, checkpoint_every=5000, eval_every=10_000,
                              max_bad_steps=100),
        data=Stage1DataConfig(resolution=256, clip_length=10, heldout_clips=8),
        model=PerFrameModelConfig(
            encoder=EncoderConfig(kind="dino_vit", vit_arch="vit_small", patch_size=8, feature_dim=256, global_dim=256, freeze=True),
            viewpoint=ViewpointConfig(hypotheses=4, hidden=256),
            articulation=ArticulationConfig(harmonics=8, pe_dim=128, hidden=256, layers=4),
            deformation=DeformationConfig(hidden=128, layers=4, condition_dim=64),
            albedo=AlbedoConfig(mode="field", hidden=128, harmonics=8),
        ),
        render=Stage1RenderConfig(spp=8, spp_grad=4, silhouette_samples=8192),
        hypotheses=HypothesisConfig(mode="sample", uniform_steps=2000, best_start=6000, best_ramp=2000, best_fraction=0.8, temperature_steps=1000.0),
        losses=Stage1LossConfig(),
        torch_threads=None,
    )


register_task("stage1", Stage1Task, Stage1Config)
register_preset("quick", quick_preset)
register_preset("full", full_preset)
