"""The run folder, its checkpoints, and the RNG states they carry.

Run folder layout (`ponymitsuba train --out RUN`):

    RUN/config.json                    the resolved config of the run (rewritten on resume)
    RUN/losses.jsonl                   one JSON line per step: {"step", "loss", "grad_norm", "scalars"}
    RUN/eval.jsonl                     one JSON line per evaluation: {"step", "metrics"}
    RUN/tensorboard/                   TensorBoard events (train/, eval/, images/)
    RUN/checkpoints/step_0000100.pt    a checkpoint after 100 steps (the newest `keep_checkpoints` kept)
    RUN/checkpoints/last.pt            the newest checkpoint (a hard link to its step file)
    RUN/ranks.json                     each rank's parameter checksum at the end
    RUN/summary.json                   what `train` returned

A checkpoint is one `torch.save` dict: `model` (the unwrapped state dict),
`optimiser`, `step` (steps completed), `rng` (torch, numpy and Python RNG
states of every rank), `world_size` and `config` (the resolved config dict:
the config is embedded, no separate JSON beside it). It holds only tensors
and plain Python data, so it loads with `torch.load(weights_only=True)`.

Every checkpoint is written to a temporary file, flushed to disk and renamed
into place; `last.pt` is then replaced by a hard link to it, atomically. A
kill at any moment leaves `last.pt` and every `step_*.pt` either the old
complete file or the new complete file, never half of one.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import shutil
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.config import diff_configs
from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import atomic_path, write_text_atomic

__all__ = [
    "CHECKPOINT_DIR", "CONFIG_FILE", "LAST", "capture_rng_state", "latest_checkpoint", "load_checkpoint",
    "open_run_dir", "prepare_run_dir", "restore_rng_state", "save_checkpoint",
]

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
CACHE_DIR = "cache"
"""A task's cache inside the run folder (e.g. stage 2's teacher records); it may be written before config.json."""
LAST = "last.pt"
CHECKPOINT_FORMAT = "ponymitsuba-checkpoint-1"
# Everything a run writes at the top of RUN/ (removed by --overwrite, nothing else is).
RUN_ENTRIES = (CONFIG_FILE, "losses.jsonl", "eval.jsonl", "tensorboard", CHECKPOINT_DIR, "ranks.json", "summary.json")
# The only setting a resumed run may change: it just moves the finish line.
RESUMABLE_CHANGES = {"trainer.steps"}

_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")


def step_file_name(step: int) -> str:
    return f"step_{step:07d}.pt"


# --- RNG states -------------------------------------------------------------------------------

def capture_rng_state() -> dict:
    """This process's torch (CPU and CUDA), numpy and Python RNG states, as checkpointable data."""
    bit_generator, key, pos, has_gauss, cached_gaussian = np.random.get_state()
    version, mt_state, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"bit_generator": bit_generator, "key": torch.from_numpy(key.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached_gaussian)},
        "python": {"version": version, "state": list(mt_state), "gauss_next": gauss_next},
    }


def restore_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state((n["bit_generator"], n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))


# --- checkpoints ------------------------------------------------------------------------------

def save_checkpoint(run_dir: Path, state: dict, keep: int) -> Path:
    """Write `state` (with its `step`) as checkpoints/step_XXXXXXX.pt and point last.pt at it.

    Keeps the `keep` newest step files (last.pt stays whatever `keep` is).
    """
    folder = Path(run_dir) / CHECKPOINT_DIR
    target = folder / step_file_name(int(state["step"]))
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as handle:
            torch.save({"format": CHECKPOINT_FORMAT, **state}, handle)
            handle.flush()
            os.fsync(handle.fileno())  # the rename must never publish a file still in the page cache only
    _point_last_at(target)
    _prune(folder, keep, keep_also=target)
    return target


def _point_last_at(target: Path) -> None:
    last = target.parent / LAST
    with atomic_path(last) as tmp:
        tmp.unlink()
        try:
            os.link(target, tmp)  # free and instant; the rename below swaps last.pt atomically
        except OSError:  # a file system without hard links
            shutil.copyfile(target, tmp)


def _prune(folder: Path, keep: int, keep_also: Path) -> None:
    steps = sorted(_step_files(folder).items())
    for step, path in steps[: max(0, len(steps) - keep)]:
        if path != keep_also or keep == 0:
            path.unlink()


