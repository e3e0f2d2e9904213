"""`ponymitsuba bench fit`: `fit` on many rendered clips with ground truth, scored from its files.

Issue 17's table: every schedule change is to be chosen on it, not on one clip. The clips
(`CLIPS`) are rendered once into a cache folder (--cache, default under --out) and reused:

* the real horse gallop (`shared_data_dir()/horse_gallop/horse_gallop.npz`, its rest mesh given
  to the fit as a PLY) from start frames 12, 24 and 36 (never the README clip, frames 0-9 seen
  from the side) and cameras at the near side 60-90 degrees from the head, three-quarter views
  (front and rear), a higher elevation and the far side;
* the built-in animal with drawn proportions (`render video`'s default mesh) in each gait of
  `GAITS` but the gallop (walk, trot, jump, eat, idle).

Azimuth 0 looks at the head (+z), 90 at the animal's left side (+x), 270 at its right. Each
clip is fitted by `fit_clip` with one `FitConfig` (the defaults, or --set KEY=VALUE) and scored
by `fit_score` from poses.json and meshes/ alone: mask IoU, PCK@0.1 over the 20 landmarks
(occluded ones included, "all") and over the visible ones (the paper's), the leg-swap rate
(`metrics.leg_swap_rate`: the share of frames whose PCK rises when the left and right legs'
landmarks are exchanged; per pair, the frames in which it alone is: `metrics.leg_pair_swaps`), the
visible PCK of the legs' 12 landmarks and of the tail's (`part_pck`) and the seconds of each phase (metrics.json's `search.seconds`). Per clip and summarised (min,
mean; with --seeds N each clip is fitted with N seeds and the summary gains the spread between a
clip's seeds). Written under --out: fit_bench.json, fit_bench.md (both after each fit), and each
clip's fit in fits/<clip>/ (fits/<clip>@seed<S>/ for the seeds after the first; reused by a later
run with the same settings).

    ponymitsuba bench fit --out out/bench-fit                   # every clip (7-20 min each; re-run to resume)
    ponymitsuba bench fit --clips horse_s12_near70,walk --out out/bench-fit-quick
    ponymitsuba bench fit --clips walk --seeds 3 --set deterministic=true --out out/bench-fit-seeds
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ponymitsuba.bench import print_report, run_as_script
from ponymitsuba.errors import InputError


@dataclass(frozen=True)
class BenchClip:
    """One benchmark clip: what is rendered and from where."""

    name: str
    source: str  # "horse" (the real gallop) or "builtin" (the built-in animal in `gait`)
    azimuth: float  # degrees (0: the head, 90: the animal's left side)
    elevation: float  # degrees above the ground plane
    start: int = 0  # first frame of the horse sequence
    gait: str | None = None  # the built-in animal's gait
    seed: int = 0  # light, albedo, background, distance (and the built-in animal's proportions and gait parameters)


CLIPS: tuple[BenchClip, ...] = (
    BenchClip("horse_s12_near70", "horse", 70.0, 10.0, start=12, seed=1),
    BenchClip("horse_s24_near85", "horse", 85.0, 5.0, start=24, seed=2),
    BenchClip("horse_s36_near60", "horse", 60.0, 15.0, start=36, seed=3),
    BenchClip("horse_s12_front45", "horse", 45.0, 15.0, start=12, seed=4),
    BenchClip("horse_s24_rear135", "horse", 135.0, 20.0, start=24, seed=5),
    BenchClip("horse_s36_high75", "horse", 75.0, 40.0, start=36, seed=6),
    BenchClip("horse_s24_far290", "horse", 290.0, 10.0, start=24, seed=7),
    BenchClip("walk", "builtin", 70.0, 10.0, gait="walk", seed=11),
    BenchClip("trot", "builtin", 110.0, 15.0, gait="trot", seed=12),
    BenchClip("jump", "builtin", 285.0, 10.0, gait="jump", seed=13),
    BenchClip("eat", "builtin", 60.0, 20.0, gait="eat", seed=14),
    BenchClip("idle", "builtin", 250.0, 15.0, gait="idle", seed=15),
)
"""The benchmark's clips (none the README clip: the horse gallop's frames 0-9 seen from the side)."""


@dataclass
class FitBenchConfig:
    """What the benchmark renders and how it fits."""

    clips: tuple[str, ...] = tuple(c.name for c in CLIPS)
    """Names of `CLIPS` to run."""
    frames: int = 10
    """Frames per clip."""
    resolution: int = 256
    """Rendered frame size (pixels)."""
    spp: int = 16
    """Samples per pixel of the rendered clips."""
    fit_set: tuple[str, ...] = ()
    """`FitConfig` overrides KEY=VALUE for every fit, as `fit --set` (the rest: its defaults)."""
    cache: str | None = None
    """Folder of the rendered clips (None: <out>/clips)."""
    seeds: int = 1
    """Fits of each clip, with the fit config's seed and the N - 1 after it: one fit is one draw of the
    searches' path (near70's visible PCK 0.72-0.91 over five runs of one schedule), so a change
    should be judged on the mean and the spread of several. With `--set deterministic=true` each
    seed's row is also the same in every run."""
    overwrite: bool = False
    """Fit every clip again; by default a clip whose fit under <out>/fits/ finished with the same clip, sizes and
    `FitConfig` is reused, so an interrupted benchmark resumes at the clip it was fitting."""


