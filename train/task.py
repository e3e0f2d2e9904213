"""The contract between the generic trainer and one training stage.

The trainer (`ponymitsuba.train.trainer`) owns the plumbing every stage
shares: seeding, the data loader and its order, the optimiser, checkpoints
with optimiser and RNG state, resume, TensorBoard, the progress bar and
DistributedDataParallel. A stage (stage 1, the per-frame model; stage 2, the
motion VAE) is a `TrainTask`: it builds its model and its dataset and says
what one step computes. Data flows one way: batch -> model -> render -> loss.

A stage's configuration is an `ExperimentConfig` subclass: a typed dataclass
whose fields are dataclasses too, so that it can be saved as JSON beside
every checkpoint and read back (`ponymitsuba.config`). Presets are registered
by name with `register_preset`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

__all__ = [
    "ExperimentConfig", "StepOutput", "TrainTask", "TrainerConfig", "config_class_for", "preset", "preset_names",
    "register_preset", "register_task", "stage_names", "task_for",
]


@dataclass
class TrainerConfig:
    """Settings of the training loop shared by every stage."""

    steps: int = 1000
    """Optimiser steps of the whole run (a resumed run continues up to this number)."""

    lr: float = 1e-4
    """Adam learning rate."""

    weight_decay: float = 0.0
    """Adam(W) weight decay."""

    grad_clip: float | None = None
    """Clip the global gradient norm to this value (None: no clipping)."""

    batch_clips: int = 1
    """Clips per step and per process (the public code: 1 clip x 10 frames)."""

    seed: int = 0
    """Seeds torch, numpy, Python and the data order; step s of rank r renders with a seed derived from (seed, s, r)."""

    log_every: int = 10
    """Write scalars to TensorBoard every this many steps."""

    image_every: int = 100
    """Write rendered images beside the inputs every this many steps (0: never)."""

    checkpoint_every: int = 100
    """Write a checkpoint every this many steps (and always at the end and on Ctrl-C)."""

    eval_every: int = 0
    """Run the task's evaluation on the held-out clips every this many steps (0: only at the end)."""

    keep_checkpoints: int = 3
    """Keep this many most recent step checkpoints (plus `last.pt`)."""

    num_workers: int = 0
    """Data-loader worker processes."""

    max_bad_steps: int = 0
    """Steps whose loss or gradient is NaN or infinite that are skipped (no update; counted in losses.jsonl,
    TensorBoard `train/bad_steps` and summary.json) before the run stops with `NonFiniteLossError`; 0: stop at the first."""


@dataclass
class ExperimentConfig:
    """Base of every stage's configuration: which stage, and its trainer settings.

    Subclasses add their own dataclass fields (data, model, losses).
    """

    stage: str = ""
    """Name of the stage (the registry key of its TrainTask)."""

    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    """The training loop."""


@dataclass
class StepOutput:
    """What one training step of a task returns."""

    loss: torch.Tensor
    """Scalar total loss; the trainer calls backward on it."""

    scalars: dict[str, float] = field(default_factory=dict)
    """Loss terms and diagnostics (floats) written to TensorBoard under `train/`."""

    images: dict[str, torch.Tensor] = field(default_factory=dict)
    """Optional pictures, [3, H, W] float in [0, 1] (sRGB for display), written under `images/`;
    only requested on image steps (see `TrainTask.step`)."""


