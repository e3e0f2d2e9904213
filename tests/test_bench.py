"""`ponymitsuba bench train`: its figures, and a warm training step that compiles no kernels."""

import json
import subprocess
import sys

from ponymitsuba.bench.train import run


def test_bench_train_reports_a_warm_step_without_new_kernels():
    rows = []
    report = run(steps=3, warmup=2, progress=rows.append)
    assert report["steps"] == 3 and report["frames"] == 10 and report["resolution"] == 128
    assert 0.0 < report["mitsuba_seconds_per_step"] < report["seconds_per_step"]
    assert 0.0 < report["mitsuba_share"] < 1.0
    assert report["peak_rss_mb"] > 100.0
    assert report["kernels_per_step"] > 10  # the render's kernels were seen at all
    # Each step has its own render seed and new poses: they must reach the kernels as data. (A step
    # whose mesh extent crosses a power of two re-spaces the batch scene and compiles its
    # silhouette kernels once: 14 kernels in 1 of 10 steps of this benchmark.)
    assert sum(row["kernels_compiled"] == 0 for row in rows) >= 2, rows


def test_bench_train_cli_prints_one_json_object():
    done = subprocess.run([sys.executable, "-m", "ponymitsuba", "bench", "train", "--json", "--steps", "1", "--warmup", "1"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert {"seconds_per_step", "mitsuba_share", "peak_rss_mb", "kernels_compiled_per_step"} <= report.keys()
