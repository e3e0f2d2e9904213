"""`ponymitsuba bench train`: its figures, and a warm training step that compiles no kernels."""

import json
import subprocess
import sys

from ponymitsuba.bench.train import run


def test_bench_train_reports_a_warm_step_without_new_kernels():
    report = run(steps=2, warmup=2)
    assert report["steps"] == 2 and report["frames"] == 10 and report["resolution"] == 128
    assert 0.0 < report["mitsuba_seconds_per_step"] < report["seconds_per_step"]
    assert 0.0 < report["mitsuba_share"] < 1.0
    assert report["peak_rss_mb"] > 100.0
    assert report["kernels_per_step"] > 10  # the render's kernels were seen at all
    # Each step has its own render seed and new poses: they must reach the kernels as data.
    assert report["kernels_compiled_per_step"] == 0, report


def test_bench_train_cli_prints_one_json_object():
    done = subprocess.run([sys.executable, "-m", "ponymitsuba", "bench", "train", "--json", "--steps", "1", "--warmup", "1"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert {"seconds_per_step", "mitsuba_share", "peak_rss_mb", "kernels_compiled_per_step"} <= report.keys()
