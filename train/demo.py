"""The main job end to end: ``ponymitsuba demo [--out DIR] [--preset quick|full]``.

Phases, each a call of the command a user would run by hand, in this order:

    animal    build, rig, pose and render the built-in animal (the old smoke run)
    dataset   render the video dataset of the built-in animal (``render dataset``)
    stage1    train stage 1 on it (``train --config quick``)
    stage2    train the motion VAE from that run (``train --config stage2-quick --init``)
    evaluate  reconstruction, MCD and its baselines, diversity, foot skating (``evaluate``)
    fit       fit one real clip (a DAVIS clip where the shared data has one, else a rendered clip)
    generate  short motions and one chained long motion (``generate``)
    export    each motion set as a rigged, animated glTF binary (``export``)
    report    DIR/report.html: loss curves, inputs beside re-renders, motion strips, metrics, viewer

A finished phase leaves ``DIR/.demo/<phase>.json`` (written last, atomically); a second run
skips it. A phase that runs again makes the later phases' records stale, so they run again too. Killed midway, a run loses at most the phase in progress, and that phase resumes
where its own command does (the trainer from its newest checkpoint, the dataset clip by clip,
generation motion by motion; the fit starts again in a scratch folder renamed on success).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

__all__ = ["DEMO_PRESETS", "PHASES", "DemoPreset", "run_main_demo"]


@dataclass(frozen=True)
class DemoPreset:
    """Sizes of one demo run."""

    clips: int = 24
    """Rendered clips of the built-in animal (proportions drawn per clip; gaits cycle through the library)."""
    heldout: int = 6
    """The last clips, kept out of training: reconstruction, MCD and its baselines are measured on them."""
    frames: int = 10
    """Frames per clip; also the VAE's sequence length K."""
    resolution: int = 128
    """Size of the rendered clips and of the training crops."""
    stage1_steps: int = 300
    """Stage-1 steps (the `quick` preset's 1,000 take about 35 minutes on 2 cores)."""
    stage2_steps: int = 400
    """Stage-2 steps (the teacher's refinement of every clip comes first, about 8 s a clip)."""
    fit_frames: int = 4
    """Frames of the real clip that the fit reconstructs."""
    fit_resolution: int = 96
    """Crop size of the fit's fine stage."""
    motions: int = 4
    """Short generated motions (K frames each)."""
    chain_frames: int = 40
    """Length of the chained motion (supp 1.1 transition latents between sequences)."""
    video_resolution: int = 160
    """Size of the generated motions' MP4 frames."""
    spp: int = 8
    """Samples per pixel of the generated motions' MP4s."""
    eval_samples: int = 32
    """Generated motions that the MCD, diversity and foot skating are measured on."""
    fit_clip: str = "cows"
    """The DAVIS clip fitted when the shared data has it (else a rendered gait clip)."""
    fit_set: tuple[str, ...] = ()
    """FitConfig overrides KEY=VALUE (as `fit --set`), e.g. fewer search steps."""
    stage1_set: tuple[str, ...] = ()
    """Stage-1 config overrides KEY=VALUE (as `train --set`), applied after the demo's own."""
    stage2_set: tuple[str, ...] = ()
    """Stage-2 config overrides KEY=VALUE (as `train --set`), applied after the demo's own."""
    animal_resolution: int = 256
    """Size of the built-in animal's still frame."""


DEMO_PRESETS = {
    # The fit's default schedule is 1,080 steps for 4 frames (29 min beside other jobs): quick keeps its 8 headings
    # and cuts the candidates and finalists to 500 steps.
    "quick": DemoPreset(fit_set=("candidates=1", "coarse_candidates=2", "finish_finalists=false", "library_motions=1",
                                 "fine_steps=100")),
    "full": DemoPreset(clips=48, heldout=8, stage1_steps=1000, stage2_steps=600, fit_frames=10, fit_resolution=128,
                       motions=8, chain_frames=100, video_resolution=256, spp=16, eval_samples=64),
}

PHASES = ("animal", "dataset", "stage1", "stage2", "evaluate", "fit", "generate", "export", "report")

_STATE = ".demo"


class _Layout:
    """Where everything goes under the demo folder."""

    def __init__(self, out: Path):
        self.out = out
        self.state = out / _STATE
        self.animal = out / "animal"
        self.data = out / "data"
        self.stage1 = out / "runs" / "stage1"
        self.stage2 = out / "runs" / "stage2"
        self.fit = out / "fit"
        self.fit_clip = out / "fit_clip"
        self.short = out / "motions" / "short"
        self.chained = out / "motions" / "chained"
        self.export = out / "export"
        self.report = out / "report.html"

    def marker(self, phase: str) -> Path:
        return self.state / f"{phase}.json"


def _phase_done(layout: _Layout, phase: str) -> dict | None:
    path = layout.marker(phase)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):  # a marker is written atomically; an unreadable one is redone
        return None


