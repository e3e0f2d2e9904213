"""Score a fit from its files alone: `poses.json` + `meshes/` against a clip's ground truth.

Independent of the fitting code by design (the acceptance test of issue 5
uses it): each frame's posed mesh is projected with the frame's 3x4
`projection` from `poses.json` to full-frame pixels, its silhouette is
rasterised exactly as the union of the projected triangles (no renderer,
no depth: the silhouette of a mesh is the union of its faces' projections),
and compared with the clip's mask; the mesh vertices named by the ground
truth's `landmarks.vertex_ids` give the 2D keypoints of PCK@0.1 (SPEC
section 7, box normalisation with the ground-truth boxes).

Pixel convention: (u right, v down), pixel centres at half-integers, so a
pixel (row r, column c) is inside when its centre (c + 0.5, r + 0.5) is.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from ponymitsuba.errors import InputError
from ponymitsuba.metrics import mask_iou, pck

__all__ = ["fit_keypoints", "project_points", "rasterise_silhouette", "score_fit"]


def project_points(projection: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[N, 3] points -> [N, 2] pixels with a 3x4 projection (homogeneous divide)."""
    projection = np.asarray(projection, dtype=np.float64)
    if projection.shape != (3, 4):
        raise InputError(f"a projection must be 3x4, got {projection.shape}")
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ projection.T
    if np.any(homogeneous[:, 2] <= 0):
        raise InputError("some mesh vertices are behind the camera of the projection")
    return homogeneous[:, :2] / homogeneous[:, 2:3]


def rasterise_silhouette(uv: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """[H, W] bool: pixels whose centre lies in at least one projected triangle."""
    from skimage.draw import polygon

    mask = np.zeros((height, width), dtype=bool)
    for face in np.asarray(faces):
        corners = uv[face]
        rows, cols = polygon(corners[:, 1] - 0.5, corners[:, 0] - 0.5, shape=(height, width))
        mask[rows, cols] = True
    return mask


def _clip_mask(clip_dir: Path, frame: int) -> np.ndarray:
    candidates = [clip_dir / f"{frame:07d}_mask.png", clip_dir / "Annotations" / f"{frame:05d}.png"]
    for path in candidates:
        if path.exists():
            mask = np.asarray(Image.open(path))
            return (mask[..., 0] if mask.ndim == 3 else mask) > 0 if "Annotations" in path.parts else (mask >= 128)
    raise InputError(f"no mask of frame {frame}", candidates[0])


def score_fit(fit_dir: str | Path, clip_dir: str | Path) -> dict:
    """Mask IoU per frame and (with ground truth landmarks) PCK@0.1 of the fit in `fit_dir`."""
    return _score(fit_dir, clip_dir)[0]


def fit_keypoints(fit_dir: str | Path, clip_dir: str | Path) -> dict | None:
    """The landmarks of the fit in `fit_dir` and of the clip's ground truth, as `score_fit` scores
    them: {"predicted", "target": [T, K, 2] pixels, "visible": [T, K] bool, "boxes": [T, 4]}
    (None when the clip has no ground-truth landmarks)."""
    return _score(fit_dir, clip_dir)[1]


def _score(fit_dir: str | Path, clip_dir: str | Path) -> tuple[dict, dict | None]:
    from ponymitsuba.mesh.io import load_mesh

    fit_dir, clip_dir = Path(fit_dir), Path(clip_dir)
    poses_path = fit_dir / "poses.json"
    if not poses_path.exists():
        raise InputError("no poses.json: not a fit output folder", poses_path)
    poses = json.loads(poses_path.read_text())
    truth_path = clip_dir / "ground_truth.json"
    truth = json.loads(truth_path.read_text()) if truth_path.exists() else None
    landmarks = truth.get("landmarks") if truth else None
    ious, predicted, target, visible, boxes = [], [], [], [], []
    for record in poses["frames"]:
        frame = int(record["frame"])
        mesh = load_mesh(fit_dir / "meshes" / f"{frame:07d}.ply")
        uv = project_points(np.asarray(record["projection"]), mesh.vertices)
        gt_mask = _clip_mask(clip_dir, frame)
        height, width = gt_mask.shape
        ious.append(mask_iou(rasterise_silhouette(uv, mesh.faces, width, height), gt_mask))
        if landmarks is not None:
            if max(landmarks["vertex_ids"]) >= mesh.num_vertices:
                raise InputError(f"the ground truth's landmarks index vertices up to {max(landmarks['vertex_ids'])}, but the fit's mesh has "
                                 f"{mesh.num_vertices}: the clip was rendered from another mesh", fit_dir / "meshes" / f"{frame:07d}.ply")
            if not 0 <= frame < len(landmarks["keypoints_2d"]):
                raise InputError(f"frame {frame} has no ground-truth landmarks", truth_path)
            keypoints = np.asarray(landmarks["keypoints_2d"][frame], dtype=np.float64)
            predicted.append(uv[np.asarray(landmarks["vertex_ids"])])
            target.append(keypoints[:, :2])
            visible.append(keypoints[:, 2] > 0)
            boxes.append(truth["boxes"][frame])
    scores = {"mask_iou": float(np.mean(ious)), "mask_iou_per_frame": [float(i) for i in ious], "frames": len(ious)}
    if landmarks is None:
        return scores, None
    keypoints = {"predicted": np.stack(predicted), "target": np.stack(target), "visible": np.stack(visible), "boxes": np.asarray(boxes, dtype=np.float64)}
    scores["pck@0.1"] = pck(keypoints["predicted"], keypoints["target"], keypoints["visible"], keypoints["boxes"])
    return scores, keypoints
