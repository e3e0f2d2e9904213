"""Issue 5's stage-1 benchmark: the quick preset on a 48-clip `render dataset` set of the built-in animal.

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