def _check_preset(layout: _Layout, name: str, preset: DemoPreset, overwrite: bool) -> None:
    path = layout.state / "preset.json"
    wanted = json.loads(json.dumps({"name": name, **dataclasses.asdict(preset)}))  # tuples as JSON gives them back
    if path.is_file() and not overwrite:
        saved = json.loads(path.read_text())
        if saved != wanted:
            changed = sorted(k for k in wanted if saved.get(k) != wanted[k])
            raise InputError(f"{layout.out} holds a demo of another preset (differs in {', '.join(changed)}): "
                             "use another --out, or --overwrite to start again")
    if overwrite and layout.state.exists():
        for sub in (layout.state, layout.animal, layout.data, layout.out / "runs", layout.fit, layout.fit_clip,
                    layout.out / "motions", layout.export, layout.report):
            if sub.is_dir():
                shutil.rmtree(sub)
            elif sub.exists():
                sub.unlink()
    write_text_atomic(path, json.dumps(wanted, indent=1))


# --------------------------------------------------------------------------- phases


def _animal(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.demo import run_demo

    paths = run_demo(layout.animal, seed=0, resolution=preset.animal_resolution, spp=32)
    return {"frame": str(layout.animal / "frame.png"), "files": [str(p) for p in paths]}


def _dataset(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.dataset.video import DatasetConfig, run_dataset

    cfg = DatasetConfig(clips=preset.clips, frames=preset.frames, resolution=preset.resolution)
    summary = run_dataset(cfg, layout.data, show_progress=progress)
    return {"data": str(layout.data), "clips": preset.clips, "rendered": summary["rendered"], "skipped": summary["skipped"]}


def _train_stage(config, data: Path, run: Path, progress: bool) -> dict:
    from ponymitsuba.train.trainer import train

    summary_path = run / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("final_step") == config.trainer.steps and not summary.get("interrupted"):
            return summary
    resume = (run / "checkpoints").is_dir() and any((run / "checkpoints").glob("*.pt"))
    summary = train(config, data, run, resume=resume, show_progress=progress, overwrite=not resume and run.exists())
    if summary.get("interrupted"):
        raise KeyboardInterrupt
    return summary


def _stage1(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.config import apply_overrides, load_config

    steps = preset.stage1_steps
    config = apply_overrides(load_config("quick"), [
        f"trainer.steps={steps}", f"trainer.eval_every={steps}", f"trainer.checkpoint_every={max(1, min(100, steps))}",
        f"data.heldout_clips={preset.heldout}", f"data.clip_length={preset.frames}", f"data.resolution={preset.resolution}",
        *preset.stage1_set,
    ])
    summary = _train_stage(config, layout.data, layout.stage1, progress)
    return {"run": str(layout.stage1), "eval": summary["eval"], "seconds_training": summary["seconds"]}


def _stage2(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.config import apply_overrides, load_config

    steps = preset.stage2_steps
    config = apply_overrides(load_config("stage2-quick"), [
        f"init={layout.stage1.resolve()}", f"trainer.steps={steps}", f"trainer.eval_every={steps}",
        f"trainer.checkpoint_every={max(1, min(100, steps))}", f"data.heldout_clips={preset.heldout}",
        f"model.frames={preset.frames}", *preset.stage2_set,
    ])
    summary = _train_stage(config, layout.data, layout.stage2, progress)
    return {"run": str(layout.stage2), "eval": summary["eval"], "seconds_training": summary["seconds"]}


def _evaluate(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.train.evaluate import evaluate_run

    report = evaluate_run(layout.stage2, layout.data, samples=preset.eval_samples, chain_frames=preset.chain_frames,
                          show_progress=progress)
    return {"evaluation": str(layout.stage2 / "evaluation.json"), "report": report}


def _fit_source(layout: _Layout, preset: DemoPreset, progress: bool) -> tuple[Path, str]:
    """The clip to fit: the shared DAVIS clip if present, else a rendered trot of the built-in animal."""
    from ponymitsuba.shared_data import shared_data_dir

    davis = shared_data_dir() / "davis" / preset.fit_clip
    if (davis / "JPEGImages").is_dir() and (davis / "Annotations").is_dir():
        return davis, f"DAVIS {preset.fit_clip} (real video)"
    from ponymitsuba.dataset.video import VideoConfig, run_video

    cfg = VideoConfig(source="gait", gait="trot", frames=preset.fit_frames, resolution=2 * preset.fit_resolution, seed=7)
    run_video(cfg, layout.fit_clip, show_progress=progress)
    return layout.fit_clip, "a rendered trot of the built-in animal (no shared DAVIS data here)"


def _fit(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.config import apply_overrides
    from ponymitsuba.train.fit import FitConfig, fit_clip

    source, described = _fit_source(layout, preset, progress)
    scratch = layout.out / "fit.partial"
    if scratch.exists():
        shutil.rmtree(scratch)
    cfg = FitConfig(resolution=preset.fit_resolution, coarse_resolution=max(16, preset.fit_resolution // 2), frames=preset.fit_frames)
    cfg = apply_overrides(cfg, preset.fit_set)
    metrics = fit_clip(source, "builtin:0", scratch, cfg, show_progress=progress)
    if layout.fit.exists():
        shutil.rmtree(layout.fit)
    os.replace(scratch, layout.fit)
    return {"fit": str(layout.fit), "source": str(source), "described": described, "mask_iou": metrics["mask_iou"],
            "frames": metrics["frames"], "seconds": metrics["seconds"], "scored": metrics.get("from_files")}


def _generate(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.train.generate import generate

    short = generate(layout.stage2, layout.short, motions=preset.motions, resolution=preset.video_resolution, spp=preset.spp,
                     show_progress=progress)
    chained = generate(layout.stage2, layout.chained, motions=1, frames=preset.chain_frames, seed=1,
                       resolution=preset.video_resolution, spp=preset.spp, show_progress=progress)
    return {"short": str(short), "chained": str(chained)}


def _export(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.train.export import export_motions

    files = {}
    for name, source in (("short", layout.short / "motions.json"), ("chained", layout.chained / "motions.json"),
                         ("fit", layout.fit / "poses.json")):
        path = layout.export / f"{name}.glb"
        export_motions(source, path)
        files[name] = str(path)
    return {"glb": files}


def _report(layout: _Layout, preset: DemoPreset, progress: bool) -> dict:
    from ponymitsuba.report import write_demo_report

    write_demo_report(layout.out, layout.report)
    return {"report": str(layout.report)}


_RUNNERS: dict[str, Callable[[_Layout, DemoPreset, bool], dict]] = {
    "animal": _animal, "dataset": _dataset, "stage1": _stage1, "stage2": _stage2, "evaluate": _evaluate,
    "fit": _fit, "generate": _generate, "export": _export, "report": _report,
}


def run_main_demo(out_dir: str | os.PathLike = "out", preset: str | DemoPreset = "quick", *, overwrite: bool = False,
                  only: tuple[str, ...] | None = None, show_progress: bool = True,
                  log: Callable[[str], None] = print) -> dict:
    """Run every phase not yet done into `out_dir`; returns {phase: its record} (also DIR/.demo/summary.json)."""
    if isinstance(preset, str):
        if preset not in DEMO_PRESETS:
            raise InputError(f"unknown demo preset {preset!r}; presets: {', '.join(DEMO_PRESETS)}")
        name, settings = preset, DEMO_PRESETS[preset]
    else:
        name, settings = "custom", preset
    if not 0 < settings.heldout < settings.clips:
        raise InputError(f"the demo needs 0 < heldout < clips, got heldout {settings.heldout} of {settings.clips} clips")
    phases = PHASES if only is None else tuple(p for p in PHASES if p in only)
    unknown = set(only or ()) - set(PHASES)
    if unknown:
        raise InputError(f"unknown demo phase(s) {', '.join(sorted(unknown))}; phases: {', '.join(PHASES)}")
    layout = _Layout(Path(out_dir))
    layout.state.mkdir(parents=True, exist_ok=True)
    _check_preset(layout, name, settings, overwrite)
    started = time.perf_counter()
    records = {}
    for number, phase in enumerate(phases, 1):
        done = _phase_done(layout, phase)
        if done is not None:
            log(f"demo [{number}/{len(phases)}] {phase}: done before ({done['seconds']:.0f} s), skipped")
            records[phase] = done
            continue
        log(f"demo [{number}/{len(phases)}] {phase} ...")
        for later in PHASES[PHASES.index(phase) + 1:]:  # they read this phase's outputs: made again, they are stale
            layout.marker(later).unlink(missing_ok=True)
        phase_started = time.perf_counter()
        record = _RUNNERS[phase](layout, settings, show_progress)
        record = {"phase": phase, "seconds": time.perf_counter() - phase_started, **record}
        write_text_atomic(layout.marker(phase), json.dumps(record, indent=1, default=str))
        records[phase] = record
        log(f"demo [{number}/{len(phases)}] {phase}: {record['seconds']:.0f} s")
    summary = {"out": str(layout.out), "preset": name, "seconds_this_run": time.perf_counter() - started,
               "seconds_all_phases": sum(r["seconds"] for r in records.values()), "phases": records}
    write_text_atomic(layout.state / "summary.json", json.dumps(summary, indent=1, default=str))
    return summary


def format_summary(summary: dict) -> str:
    """Where everything went, one line a phase."""
    where = {"animal": "frame", "dataset": "data", "stage1": "run", "stage2": "run", "evaluate": "evaluation", "fit": "fit",
             "generate": "short", "export": "glb", "report": "report"}
    lines = [f"demo ({summary['preset']}): {summary['seconds_all_phases'] / 60:.1f} min over all phases "
             f"({summary['seconds_this_run'] / 60:.1f} min this run)"]
    for phase, record in summary["phases"].items():
        target = record.get(where.get(phase, ""), "")
        if phase == "generate":
            target = f"{record['short']}, {record['chained']}"
        elif phase == "export":
            target = ", ".join(record["glb"].values())
        lines.append(f"  {phase:9s} {record['seconds']:7.0f} s  {target}")
    return "\n".join(lines)