def bench_clip(name: str) -> BenchClip:
    """The clip of `CLIPS` named `name` (an `InputError` naming the clips otherwise)."""
    for clip in CLIPS:
        if clip.name == name:
            return clip
    raise InputError(f"bench fit: unknown clip {name!r}; the clips are {', '.join(c.name for c in CLIPS)}")


def render_bench_clip(clip: BenchClip, cfg: FitBenchConfig, cache: Path) -> tuple[Path, str]:
    """Render `clip` into `cache/<name>` (frames already there are kept) and return its folder and
    the mesh the fit is given (the horse's rest mesh as a PLY, or the built-in animal's source)."""
    from ponymitsuba.dataset.video import VideoConfig, run_video

    folder = cache / clip.name
    view = {"azimuth_range": [clip.azimuth, clip.azimuth], "elevation_range": [clip.elevation, clip.elevation]}
    common = {"frames": cfg.frames, "resolution": cfg.resolution, "spp": cfg.spp, "seed": clip.seed, **view}
    if clip.source == "horse":
        from ponymitsuba.mesh.io import save_mesh
        from ponymitsuba.mesh.types import TriMesh
        from ponymitsuba.shared_data import shared_data_dir

        sequence = shared_data_dir() / "horse_gallop" / "horse_gallop.npz"
        if not sequence.exists():
            raise InputError("the horse gallop is missing (shared data)", sequence)
        run_video(VideoConfig(source="mesh_sequence", sequence=str(sequence), start=clip.start, **common), folder / "clip")
        mesh = cache / "horse_rest.ply"
        if not mesh.exists():
            data = np.load(sequence)
            save_mesh(mesh, TriMesh(data["rest_vertices"], data["faces"]))
        return folder / "clip", str(mesh)
    if clip.source != "builtin":
        raise InputError(f"bench fit: clip {clip.name!r} has an unknown source {clip.source!r}")
    run_video(VideoConfig(source="gait", gait=clip.gait, **common), folder / "clip")
    truth = json.loads((folder / "clip" / "ground_truth.json").read_text())
    return folder / "clip", truth["source"]["mesh"]


