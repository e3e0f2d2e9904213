"""Evaluation of a stage-2 run against ground truth (`ponymitsuba evaluate --run RUN --data DIR [--json]`).

Held-out clips are the run's own split (the last `data.heldout_clips` clip
folders of DIR). What is measured (docs/motion.md gives the definitions):

* reconstruction: each held-out clip's bone features are encoded and the
  posterior mean decoded; ``reconstruction.angle_error_deg`` is the mean
  absolute Euler difference to the teacher's angles, ``mask_iou`` the IoU of
  its Mitsuba render (under the teacher's root pose and shape) against the
  clip's masks, beside the teacher's own (``mask_iou_teacher``), and PCK@0.1
  of the 21 projected joints against the clips' ground-truth keypoints
  (visible ones, the box's longer side as the normaliser), beside the
  teacher's;
* generation: `samples` motions of K frames from z ~ N(0, I) x scale. Every
  motion set is compared as 2D keypoints: the 21 joints of the stage-1
  instance's rest skeleton posed by the motion's bone rotations, root held
  (the motion alone, not the animal's shape or path), projected
  orthographically from a fixed three-quarter view (yaw 45, pitch 20
  degrees). MCD (`metrics.motion_chamfer_distance`, motions cut into 10-frame
  pieces as supp 2.3 does for K = 20 and 50) against the held-out
  clips' true motions, for the generated set and the baselines: the rest
  pose held still, random rotations uniform within the joint limits drawn
  per frame, the teacher's motions of the training clips, and the training
  clips' true motions (the data's floor). Diversity (`metrics.motion_diversity`),
  motion strength (`metrics.motion_strength`, mean over motions) and foot
  skating (`metrics.foot_skating` of the 4 foot joints in the body frame,
  contact within 0.05 of the motion's lowest foot; mean over motions) of
  each set;
* a chained motion of 50 frames (supp 1.1): its largest seam step against
  the largest step inside its sequences (mean absolute angle change per
  frame, degrees).

The report is written to RUN/evaluation.json (atomically) and returned.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

__all__ = ["CONTACT_HEIGHT", "evaluate_run", "format_report", "motion_feet", "motion_keypoints", "random_motions"]

CONTACT_HEIGHT = 0.05
"""Foot contact: within this height (SPEC units: the animal's longest side is 2) of the motion's lowest foot."""

VIEW_YAW_DEG, VIEW_PITCH_DEG = 45.0, 20.0


def _view_rotation() -> torch.Tensor:
    yaw, pitch = math.radians(VIEW_YAW_DEG), math.radians(VIEW_PITCH_DEG)
    ry = torch.tensor([[math.cos(yaw), 0.0, math.sin(yaw)], [0.0, 1.0, 0.0], [-math.sin(yaw), 0.0, math.cos(yaw)]])
    rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(pitch), -math.sin(pitch)], [0.0, math.sin(pitch), math.cos(pitch)]])
    return rx @ ry


def _posed_joints(skeleton, rest_joints: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    from ponymitsuba.rig.skinning import posed_joints

    return posed_joints(rest_joints.to(angles.dtype), skeleton, angles)


def motion_keypoints(skeleton, rest_joints: torch.Tensor, angles: torch.Tensor) -> np.ndarray:
    """[..., K, J, 2] keypoints of motions [..., K, B, 3]: the rest skeleton posed, root held, seen from the fixed view."""
    with torch.no_grad():
        joints = _posed_joints(skeleton, rest_joints, angles) @ _view_rotation().T
    return torch.stack([joints[..., 0], -joints[..., 1]], -1).numpy().astype(np.float64)


def motion_feet(skeleton, rest_joints: torch.Tensor, angles: torch.Tensor) -> np.ndarray:
    """[..., K, 4, 3] foot joints (`metrics.JOINT_FEET`) of motions [..., K, B, 3] in the body frame (root held)."""
    from ponymitsuba.metrics import JOINT_FEET

    with torch.no_grad():
        return _posed_joints(skeleton, rest_joints, angles)[..., list(JOINT_FEET), :].numpy().astype(np.float64)


def random_motions(count: int, frames: int, limits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """[count, K, B, 3] bone angles uniform within the joint limits [B, 3], drawn independently per frame."""
    u = torch.rand((count, frames) + tuple(limits.shape), generator=generator)
    return (2.0 * u - 1.0) * limits


def _windows(angles: torch.Tensor, k: int) -> list[torch.Tensor]:
    """Consecutive non-overlapping K-frame pieces of a [T, B, 3] motion (a shorter motion gives none)."""
    return [angles[s:s + k] for s in range(0, angles.shape[0] - k + 1, k)]


def _truth(folder: Path) -> dict | None:
    path = Path(folder) / "ground_truth.json"
    if not path.is_file():
        return None
    truth = json.loads(path.read_text())
    return truth if truth.get("bone_rotations_euler_xyz") is not None else None


def _pck_of_pose(frozen, record: dict, angles: torch.Tensor, truth: dict) -> tuple[int, int]:
    """(correct, visible) PCK@0.1 counts of the 21 joints posed by `angles` under the record's root pose, in the full frame."""
    from ponymitsuba.model.articulation import project_to_pixels
    from ponymitsuba.rig.skinning import posed_joints

    model = frozen.model
    with torch.no_grad():
        joints = posed_joints(record["rest_joints"], model.skeleton, angles, record["rotation"], record["translation"])  # [K, J, 3] world
        cam = joints @ model.world_to_camera[:3, :3].T + model.world_to_camera[:3, 3]
        uv = project_to_pixels(cam, model.focal_px, model.image_size, model.image_size)  # crop pixels
    boxes = record["crop_boxes"]  # [K, 3] x0, y0, side of the crop in the full frame
    full = boxes[:, None, :2] + uv * (boxes[:, None, 2:3] / model.image_size)
    correct = visible = 0
    for k, t in enumerate(record["frame_indices"].tolist()):
        target = np.asarray(truth["keypoints_2d"][t], dtype=np.float64)  # [J, 3] u, v, visible
        x0, y0, w, h = truth["boxes"][t]
        seen = target[:, 2] > 0.5
        error = np.linalg.norm(full[k].numpy() - target[:, :2], axis=1)
        correct += int((error[seen] <= 0.1 * max(w, h)).sum())
        visible += int(seen.sum())
    return correct, visible


def evaluate_run(run: str | os.PathLike, data: str | os.PathLike, samples: int = 64, seed: int = 0, chain_frames: int = 50,
                 show_progress: bool = True) -> dict:
    """Every measure of the module docstring for the stage-2 run `run` on the clips of `data`; also RUN/evaluation.json."""
    from tqdm import tqdm

    from ponymitsuba import metrics as M
    from ponymitsuba.train.generate import _angle_limits, chain, load_motion_run, sample_motions, seam_report

    started = time.perf_counter()
    if samples < 2:
        raise InputError(f"--samples must be >= 2 (diversity compares pairs), got {samples}")
    loaded = load_motion_run(run)
    task, model = loaded.task, loaded.model
    frozen, k = task.frozen, model.config.frames
    train_set, heldout_set = task.build_datasets(Path(data))
    if heldout_set is None:
        raise InputError("the run holds out no clips (data.heldout_clips = 0): nothing to evaluate on", data)
    skeleton, rest_joints = frozen.model.skeleton, frozen.model.rest_joints

    # ---------------------------------------------------------------- reconstruction
    errors, ious, ious_teacher = [], [], []
    pck = {"vae": [0, 0], "teacher": [0, 0]}
    heldout_truth: list[torch.Tensor] = []
    for record in (tqdm(heldout_set.records, desc="evaluate: reconstruction", unit="clip", disable=not show_progress)):
        angles = task.reconstruct(model, record)
        errors.append(float(torch.rad2deg((angles - record["teacher"]).abs()).mean()))
        target = record["masks"].float() / 255.0
        for pose, into in ((angles, ious), (record["teacher"], ious_teacher)):
            masks = task.render_masks(record, pose)
            into += [M.mask_iou(masks[t], target[t]) for t in range(masks.shape[0])]
        truth = _truth(record["folder"])
        if truth is not None and truth.get("keypoints_2d") is not None:
            for name, pose in (("vae", angles), ("teacher", record["teacher"])):
                c, v = _pck_of_pose(frozen, record, pose, truth)
                pck[name][0] += c
                pck[name][1] += v
    for sequence in heldout_set.sequences:
        truth = _truth(sequence["folder"])
        if truth is not None:
            heldout_truth += _windows(torch.tensor(truth["bone_rotations_euler_xyz"], dtype=torch.float32), k)
    reconstruction = {"clips": len(errors), "angle_error_deg": float(np.mean(errors)), "mask_iou": float(np.mean(ious)),
                      "mask_iou_teacher": float(np.mean(ious_teacher))}
    if pck["vae"][1]:
        reconstruction.update(pck=pck["vae"][0] / pck["vae"][1], pck_teacher=pck["teacher"][0] / pck["teacher"][1])
    report: dict = {"run": str(loaded.run_dir), "checkpoint_step": loaded.step, "variant": model.config.variant,
                    "teacher": task.config.teacher, "frames": k, "reconstruction": reconstruction}

    # ---------------------------------------------------------------- generation
    if model.generative and heldout_truth:
        generator = torch.Generator().manual_seed(int(seed))
        _, generated = sample_motions(model, samples, generator)
        limits = _angle_limits(model)
        train_truth = []
        for sequence in train_set.sequences:
            truth = _truth(sequence["folder"])
            if truth is not None:
                train_truth += _windows(torch.tensor(truth["bone_rotations_euler_xyz"], dtype=torch.float32), k)
        sets = {
            "generated": generated,
            "rest": torch.zeros((1, k) + tuple(limits.shape)),
            "random": random_motions(samples, k, limits, generator),
            "teacher_train": torch.stack([r["teacher"] for r in train_set.records]),
            "heldout_truth": torch.stack(heldout_truth),
        }
        if train_truth:
            sets["train_truth"] = torch.stack(train_truth)
        reference = motion_keypoints(skeleton, rest_joints, sets["heldout_truth"])
        table = {}
        for name, angles in sets.items():
            keypoints = motion_keypoints(skeleton, rest_joints, angles)
            feet = motion_feet(skeleton, rest_joints, angles)
            row = {"motions": int(angles.shape[0]),
                   "strength": float(np.mean([M.motion_strength(m) for m in keypoints])),
                   "foot_skating": float(np.mean([M.foot_skating(f, contact_height=CONTACT_HEIGHT) for f in feet])),
                   "diversity": float(M.motion_diversity(keypoints)) if angles.shape[0] >= 2 else 0.0}
            if name != "heldout_truth":
                row["mcd"] = float(M.motion_chamfer_distance(list(keypoints), list(reference), piece=10))
            table[name] = row
        report["generation"] = table
        floor = table.get("train_truth", {}).get("mcd")
        mcd = table["generated"]["mcd"]
        report["generation_ratios"] = {
            "mcd_over_floor": mcd / floor if floor else None,
            "mcd_over_rest": mcd / table["rest"]["mcd"] if table["rest"]["mcd"] else None,
            "mcd_over_random": mcd / table["random"]["mcd"] if table["random"]["mcd"] else None,
            "skating_over_truth": table["generated"]["foot_skating"] / table["heldout_truth"]["foot_skating"]
            if table["heldout_truth"]["foot_skating"] else None,
        }
        chained = chain(model, chain_frames, torch.Generator().manual_seed(int(seed) + 1))
        report["chain"] = {"frames": int(chained["angles"].shape[0]), **seam_report(chained["angles"], chained["seams"])}
    report["seconds"] = time.perf_counter() - started
    write_text_atomic(Path(run) / "evaluation.json", json.dumps(report, indent=2) + "\n")
    return report


def format_report(report: dict) -> str:
    """The report as a few plain-text tables."""
    r = report["reconstruction"]
    lines = [f"evaluate: {report['run']} (step {report['checkpoint_step']}, variant {report['variant']}, teacher {report['teacher']}, K={report['frames']})",
             f"reconstruction of {r['clips']} held-out clips: angle error to the teacher {r['angle_error_deg']:.2f} deg, "
             f"mask IoU {r['mask_iou']:.3f} (teacher {r['mask_iou_teacher']:.3f})"
             + (f", PCK@0.1 {r['pck']:.3f} (teacher {r['pck_teacher']:.3f})" if "pck" in r else "")]
    if "generation" in report:
        lines.append(f"{'set':<14} {'motions':>7} {'MCD':>8} {'diversity':>9} {'strength':>9} {'skating':>9}")
        for name, row in report["generation"].items():
            mcd = f"{row['mcd']:.4f}" if "mcd" in row else "-"
            lines.append(f"{name:<14} {row['motions']:>7} {mcd:>8} {row['diversity']:>9.4f} {row['strength']:>9.4f} {row['foot_skating']:>9.4f}")
        ratios = report["generation_ratios"]
        lines.append("generated: " + ", ".join(f"{k} {v:.3f}" for k, v in ratios.items() if v is not None))
        c = report["chain"]
        lines.append(f"chain of {c['frames']} frames: largest seam step {c['max_seam_step_deg']:.3f} deg, "
                     f"largest step inside its sequences {c['max_inside_step_deg']:.3f} deg ({c['seams']} seams)")
    lines.append(f"({report['seconds']:.1f} s)")
    return "\n".join(lines)
