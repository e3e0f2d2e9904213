"""The generic training loop every stage shares (`ponymitsuba train`).

`train(config, data_dir, out_dir)` builds the stage's `TrainTask` from the
config and runs `config.trainer.steps` optimiser steps. What it guarantees:

- Determinism: torch, numpy and Python are seeded from `trainer.seed`; the
  data order is a fixed function of (seed, step, rank) (`StepOrder`), and so
  is the seed handed to the renderer each step (`render_seed`). A resumed run
  restores model, optimiser and RNG states and continues exactly where the
  uninterrupted run would be (with `num_workers=0`; data-side randomness in
  worker processes should be derived from the item index).
- Checkpoints (`ponymitsuba.train.checkpoint`): every `checkpoint_every`
  steps, at the end, and on Ctrl-C / SIGTERM, atomically. The first Ctrl-C
  (or a SIGTERM) finishes the current forward pass, saves and exits; a
  second Ctrl-C stops at once without saving.
- A non-finite loss or gradient skips the step's update (it is logged and
  counted; the count is checkpointed) while at most `trainer.max_bad_steps`
  steps were skipped; beyond that it stops the run with `NonFiniteLossError`
  naming the step and the loss terms; no checkpoint is written for it, so
  the last good one stays.
- Logs (rank 0 only): a tqdm bar with the loss, TensorBoard under
  RUN/tensorboard (scalars every `log_every`, the task's images every
  `image_every`, evaluation every `eval_every` and at the end), and a plain
  RUN/losses.jsonl (one line per step) that a resume first cuts back to the
  checkpoint's step, so it always holds one clean curve.
- Distributed (`ponymitsuba.train.distributed`): under torchrun each rank
  takes its share of each step's clips, DDP averages the gradients; the
  logged loss is the mean over ranks (the other scalars are rank 0's), and at
  the end the ranks' parameter checksums must agree (RUN/ranks.json).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.config import to_dict
from ponymitsuba.errors import InputError, PonymitsubaError
from ponymitsuba.io.atomic import write_text_atomic
from ponymitsuba.seeds import derive_seed
from ponymitsuba.train import checkpoint as ckpt
from ponymitsuba.train.distributed import DistributedContext, check_checksums_agree, parameter_checksum, unwrap
from ponymitsuba.train.task import ExperimentConfig, StepOutput, TrainerConfig, task_for

__all__ = ["NonFiniteLossError", "StepOrder", "collate_items", "derive_seed", "render_seed", "train"]


class NonFiniteLossError(PonymitsubaError, FloatingPointError):
    """The loss (or its gradient) became NaN or infinite."""


# --- seeds and data order ---------------------------------------------------------------------

def render_seed(seed: int, step: int, rank: int) -> int:
    """The renderer's seed for `step` on `rank`: fits in 31 bits, identical in a resumed run."""
    return derive_seed("render", seed, step, rank)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed & 0xFFFFFFFF)
    torch.manual_seed(seed)


