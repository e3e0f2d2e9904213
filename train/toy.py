"""The `toy` stage: the trainer's self-test (`ponymitsuba train --config toy`).

A small MLP regresses a fixed random smooth function from synthetic items;
it needs no data folder (`--data` is ignored) and trains in seconds on a
CPU. It exercises everything the trainer promises a real stage: dropout
draws from torch's global RNG, each step perturbs its inputs with noise
seeded by the step's `render_seed` (standing in for the renderer's sampling
noise), items carry a non-tensor value (their index, collated as a list),
images are returned on image steps and `evaluate` reports a held-out error.
A resumed toy run matches an uninterrupted one only if all of that is
restored exactly, which is what tests/test_trainer.py checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from ponymitsuba.train.task import (
    ExperimentConfig,
    StepOutput,
    TrainerConfig,
    TrainTask,
    register_preset,
    register_task,
)

__all__ = ["ToyConfig", "ToyDataConfig", "ToyModelConfig", "ToyTask"]


@dataclass
class ToyDataConfig:
    """The synthetic regression problem."""

    train_items: int = 64
    """Items in the training set."""

    heldout_items: int = 16
    """Items in the held-out set (0: no evaluation)."""

    input_dim: int = 8
    """Size of each item's input vector."""

    output_dim: int = 2
    """Size of each item's target vector."""

    data_seed: int = 1234
    """Seed of the inputs and of the target function (independent of trainer.seed)."""

    input_noise: float = 0.05
    """Standard deviation of the noise added to the inputs each step, drawn from the step's render seed."""


@dataclass
class ToyModelConfig:
    """The MLP."""

    hidden: tuple[int, ...] = (32, 32)
    """Widths of the hidden layers."""

    activation: Literal["tanh", "relu"] = "tanh"
    """Non-linearity between layers."""

    dropout: float = 0.1
    """Dropout after each hidden layer (training only)."""


def _toy_trainer() -> TrainerConfig:
    return TrainerConfig(steps=200, lr=3e-3, batch_clips=8, log_every=10, image_every=50, checkpoint_every=50, eval_every=50)


@dataclass
class ToyConfig(ExperimentConfig):
    """The trainer's self-test stage."""

    stage: str = "toy"
    """Name of the stage (the registry key of its TrainTask)."""

    trainer: TrainerConfig = field(default_factory=_toy_trainer)
    """The training loop."""

    data: ToyDataConfig = field(default_factory=ToyDataConfig)
    """The synthetic data."""

    model: ToyModelConfig = field(default_factory=ToyModelConfig)
    """The network."""


class ToyDataset(torch.utils.data.Dataset):
    """Items {"x": [input_dim], "y": [output_dim], "index": int}."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor):
        self.x, self.y = x, y

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, index: int) -> dict:
        return {"x": self.x[index], "y": self.y[index], "index": int(index)}


class ToyTask(TrainTask):
    config: ToyConfig

    def build_model(self) -> torch.nn.Module:
        m, d = self.config.model, self.config.data
        activation = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[m.activation]
        layers: list[torch.nn.Module] = []
        width = d.input_dim
        for hidden in m.hidden:
            layers += [torch.nn.Linear(width, hidden), activation(), torch.nn.Dropout(m.dropout)]
            width = hidden
        layers.append(torch.nn.Linear(width, d.output_dim))
        return torch.nn.Sequential(*layers)

    def build_datasets(self, data_dir: Path | None):
        d = self.config.data
        # Own generator: the data must not depend on (or shift) the trainer's random streams.
        generator = torch.Generator().manual_seed(d.data_seed)
        mixing = torch.randn(d.input_dim, 16, generator=generator) / d.input_dim**0.5  # a smooth target, learnt in a few steps
        readout = torch.randn(16, d.output_dim, generator=generator) / 4.0
        x = torch.randn(d.train_items + d.heldout_items, d.input_dim, generator=generator)
        y = torch.sin(x @ mixing) @ readout
        train = ToyDataset(x[: d.train_items], y[: d.train_items])
        heldout = ToyDataset(x[d.train_items:], y[d.train_items:]) if d.heldout_items else None
        return train, heldout

    def step(self, model, batch, step, render_seed, want_images) -> StepOutput:
        noise = torch.Generator().manual_seed(render_seed)
        x = batch["x"] + self.config.data.input_noise * torch.randn(batch["x"].shape, generator=noise)
        prediction = model(x)
        mse = torch.nn.functional.mse_loss(prediction, batch["y"])
        images = {"prediction_vs_target": _scatter_image(prediction.detach(), batch["y"])} if want_images else {}
        return StepOutput(loss=mse, scalars={"mse": float(mse.detach()), "prediction_std": float(prediction.detach().std())}, images=images)

    def evaluate(self, model, dataset) -> dict[str, float]:
        prediction = model(dataset.x)
        return {"mse": float(torch.nn.functional.mse_loss(prediction, dataset.y))}


def _scatter_image(prediction: torch.Tensor, target: torch.Tensor, size: int = 32) -> torch.Tensor:
    """[3, size, size]: target (green) against prediction (red) of the first output, item by column."""
    image = torch.zeros(3, size, size)
    scale = max(float(target[:, 0].abs().max()), 1e-6)
    for i in range(len(target)):
        column = int(i * size / len(target))
        for channel, value in ((1, target[i, 0]), (0, prediction[i, 0])):
            row = int((1 - (float(value) / scale + 1) / 2) * (size - 1))
            image[channel, min(max(row, 0), size - 1), column] = 1.0
    return image


register_preset("toy", ToyConfig)
register_task("toy", ToyTask, config_class=ToyConfig)