def _step_files(folder: Path) -> dict[int, Path]:
    if not folder.is_dir():
        return {}
    found = {}
    for path in folder.iterdir():
        match = _STEP_FILE.match(path.name)
        if match:
            found[int(match.group(1))] = path
    return found


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest complete checkpoint of a run: its highest step file, else last.pt, else None."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    steps = _step_files(folder)
    if steps:
        return steps[max(steps)]
    last = folder / LAST
    return last if last.is_file() else None


def load_checkpoint(path: Path) -> dict:
    """A checkpoint dict (tensors on the CPU); InputError naming the file if it is not one."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError("no such checkpoint", path) from None
    except Exception as err:  # torch raises RuntimeError, EOFError, UnpicklingError, ... for broken files
        raise InputError(f"cannot read the checkpoint (truncated, or not a ponymitsuba checkpoint): {err}", path) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"not a ponymitsuba checkpoint (format {state.get('format') if isinstance(state, dict) else None!r})", path)
    return state


# --- the run folder ---------------------------------------------------------------------------

def open_run_dir(run_dir: Path, config: dict, resume: bool, overwrite: bool) -> tuple[Path | None, bool]:
    """Decide, without writing, how this run may use `run_dir`: (checkpoint to resume from, clear the folder first).

    - a folder holding a run (config.json) of another config: refused unless `resume` (the configs
      may differ only in trainer.steps; otherwise the error lists the differing keys) or `overwrite`;
    - a run of the same config: refused unless `resume` or `overwrite` once it has a checkpoint
      (a run that stopped before its first checkpoint has nothing to keep and starts again);
    - `resume` needs a run with at least one checkpoint;
    - a non-empty folder that holds no run: refused unless `overwrite`.
    """
    run_dir = Path(run_dir)
    if resume and overwrite:
        raise InputError("--resume continues the run in this folder and --overwrite deletes it; pass one of them", run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError("the run folder exists and is not a folder", run_dir)
    config_file = run_dir / CONFIG_FILE
    if not config_file.is_file():
        if resume:
            raise InputError(f"--resume: no training run here (no {CONFIG_FILE})", run_dir)
        if run_dir.is_dir() and any(p.name != CACHE_DIR for p in run_dir.iterdir()) and not overwrite:
            raise InputError("folder is not empty and holds no training run; pass --overwrite to write into it anyway", run_dir)
        return None, overwrite
    if overwrite:
        return None, True
    try:
        existing = json.loads(config_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the run's config ({err}); pass --overwrite to start again", config_file) from None
    differences = diff_configs(existing, config)
    checkpoint = latest_checkpoint(run_dir)
    if not resume:
        if differences:
            listed = ", ".join(key for key, _, _ in differences)
            raise InputError(f"folder holds a run of another config (differing: {listed}); pass --overwrite to replace it, "
                             f"or --resume to continue it (only trainer.steps may differ)", run_dir)
        if checkpoint is not None:
            raise InputError("folder already holds a run of this config; pass --resume to continue it or --overwrite to start again", run_dir)
        return None, True
    blocking = [(key, old, new) for key, old, new in differences if key not in RESUMABLE_CHANGES]
    if blocking:
        listed = "; ".join(f"{key}: {json.dumps(old)} in the run, {json.dumps(new)} now" for key, old, new in blocking)
        raise InputError(f"--resume: the config differs from the run's {CONFIG_FILE} in {listed} "
                         f"(only trainer.steps may change on resume; use --overwrite or another --out to start a new run)", run_dir)
    if checkpoint is None:
        raise InputError(f"--resume: the run has no checkpoint in {CHECKPOINT_DIR}/ (it stopped before its first one); "
                         f"run the same command without --resume to start it again", run_dir)
    return checkpoint, False


def prepare_run_dir(run_dir: Path, config: dict, clear: bool) -> None:
    """Create the run folder (first deleting a previous run's files if `clear`) and write config.json."""
    run_dir = Path(run_dir)
    if clear and run_dir.is_dir():
        for name in RUN_ENTRIES:
            path = run_dir / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    for stale in (run_dir / CHECKPOINT_DIR).glob(".*.tmp*"):  # temporaries of a run killed mid-write
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()
    write_text_atomic(run_dir / CONFIG_FILE, json.dumps(config, indent=2) + "\n")
