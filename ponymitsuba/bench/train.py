"""`ponymitsuba bench train`: the stage-1 training step of the quick preset.

Renders a tiny data set (1 clip x 10 frames at 128 px of the built-in
animal) into a temporary folder, builds the quick preset's model and runs
Adam steps on that clip: seconds per step (median after warm-up), the peak
resident memory of the process, and the share of the step spent in Mitsuba:
the `render` call of the step (forward) plus its backward pass, timed by
autograd markers on the render's inputs and output (from the gradient's
arrival at the image to its arrival at the vertices / light / albedo), and the JIT kernels a step
launches and compiles (none should be compiled once warm: see `KernelCounter`;
its kernel history is on during the timed steps, so their times include its
bookkeeping).

    python -m ponymitsuba.bench.train --json
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch


class _Clock:
    """Collects the Mitsuba forward and backward times of one step."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.forward = 0.0
        self.backward = 0.0
        self._begin: float | None = None

    def begin_backward(self) -> None:
        self._begin = time.perf_counter()

    def end_backward(self) -> None:
        if self._begin is not None:  # the first input to receive its gradient ends Mitsuba's backward
            self.backward += time.perf_counter() - self._begin
            self._begin = None


class _Stamp(torch.autograd.Function):
    """Identity whose backward calls `action` when the gradient passes."""

    @staticmethod
    def forward(ctx, tensor, action):
        ctx.action = action
        return tensor.view_as(tensor)

    @staticmethod
    def backward(ctx, grad):
        ctx.action()
        return grad, None


class KernelCounter:
    """Counts the JIT kernels a step launches and how many of them were new to the process.

    A kernel is new when it missed drjit's in-memory cache: compiled, or loaded from the disk
    cache (which an earlier run of this same benchmark filled, so it would hide compilation).
    A value that changes per step and reaches a kernel as a constant shows up here as
    compilations at every step.
    """

    def __enter__(self):
        import drjit as dr

        self._was = dr.flag(dr.JitFlag.KernelHistory)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        return self

    def __exit__(self, *exc):
        import drjit as dr

        dr.set_flag(dr.JitFlag.KernelHistory, self._was)

    def reset(self) -> None:
        import drjit as dr

        dr.kernel_history()  # reading clears it

    def take(self) -> tuple[list[dict], list[dict]]:
        """(JIT kernels launched, those new to the process) since the last reset or take."""
        import drjit as dr

        launched = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        return launched, [k for k in launched if not k["cache_hit"] or k["cache_disk"]]


def _timed_render(render, clock: _Clock):
    """Wrap a task's `_render(vertices, faces, cameras, lights, albedo, settings)` with the clock."""
    from ponymitsuba.render import Lights

    def stamped(tensor):
        return _Stamp.apply(tensor, clock.end_backward) if isinstance(tensor, torch.Tensor) and tensor.requires_grad else tensor

    def wrapped(vertices, faces, cameras, lights, albedo, settings):
        vertices, albedo = stamped(vertices), stamped(albedo)
        if lights is not None:
            lights = Lights(stamped(lights.direction), stamped(lights.ambient), stamped(lights.diffuse))
        start = time.perf_counter()
        images = render(vertices, faces, cameras, lights, albedo, settings)
        clock.forward += time.perf_counter() - start
        return _Stamp.apply(images, clock.begin_backward) if images.requires_grad else images

    return wrapped


def _batch(item: dict) -> dict:
    return {k: (v[None] if isinstance(v, torch.Tensor) and v.dim() > 0 else v) for k, v in item.items()}


