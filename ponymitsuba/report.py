"""DIR/report.html of a demo run: one self-contained page beside the files it shows.

Loss curves are inline SVG drawn here (no plotting library, nothing fetched); pictures are
PNGs written under DIR/report_files/ and linked relatively, so the folder can be moved or
served as it is. The motion viewer, where the export phase wrote GLBs, is the packaged
three.js page of `ponymitsuba.viewer` (no network at view time).
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path

import numpy as np

from ponymitsuba.io.atomic import write_text_atomic

__all__ = ["loss_curve_svg", "motion_strip", "write_demo_report"]

# The demo's phase order (train.demo.PHASES; not imported: the report must not pull in the training code).
_PHASE_ORDER = {p: i for i, p in enumerate(("animal", "dataset", "stage1", "stage2", "evaluate", "fit", "generate", "export", "report"))}


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a kill: the trainer cuts it back on resume
            continue
    return rows


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or values.size < window:
        return values
    kernel = np.ones(window) / window
    padded = np.concatenate([np.full(window // 2, values[0]), values, np.full(window - 1 - window // 2, values[-1])])
    return np.convolve(padded, kernel, mode="valid")


def loss_curve_svg(steps: list[float], losses: list[float], title: str, width: int = 420, height: int = 200) -> str:
    """An SVG line chart of `losses` over `steps` (log scale when the loss spans more than a decade); '' if empty."""
    pairs = [(s, v) for s, v in zip(steps, losses) if isinstance(v, (int, float)) and math.isfinite(v)]
    if len(pairs) < 2:
        return ""
    x = np.array([p[0] for p in pairs], dtype=float)
    y = np.array([p[1] for p in pairs], dtype=float)
    log = bool(y.min() > 0 and y.max() / y.min() > 10.0)
    shown = np.log10(y) if log else y
    smooth = _smooth(shown, max(1, len(shown) // 50))
    pad_l, pad_r, pad_t, pad_b = 48, 10, 22, 26
    lo, hi = float(shown.min()), float(shown.max())
    hi = hi if hi > lo else lo + 1.0
    x_lo, x_hi = float(x.min()), float(x.max())

    def point(px: float, py: float) -> str:
        sx = pad_l + (px - x_lo) / (x_hi - x_lo) * (width - pad_l - pad_r)
        sy = pad_t + (hi - py) / (hi - lo) * (height - pad_t - pad_b)
        return f"{sx:.1f},{sy:.1f}"

    raw = " ".join(point(a, b) for a, b in zip(x, shown))
    fit = " ".join(point(a, b) for a, b in zip(x, smooth))

    def label(v: float) -> str:
        return f"{10 ** v:.3g}" if log else f"{v:.3g}"

    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="curve">'
            f'<text x="{pad_l}" y="14" font-size="12">{html.escape(title)}{" (log)" if log else ""}</text>'
            f'<rect x="{pad_l}" y="{pad_t}" width="{width - pad_l - pad_r}" height="{height - pad_t - pad_b}" fill="none" stroke="#bbb"/>'
            f'<polyline points="{raw}" fill="none" stroke="#9ecae1" stroke-width="1"/>'
            f'<polyline points="{fit}" fill="none" stroke="#08519c" stroke-width="2"/>'
            f'<text x="{pad_l - 4}" y="{pad_t + 10}" font-size="10" text-anchor="end">{label(hi)}</text>'
            f'<text x="{pad_l - 4}" y="{height - pad_b}" font-size="10" text-anchor="end">{label(lo)}</text>'
            f'<text x="{pad_l}" y="{height - 8}" font-size="10">step {x_lo:.0f}</text>'
            f'<text x="{width - pad_r}" y="{height - 8}" font-size="10" text-anchor="end">{x_hi:.0f}</text></svg>')


def motion_strip(video: Path, out: Path, count: int = 6) -> Path | None:
    """`count` evenly spaced frames of an MP4 side by side, as a PNG at `out` (None: no readable video)."""
    import imageio_ffmpeg

    from ponymitsuba.io.images import write_png_u8

    if not video.is_file():
        return None
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    width, height = meta["size"]
    frames = [np.frombuffer(f, dtype=np.uint8).reshape(height, width, 3) for f in reader]
    if not frames:
        return None
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    write_png_u8(out, np.concatenate([frames[i] for i in picks], axis=1))
    return out


def _fmt(value, digits: int = 3) -> str:
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return html.escape(str(value))


def _table(rows: list[tuple[str, ...]], header: tuple[str, ...]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _metrics_rows(phases: dict) -> list[tuple[str, str, str]]:
    rows = []
    s1 = phases.get("stage1", {}).get("eval", {})
    if s1:
        rows.append(("stage 1", "held-out mask IoU, refined / network", f"{_fmt(s1.get('mask_iou'))} / {_fmt(s1.get('mask_iou_network'))}"))
    s2 = phases.get("stage2", {}).get("eval", {})
    if s2:
        rows.append(("stage 2", "held-out reconstruction: angle error to the teacher (deg)", _fmt(s2.get("angle_error_deg"), 2)))
        rows.append(("stage 2", "held-out mask IoU, VAE / teacher", f"{_fmt(s2.get('mask_iou'))} / {_fmt(s2.get('mask_iou_teacher'))}"))
    report = phases.get("evaluate", {}).get("report", {})
    gen = report.get("generation", {})
    if gen:
        g = gen.get("generated", {})
        rows.append(("generation", "MCD to held-out truth (lower is better)", _fmt(g.get("mcd"))))
        for base, text in (("rest", "rest pose held"), ("random", "random rotations in the limits"), ("train_truth", "training clips' truth (floor)")):
            if base in gen:
                rows.append(("baseline", f"MCD, {text}", _fmt(gen[base].get("mcd"))))
        truth = gen.get("heldout_truth", {})
        rows.append(("generation", "diversity, generated / held-out truth", f"{_fmt(g.get('diversity'))} / {_fmt(truth.get('diversity'))}"))
        rows.append(("generation", "foot skating, generated / held-out truth", f"{_fmt(g.get('foot_skating'))} / {_fmt(truth.get('foot_skating'))}"))
    chain = report.get("chain", {})
    if chain:
        rows.append(("chained", f"{chain.get('frames')} frames: largest seam step / largest step inside (deg)",
                     f"{_fmt(chain.get('max_seam_step_deg'), 2)} / {_fmt(chain.get('max_inside_step_deg'), 2)}"))
    fit = phases.get("fit", {})
    if fit:
        rows.append(("fit", f"{html.escape(str(fit.get('described', '')))}: mask IoU over {fit.get('frames')} frames",
                     f"{_fmt(fit.get('mask_iou'))} ({fit.get('seconds', 0):.0f} s)"))
    return rows


def _viewer_section(out: Path, phases: dict) -> str:
    glbs = phases.get("export", {}).get("glb", {})
    if not glbs:
        return "<p>No exported motions (the export phase has not run).</p>"
    from ponymitsuba.viewer import write_viewer

    # Inlined: a report opened from disk (file://) may not fetch files beside it, and a data: URL needs no fetch.
    page = write_viewer({name: Path(path) for name, path in glbs.items()}, out / "report_files" / "viewer.html", embed=True)
    rel = os.path.relpath(page, out)
    links = " · ".join(f'<a href="{html.escape(os.path.relpath(p, out))}">{html.escape(n)}.glb</a>' for n, p in glbs.items())
    return (f'<iframe src="{html.escape(rel)}" width="720" height="480" style="border:1px solid #ccc"></iframe>'
            f"<p>Downloads: {links} (glTF 2.0: mesh, skin, one animation per motion; opens in Blender or any glTF viewer)</p>")


def write_demo_report(out: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Write the report of the demo folder `out` (its DIR/.demo/*.json records) to `path`."""
    out, path = Path(out), Path(path)
    files = out / "report_files"
    files.mkdir(parents=True, exist_ok=True)
    phases = {}
    for marker in sorted((out / ".demo").glob("*.json"), key=lambda p: (_PHASE_ORDER.get(p.stem, len(_PHASE_ORDER)), p.stem)):
        record = json.loads(marker.read_text())
        if "phase" in record:
            phases[record["phase"]] = record
    parts = [f"<h1>ponymitsuba demo</h1><p>Folder <code>{html.escape(str(out.resolve()))}</code>; "
             f"phases done: {', '.join(phases) or 'none'}; {sum(r['seconds'] for r in phases.values()) / 60:.1f} min.</p>"]
    parts.append("<h2>Metrics</h2>" + _table(_metrics_rows(phases), ("part", "measure", "value")))
    curves = []
    for stage in ("stage1", "stage2"):
        rows = _read_jsonl(out / "runs" / stage / "losses.jsonl")
        svg = loss_curve_svg([r["step"] for r in rows], [r.get("loss") for r in rows], f"{stage} training loss")
        if svg:
            curves.append(svg)
    parts.append("<h2>Training</h2>" + ("".join(curves) or "<p>No training logs yet.</p>"))
    animal = out / "animal" / "frame.png"
    if animal.is_file():
        parts.append(f'<h2>The built-in animal</h2><img src="{html.escape(os.path.relpath(animal, out))}" width="256">')
    fit = phases.get("fit")
    if fit:
        overlays = sorted((out / "fit" / "overlays").glob("*.png"))
        if overlays:
            cells = "".join(f'<img src="{html.escape(os.path.relpath(p, out))}" height="160">' for p in overlays[:6])
            parts.append(f"<h2>Fit of one clip</h2><p>{html.escape(str(fit.get('described', '')))}: each input frame with the "
                         f"fitted animal re-rendered over it by Mitsuba (the green line is the input mask's outline).</p>{cells}")
    strips = []
    for kind in ("short", "chained"):
        folder = out / "motions" / kind
        motions_file = folder / "motions.json"
        if not motions_file.is_file():
            continue
        for record in json.loads(motions_file.read_text())["motions"]:
            strip = motion_strip(folder / record["video"], files / f"strip_{kind}_{record['name']}.png")
            if strip is not None:
                strips.append(f'<figure><img src="{html.escape(os.path.relpath(strip, out))}" height="120">'
                              f"<figcaption>{kind} {html.escape(record['name'])}: {len(record['frames'])} frames "
                              f'(<a href="{html.escape(os.path.relpath(folder / record["video"], out))}">MP4</a>)</figcaption></figure>')
    parts.append("<h2>Generated motions</h2>" + ("".join(strips) or "<p>None yet.</p>"))
    parts.append("<h2>Viewer</h2>" + _viewer_section(out, phases))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}svg.curve{margin-right:12px}figure{margin:6px 0}")
    page = f'<!doctype html><html><head><meta charset="utf-8"><title>ponymitsuba demo</title><style>{style}</style></head><body>{"".join(parts)}</body></html>'
    write_text_atomic(path, page)
    return path
