"""Issue 5's stage-1 benchmark (and issue 15's stage 2 after it): the quick presets on a 48-clip `render dataset` set of the built-in animal.

The command line of the README (`render dataset`, then `train --config quick`), run as subprocesses;
the held-out IoU comes from the run's summary (`Stage1Task.evaluate`: the refined prediction, with
the network's own beside it). Issue 5 asks for >= 0.80 in under 30 minutes on 2 cores. Slow (about
15 minutes on a quiet 2-core machine; 24 before the renderer stopped compiling kernels at every step).
"""

import json
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.slow


def test_quick_preset_reaches_the_issue_iou_in_30_minutes(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    cli = [sys.executable, "-m", "ponymitsuba"]
    rendered = subprocess.run(cli + ["render", "dataset", "--out", str(data), "--clips", "48", "--frames", "10",
                                     "--resolution", "128", "--workers", "2"], capture_output=True, text=True, timeout=900)
    assert rendered.returncode == 0, rendered.stderr[-3000:]
    start = time.monotonic()
    trained = subprocess.run(cli + ["train", "--config", "quick", "--data", str(data), "--out", str(run), "--quiet"],
                             capture_output=True, text=True, timeout=2400)
    seconds = time.monotonic() - start
    assert trained.returncode == 0, trained.stderr[-3000:]
    result = json.loads((run / "summary.json").read_text())["eval"]
    print(f"\nstage 1 quick: held-out mask IoU {result['mask_iou']:.3f} (network alone {result['mask_iou_network']:.3f}), "
          f"{result['frames']:.0f} frames, {seconds:.0f} s")
    assert result["frames"] == 80
    assert result["mask_iou"] >= 0.80 and seconds < 1800
    assert result["mask_iou_network"] < result["mask_iou"]
    summary = json.loads((run / "summary.json").read_text())
    print(f"stage 1 quick: skipped (non-finite) steps {summary.get('bad_steps', [])}")
    assert len(summary.get("bad_steps", [])) <= 10  # more stops the run (trainer.max_bad_steps of the preset)

    # issue 15: stage 2 quick on the same run and data, then the held-out evaluation
    stage2 = tmp_path / "stage2"
    start = time.monotonic()
    trained = subprocess.run(cli + ["train", "--config", "stage2-quick", "--init", str(run), "--data", str(data), "--out", str(stage2),
                                    "--quiet"], capture_output=True, text=True, timeout=1800)
    seconds = time.monotonic() - start
    assert trained.returncode == 0, trained.stderr[-3000:]
    evaluated = subprocess.run(cli + ["evaluate", "--run", str(stage2), "--data", str(data), "--json", "--quiet"],
                               capture_output=True, text=True, timeout=900)
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    report = json.loads(evaluated.stdout.strip().splitlines()[-1])
    print(evaluated.stdout)
    print(f"stage 2 quick: {seconds:.0f} s")
    assert seconds < 1200  # issue 15: under 20 minutes on 2 cores
    generation = report["generation"]
    assert generation["generated"]["mcd"] < 0.5 * generation["random"]["mcd"]
    assert generation["generated"]["diversity"] > 0.02  # it moves (the rest pose: 0)
    assert report["chain"]["max_seam_step_deg"] <= report["chain"]["max_inside_step_deg"]