class StepOrder(torch.utils.data.Sampler):
    """Which dataset items each step of each rank sees; yields one list of indices per step.

    Items are drawn from an endless sequence of epochs, each a permutation of the dataset
    from a generator seeded by (seed, epoch). Step s of W ranks takes positions
    s*B*W ... (s+1)*B*W - 1 of that sequence, rank r the B of them starting at s*B*W + r*B:
    global step s maps to fixed (epoch, position) pairs, the ranks' shares are disjoint, and a
    run resumed at step s continues exactly.
    """

    def __init__(self, dataset_size: int, batch_clips: int, seed: int, start_step: int, stop_step: int,
                 rank: int = 0, world_size: int = 1):
        if dataset_size < 1:
            raise ValueError("the training set is empty")
        self.dataset_size, self.batch_clips, self.seed = dataset_size, batch_clips, seed
        self.start_step, self.stop_step = start_step, stop_step
        self.rank, self.world_size = rank, world_size
        self._epochs: dict[int, list[int]] = {}

    def epoch_order(self, epoch: int) -> list[int]:
        if epoch not in self._epochs:
            if len(self._epochs) > 2:  # a step spans at most a few epochs
                self._epochs.pop(min(self._epochs))
            generator = torch.Generator().manual_seed(derive_seed("order", self.seed, epoch))
            self._epochs[epoch] = torch.randperm(self.dataset_size, generator=generator).tolist()
        return self._epochs[epoch]

    def indices(self, step: int) -> list[int]:
        first = (step * self.world_size + self.rank) * self.batch_clips
        positions = range(first, first + self.batch_clips)
        return [self.epoch_order(p // self.dataset_size)[p % self.dataset_size] for p in positions]

    def __iter__(self):
        for step in range(self.start_step, self.stop_step):
            yield self.indices(step)

    def __len__(self) -> int:
        return max(0, self.stop_step - self.start_step)


def collate_items(items: list[dict]) -> dict:
    """A batch of dataset items: tensors stacked on a new first axis, other values as lists."""
    keys = list(items[0])
    for item in items[1:]:
        if list(item) != keys:
            raise InputError(f"dataset items have different keys: {sorted(keys)} and {sorted(item)}")
    batch = {}
    for key in keys:
        values = [item[key] for item in items]
        if isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise InputError(f"dataset items' {key!r} tensors differ in shape ({sorted(shapes)}); they cannot be batched")
            batch[key] = torch.stack(values)
        else:
            batch[key] = values
    return batch


# --- logs -------------------------------------------------------------------------------------

class JsonLines:
    """An append-only JSON-lines log that a resume cuts back to the checkpoint's step."""

    def __init__(self, path: Path, keep_before_step: int | None):
        self.path = path
        if keep_before_step is not None:
            self._truncate(keep_before_step)
        self._file = open(path, "a", encoding="utf-8")

    def _truncate(self, step: int) -> None:
        if not self.path.is_file():
            return
        kept = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # the half line of a killed run
                continue
            if record.get("step", step) < step:
                kept.append(line)
        write_text_atomic(self.path, "".join(f"{line}\n" for line in kept))

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class StopRequest:
    """SIGINT / SIGTERM set a flag that the loop checks once per step (so a checkpoint is consistent).

    A second SIGINT raises KeyboardInterrupt at once. Outside the main thread signals cannot be
    caught; there this does nothing.
    """

    def __init__(self):
        self.signal_number: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame):
        if self.signal_number == signal.SIGINT and signum == signal.SIGINT:
            raise KeyboardInterrupt
        if self.signal_number is None:
            self.signal_number = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        return False


@contextlib.contextmanager
def _rng_untouched():
    """Evaluation must not shift the training's random streams (or an eval step would change the curve)."""
    np_state, py_state = np.random.get_state(), random.getstate()
    with torch.random.fork_rng(devices=[]):
        yield
    np.random.set_state(np_state)
    random.setstate(py_state)


# --- the loop ---------------------------------------------------------------------------------

def _check_trainer_config(t: TrainerConfig) -> None:
    for name in ("steps", "log_every", "image_every", "checkpoint_every", "eval_every", "keep_checkpoints", "num_workers"):
        if getattr(t, name) < 0:
            raise InputError(f"trainer.{name} must be >= 0, got {getattr(t, name)}")
    if t.batch_clips < 1:
        raise InputError(f"trainer.batch_clips must be >= 1, got {t.batch_clips}")
    if t.max_bad_steps < 0:
        raise InputError(f"trainer.max_bad_steps must be >= 0, got {t.max_bad_steps}")
    if t.grad_clip is not None and not t.grad_clip > 0:
        raise InputError(f"trainer.grad_clip must be > 0 or null, got {t.grad_clip}")


def _format_terms(output: StepOutput) -> str:
    terms = dict(output.scalars)
    return ", ".join(f"{k}={v:.6g}" if isinstance(v, (int, float)) else f"{k}={v}" for k, v in terms.items()) or "none reported"


def train(config: ExperimentConfig, data_dir: str | os.PathLike | None, out_dir: str | os.PathLike,
          resume: bool = False, show_progress: bool = True, *, overwrite: bool = False) -> dict:
    """Train `config`'s stage on `data_dir`, writing the run folder `out_dir`; returns a summary dict.

    The summary has: run_dir, stage, start_step, steps (the target), final_step, final_loss,
    eval (the last metrics), seconds, steps_per_second, checkpoint, world_size, checksum, ranks
    (each rank's checksum) and interrupted (None, or the signal's name).
    """
    dist_ctx = DistributedContext.from_environment()
    try:
        return _train(config, data_dir, Path(out_dir), resume, overwrite, show_progress, dist_ctx)
    finally:
        dist_ctx.close()


def _train(config, data_dir, run_dir: Path, resume, overwrite, show_progress, dist_ctx: DistributedContext) -> dict:
    t: TrainerConfig = config.trainer
    _check_trainer_config(t)
    config_dict = to_dict(config)

    # Every rank checks (read-only, same answer) before the slow building; rank 0 alone writes,
    # and only once the data loaded, so that a typo in --data does not leave a run folder behind.
    resume_from, clear = ckpt.open_run_dir(run_dir, config_dict, resume, overwrite)

    # Same seed on every rank for building: identical datasets and initial weights.
    seed_everything(t.seed)
    task = task_for(config)
    task.run_dir = run_dir
    model = task.build_model()
    train_set, heldout_set = task.build_datasets(None if data_dir is None else Path(data_dir))
    if len(train_set) == 0:
        raise InputError("the training set is empty", data_dir)
    dist_ctx.barrier()
    if dist_ctx.is_main:
        ckpt.prepare_run_dir(run_dir, config_dict, clear)
    dist_ctx.barrier()
    optimiser = torch.optim.AdamW(task.parameter_groups(model), lr=t.lr, weight_decay=t.weight_decay)

    start_step = 0
    restored = None
    bad_steps: list[int] = []
    if resume_from is not None:
        state = ckpt.load_checkpoint(resume_from)
        unwrap(model).load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        start_step = int(state["step"])
        bad_steps = [int(s) for s in state.get("bad_steps", [])]
        if state.get("world_size") == dist_ctx.world_size:
            restored = state["rng"][dist_ctx.rank]
        elif dist_ctx.is_main:
            print(f"train: the checkpoint was written by {state.get('world_size')} process(es), this run has "
                  f"{dist_ctx.world_size}; random streams restart from the seed (the run will not match an uninterrupted one)")
    model = dist_ctx.wrap(model)
    # The step-time random streams (dropout, augmentation) differ per rank, so that ranks do not
    # draw the same noise for different clips.
    if restored is not None:
        ckpt.restore_rng_state(restored)
    else:
        seed_everything(derive_seed("train", t.seed, dist_ctx.rank, start_step))

    order = StepOrder(len(train_set), t.batch_clips, t.seed, start_step, t.steps, dist_ctx.rank, dist_ctx.world_size)
    # The loader's own generator: otherwise creating its iterator draws from torch's global RNG,
    # and a resumed run's dropout masks would be one draw off.
    loader = torch.utils.data.DataLoader(train_set, batch_sampler=order, collate_fn=collate_items, num_workers=t.num_workers,
                                         generator=torch.Generator().manual_seed(derive_seed("loader", t.seed, dist_ctx.rank, start_step)))
    params = [p for group in optimiser.param_groups for p in group["params"]]

    logs = _RunLogs(run_dir, dist_ctx.is_main, start_step, resumed=resume_from is not None)
    progress = _progress_bar(t.steps, start_step, config.stage, disable=not (show_progress and dist_ctx.is_main))
    run = _Loop(task, model, optimiser, params, loader, t, run_dir, config_dict, heldout_set, dist_ctx, logs, progress)
    run.last_checkpoint = resume_from
    run.bad_steps = bad_steps
    try:
        if resume_from is not None and t.eval_every and start_step % t.eval_every == 0 and start_step < t.steps:
            run.evaluate(start_step)  # the killed run's evaluation here was cut from eval.jsonl with its later lines
        step, interrupted = run.steps(start_step, config.stage)
        if interrupted is None and run.evaluated_at != step:
            run.evaluate(step)
    finally:
        progress.close()
        logs.close()

    seconds = time.perf_counter() - run.started
    checksums = dist_ctx.gather(parameter_checksum(model))
    hosts = dist_ctx.gather({"host": socket.gethostname(), "pid": os.getpid()})
    ranks = [{"rank": r, "checksum": c, **info} for r, (c, info) in enumerate(zip(checksums, hosts))]
    summary = {
        "run_dir": str(run_dir), "stage": config.stage, "start_step": start_step, "steps": t.steps, "final_step": step,
        "final_loss": run.last_loss, "eval": run.last_eval, "seconds": seconds,
        "steps_per_second": (step - start_step) / seconds if seconds > 0 else 0.0,
        "checkpoint": None if run.last_checkpoint is None else str(run_dir / ckpt.CHECKPOINT_DIR / ckpt.LAST),
        "world_size": dist_ctx.world_size, "rank": dist_ctx.rank, "checksum": checksums[0], "ranks": ranks,
        "interrupted": interrupted, "bad_steps": list(run.bad_steps),
    }
    if dist_ctx.is_main:
        write_text_atomic(run_dir / "ranks.json", json.dumps(ranks, indent=2) + "\n")
        write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    check_checksums_agree(checksums)  # after ranks.json, so that the record shows the disagreement
    return summary


class _Loop:
    """The optimisation loop of one `train` call, with its checkpoint and evaluation hooks."""

    def __init__(self, task, model, optimiser, params, loader, t: TrainerConfig, run_dir: Path, config_dict: dict,
                 heldout_set, dist_ctx: DistributedContext, logs: _RunLogs, progress):
        self.task, self.model, self.optimiser, self.params, self.loader, self.t = task, model, optimiser, params, loader, t
        self.run_dir, self.config_dict, self.heldout_set, self.dist, self.logs, self.progress = run_dir, config_dict, heldout_set, dist_ctx, logs, progress
        self.last_checkpoint: Path | None = None
        self.last_eval: dict[str, float] = {}
        self.evaluated_at: int | None = None
        self.last_loss: float | None = None
        self.bad_steps: list[int] = []
        """Steps skipped for a non-finite loss or gradient (this run and the runs it resumed)."""
        self.started = time.perf_counter()

    def steps(self, start_step: int, stage: str) -> tuple[int, str | None]:
        """Run steps start_step ... t.steps - 1; returns (steps completed, the stopping signal's name or None)."""
        t, dist_ctx = self.t, self.dist
        with StopRequest() as stop:
            self.model.train()
            batches = iter(self.loader)
            for step in range(start_step, t.steps):
                # The random state before this step's data and forward pass: a stop after the forward
                # pass saves this one, so that the resumed run redraws the step's dropout exactly.
                rng_before_step = ckpt.capture_rng_state()
                batch = next(batches)
                want_images = dist_ctx.is_main and t.image_every > 0 and step % t.image_every == 0
                output = self.task.step(self.model, batch, step, render_seed(t.seed, step, dist_ctx.rank), want_images)
                loss = output.loss
                if loss.numel() != 1:
                    raise TypeError(f"the {stage} task's step returned a loss of shape {tuple(loss.shape)}, not a scalar")
                local_loss = float(loss.detach())
                nonfinite, stop_now, mean_loss = dist_ctx.step_status(not math.isfinite(local_loss), stop.signal_number is not None, local_loss)
                if stop_now:  # this step's update is not applied: the checkpoint holds `step` whole steps
                    self.save(step, rng_before_step)
                    return step, signal.Signals(stop.signal_number).name if stop.signal_number else "a signal on another rank"
                self.optimiser.zero_grad(set_to_none=True)
                if nonfinite:
                    self._bad_step(step, f"non-finite loss at step {step} (loss {local_loss} on rank {dist_ctx.rank}; "
                                         f"terms: {_format_terms(output)})", output, mean_loss, float("nan"))
                    continue
                loss.backward()
                grad_norm = self._gradient_norm()  # after DDP's all-reduce: every rank sees the same norm
                if not math.isfinite(grad_norm):
                    self._bad_step(step, f"non-finite gradient at step {step} (gradient norm {grad_norm}, loss {mean_loss:.6g}; "
                                         f"terms: {_format_terms(output)})", output, mean_loss, grad_norm)
                    continue
                self.optimiser.step()
                done = step + 1
                self.last_loss = mean_loss
                self.logs.step(step, mean_loss, grad_norm, output, self.optimiser, t, len(self.bad_steps))
                self.progress.set_postfix(loss=f"{mean_loss:.4g}", refresh=False)
                self._after_step(done)
        return max(start_step, t.steps), None

    def _after_step(self, done: int) -> None:
        t = self.t
        self.progress.update(1)
        if t.eval_every and done % t.eval_every == 0:
            self.evaluate(done)
        if (t.checkpoint_every and done % t.checkpoint_every == 0) or done == t.steps:
            self.save(done)

    def _bad_step(self, step: int, problem: str, output: StepOutput, loss: float, grad_norm: float) -> None:
        """Skip `step`'s update (no optimiser step), or stop the run once more than max_bad_steps were skipped."""
        self.optimiser.zero_grad(set_to_none=True)
        if len(self.bad_steps) >= self.t.max_bad_steps:
            skipped = f"; {len(self.bad_steps)} earlier step(s) were skipped (trainer.max_bad_steps={self.t.max_bad_steps})" if self.bad_steps else ""
            raise NonFiniteLossError(f"{problem}{skipped}; {self._last_good()}")
        self.bad_steps.append(step)
        if self.dist.is_main:
            from tqdm import tqdm

            tqdm.write(f"train: skipped the update of step {step}, {problem} "
                       f"({len(self.bad_steps)} of at most trainer.max_bad_steps={self.t.max_bad_steps})")
        self.logs.step(step, loss, grad_norm, output, self.optimiser, self.t, len(self.bad_steps), skipped=True)
        self._after_step(step + 1)

    def _gradient_norm(self) -> float:
        """The global gradient norm, after clipping it to trainer.grad_clip when that is set."""
        grads = [p.grad for p in self.params if p.grad is not None]
        if self.t.grad_clip is not None:
            return float(torch.nn.utils.clip_grad_norm_(self.params, self.t.grad_clip))
        return float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0

    def save(self, steps_done: int, rng_state: dict | None = None) -> None:
        rng_states = self.dist.gather(rng_state or ckpt.capture_rng_state())  # a collective: every rank calls it
        if self.dist.is_main:
            self.last_checkpoint = ckpt.save_checkpoint(self.run_dir, {
                "step": steps_done, "model": unwrap(self.model).state_dict(), "optimiser": self.optimiser.state_dict(),
                "rng": rng_states, "world_size": self.dist.world_size, "config": self.config_dict,
                "bad_steps": list(self.bad_steps),
            }, self.t.keep_checkpoints)
        else:
            self.last_checkpoint = self.run_dir / ckpt.CHECKPOINT_DIR / ckpt.step_file_name(steps_done)

    def evaluate(self, steps_done: int) -> None:
        self.evaluated_at = steps_done
        if self.heldout_set is None or not self.dist.is_main:
            return
        inner = unwrap(self.model)  # not the DDP wrapper: its forward would wait for the other ranks
        inner.eval()
        try:
            with _rng_untouched(), torch.no_grad():
                self.last_eval = {k: float(v) for k, v in self.task.evaluate(inner, self.heldout_set).items()}
        finally:
            inner.train()
        self.logs.evaluation(steps_done, self.last_eval)

    def _last_good(self) -> str:
        if self.last_checkpoint is None:
            return "no checkpoint was written yet"
        return f"the last good checkpoint, {self.last_checkpoint} (= {ckpt.LAST}), is kept"


def _progress_bar(total: int, initial: int, stage: str, disable: bool):
    # tqdm directly rather than dataset.jobs.progress_bar: that one counts frames and cannot start part-way.
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=f"train {stage}", unit="step", disable=disable, dynamic_ncols=True)


