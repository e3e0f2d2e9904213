"""The ablations of supp Tables 1-3 (`ponymitsuba ablate --preset quick --init STAGE1_RUN --data DATA [--out DIR]`).

Every row is a stage-2 run trained from the same frozen stage-1 run and
evaluated by `train.evaluate.evaluate_run`:

* Table 1 (reconstruction of the held-out clips: PCK@0.1, mask IoU): the
  final model; without spatial transformers (`model.variant=no_spatial`);
  without the teacher loss (`losses.teacher=0`, trained by the rendering
  losses through Mitsuba instead: `losses.render=1`); without the motion VAE
  (`model.variant=per_frame`).
* Table 2 (MCD of generated motions, cut into 10-frame pieces): K = 10, 20,
  50, all three trained and evaluated on one set of long clips (`--long-data`,
  clips of at least 50 frames; rendered into OUT/long_data when not given),
  each step seeing the same number of frames (`frames_per_step` / K clips).
* Table 3 (PCK@0.1, mask IoU and MCD): lambda_KL = 0.01, 0.001, 0.0001.

The rows of Table 1 and 3 share the final model (lambda_KL = 0.001). A row
whose run finished and was evaluated is not trained again: a killed ablation
resumes with the same command. OUT/ablation.json and OUT/ablation.md (the
tables with the supp's numbers beside ours) are written atomically at the end.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

__all__ = ["ABLATION_PRESETS", "AblationPreset", "SUPP", "run_ablation"]

SUPP = {
    "table1": {"final": (37.6, 62.0), "no_spatial": (33.4, 58.9), "no_teacher": (32.4, 57.9), "no_vae": (44.3, 66.7)},
    "table2": {10: 38.03, 20: 38.25, 50: 39.25},
    "table3": {0.01: (33.58, 59.85), 0.001: (37.63, 62.03), 0.0001: (35.75, 61.11)},
}
"""The supp's numbers (real videos: PASCAL / APT-36K; PCK and IoU in %, MCD in the paper's units): only the ordering compares."""


@dataclass
class AblationPreset:
    """Sizes of one ablation run."""

    base: str = "stage2-quick"
    """The stage-2 preset every row starts from."""

    steps: int = 600
    """Training steps of every row (the rendering row included)."""

    render_steps: int = 150
    """Training steps of the no-teacher row (each renders one clip through Mitsuba)."""

    samples: int = 64
    """Generated motions per evaluation."""

    long_clips: int = 12
    """Clips of the rendered long set for Table 2."""

    long_frames: int = 50
    """Frames of each long clip (>= the largest K)."""

    long_heldout: int = 3
    """Long clips held out for Table 2's MCD."""

    long_resolution: int = 128
    """Frame size of the rendered long clips (stage 1 crops and resizes them to its own resolution)."""

    frames_per_step: int = 80
    """Table 2: clips per step are this many frames over K (the same frames per step for every K)."""

    overrides: tuple[str, ...] = ()
    """Further --set overrides of every row (e.g. smaller models in tests)."""


ABLATION_PRESETS = {
    "quick": AblationPreset(),
    "full": AblationPreset(base="stage2-full", steps=100_000, render_steps=20_000, samples=256, long_clips=64, long_heldout=8),
}


def _rows(preset: AblationPreset) -> list[tuple[str, str, list[str], str]]:
    """(table, row, overrides, data kind) of every run; data kind "short" (DATA) or "long" (the long clips)."""
    steps = [f"trainer.steps={preset.steps}"]
    rows = [
        ("table1", "final", steps, "short"),
        ("table1", "no_spatial", steps + ["model.variant=no_spatial"], "short"),
        ("table1", "no_teacher", [f"trainer.steps={preset.render_steps}", "losses.teacher=0", "losses.render=1.0", "trainer.batch_clips=1",
                                  "trainer.eval_every=0"], "short"),
        ("table1", "no_vae", steps + ["model.variant=per_frame"], "short"),
    ]
    for k in (10, 20, 50):
        # the same frames per step for every K (8 clips of 10, 4 of 20, 1 of 50): K=50 at 8 clips took 1.3 s a step
        rows.append(("table2", f"K={k}", steps + [f"model.frames={k}", f"data.heldout_clips={preset.long_heldout}", "trainer.eval_every=0",
                                                   f"trainer.batch_clips={max(1, preset.frames_per_step // k)}"], "long"))
    for kl in (0.01, 0.0001):
        rows.append(("table3", f"kl={kl}", steps + [f"losses.kl={kl}"], "short"))
    return rows


def _long_data(out: Path, preset: AblationPreset, long_data: str | os.PathLike | None, show_progress: bool) -> Path:
    if long_data is not None:
        return Path(long_data)
    from ponymitsuba.dataset.video import DatasetConfig, run_dataset

    folder = out / "long_data"
    run_dataset(DatasetConfig(clips=preset.long_clips, frames=preset.long_frames, resolution=preset.long_resolution, seed=77), folder, show_progress=show_progress)
    return folder