def run(steps: int = 10, warmup: int = 2, resolution: int = 128, frames: int = 10, progress=None) -> dict:
    from ponymitsuba.dataset.video import DatasetConfig, run_dataset
    from ponymitsuba.train.stage1 import Stage1Task, quick_preset

    cfg = quick_preset()
    cfg.data.resolution, cfg.data.clip_length, cfg.data.heldout_clips = resolution, frames, 0
    with tempfile.TemporaryDirectory(prefix="ponymitsuba_bench_train_") as tmp:
        run_dataset(DatasetConfig(clips=1, frames=frames, resolution=resolution, spp=4, seed=0), Path(tmp), show_progress=False)
        task = Stage1Task(cfg)
        torch.manual_seed(cfg.trainer.seed)
        model = task.build_model()
        train, _ = task.build_datasets(Path(tmp))
    clock = _Clock()
    task._render = _timed_render(task._render, clock)
    optimiser = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.trainer.lr)
    batch = _batch(train[0])
    rows = []
    with KernelCounter() as kernels:
        for index in range(warmup + steps):
            clock.reset()
            kernels.reset()
            start = time.perf_counter()
            out = task.step(model, batch, step=index, render_seed=1000 + index, want_images=False)
            optimiser.zero_grad()
            out.loss.backward()
            optimiser.step()
            seconds = time.perf_counter() - start
            if index >= warmup:
                launched, compiled = kernels.take()
                rows.append({"step_s": seconds, "mitsuba_forward_s": clock.forward, "mitsuba_backward_s": clock.backward,
                             "kernels": len(launched), "kernels_compiled": len(compiled)})
                if progress:
                    progress(rows[-1])
    step_s = [r["step_s"] for r in rows]
    mitsuba_s = [r["mitsuba_forward_s"] + r["mitsuba_backward_s"] for r in rows]
    return {
        "preset": "quick",
        "clips": 1,
        "frames": frames,
        "resolution": resolution,
        "hypothesis_mode": cfg.hypotheses.mode,
        "render_mode": cfg.render.mode,
        "torch_threads": torch.get_num_threads(),
        "steps": steps,
        "seconds_per_step": statistics.median(step_s),
        "seconds_per_step_min": min(step_s),
        "mitsuba_seconds_per_step": statistics.median(mitsuba_s),
        "mitsuba_forward_seconds": statistics.median(r["mitsuba_forward_s"] for r in rows),
        "mitsuba_backward_seconds": statistics.median(r["mitsuba_backward_s"] for r in rows),
        "mitsuba_share": sum(mitsuba_s) / sum(step_s),
        "kernels_per_step": statistics.median(r["kernels"] for r in rows),
        "kernels_compiled_per_step": statistics.mean(r["kernels_compiled"] for r in rows),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,  # kilobytes on Linux
    }


def _print_report(report: dict) -> None:
    print(f"stage-1 training step, {report['preset']} preset: {report['clips']} clip x {report['frames']} frames at {report['resolution']} px, "
          f"hypotheses '{report['hypothesis_mode']}', render '{report['render_mode']}', torch threads {report['torch_threads']}")
    print(f"  seconds per step      {report['seconds_per_step']:.3f} s (median of {report['steps']}, min {report['seconds_per_step_min']:.3f} s)")
    print(f"  Mitsuba per step      {report['mitsuba_seconds_per_step']:.3f} s (forward {report['mitsuba_forward_seconds']:.3f} s, backward {report['mitsuba_backward_seconds']:.3f} s)")
    print(f"  Mitsuba share         {100 * report['mitsuba_share']:.0f}% of the step")
    print(f"  JIT kernels per step  {report['kernels_per_step']:.0f}, new to the process {report['kernels_compiled_per_step']:.1f} (0 once warm)")
    print(f"  peak RSS              {report['peak_rss_mb']:.0f} MB")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--steps", type=int, default=10, help="timed steps (default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first (kernel compilation)")


def main(args: argparse.Namespace) -> int:
    def progress(row):
        if not args.json:
            print(f"  step {row['step_s']:.2f} s, Mitsuba {row['mitsuba_forward_s'] + row['mitsuba_backward_s']:.2f} s", file=sys.stderr)

    report = run(steps=args.steps, warmup=args.warmup, progress=progress)
    if args.json:
        print(json.dumps(report))
    else:
        _print_report(report)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m ponymitsuba.bench.train", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