def clip_scores(fit_dir: Path, clip_dir: Path) -> dict:
    """The benchmark's figures of one fit, from its files: mask IoU, PCK@0.1 over all and over the
    visible landmarks, the leg-swap rate, and the fit's seconds (in all and per phase)."""
    from ponymitsuba.fit_score import fit_keypoints, score_fit
    from ponymitsuba.metrics import LANDMARK_LEFT_RIGHT_SWAP, leg_pair_swaps, leg_swap_rate, pck

    scores = score_fit(fit_dir, clip_dir)
    keypoints = fit_keypoints(fit_dir, clip_dir)
    metrics = json.loads((fit_dir / "metrics.json").read_text())
    row = {"mask_iou": scores["mask_iou"], "seconds": float(metrics["seconds"]), "phase_seconds": metrics["search"]["seconds"]}
    if "rgb_weight" in metrics["search"]:  # the RGB loss's weight as `FitConfig.rgb_level` calibrated it
        row["rgb_weight"] = metrics["search"]["rgb_weight"]["weight"]
    if "camera_elevation_deg" in metrics["search"]:  # how far above the animal the fit put the camera, over the frames
        row["fit_elevation"] = float(np.mean(metrics["search"]["camera_elevation_deg"]))
    if keypoints is not None:
        predicted, target, visible, boxes = (keypoints[k] for k in ("predicted", "target", "visible", "boxes"))
        every = np.ones_like(visible)
        row["pck_all"] = pck(predicted, target, every, boxes)
        row["pck_visible"] = scores["pck@0.1"]
        row["leg_swap_rate"] = leg_swap_rate(predicted, target, every, boxes, LANDMARK_LEFT_RIGHT_SWAP)
        # Which pair is on its mirror side in which frames ("0011100000": frames 2-4), for the diagnoses of a cue.
        row["pair_swaps"] = {pair: "".join("1" if x else "0" for x in frames)
                             for pair, frames in leg_pair_swaps(predicted, target, every, boxes).items()}
        row.update(part_pck(predicted, target, visible, boxes))
    return row


def part_pck(predicted: np.ndarray, target: np.ndarray, visible: np.ndarray, boxes: np.ndarray) -> dict[str, float]:
    """PCK@0.1 over the visible landmarks of each part of `PART_LANDMARKS` ({"pck_legs", "pck_tail"}; a part
    with no visible landmark is left out), from landmarks [T, 20, 2], visibility [T, 20] and boxes [T, 4]."""
    from ponymitsuba.metrics import pck

    return {f"pck_{part}": pck(predicted[:, ids], target[:, ids], visible[:, ids], boxes)
            for part, ids in PART_LANDMARKS.items() if visible[:, ids].any()}


def _part_landmarks() -> dict[str, list[int]]:
    from ponymitsuba.mesh.landmarks import NAMES

    legs = [i for i, name in enumerate(NAMES) if name.endswith(("_hoof", "_knee", "_upper"))]
    return {"legs": legs, "tail": [NAMES.index("tail")]}


PART_LANDMARKS = _part_landmarks()
"""Landmarks (indices into `mesh.landmarks.NAMES`) of the parts whose visible PCK gets a column: the legs'
12 (hooves, knees, upper legs) and the tail's."""

SUMMARISED = ("mask_iou", "pck_all", "pck_visible", "leg_swap_rate", "pck_legs", "pck_tail", "seconds")


def summarise(rows: list[dict]) -> dict:
    """Min and mean over the rows (every clip's every seed) of each figure of `SUMMARISED` (those the
    rows have), and where a clip has several seeds the spread: the mean over those clips of the
    largest minus the smallest of its seeds' values."""
    summary = {}
    by_clip: dict[str, list[dict]] = {}
    for row in rows:
        by_clip.setdefault(row["clip"], []).append(row)
    for key in SUMMARISED:
        values = [row[key] for row in rows if key in row]
        if values:
            summary[key] = {"min": float(np.min(values)), "mean": float(np.mean(values))}
            ranges = [np.ptp([r[key] for r in runs if key in r]) for runs in by_clip.values() if sum(key in r for r in runs) > 1]
            if ranges:
                summary[key]["spread"] = float(np.mean(ranges))
    return summary