class TrainTask(abc.ABC):
    """One training stage: its model, its data, and what a step computes."""

    run_dir: Path | None = None
    """The run folder, set by the trainer before `build_datasets` (a task may keep a cache in RUN/cache)."""

    def __init__(self, config: ExperimentConfig):
        self.config = config

    @abc.abstractmethod
    def build_model(self) -> torch.nn.Module:
        """The trainable model (the trainer wraps it in DDP when distributed)."""

    @abc.abstractmethod
    def build_datasets(self, data_dir: Path) -> tuple[torch.utils.data.Dataset, torch.utils.data.Dataset | None]:
        """(training set, held-out set or None) read from `data_dir`; items are dicts of tensors."""

    def parameter_groups(self, model: torch.nn.Module) -> list[dict]:
        """Optimiser parameter groups; the default is every trainable parameter at the trainer's lr."""
        return [{"params": [p for p in model.parameters() if p.requires_grad]}]

    @abc.abstractmethod
    def step(self, model: torch.nn.Module, batch: dict, step: int, render_seed: int, want_images: bool) -> StepOutput:
        """Forward one batch and return its loss.

        Args:
            model: the model, possibly DDP-wrapped (call it, do not reach into `.module` for the forward).
            batch: a collated batch of `batch_clips` dataset items.
            step: the global step (0-based) being computed.
            render_seed: the seed to give the renderer this step (deterministic in seed, step and rank,
                so that a resumed run renders the same noise as an uninterrupted one).
            want_images: fill `StepOutput.images` this step.
        """

    def evaluate(self, model: torch.nn.Module, dataset: torch.utils.data.Dataset) -> dict[str, float]:
        """Metrics on held-out data (e.g. mask IoU), written under `eval/`. Default: none."""
        return {}


_PRESETS: dict[str, Callable[[], ExperimentConfig]] = {}
_TASKS: dict[str, Callable[[ExperimentConfig], TrainTask]] = {}
_CONFIG_CLASSES: dict[str, type[ExperimentConfig]] = {}


def register_preset(name: str, factory: Callable[[], ExperimentConfig]) -> None:
    """Make `factory()` available as `ponymitsuba train --config NAME`."""
    _PRESETS[name] = factory


def register_task(stage: str, factory: Callable[[ExperimentConfig], TrainTask], config_class: type[ExperimentConfig] | None = None) -> None:
    """Make `factory(config)` the TrainTask of configs whose `stage` is `stage`.

    config_class: the stage's ExperimentConfig subclass, which a saved config.json with this
    `stage` is read into (`ponymitsuba.config`); default: the class of the stage's presets.
    """
    _TASKS[stage] = factory
    if config_class is not None:
        _CONFIG_CLASSES[stage] = config_class


def _load_builtin_stages() -> None:
    # Stages register themselves on import; importing here keeps the trainer free of stage imports.
    import importlib

    for module in ("ponymitsuba.train.toy", "ponymitsuba.train.stage1", "ponymitsuba.train.stage2"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:  # a stage not written yet must not break the others
            if err.name != module:
                raise


def preset_names() -> list[str]:
    _load_builtin_stages()
    return sorted(_PRESETS)


def stage_names() -> list[str]:
    _load_builtin_stages()
    return sorted(_TASKS)


def config_class_for(stage: str) -> type[ExperimentConfig] | None:
    """The config class of `stage`: the one given to `register_task`, else the class of its presets."""
    _load_builtin_stages()
    if stage in _CONFIG_CLASSES:
        return _CONFIG_CLASSES[stage]
    classes = {type(cfg) for cfg in (factory() for factory in _PRESETS.values()) if cfg.stage == stage}
    if len(classes) > 1:
        raise TypeError(f"stage {stage!r} has presets of several config classes; pass config_class= to register_task")
    return classes.pop() if classes else None


def preset(name: str) -> ExperimentConfig:
    """A fresh copy of the preset `name`."""
    _load_builtin_stages()
    if name not in _PRESETS:
        from ponymitsuba.errors import InputError

        raise InputError(f"unknown preset {name!r}; presets: {', '.join(sorted(_PRESETS)) or 'none'}")
    return _PRESETS[name]()


def task_for(config: ExperimentConfig) -> TrainTask:
    """The TrainTask of `config.stage`."""
    _load_builtin_stages()
    if config.stage not in _TASKS:
        from ponymitsuba.errors import InputError

        raise InputError(f"unknown stage {config.stage!r}; stages: {', '.join(sorted(_TASKS)) or 'none'}")
    return _TASKS[config.stage](config)
