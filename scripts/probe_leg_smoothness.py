"""Probe: would a smoothness prior keep a leg pair's identity over time?

On the built-in clips' ground truth, every contiguous segment of frames gets one leg pair exchanged
(`searches.mirrored_legs`), and the segment's change of the legs' summed squared velocities (first
differences of their Euler angles) and accelerations (second differences) is printed, the segments
that lower them most first. A prior on either would keep the legs' identity only if every
exchanged segment cost more than the truth (all changes positive). Usage:

    PYTHONPATH=. .venv/bin/python scripts/probe_leg_smoothness.py --cache out/bench-fit-clips walk trot
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ponymitsuba.rig.skeleton import LEG_BONES
from train.fit.searches import LEG_PAIRS, mirrored_legs


def roughness(angles: torch.Tensor, order: int) -> float:
    """Summed squared `order`-th differences over time of the legs' angles [T, 20, 3]."""
    series = angles[:, list(LEG_BONES)].flatten(1)
    for _ in range(order):
        series = series[1:] - series[:-1]
    return float(series.square().sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, help="the `bench fit --cache` folder with the built-in clips")
    parser.add_argument("clips", nargs="+", help="built-in clips (walk, trot, jump, eat, idle)")
    parser.add_argument("--top", type=int, default=3, help="segments printed per pair")
    args = parser.parse_args()
    for clip in args.clips:
        truth = json.loads((Path(args.cache) / clip / "clip" / "ground_truth.json").read_text())
        angles = torch.tensor(truth["bone_rotations_euler_xyz"], dtype=torch.float64)  # [T, 20, 3]
        frames = angles.shape[0]
        base = {order: roughness(angles, order) for order in (1, 2)}
        for pair in LEG_PAIRS:
            exchanged = mirrored_legs(angles, (pair,))
            rows = []
            for start in range(frames):
                for end in range(start + 1, frames + 1):
                    posed = angles.clone()
                    posed[start:end] = exchanged[start:end]
                    rows.append((roughness(posed, 2) - base[2], roughness(posed, 1) - base[1], start, end))
            for order, key in ((2, lambda r: r[0]), (1, lambda r: r[1])):
                best = sorted(rows, key=key)[: args.top]
                text = ", ".join(f"frames {s}-{e - 1}: velocity {dv:+.3f}, acceleration {da:+.3f}" for da, dv, s, e in best)
                print(f"{clip} {pair} (truth: velocity {base[1]:.3f}, acceleration {base[2]:.3f}), lowest by order {order}: {text}")


if __name__ == "__main__":
    main()
