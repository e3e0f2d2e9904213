"""Stage 2: the motion VAE trained against a frozen stage-1 model (SPEC sections 4 and 6).

    ponymitsuba train --config stage2-quick --init STAGE1_RUN --data DATA --out RUN

The stage-1 run (`init`: its folder or a checkpoint file) is loaded and
frozen. Everything stage 2 needs from it is computed once per clip and cached
in RUN/cache/ (`teacher_cache`): each frame's bone features and global image
feature under the best-scored viewpoint hypothesis, the teacher's bone
angles, and the pose and appearance for rendering (root pose, the clip's
deformed rest mesh and joints, light, albedo). A training step then costs no
renderer call: the VAE encodes a clip's bone features, decodes its angles,
and is trained by

    teacher * MSE(angles, teacher angles) + kl * KL(q(z | clip) || N(0, I))

(public code: 100 and 0.001). `losses.render` > 0 adds stage 1's rendering
losses through Mitsuba (mask L2, inverse DT, RGB L1; the supp's "expensive
rendering step") on the batch's first `losses.render_clips` clips, posed with
the VAE's angles under the cached root pose; the "no teacher" ablation is
`losses.teacher=0` with it on.

The teacher (`teacher`):

* ``"network"``: the stage-1 articulation network's angles (the paper's);
* ``"refined"``: the stage-1 prediction after its per-frame silhouette
  refinement (`model.refine`, the stage-1 run's `refine` settings; root, bones
  and the clip's scale), whose masks match far better (0.82 against 0.62
  held-out IoU for the quick preset). The cache then holds the refined root
  pose and rest mesh as well;
* ``"fit"``: bone angles of `ponymitsuba fit` outputs, read from
  `data.fit_dir/<clip folder name>/poses.json` (every training clip must have
  one); root pose and shape stay the network's.

Evaluation (`evaluate`, on the held-out clips): each clip is encoded and its
posterior mean decoded; ``angle_error_deg`` is the mean absolute difference
(degrees, over frames, bones and Euler axes) to the teacher's angles,
``mask_iou`` the IoU of the VAE's pose rendered by Mitsuba against the
clip's masks, ``mask_iou_teacher`` that of the teacher's pose under the same
root and shape, and, where the clips have ground truth, ``angle_error_gt_deg``
and ``angle_error_gt_teacher_deg`` against the true bone rotations.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ponymitsuba import losses as L
from ponymitsuba.errors import InputError
from ponymitsuba.model.motion_vae import MotionVAE, MotionVAEConfig
from ponymitsuba.train.checkpoint import CACHE_DIR
from ponymitsuba.train.task import (
    ExperimentConfig,
    StepOutput,
    TrainerConfig,
    TrainTask,
    register_preset,
    register_task,
)

__all__ = [
    "FrozenStage1", "Stage2Config", "Stage2DataConfig", "Stage2LossConfig", "Stage2Task", "TEACHERS", "load_stage1",
    "full_preset", "quick_preset",
]

TEACHERS = ("network", "refined", "fit")


# --------------------------------------------------------------------------- configuration


@dataclass
class Stage2DataConfig:
    """Which clips, the held-out split, and where `fit` teachers are read from."""

    clips_subdir: str = "clips"
    """Clip folders are read from DATA/<clips_subdir> when it exists (a `render dataset` folder), else from DATA."""

    heldout_clips: int = 8
    """The last this many clip folders (sorted by name) are held out for evaluation (0: none)."""

    max_train_clips: int | None = None
    """Use at most this many training folders (None: all others)."""

    clip_step: int | None = None
    """Frames between the starts of consecutive K-frame windows of a longer clip (None: K, no overlap)."""

    fit_dir: Path | None = None
    """teacher "fit": the folder holding one `ponymitsuba fit` output folder per clip, named as the clip's folder."""

    cache_dir: Path | None = None
    """Where the teacher cache lives (None: RUN/cache); runs from one stage-1 run on one data folder can share it."""