def _train_and_evaluate(config, data: Path, run: Path, samples: int, show_progress: bool) -> dict:
    from ponymitsuba.train.checkpoint import latest_checkpoint, load_checkpoint
    from ponymitsuba.train.evaluate import evaluate_run
    from ponymitsuba.train.trainer import train

    done = run / "evaluation.json"
    if done.is_file() and (run / "summary.json").is_file():
        summary = json.loads((run / "summary.json").read_text())
        if summary.get("final_step") == config.trainer.steps:
            return json.loads(done.read_text())
    checkpoint = latest_checkpoint(run) if (run / "config.json").is_file() else None
    finished = checkpoint is not None and int(load_checkpoint(checkpoint)["step"]) >= config.trainer.steps
    if not finished:
        train(config, data, run, resume=checkpoint is not None, show_progress=show_progress)
    return evaluate_run(run, data, samples=samples, show_progress=show_progress)


def run_ablation(init: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, preset: str | AblationPreset = "quick",
                 long_data: str | os.PathLike | None = None, show_progress: bool = True) -> dict:
    """Train and evaluate every row; returns {"tables": ..., "rows": {table/row: evaluation}, "seconds"}."""
    from ponymitsuba.config import apply_overrides
    from ponymitsuba.train.task import preset as stage_preset

    if isinstance(preset, str):
        if preset not in ABLATION_PRESETS:
            raise InputError(f"unknown ablation preset {preset!r}; presets: {', '.join(ABLATION_PRESETS)}")
        preset = ABLATION_PRESETS[preset]
    started = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = _rows(preset)
    long_folder = _long_data(out, preset, long_data, show_progress) if any(kind == "long" for *_, kind in rows) else None
    results: dict[str, dict] = {}
    for table, row, overrides, kind in rows:
        name = f"{table}/{row}"
        if show_progress:
            print(f"ablate: {name}", flush=True)
        # one teacher cache for every row (records are whole sequences: every K cuts its windows from them)
        shared = [f"init={Path(init).resolve()}", f"data.cache_dir={(out / 'cache').resolve()}"]
        config = apply_overrides(stage_preset(preset.base), [*shared, *preset.overrides, *overrides])
        source = long_folder if kind == "long" else Path(data)
        results[name] = _train_and_evaluate(config, source, out / table / row.replace("=", "_"), preset.samples, show_progress)
    results["table3/kl=0.001"] = results["table1/final"]
    report = {"preset": preset.__dict__ | {"overrides": list(preset.overrides)}, "tables": _tables(results), "rows": results,
              "seconds": time.perf_counter() - started}
    write_text_atomic(out / "ablation.json", json.dumps(report, indent=2) + "\n")
    write_text_atomic(out / "ablation.md", format_tables(report["tables"]))
    return report


def _tables(results: dict[str, dict]) -> dict:
    def recon(name):
        r = results[name]["reconstruction"]
        return {"pck": r.get("pck"), "mask_iou": r["mask_iou"]}

    def mcd(name):
        g = results[name].get("generation")
        return None if g is None else g["generated"]["mcd"]

    return {
        "table1": {row: {**recon(f"table1/{row}"), "supp": SUPP["table1"][row]} for row in ("final", "no_spatial", "no_teacher", "no_vae")},
        "table2": {str(k): {"mcd": mcd(f"table2/K={k}"), "supp": SUPP["table2"][k]} for k in (10, 20, 50)},
        "table3": {str(kl): {**recon(f"table3/kl={kl}"), "mcd": mcd(f"table3/kl={kl}"), "supp": SUPP["table3"][kl]}
                   for kl in (0.01, 0.001, 0.0001)},
    }


def _num(value) -> str:
    return "-" if value is None else f"{value:.4f}"


def _pct(value) -> str:
    return "-" if value is None else f"{100.0 * value:.1f}%"


def format_tables(tables: dict) -> str:
    """The three tables as markdown, ours beside the supp's."""
    lines = ["## Table 1: architecture (held-out reconstruction)", "",
             "| row | PCK@0.1 | mask IoU | supp PCK@0.1 | supp mask IoU |", "| --- | --- | --- | --- | --- |"]
    for row, r in tables["table1"].items():
        lines.append(f"| {row} | {_pct(r['pck'])} | {_pct(r['mask_iou'])} | {r['supp'][0]}% | {r['supp'][1]}% |")
    lines += ["", "## Table 2: sequence length (MCD of generated motions, 10-frame pieces)", "", "| K | MCD | supp MCD |", "| --- | --- | --- |"]
    for k, r in tables["table2"].items():
        lines.append(f"| {k} | {_num(r['mcd'])} | {r['supp']} |")
    lines += ["", "## Table 3: KL weight", "", "| lambda_KL | PCK@0.1 | mask IoU | MCD | supp PCK@0.1 | supp mask IoU |",
              "| --- | --- | --- | --- | --- | --- |"]
    for kl, r in tables["table3"].items():
        lines.append(f"| {kl} | {_pct(r['pck'])} | {_pct(r['mask_iou'])} | {_num(r['mcd'])} | "
                     f"{r['supp'][0]}% | {r['supp'][1]}% |")
    return "\n".join(lines) + "\n"