def run(cfg: FitBenchConfig, out: str | Path, progress=None, show_progress: bool = False) -> dict:
    """Render (or reuse) and fit every clip of `cfg`, writing `OUTPUTS` under `out` as each clip ends; returns the
    report (rows and summary)."""
    from ponymitsuba.config import apply_overrides
    from ponymitsuba.io.atomic import write_text_atomic
    from ponymitsuba.train.fit import FitConfig, fit_clip

    out = Path(out)
    cache = Path(cfg.cache) if cfg.cache else out / "clips"
    clips = [bench_clip(name) for name in cfg.clips]
    if not clips:
        raise InputError("bench fit: no clips")
    fit_cfg = apply_overrides(FitConfig(), cfg.fit_set)
    fit_cfg.validate()
    started, rows = time.perf_counter(), []

    def report() -> dict:
        return {"config": asdict(cfg), "fit_config": asdict(fit_cfg), "rows": rows, "summary": summarise(rows), "seconds": time.perf_counter() - started}

    if int(cfg.seeds) < 1:
        raise InputError(f"bench fit: seeds must be >= 1, got {cfg.seeds}")
    for clip in clips:
        clip_dir, mesh = render_bench_clip(clip, cfg, cache)
        for k in range(int(cfg.seeds)):
            seed_cfg = replace(fit_cfg, seed=fit_cfg.seed + k)
            fit_dir = out / "fits" / fit_folder(clip.name, seed_cfg.seed, k)
            marker = json.loads(json.dumps({"clip": asdict(clip), "frames": cfg.frames, "resolution": cfg.resolution, "spp": cfg.spp,
                                            "fit_config": asdict(seed_cfg)}))  # as it reads back (tuples as lists)
            reused = not cfg.overwrite and _same_fit(_finished_fit(fit_dir), marker)
            if not reused:
                (fit_dir / BENCH_MARKER).unlink(missing_ok=True)
                fit_clip(clip_dir, mesh, fit_dir, seed_cfg, show_progress=show_progress)
                write_text_atomic(fit_dir / BENCH_MARKER, json.dumps(marker, indent=1))
            rows.append({"clip": clip.name, **asdict(clip), "fit_seed": seed_cfg.seed, **clip_scores(fit_dir, clip_dir), "reused": reused})
            write_outputs(report(), out)  # the table so far: a killed run keeps every finished fit's row
            if progress is not None:
                progress(rows[-1])
    return report()


def fit_folder(clip: str, seed: int, k: int) -> str:
    """The folder under <out>/fits/ of a clip's fit with `seed`, the clip's `k`-th seed: the clip's
    name for the first (as before seeds existed, so those fits are reused), `<clip>@seed<seed>` after."""
    return clip if k == 0 else f"{clip}@seed{seed}"


BENCH_MARKER = "bench_fit.json"
"""Written into a clip's fit folder once its fit has finished: what it was fitted from (the resume check)."""


def _same_fit(finished: dict | None, wanted: dict) -> bool:
    """Whether a finished fit's marker is the fit `wanted` describes. A `FitConfig` field the marker lacks (added
    to the fit since) counts as the same when `wanted` has it at the value that behaves as the fit did before
    the field existed (its default, or `BEHAVIOUR_BEFORE_THE_FIELD`), so a table measured before stays reusable."""
    from ponymitsuba.train.fit import FitConfig
    from ponymitsuba.train.fit.config import BEHAVIOUR_BEFORE_THE_FIELD

    if finished is None or {k: v for k, v in finished.items() if k != "fit_config"} != {k: v for k, v in wanted.items() if k != "fit_config"}:
        return False
    defaults = json.loads(json.dumps(asdict(FitConfig())))
    old, new = finished.get("fit_config", {}), wanted["fit_config"]
    if set(old) - set(new):
        return False  # a field since removed: the old fit may have run a move that is gone
    before = {**defaults, **BEHAVIOUR_BEFORE_THE_FIELD}
    return all(old[k] == v if k in old else v == before.get(k) for k, v in new.items())


def _finished_fit(fit_dir: Path) -> dict | None:
    """The marker of a finished benchmark fit in `fit_dir` (None: none, or unreadable, or its metrics are missing)."""
    try:
        if not (fit_dir / "metrics.json").is_file():
            return None
        return json.loads((fit_dir / BENCH_MARKER).read_text())
    except (OSError, ValueError):
        return None


def _cell(value, whole: bool = False) -> str:
    if value is None:
        return "-"
    return f"{value:.{0 if whole else 3}f}" if isinstance(value, float) else str(value)


def _figure_cells(figure) -> str:
    """The cells of `SUMMARISED`, `figure(name)` each: scores to 3 decimals, seconds whole."""
    return " | ".join(_cell(figure(k), whole=k == "seconds") for k in SUMMARISED)