@dataclass
class Stage2LossConfig:
    """Loss weights of stage 2 (public code: teacher 100, KL 0.001, rendering off)."""

    teacher: float = 100.0
    """MSE between the VAE's bone angles and the teacher's (radians^2)."""

    kl: float = 0.001
    """KL divergence of the posterior to N(0, I) (supp Table 3: 0.01, 0.001, 0.0001)."""

    render: float = 0.0
    """Weight of stage 1's rendering losses through Mitsuba on the VAE's pose (0: off, no renderer call)."""

    render_clips: int = 1
    """Clips of each batch rendered when `render` > 0."""

    articulation_smooth: float = 0.0
    """MSE of consecutive articulation velocities of the decoded motion (stage 1's smoothness term)."""


@dataclass
class Stage2Config(ExperimentConfig):
    """Stage 2: the motion VAE on the features of a frozen stage-1 run."""

    stage: str = "stage2"
    """Registry key of the task."""

    init: str = ""
    """The stage-1 run (its folder, or a checkpoint .pt of it) whose model is frozen and read (`--init`)."""

    teacher: str = "refined"
    """Whose bone angles the VAE learns: "network", "refined" or "fit" (see the module docstring)."""

    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    """The training loop."""

    data: Stage2DataConfig = field(default_factory=Stage2DataConfig)
    """Clips and the held-out split."""

    model: MotionVAEConfig = field(default_factory=MotionVAEConfig)
    """The motion VAE and its ablation switches."""

    losses: Stage2LossConfig = field(default_factory=Stage2LossConfig)
    """Loss weights."""

    eval_render_seed: int = 0
    """Render seed of the evaluation's masks (fixed, so that evaluations compare)."""

    torch_threads: int | None = 1
    """torch intra-op threads (None: leave torch's setting; 1 is fastest on a shared 2-core CPU)."""


# --------------------------------------------------------------------------- the frozen stage-1 model


@dataclass
class FrozenStage1:
    """A stage-1 run loaded for reading: its task (settings, renderer), model (eval mode, no gradients), identity."""

    task: object
    model: torch.nn.Module
    step: int
    checksum: str
    source: Path


def _stage1_files(init: str | Path) -> tuple[Path, Path]:
    """(checkpoint file, what to name in errors) of a stage-1 run folder or checkpoint file."""
    if not str(init):
        raise InputError("stage 2 needs a stage-1 run: pass --init STAGE1_RUN (or --set init=PATH)")
    path = Path(init)
    if path.is_dir():
        checkpoint = path / "checkpoints" / "last.pt"
        if not checkpoint.is_file():
            raise InputError("no stage-1 checkpoint (checkpoints/last.pt): train stage 1 first "
                             "(ponymitsuba train --config quick ...) or give its checkpoint file", path)
        return checkpoint, path
    if path.is_file():
        return path, path
    raise InputError("no such stage-1 run folder or checkpoint", path)


def load_stage1(init: str | Path) -> FrozenStage1:
    """The frozen stage-1 model of `init` (a run folder or a checkpoint); clear errors for anything else."""
    from ponymitsuba.config import from_dict
    from ponymitsuba.train.checkpoint import load_checkpoint
    from ponymitsuba.train.distributed import parameter_checksum
    from ponymitsuba.train.stage1 import Stage1Task

    checkpoint, source = _stage1_files(init)
    state = load_checkpoint(checkpoint)
    if not isinstance(state, dict) or "config" not in state or "model" not in state:
        raise InputError("not a ponymitsuba training checkpoint (no config or model inside)", checkpoint)
    stage = state["config"].get("stage") if isinstance(state["config"], dict) else None
    if stage != "stage1":
        raise InputError(f"is a checkpoint of stage {stage!r}, not of stage 1: --init needs a stage-1 run", checkpoint)
    config = from_dict(ExperimentConfig, state["config"], source=checkpoint)
    task = Stage1Task(config)
    model = task.build_model()
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise InputError(f"the checkpoint's weights do not fit its own config (another code version or skeleton?): "
                         f"{' '.join(first[:3])}", checkpoint) from None
    if model.skeleton.num_bones != 20:
        raise InputError(f"the stage-1 instance has {model.skeleton.num_bones} bones; the motion VAE needs the 20-bone skeleton", checkpoint)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return FrozenStage1(task, model, int(state.get("step", 0)), parameter_checksum(model), Path(source))


