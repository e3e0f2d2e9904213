"""Probe: does a motion prior tell a fitted leg pair's sides apart? (issue 17; nothing in the fit uses it)

The prior is the fit's gait library (`train.fit.searches.pose_library`: walk, trot and gallop, both
leads, 24 phases), the motions the built-in animal's videos are made of and so the distribution a
motion VAE trained here learns. For every finished fit it compares each frame's legs, with each
leg pair as fitted or exchanged (`mirrored_legs`), to the best library motion (a gait, a lead, a
phase at frame 0, a phase step of -3..3 / 24 a frame), in the legs' joint positions with the spine
at rest (so the root and spine, which the exchanges leave alone, drop out), in body lengths. The
exchanges are chosen per frame by the fit's dynamic programme (`searches.smooth_choice`) with a cost per change; the choice is then
checked against the ground truth (`metrics.leg_pair_swaps`): a pair-frame is *fixed* when the
prior exchanges a pair that was on its mirror side and *broken* when it exchanges a right one.

    .venv/bin/python scripts/probe_motion_prior.py --cache out/bench-fit-clips out/bench-fit/fits/*
    .venv/bin/python scripts/probe_motion_prior.py --cache out/bench-fit-clips --truth walk,trot

`--truth CLIP,...` runs the same on the built-in clips' ground-truth angles with the front pair
exchanged in the first half of the frames: the prior should find that half.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.data.gaits import nominal_skeleton
from ponymitsuba.fit_score import fit_keypoints
from ponymitsuba.metrics import leg_pair_swaps
from ponymitsuba.rig.skeleton import NUM_SPINE_BONES
from ponymitsuba.rig.skinning import posed_joints
from train.fit.searches import LEG_SWAPS, LIBRARY_GAITS, LIBRARY_LEADS, mirrored_legs, pose_library, smooth_choice

LEG_JOINTS = list(range(9, 21))  # the 21-joint skeleton's legs: 9 + 3 l .. 11 + 3 l
PHASE_STEPS = range(-3, 4)


def leg_positions(skeleton, angles: torch.Tensor) -> torch.Tensor:
    """[..., 12 * 3] leg joint positions of `angles` [..., 20, 3] with the spine at rest, in body lengths."""
    angles = angles.clone()
    angles[..., :NUM_SPINE_BONES, :] = 0.0
    body = float((skeleton.joints[0] - skeleton.joints[8]).norm())
    return posed_joints(skeleton.joints.float(), skeleton, angles)[..., LEG_JOINTS, :].flatten(-2) / body


def prior_choice(skeleton, angles: torch.Tensor, switch_cost: float) -> tuple[list[int], float, float, str]:
    """The exchanges (indices into LEG_SWAPS) per frame that bring `angles` [T, 20, 3] nearest one library
    motion, that motion's cost and the cost with no exchange, and the motion."""
    library = pose_library(skeleton)  # [G, L, P, 20, 3]
    gaits, leads, phases = library.shape[:3]
    frames = angles.shape[0]
    lib = leg_positions(skeleton, library.reshape(-1, 20, 3)).reshape(gaits * leads, phases, -1)  # [M, P, 36]
    variants = leg_positions(skeleton, torch.stack([mirrored_legs(angles, s) for s in LEG_SWAPS]))  # [S, T, 36]
    dist = ((lib[:, :, None, None] - variants[None, None]) ** 2).sum(-1)  # [M, P, S, T]
    t = torch.arange(frames)
    swaps = len(LEG_SWAPS)
    # One-hot values: smooth_choice's squared jump is 2 for a change of exchange, 0 for none.
    one_hot = torch.eye(swaps)[:, None].expand(swaps, frames, swaps)  # [S, T, S]
    best = None
    for step in PHASE_STEPS:
        for phase0 in range(phases):
            cost = dist[:, (phase0 + step * t) % phases, :, t].permute(1, 2, 0)  # [M, S, T]
            for m in range(gaits * leads):
                choice = smooth_choice(cost[m], one_hot, switch_cost / 2)  # [T]
                value = float(cost[m, choice, t].sum()) + switch_cost * int((choice[1:] != choice[:-1]).sum())
                if best is None or value < best[0]:
                    motion = f"{LIBRARY_GAITS[m // leads]}, {LIBRARY_LEADS[m % leads]} lead, phase0 {phase0}/{phases} step {step}"
                    best = (value, choice.tolist(), float(cost[m, 0].sum()), motion)
    value, path, as_fitted, motion = best
    return path, value, as_fitted, motion