def _wait_for_a_later_second(folder: Path) -> None:
    """Sleep until the clock passes every existing event file's timestamp (whole seconds).

    TensorBoard reads a run's event files in name order, which starts with the creation second;
    a resume within the same second as the killed run would be read first and its purge lost.
    """
    stamps = []
    for path in folder.glob("events.out.tfevents.*"):
        with contextlib.suppress(IndexError, ValueError):
            stamps.append(int(path.name.split(".")[3]))
    while stamps and time.time() < max(stamps) + 1:
        time.sleep(0.05)


def _json_number(value: float) -> float | str:
    """A float for JSON: NaN and infinities as the strings "nan", "inf", "-inf" (strict JSON has no such numbers)."""
    return value if math.isfinite(value) else str(value)


class _RunLogs:
    """losses.jsonl, eval.jsonl and TensorBoard of rank 0 (nothing on the other ranks)."""

    def __init__(self, run_dir: Path, enabled: bool, start_step: int, resumed: bool):
        self.enabled = enabled
        if not enabled:
            return
        keep = start_step if resumed else 0
        self.losses = JsonLines(run_dir / "losses.jsonl", keep)
        self.evals = JsonLines(run_dir / "eval.jsonl", keep)
        from torch.utils.tensorboard import SummaryWriter

        folder = run_dir / "tensorboard"
        if resumed:
            _wait_for_a_later_second(folder)
        # purge_step: TensorBoard drops the events a killed run wrote past the checkpoint.
        self.writer = SummaryWriter(str(folder), purge_step=start_step if resumed else None)

    def step(self, step: int, loss: float, grad_norm: float, output: StepOutput, optimiser, t: TrainerConfig,
             bad_steps: int = 0, skipped: bool = False) -> None:
        if not self.enabled:
            return
        scalars = {k: float(v) for k, v in output.scalars.items()}
        record = {"step": step, "loss": _json_number(loss), "grad_norm": _json_number(grad_norm),
                  "scalars": {k: _json_number(v) for k, v in scalars.items()}}
        if skipped:  # the update was not applied (non-finite loss or gradient)
            record["skipped"] = True
        self.losses.write(record)
        if bad_steps or skipped:
            self.writer.add_scalar("train/bad_steps", bad_steps, step)
        if skipped:
            return
        if t.log_every and step % t.log_every == 0:
            self.writer.add_scalar("train/loss", loss, step)
            self.writer.add_scalar("train/grad_norm", grad_norm, step)
            self.writer.add_scalar("train/lr", optimiser.param_groups[0]["lr"], step)
            for name, value in scalars.items():
                self.writer.add_scalar(f"train/{name}", value, step)
        for name, image in output.images.items():
            self.writer.add_image(f"images/{name}", image.detach().float().clamp(0, 1).cpu(), step)

    def evaluation(self, steps_done: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.evals.write({"step": steps_done, "metrics": metrics})
        for name, value in metrics.items():
            self.writer.add_scalar(f"eval/{name}", value, steps_done)

    def close(self) -> None:
        if self.enabled:
            self.losses.close()
            self.evals.close()
            self.writer.close()