# --------------------------------------------------------------------------- the teacher cache


def _select(tensor: torch.Tensor, best: torch.Tensor) -> torch.Tensor:
    from ponymitsuba.model.per_frame import select_hypothesis

    return select_hypothesis(tensor, best)


def _fit_angles(fit_dir: Path | None, sequence: str, frame_indices: torch.Tensor, bones: int) -> torch.Tensor:
    """[K, B, 3] bone angles of `ponymitsuba fit`'s poses.json for the clip's frames."""
    if fit_dir is None:
        raise InputError('teacher "fit" needs data.fit_dir (a folder of `ponymitsuba fit` outputs, one per clip folder)')
    path = Path(fit_dir) / sequence / "poses.json"
    if not path.is_file():
        raise InputError(f'teacher "fit": clip {sequence!r} has no fit output (run `ponymitsuba fit --data CLIP --out {Path(fit_dir) / sequence}`)', path)
    try:
        frames = json.loads(path.read_text())["frames"]
        by_index = {int(f.get("frame", i)): f for i, f in enumerate(frames)}
        angles = torch.tensor([by_index[int(t)]["bone_rotations_euler_xyz"] for t in frame_indices.tolist()], dtype=torch.float32)
    except (KeyError, ValueError, TypeError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the bone rotations of the clip's frames {frame_indices.tolist()}: {err!r}", path) from None
    if angles.shape[1:] != (bones, 3) or not torch.isfinite(angles).all():
        raise InputError(f"bone_rotations_euler_xyz must be finite [{bones}, 3] per frame, got {tuple(angles.shape[1:])}", path)
    return angles


def teacher_record(frozen: FrozenStage1, item: dict, teacher: str, fit_dir: Path | None = None) -> dict:
    """Everything stage 2 reads of one clip, computed by the frozen stage-1 model (no gradient).

    item: a `ClipDataset` item ("images" [K, 3, R, R], "masks", "dts" [K, 1, R, R], ...) ->
    {"features" [K, B, D], "global" [K, G], "teacher" [K, B, 3], "network_angles" [K, B, 3],
     "rotation" [K, 3, 3], "translation" [K, 3], "rest_vertices" [V, 3], "rest_joints" [J, 3],
     "light_direction" [K, 3], "ambient" [K], "diffuse" [K], "albedo" [K, V, 3], "masks" [K, R, R] (uint8 0/255),
     "sequence", "frame_indices" [K]}.
    """
    from ponymitsuba.model.refine import SilhouetteRefineConfig, refine_chosen_hypothesis

    if teacher not in TEACHERS:
        raise InputError(f"teacher must be one of {', '.join(TEACHERS)}, got {teacher!r}")
    model = frozen.model
    images, masks = item["images"][None], item["masks"][None]
    with torch.no_grad():
        out = model(images, masks if model.uses_masks else None)
        best = out["predicted_loss"].argmin(1)  # [K]
        record = {
            "features": _select(out["bone_features"], best).float(),
            "global": out["global_feature"].float(),
            "network_angles": _select(out["angles"], best).float(),
            "rotation": _select(out["rotation"], best), "translation": _select(out["translation"], best),
            "rest_vertices": out["rest_vertices"][0], "rest_joints": out["rest_joints"][0],
            "light_direction": out["light_direction"], "ambient": out["ambient"], "diffuse": out["diffuse"],
            "albedo": out["albedo"],
        }
    record["teacher"] = record["network_angles"]
    if teacher == "refined":
        refine_cfg = frozen.task.config.refine
        if refine_cfg.steps <= 0:
            refine_cfg = SilhouetteRefineConfig(steps=100, targets=1024, scale=True)
        refined = refine_chosen_hypothesis(model, out, best, item["masks"][:, 0], item["dts"][:, 0], refine_cfg,
                                           frames_per_clip=images.shape[1])
        record.update(teacher=refined["angles"][:, 0].float(), rotation=refined["rotation"][:, 0], translation=refined["translation"][:, 0],
                      rest_vertices=refined["rest_vertices"][0], rest_joints=refined["rest_joints"][0])
    elif teacher == "fit":
        record["teacher"] = _fit_angles(fit_dir, item["sequence"], item["frame_indices"], record["network_angles"].shape[1])
    record["masks"] = (item["masks"][:, 0] >= 0.5).to(torch.uint8) * 255
    record["sequence"] = item["sequence"]
    record["frame_indices"] = item["frame_indices"].clone()
    return {k: (v.detach().contiguous() if isinstance(v, torch.Tensor) else v) for k, v in record.items()}


def _cache_folder(root: Path, frozen: FrozenStage1, teacher: str, clip_cfg, data_dir: Path) -> Path:
    """ROOT/cache/<teacher>-<key>: the key hashes what the records depend on (stage-1 weights, teacher, crops, data folder).

    Records are whole sequences (windows are cut from them), so runs of any K share one cache."""
    key = json.dumps([frozen.checksum, teacher, clip_cfg.resolution, clip_cfg.margin, str(Path(data_dir).resolve())])
    return root / CACHE_DIR / f"{teacher}-{hashlib.sha256(key.encode()).hexdigest()[:12]}"


PER_FRAME_KEYS = ("features", "global", "teacher", "network_angles", "rotation", "translation", "light_direction", "ambient", "diffuse",
                  "albedo", "masks", "frame_indices", "crop_boxes")
"""Keys of a cached record with one entry per frame (the others are per sequence)."""


def _whole_sequence(folder: Path, resolution: int, margin: float):
    """A `ClipDataset` whose one item is every frame of the sequence in `folder` (crops as stage 1 cut them)."""
    from ponymitsuba.data.clips import ClipDataConfig, ClipDataset

    frames = len(ClipDataset([folder], ClipDataConfig(resolution=resolution, margin=margin, clip_length=1)))
    try:
        return ClipDataset([folder], ClipDataConfig(resolution=resolution, margin=margin, clip_length=frames, clip_step=frames))
    except InputError as err:
        raise InputError(f"stage 2 reads every sequence whole, and this one has gaps ({err.problem})", folder) from None


def teacher_cache(frozen: FrozenStage1, folders: list[Path], teacher: str, folder: Path, clip_cfg, fit_dir: Path | None = None,
                  show_progress: bool = True, desc: str = "stage-2 cache") -> list[dict]:
    """`teacher_record` of every sequence folder (all its frames at once), one file per sequence in `folder`, written
    atomically: a killed run keeps the sequences it finished and computes only the rest. Each record also holds
    "folder" (the sequence folder) and "crop_boxes" [T, 3]."""
    from tqdm import tqdm

    from ponymitsuba.io.atomic import atomic_path

    folder.mkdir(parents=True, exist_ok=True)
    records = []
    for sequence_folder in tqdm(folders, desc=desc, unit="clip", disable=not show_progress, dynamic_ncols=True):
        path = folder / f"{Path(sequence_folder).name}.pt"
        record = None
        if path.is_file():
            try:
                record = torch.load(path, weights_only=False)
            except Exception:  # a file from another version: computed again
                record = None
        if record is None:
            item = _whole_sequence(Path(sequence_folder), clip_cfg.resolution, clip_cfg.margin)[0]
            record = teacher_record(frozen, item, teacher, fit_dir)
            record["crop_boxes"] = item["crop_boxes"].clone()
            record["folder"] = str(sequence_folder)
            with atomic_path(path) as tmp:
                torch.save(record, tmp)
        records.append(record)
    return records


def window(record: dict, start: int, frames: int) -> dict:
    """Frames start .. start + frames - 1 of a cached sequence record (per-frame tensors sliced, the rest shared)."""
    out = {k: (v[start:start + frames] if k in PER_FRAME_KEYS else v) for k, v in record.items()}
    out["window_start"] = start
    return out


class _RecordSet(torch.utils.data.Dataset):
    """K-frame windows of cached sequence records; items {"features", "global", "teacher", "index"}.

    sequences: the cached records (whole sequences); records: the windows (`window`), `step` frames apart
    (a sequence shorter than K gives none)."""

    def __init__(self, sequences: list[dict], frames: int, step: int | None = None):
        step = int(step or frames)
        self.sequences = sequences
        self.records = [window(r, start, frames) for r in sequences for start in range(0, r["teacher"].shape[0] - frames + 1, step)]
        self.sequence_of = [s for s, r in enumerate(sequences) for _ in range(0, r["teacher"].shape[0] - frames + 1, step)]

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        r = self.records[index]
        return {"features": r["features"], "global": r["global"], "teacher": r["teacher"], "index": torch.tensor(index)}


# --------------------------------------------------------------------------- the task


def posed_vertices(frozen: FrozenStage1, record: dict, angles: torch.Tensor) -> torch.Tensor:
    """[K, V, 3] world-space vertices of a cached clip posed with bone angles [K, B, 3] (differentiable in angles)."""
    from ponymitsuba.rig.skinning import forward_kinematics

    model = frozen.model
    frames = angles.shape[0]
    joints = record["rest_joints"].expand(frames, -1, -1)
    transforms = forward_kinematics(joints[:, None], model.skeleton, angles[:, None])[..., :3, :]  # [K, 1, B, 3, 4]
    out = {"bone_transforms": transforms, "rotation": record["rotation"][:, None], "translation": record["translation"][:, None],
           "rest_vertices": record["rest_vertices"].expand(frames, -1, -1)}
    return model.posed_vertices(out, None)[:, 0]


class Stage2Task(TrainTask):
    """The stage-2 `TrainTask`: a motion VAE on cached stage-1 features, trained by the teacher and KL losses."""

    config: Stage2Config

    def __init__(self, config: Stage2Config):
        super().__init__(config)
        if config.torch_threads:
            torch.set_num_threads(int(config.torch_threads))
        if config.teacher not in TEACHERS:
            raise InputError(f"teacher must be one of {', '.join(TEACHERS)}, got {config.teacher!r}")
        for name in ("teacher", "kl", "render", "articulation_smooth"):
            value = getattr(config.losses, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"losses.{name} must be a finite number >= 0, got {value}")
        if config.losses.teacher == 0 and config.losses.render == 0:
            raise InputError("losses.teacher and losses.render are both 0: nothing would train the VAE")
        self.frozen = load_stage1(config.init)
        self.run_dir: Path | None = None
        self._train_records: list[dict] = []
        self._clip_sets: dict[str, object] = {}

    # ----------------------------------------------------------------- building

    def feature_dim(self) -> int:
        model = self.frozen.model
        return model.config.encoder.global_dim if self.config.model.variant == "no_spatial" else model.bone_features.out_dim

    def build_model(self) -> MotionVAE:
        stage1 = self.frozen.model
        return MotionVAE(self.config.model, self.feature_dim(), stage1.skeleton.num_bones, stage1.articulation.max_angle_deg)

    def clip_config(self):
        from ponymitsuba.data.clips import ClipDataConfig

        s1 = self.frozen.task.config.data
        return ClipDataConfig(resolution=s1.resolution, margin=s1.margin, clip_length=self.config.model.frames,
                              clip_step=self.config.data.clip_step)

    def build_datasets(self, data_dir: Path):
        from ponymitsuba.train.stage1 import split_clip_folders

        if data_dir is None:
            raise InputError("stage 2 needs --data (the clips stage 1 was trained on, or others of the same animal)")
        cfg, frames = self.config.data, self.config.model.frames
        train, heldout = split_clip_folders(Path(data_dir), cfg)
        clip_cfg = self.clip_config()
        root = Path(cfg.cache_dir) if cfg.cache_dir is not None else (self.run_dir or Path(data_dir))
        folder = _cache_folder(root, self.frozen, self.config.teacher, clip_cfg, Path(data_dir))
        train_sequences = teacher_cache(self.frozen, train, self.config.teacher, folder / "train", clip_cfg, cfg.fit_dir,
                                        desc="stage-2 cache (train)")
        train_set = _RecordSet(train_sequences, frames, cfg.clip_step)
        if len(train_set) == 0:
            raise InputError(f"no training clip has {frames} frames (model.frames)", data_dir)
        self._train_records = train_set.records
        heldout_set = None
        if heldout:
            # held-out clips are never trained on; their teacher is the measure of reconstruction
            teacher = "refined" if self.config.teacher == "fit" and cfg.fit_dir is None else self.config.teacher
            heldout_set = _RecordSet(teacher_cache(self.frozen, heldout, teacher, folder / "heldout", clip_cfg, cfg.fit_dir,
                                                   desc="stage-2 cache (held out)"), frames, cfg.clip_step)
        return train_set, heldout_set

    def _window_item(self, record: dict) -> dict:
        """Images and distance transforms of a training window (rendering losses), its sequence decoded once."""
        key = record["folder"]
        if key not in self._clip_sets:
            clip_cfg = self.clip_config()
            self._clip_sets[key] = _whole_sequence(Path(key), clip_cfg.resolution, clip_cfg.margin)[0]
        item, start, frames = self._clip_sets[key], record["window_start"], record["teacher"].shape[0]
        return {k: item[k][start:start + frames] for k in ("images", "masks", "dts", "dts_inside")}

    # ----------------------------------------------------------------- one step

    def _inputs(self, batch: dict) -> torch.Tensor:
        return batch["global"] if self.config.model.variant == "no_spatial" else batch["features"]

    def _render_losses(self, angles: torch.Tensor, batch: dict, render_seed: int) -> tuple[torch.Tensor, dict]:
        """Stage 1's rendering losses of the batch's first `render_clips` clips posed with `angles` [N, K, B, 3]."""
        from ponymitsuba.render import Lights

        s1 = self.frozen.task
        clips = min(self.config.losses.render_clips, angles.shape[0])
        total, terms_sum = angles.new_zeros(()), {}
        for c in range(clips):
            index = int(batch["index"][c])
            record = self._train_records[index]
            item = self._window_item(record)
            vertices = posed_vertices(self.frozen, record, angles[c])
            cameras = self.frozen.model.world_to_camera.expand(vertices.shape[0], 4, 4)
            lights = Lights(record["light_direction"], record["ambient"], record["diffuse"])
            rendered = s1._render(vertices, self.frozen.model.faces, cameras, lights, record["albedo"], s1._settings(render_seed + c))
            interior = item["dts_inside"][:, 0]
            terms = s1._frame_losses(rendered, item["images"], item["masks"][:, 0], interior, item["dts"][:, 0])
            weights = {"mask": s1.config.losses.mask, "mask_inv_dt": s1.config.losses.mask_inv_dt, "mask_dt": s1.config.losses.mask_dt,
                       "rgb": s1.config.losses.rgb}
            total = total + sum(weights[n] * v.mean() for n, v in terms.items()) / clips
            for n, v in terms.items():
                terms_sum[f"loss_render_{n}"] = terms_sum.get(f"loss_render_{n}", 0.0) + float(v.detach().mean()) / clips
        return total, terms_sum

    def step(self, model, batch, step, render_seed, want_images) -> StepOutput:
        cfg = self.config
        generator = torch.Generator().manual_seed(int(render_seed))
        out = model(self._inputs(batch), generator)
        angles, teacher = out["angles"], batch["teacher"]
        terms = {"teacher": L.teacher_loss(angles, teacher)}
        if "mu" in out:
            terms["kl"] = L.kl_divergence(out["mu"], out["logvar"])
        if cfg.losses.articulation_smooth > 0:
            terms["articulation_smooth"] = L.articulation_smoothness(angles.flatten(2))
        total = sum(getattr(cfg.losses, name) * value for name, value in terms.items())
        scalars = {}
        if cfg.losses.render > 0:
            render_loss, scalars = self._render_losses(angles, batch, render_seed)
            terms["render"] = render_loss
            total = total + cfg.losses.render * render_loss
        with torch.no_grad():
            scalars.update({f"loss_{n}": float(v.detach()) for n, v in terms.items()})
            scalars["loss"] = float(total.detach())
            scalars["angle_error_deg"] = float(torch.rad2deg((angles - teacher).abs()).mean())
            if "mu" in out:
                scalars["posterior_std"] = float(torch.exp(0.5 * out["logvar"]).mean())
        return StepOutput(total, scalars)

    # ----------------------------------------------------------------- evaluation

    def reconstruct(self, model, record: dict) -> torch.Tensor:
        """[K, B, 3] angles of a cached clip encoded and decoded through the posterior mean (no sampling)."""
        inputs = record["global"] if self.config.model.variant == "no_spatial" else record["features"]
        with torch.no_grad():
            return model(inputs[None], sample=False)["angles"][0]

    def render_masks(self, record: dict, angles: torch.Tensor) -> torch.Tensor:
        """[K, R, R] Mitsuba soft masks of a cached clip posed with `angles` (evaluation seed)."""
        with torch.no_grad():
            return self.frozen.task.render_masks(self.frozen.model, posed_vertices(self.frozen, record, angles), seed=self.config.eval_render_seed)

    def evaluate(self, model, dataset) -> dict[str, float]:
        from ponymitsuba.metrics import mask_iou

        was_training = model.training
        model.eval()
        errors, errors_gt, errors_gt_teacher, ious, ious_teacher = [], [], [], [], []
        try:
            for record in dataset.records:
                angles = self.reconstruct(model, record)
                errors.append(float(torch.rad2deg((angles - record["teacher"]).abs()).mean()))
                target = record["masks"].float() / 255.0
                for name, pose, into in (("vae", angles, ious), ("teacher", record["teacher"], ious_teacher)):
                    masks = self.render_masks(record, pose)
                    into += [mask_iou(masks[t], target[t]) for t in range(masks.shape[0])]
                truth = _ground_truth_angles(record)
                if truth is not None:
                    errors_gt.append(float(torch.rad2deg((angles - truth).abs()).mean()))
                    errors_gt_teacher.append(float(torch.rad2deg((record["teacher"] - truth).abs()).mean()))
        finally:
            model.train(was_training)
        if not errors:
            warnings.warn("evaluate: the held-out set has no clips", stacklevel=2)
            return {}
        result = {"angle_error_deg": float(np.mean(errors)), "mask_iou": float(np.mean(ious)), "mask_iou_teacher": float(np.mean(ious_teacher)),
                  "clips": float(len(errors))}
        if errors_gt:
            result.update(angle_error_gt_deg=float(np.mean(errors_gt)), angle_error_gt_teacher_deg=float(np.mean(errors_gt_teacher)))
        return result


def _ground_truth_angles(record: dict) -> torch.Tensor | None:
    """[K, B, 3] true bone rotations of a cached window's frames from its folder's ground_truth.json (None: none)."""
    path = Path(record["folder"]) / "ground_truth.json"
    if not path.is_file():
        return None
    rotations = json.loads(path.read_text()).get("bone_rotations_euler_xyz")
    if rotations is None:
        return None
    return torch.tensor(rotations, dtype=torch.float32)[record["frame_indices"]]


# --------------------------------------------------------------------------- presets


def quick_preset() -> Stage2Config:
    """CPU minutes: a VAE of width 128 (2 layers per transformer) on a stage-1 quick run's cached features, 600 steps
    (on the 40-clip quick data the held-out angle error was lowest near step 500 and rose after: 7.7 degrees at 500,
    8.3 at 1,500 while the training error fell to 3.5; docs/experiments/2026-12-16-stage2.md)."""
    return Stage2Config(
        trainer=TrainerConfig(steps=600, lr=5e-4, batch_clips=8, log_every=10, image_every=0, checkpoint_every=200, eval_every=300,
                              seed=0, grad_clip=1.0, max_bad_steps=10),
        model=MotionVAEConfig(width=128, layers=2, heads=4, feedforward=256),
    )


def full_preset() -> Stage2Config:
    """The public code's sizes: width 256, 4 layers, 4 heads, feed-forward 1024; 500k steps of 16 clips."""
    return Stage2Config(
        trainer=TrainerConfig(steps=500_000, lr=1e-4, batch_clips=16, log_every=100, image_every=0, checkpoint_every=5000,
                              eval_every=10_000, grad_clip=1.0, max_bad_steps=100),
        model=MotionVAEConfig(),
        torch_threads=None,
    )


register_task("stage2", Stage2Task, Stage2Config)
register_preset("stage2-quick", quick_preset)
register_preset("stage2-full", full_preset)