def wrong_pattern(swaps: dict[str, np.ndarray]) -> list[int]:
    """The exchange (index into LEG_SWAPS) per frame that would put every pair right."""
    return [int(f) + 2 * int(b) for f, b in zip(swaps["front"], swaps["back"])]


def score(chosen: list[int], needed: list[int]) -> tuple[int, int, int, int]:
    """(pair-frames, pair-frames on the mirror side, fixed, broken) of the chosen exchanges against the needed ones."""
    wrong = fixed = broken = 0
    for c, n in zip(chosen, needed):
        for bit in (1, 2):
            wrong += bool(n & bit)
            fixed += bool(c & bit) and bool(n & bit)
            broken += bool(c & bit) and not n & bit
    return 2 * len(chosen), wrong, fixed, broken


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("fits", nargs="*", help="finished fit folders named after their bench clip")
    parser.add_argument("--cache", required=True, help="the bench clip cache (bench fit --cache)")
    parser.add_argument("--switch-cost", type=float, default=0.05, help="cost of a change of exchange between frames (body lengths squared)")
    parser.add_argument("--truth", default="", help="comma-separated built-in clips whose ground truth to probe as well")
    args = parser.parse_args()
    cache = Path(args.cache)
    totals = np.zeros(4, dtype=int)
    for clip in filter(None, args.truth.split(",")):
        truth = json.loads((cache / clip / "clip" / "ground_truth.json").read_text())
        angles = torch.tensor(truth["bone_rotations_euler_xyz"], dtype=torch.float32)
        half = angles.shape[0] // 2
        exchanged = angles.clone()
        exchanged[:half] = mirrored_legs(angles[:half], ("front",))
        for name, a, needed in (("as is", angles, [0] * len(angles)), ("front exchanged in the first half", exchanged, [1] * half + [0] * (len(angles) - half))):
            path, value, as_fitted, motion = prior_choice(nominal_skeleton(), a, args.switch_cost)
            print(f"truth {clip}, {name}: chosen {path}, needed {needed}; cost {value:.3f} (no exchange {as_fitted:.3f}), {motion}")
    for fit in map(Path, args.fits):
        clip = fit.name.split("@")[0]
        poses = json.loads((fit / "poses.json").read_text())
        angles = torch.tensor([f["bone_rotations_euler_xyz"] for f in poses["frames"]], dtype=torch.float32)
        # The fit's rig with the built-in topology: the fit's heuristic skeleton has the same bones.
        skeleton = dataclasses.replace(nominal_skeleton(), joints=torch.tensor(poses["clip"]["rest_joints"], dtype=torch.float64))
        keypoints = fit_keypoints(fit, cache / clip / "clip")
        every = np.ones_like(keypoints["visible"])
        needed = wrong_pattern(leg_pair_swaps(keypoints["predicted"], keypoints["target"], every, keypoints["boxes"]))
        path, value, as_fitted, motion = prior_choice(skeleton, angles, args.switch_cost)
        counts = np.array(score(path, needed))
        totals += counts
        print(f"{fit}: chosen {path}, needed {needed}; cost {value:.3f} (no exchange {as_fitted:.3f}), {motion}; "
              f"fixed {counts[2]} of {counts[1]} wrong, broke {counts[3]} of {counts[0] - counts[1]} right pair-frames")
    if args.fits:
        print(f"all: fixed {totals[2]} of {totals[1]} wrong pair-frames, broke {totals[3]} of {totals[0] - totals[1]} right ones")


if __name__ == "__main__":
    main()