def markdown_table(report: dict) -> str:
    """The per-clip rows and the summary as a Markdown table (phase seconds in the last column)."""
    lines = ["| clip | mask IoU | PCK all | PCK visible | leg swaps | PCK legs | PCK tail | seconds | seconds per phase | front / back pair exchanged | RGB weight | camera elevation: fit / clip |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    seeded = len({row["clip"] for row in report["rows"]}) < len(report["rows"])
    for row in report["rows"]:
        phases = ", ".join(f"{k} {v:.0f}" for k, v in row["phase_seconds"].items())
        name = f"{row['clip']} (seed {row['fit_seed']})" if seeded else row["clip"]
        pairs = " / ".join(row["pair_swaps"].get(k, "-") for k in ("front", "back")) if "pair_swaps" in row else "-"
        elevation = f"{row['fit_elevation']:.1f} / {row['elevation']:.0f}" if "fit_elevation" in row else "-"
        lines.append(f"| {name} | " + _figure_cells(row.get) + f" | {phases} | {pairs} | {_cell(row.get('rgb_weight'))} | {elevation} |")
    for stat in ("min", "mean") + (("spread",) if seeded else ()):
        lines.append(f"| **{stat}** | " + _figure_cells(lambda k: report["summary"].get(k, {}).get(stat)) + " | | | | |")
    return "\n".join(lines)


OUTPUTS = ("fit_bench.json", "fit_bench.md")
"""What `write_outputs` writes under the benchmark's folder."""


def write_outputs(report: dict, out: str | Path) -> list[str]:
    from ponymitsuba.io.atomic import write_text_atomic

    out = Path(out)
    write_text_atomic(out / OUTPUTS[0], json.dumps(report, indent=1))
    reused = sum(1 for row in report["rows"] if row.get("reused"))
    header = f"`fit` on {len(report['rows'])} clips" + (f" ({reused} reused from an earlier run)" if reused else "") + f", {report['seconds']:.0f} s in this run."
    write_text_atomic(out / OUTPUTS[1], header + "\n\n" + markdown_table(report) + "\n")
    return list(OUTPUTS)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = FitBenchConfig()
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--out", default="out/bench-fit", help="folder of fit_bench.json, fit_bench.md and fits/ (default out/bench-fit)")
    parser.add_argument("--clips", default=",".join(defaults.clips), help=f"clips, comma-separated (default all: {', '.join(defaults.clips)})")
    parser.add_argument("--cache", default=None, help="folder of the rendered clips, reused between runs (default OUT/clips)")
    parser.add_argument("--frames", type=int, default=defaults.frames, help=f"frames per clip (default {defaults.frames})")
    parser.add_argument("--resolution", type=int, default=defaults.resolution, help=f"rendered frame size (default {defaults.resolution})")
    parser.add_argument("--spp", type=int, default=defaults.spp, help=f"samples per pixel of the clips (default {defaults.spp})")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a FitConfig field for every fit (repeatable; VALUE is JSON, else a string)")
    parser.add_argument("--seeds", type=int, default=defaults.seeds, help="fits of each clip, with the fit's seed and the ones after it; "
                        "the table gains each clip's spread (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--overwrite", action="store_true", help="fit every clip again (default: reuse the finished fits under OUT/fits/ "
                        "made from the same clip, sizes and fit config, so an interrupted run resumes)")


def main(args: argparse.Namespace) -> int:
    cfg = FitBenchConfig(clips=tuple(filter(None, args.clips.split(","))), frames=args.frames, resolution=args.resolution, spp=args.spp,
                         fit_set=tuple(args.set), cache=args.cache, seeds=args.seeds, overwrite=args.overwrite)

    def progress(row):
        if not args.json:
            print(f"  {row['clip']} (seed {row['fit_seed']}): mask IoU {row['mask_iou']:.3f}, PCK visible {_cell(row.get('pck_visible'))}, "
                  f"leg swaps {_cell(row.get('leg_swap_rate'))}, PCK legs {_cell(row.get('pck_legs'))}, tail {_cell(row.get('pck_tail'))} ({row['seconds']:.0f} s{', reused' if row['reused'] else ''})", file=sys.stderr)

    report = run(cfg, args.out, progress, show_progress=not (args.quiet or args.json))  # its outputs are written by now
    print_report(report, args.json, markdown_table(report), list(OUTPUTS), args.out)
    return 0


if __name__ == "__main__":
    run_as_script("fit", __doc__, add_arguments, main)
