"""`ponymitsuba render video` and `render dataset`: articulated clips with ground truth.

A clip folder, in the video layout of SPEC section 8:

    0000000_rgb.png     sRGB frame (full frame, W x H)
    0000000_mask.png    8-bit coverage
    0000000_box.txt     "frame_id x0 y0 w h full_w full_h sharpness": the bounding
                        box of the mask's pixels >= 128 in the full frame; sharpness = variance of
                        the grey image's Laplacian inside the box
    .truth/0000000.json the frame's part of the ground truth (camera, box, keypoints)
    ground_truth.json   assembled from the records once every frame has one
                        (a clip is complete when it exists)

ground_truth.json (schema "ponymitsuba video ground truth v1"):

    source              what moved: {"kind": "gait" | "motion" | "mesh_sequence", ...}
    image_size          [W, H]
    camera              {"fov_x_deg", "K", "world_to_camera_opencv": [T][4][4]} (OpenCV axes)
    frame               "SPEC": y up, head +z, units of the rest mesh normalised to longest side 2
    root_pose           [T] {"axis_angle", "translation"}, or null for a mesh sequence
    bone_names, bone_rotations_euler_xyz [T][20][3], joints_3d [T][21][3],
    keypoints_2d        [T][21][3] (u, v, visible) of the joints, or null for a mesh sequence
    landmarks           {"names", "vertex_ids", "points_3d": [T][20][3], "keypoints_2d": [T][20][3]}
                        20 fixed mesh vertices (ponymitsuba.mesh.landmarks), always present
    boxes               [T] [x0, y0, w, h]
    lights, albedo, background    the randomised appearance

Pixel coordinates: u right, v down, pixel centres at half-integers. A
keypoint is visible when it is in the frame, on the mask, and no more than a
small thickness behind the visible surface.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.dataset.jobs import Shard, prepare_job_dir, progress_bar, single_threaded_torch
from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

SOURCES = ("gait", "motion", "mesh_sequence")


@dataclass
class VideoConfig:
    """One clip (or, with `render dataset`, the template of every clip).

    Attributes:
        source: "gait" (procedural), "motion" (a motion JSON file) or "mesh_sequence" (npz).
        gait: a gait name, or "random" (picked from the seed).
        motion: motion JSON path (source "motion").
        sequence: npz with `vertices` (T, V, 3), `faces` and `rest_vertices` (source "mesh_sequence").
        start: first frame of the mesh sequence or motion file.
        mesh: mesh file, or "builtin[:SEED]", for gait/motion sources; None = the
            built-in animal with proportions drawn from the seed.
        frames: frames in the clip.
        resolution: frame width and height.
        spp: samples per pixel.
        seed: draws camera, light, albedo, background, proportions and gait parameters.
        azimuth_range / elevation_range / distance_range: the random camera (degrees, units).
        background: "random", "flat", "gradient" or "image".
        background_images: folder of images for the "image" background.
    """

    source: str = "gait"
    gait: str = "random"
    motion: str | None = None
    sequence: str | None = None
    start: int = 0
    mesh: str | None = None
    frames: int = 10
    resolution: int = 256
    spp: int = 16
    seed: int = 0
    azimuth_range: list[float] = field(default_factory=lambda: [0.0, 360.0])
    elevation_range: list[float] = field(default_factory=lambda: [0.0, 30.0])
    distance_range: list[float] = field(default_factory=lambda: [8.0, 11.0])
    background: str = "random"
    background_images: str | None = None

    def validate(self) -> None:
        from ponymitsuba.instance import builtin_seed

        if self.source not in SOURCES:
            raise InputError(f"video source must be one of {SOURCES}, got {self.source!r}")
        if self.resolution <= 0 or self.frames <= 0 or self.spp <= 0:
            raise InputError(f"resolution, frames and spp must be positive, got {self.resolution}, {self.frames}, {self.spp}")
        if self.source == "motion" and (self.motion is None or not Path(self.motion).is_file()):
            raise InputError("motion file not found", self.motion)
        if self.source == "mesh_sequence" and (self.sequence is None or not Path(self.sequence).is_file()):
            raise InputError("mesh sequence not found", self.sequence)
        if self.mesh is not None and builtin_seed(self.mesh) is None and not Path(self.mesh).is_file():
            raise InputError("mesh file not found", self.mesh)
        if self.background not in ("random", "flat", "gradient", "image"):
            raise InputError(f"background must be random, flat, gradient or image, got {self.background!r}")
        if self.background == "image" and not self.background_images:
            raise InputError("background 'image' needs --background-images DIR")


@dataclass
class _Appearance:
    azimuth: float
    elevation: float
    distance: float
    light_direction: list[float]
    ambient: float
    diffuse: float
    albedo: list[float]
    background: dict


def _draw_appearance(cfg: VideoConfig, rng: np.random.Generator) -> _Appearance:
    theta = rng.uniform(0.0, 2 * math.pi)
    light = [float(math.cos(theta) * 0.6), float(rng.uniform(0.5, 1.0)), float(math.sin(theta) * 0.6)]
    kind = cfg.background if cfg.background != "random" else str(rng.choice(["flat", "gradient"] + (["image"] if cfg.background_images else [])))
    background: dict = {"kind": kind}
    if kind == "flat":
        background["colour"] = rng.uniform(0.05, 0.9, 3).round(4).tolist()
    elif kind == "gradient":
        background["top"] = rng.uniform(0.3, 1.0, 3).round(4).tolist()
        background["bottom"] = rng.uniform(0.02, 0.5, 3).round(4).tolist()
    else:
        images = sorted(p for p in Path(cfg.background_images).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not images:
            raise InputError("no .png/.jpg images in the background folder", cfg.background_images)
        background["image"] = str(images[int(rng.integers(len(images)))])
    return _Appearance(
        azimuth=float(rng.uniform(*cfg.azimuth_range)),
        elevation=float(rng.uniform(*cfg.elevation_range)),
        distance=float(rng.uniform(*cfg.distance_range)),
        light_direction=light,
        ambient=float(rng.uniform(0.15, 0.45)),
        diffuse=float(rng.uniform(0.5, 1.0)),
        albedo=rng.uniform(0.15, 0.75, 3).round(4).tolist(),
        background=background,
    )


def _background_image(spec: dict, size: int) -> np.ndarray:
    from ponymitsuba.render.appearance import load_background, vertical_gradient

    if spec["kind"] == "flat":
        return np.broadcast_to(np.asarray(spec["colour"], dtype=np.float32), (size, size, 3))
    if spec["kind"] == "gradient":
        return vertical_gradient(size, size, spec["top"], spec["bottom"]).numpy()
    return load_background(spec["image"], size, size).numpy()


class _Clip:
    """The moving geometry of one clip: vertices (T, V, 3), faces, and what is known about it."""

    def __init__(self, cfg: VideoConfig, rng: np.random.Generator):
        from ponymitsuba.mesh.landmarks import landmark_vertices

        self.rotations = self.root_rotation = self.root_translation = self.joints = None
        self.bone_names = None
        if cfg.source == "mesh_sequence":
            self._load_sequence(cfg)
        else:
            self._pose_instance(cfg, rng)
        self.landmark_ids = landmark_vertices(self.rest)

    def _load_sequence(self, cfg: VideoConfig) -> None:
        from ponymitsuba.mesh.normalise import normalise
        from ponymitsuba.mesh.types import TriMesh

        try:
            data = np.load(cfg.sequence)
            vertices, faces = np.asarray(data["vertices"], np.float64), np.asarray(data["faces"], np.int64)
            rest = np.asarray(data["rest_vertices"], np.float64) if "rest_vertices" in data else vertices[0]
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"not a mesh sequence npz with 'vertices' and 'faces' ({exc})", cfg.sequence) from exc
        if vertices.ndim != 3 or vertices.shape[2] != 3 or vertices.shape[1] != rest.shape[0]:
            raise InputError(f"sequence vertices must be (T, V, 3) with V = {rest.shape[0]}, got {vertices.shape}", cfg.sequence)
        if not 0 <= cfg.start or cfg.start + cfg.frames > vertices.shape[0]:
            raise InputError(f"frames {cfg.start}..{cfg.start + cfg.frames - 1} requested, the sequence has {vertices.shape[0]}", cfg.sequence)
        normalised, similarity = normalise(TriMesh(rest, faces))
        self.rest, self.faces = normalised.vertices, faces
        self.vertices = np.stack([similarity.apply(v) for v in vertices[cfg.start : cfg.start + cfg.frames]])
        self.source = {"kind": "mesh_sequence", "file": str(cfg.sequence), "start": cfg.start, "input_to_spec_frame": similarity.to_dict()}

    def _pose_instance(self, cfg: VideoConfig, rng: np.random.Generator) -> None:
        from ponymitsuba.data.gaits import GAITS, GaitParams, generate_motion, load_motion
        from ponymitsuba.instance import prepare_instance
        from ponymitsuba.rig.skinning import posed_joints

        source = cfg.mesh if cfg.mesh is not None else f"builtin:{int(rng.integers(1 << 30))}"
        instance = prepare_instance(source, skinning="public")
        if cfg.source == "gait":
            gait = cfg.gait if cfg.gait != "random" else GAITS[int(rng.integers(len(GAITS)))]
            motion = generate_motion(GaitParams.sample(gait, int(rng.integers(1 << 30))), cfg.frames, instance.skeleton)
            self.source = {"kind": "gait", "gait": gait, "params": motion.params.to_dict(), "mesh": source}
        else:
            full = load_motion(cfg.motion)
            if cfg.start + cfg.frames > full.num_frames:
                raise InputError(f"frames {cfg.start}..{cfg.start + cfg.frames - 1} requested, the motion has {full.num_frames}", cfg.motion)
            motion = full
            self.source = {"kind": "motion", "file": str(cfg.motion), "start": cfg.start, "mesh": source}
        sl = slice(cfg.start if cfg.source == "motion" else 0, (cfg.start if cfg.source == "motion" else 0) + cfg.frames)
        self.rotations, self.root_rotation, self.root_translation = motion.rotations[sl], motion.root_rotation[sl], motion.root_translation[sl]
        # Keep the animal centred on the origin: the camera tracks the root anyway, but a
        # gallop's forward travel would otherwise leave the frame.
        self.vertices = instance.pose(self.rotations, self.root_rotation, self.root_translation).detach().double().numpy()
        self.joints = posed_joints(instance.skeleton.joints.float(), instance.skeleton, self.rotations, self.root_rotation, self.root_translation, root_format="axis_angle").numpy()
        self.rest, self.faces = instance.mesh.vertices, instance.mesh.faces
        self.bone_names = list(instance.skeleton.names)


def _tracking_camera(look: _Appearance, target: np.ndarray, resolution: int):
    from ponymitsuba.scenes.camera import Camera, look_at, orbit_position

    return Camera(look_at(target + orbit_position(look.azimuth, look.elevation, look.distance), target), width=resolution, height=resolution)


def _sharpness(rgb8: np.ndarray, box) -> float:
    grey = rgb8[..., :3].astype(np.float64).mean(-1)
    x0, y0, w, h = box
    crop = grey[y0 : y0 + h, x0 : x0 + w]
    if crop.shape[0] < 3 or crop.shape[1] < 3:
        return 0.0
    lap = crop[1:-1, 1:-1] * 4 - crop[:-2, 1:-1] - crop[2:, 1:-1] - crop[1:-1, :-2] - crop[1:-1, 2:]
    return float(lap.var())


def render_clip(cfg: VideoConfig, out: Path, frames: list[int] | None = None, progress=None) -> int:
    """Render `frames` (default all) of one clip into `out`; returns how many were rendered.

    Each frame writes its images, box and a record `.truth/<frame>.json`; the
    run that finds every frame's record present writes ground_truth.json, so
    shards of one clip assemble the same file a single run writes.
    """
    with single_threaded_torch():  # bytes must not depend on the machine's load
        return _render_clip(cfg, out, frames, progress)


def _frame_paths(out: Path, t: int) -> list[Path]:
    stem = f"{t:07d}"
    return [out / f"{stem}_rgb.png", out / f"{stem}_mask.png", out / f"{stem}_box.txt", out / ".truth" / f"{stem}.json"]


def _render_clip(cfg: VideoConfig, out: Path, frames: list[int] | None, progress) -> int:
    from ponymitsuba.dataset.writers import keypoints_with_visibility
    from ponymitsuba.io.images import linear_to_srgb8, write_png_u8
    from ponymitsuba.render import Lights, RenderSettings
    from ponymitsuba.render.views import render_view

    rng = np.random.default_rng(cfg.seed)
    clip = _Clip(cfg, rng)
    look = _draw_appearance(cfg, rng)
    background = _background_image(look.background, cfg.resolution)
    lights = Lights(torch.tensor(look.light_direction), torch.tensor(look.ambient), torch.tensor(look.diffuse))
    out.mkdir(parents=True, exist_ok=True)
    todo = [t for t in (range(cfg.frames) if frames is None else frames) if not all(p.is_file() for p in _frame_paths(out, t))]
    for t in todo:
        vertices = clip.vertices[t]
        camera = _tracking_camera(look, vertices.mean(0), cfg.resolution)
        view = render_view(vertices, clip.faces, camera, lights, torch.tensor(look.albedo), RenderSettings(mode="shading", spp=cfg.spp, seed=cfg.seed * 7919 + t))
        rgb8 = linear_to_srgb8(view.rgba[..., :3] + (1.0 - view.rgba[..., 3:4]) * background)
        mask8 = np.round(np.clip(view.rgba[..., 3], 0, 1) * 255).astype(np.uint8)
        mask = mask8 >= 128  # the box is of the mask as written
        if not mask.any():
            raise InputError(f"frame {t} of the clip renders an empty mask (the camera misses the animal)", out)
        ys, xs = np.nonzero(mask)
        box = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
        rgb_path, mask_path, box_path, record_path = _frame_paths(out, t)
        write_png_u8(rgb_path, rgb8)
        write_png_u8(mask_path, mask8)
        write_text_atomic(box_path, f"{t} {box[0]} {box[1]} {box[2]} {box[3]} {cfg.resolution} {cfg.resolution} {_sharpness(rgb8, box):.4f}\n")
        record = {
            "world_to_camera_opencv": camera.world_to_camera.tolist(),
            "box": box,
            "keypoints_2d": None if clip.joints is None else keypoints_with_visibility(clip.joints[t], camera, view),
            "landmarks_2d": keypoints_with_visibility(vertices[clip.landmark_ids], camera, view, thickness=0.15),
        }
        write_text_atomic(record_path, json.dumps(record))
        if progress:
            progress(1)
    if all(_frame_paths(out, t)[3].is_file() for t in range(cfg.frames)):
        _write_ground_truth(cfg, out, clip, look)
    return len(todo)


def _write_ground_truth(cfg: VideoConfig, out: Path, clip: _Clip, look: _Appearance) -> None:
    from ponymitsuba.dataset.writers import camera_record
    from ponymitsuba.mesh.landmarks import NAMES

    records = [json.loads(_frame_paths(out, t)[3].read_text()) for t in range(cfg.frames)]
    first = camera_record(_tracking_camera(look, clip.vertices[0].mean(0), cfg.resolution))
    truth = {
        "schema": "ponymitsuba video ground truth v1",
        "source": clip.source,
        "frames": cfg.frames,
        "image_size": [cfg.resolution, cfg.resolution],
        "frame": "SPEC: y up, head +z, units of the rest mesh normalised to longest side 2",
        "camera": {"fov_x_deg": first["fov_x_deg"], "K": first["K"], "world_to_camera_opencv": [r["world_to_camera_opencv"] for r in records]},
        "root_pose": None if clip.rotations is None else [{"axis_angle": r.tolist(), "translation": tr.tolist()} for r, tr in zip(clip.root_rotation, clip.root_translation)],
        "bone_names": clip.bone_names,
        "bone_rotations_euler_xyz": None if clip.rotations is None else clip.rotations.tolist(),
        "joints_3d": None if clip.joints is None else clip.joints.tolist(),
        "keypoints_2d": None if clip.joints is None else [r["keypoints_2d"] for r in records],
        "landmarks": {"names": list(NAMES), "vertex_ids": clip.landmark_ids, "points_3d": clip.vertices[:, clip.landmark_ids].tolist(), "keypoints_2d": [r["landmarks_2d"] for r in records]},
        "boxes": [r["box"] for r in records],
        "lights": {"direction": look.light_direction, "ambient": look.ambient, "diffuse": look.diffuse},
        "albedo": look.albedo,
        "background": look.background,
    }
    write_text_atomic(out / "ground_truth.json", json.dumps(truth))


def clip_done(out: Path) -> bool:
    return (out / "ground_truth.json").is_file()


def run_video(cfg: VideoConfig, out_dir, shard: Shard = Shard(), overwrite: bool = False, show_progress: bool = False) -> dict:
    """Render this shard's missing frames of one clip (frames t with t % N == I)."""
    cfg.validate()
    out = prepare_job_dir(out_dir, "video", asdict(cfg), ["ground_truth.json", ".truth"] + [f"{t:07d}_{k}" for t in range(cfg.frames) for k in ("rgb.png", "mask.png", "box.txt")], overwrite)
    frames = shard.items(cfg.frames)
    started = time.perf_counter()
    with progress_bar(len(frames), "video", disable=not show_progress) as bar:
        rendered = render_clip(cfg, out, frames, bar.update)
    return {"rendered": rendered, "skipped": len(frames) - rendered, "seconds": time.perf_counter() - started}


@dataclass
class DatasetConfig:
    """A training set: `clips` clips of the built-in animal, gaits cycling through the library.

    Attributes:
        clips: number of clips. frames: frames per clip. resolution, spp: as for a clip.
        seed: clip i uses seed (seed * 1000003 + i). gait: "random" or one gait for all clips.
        mesh: None draws the built-in animal's proportions per clip (from the clip's seed);
            "builtin:SEED" (the training default instance is builtin:0) or a mesh file
            animates that one animal in every clip.
    """

    clips: int = 40
    frames: int = 10
    resolution: int = 128
    spp: int = 8
    seed: int = 0
    gait: str = "cycle"
    background_images: str | None = None
    mesh: str | None = None

    def clip_config(self, i: int) -> VideoConfig:
        from ponymitsuba.data.gaits import GAITS

        gait = GAITS[i % len(GAITS)] if self.gait == "cycle" else self.gait
        return VideoConfig(source="gait", gait=gait, frames=self.frames, resolution=self.resolution, spp=self.spp, seed=self.seed * 1000003 + i, background_images=self.background_images, mesh=self.mesh)


def _render_clip_task(args) -> int:
    cfg, out = args
    torch.set_num_threads(1)
    render_clip(cfg, Path(out))
    return 1


def run_dataset(cfg: DatasetConfig, out_dir, shard: Shard = Shard(), workers: int = 1, overwrite: bool = False, show_progress: bool = True) -> dict:
    if cfg.clips <= 0 or cfg.frames <= 0 or cfg.resolution <= 0:
        raise InputError(f"clips, frames and resolution must be positive, got {cfg.clips}, {cfg.frames}, {cfg.resolution}")
    cfg.clip_config(0).validate()
    out = prepare_job_dir(out_dir, "dataset", asdict(cfg), ["clips"], overwrite)
    todo = [i for i in shard.items(cfg.clips) if not clip_done(out / "clips" / f"{i:05d}")]
    skipped = len(shard.items(cfg.clips)) - len(todo)
    started = time.perf_counter()
    with progress_bar(len(todo) * cfg.frames, "dataset", disable=not show_progress) as bar:
        if workers <= 1:
            for i in todo:
                render_clip(cfg.clip_config(i), out / "clips" / f"{i:05d}")
                bar.update(cfg.frames)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                for _ in pool.map(_render_clip_task, [(cfg.clip_config(i), str(out / "clips" / f"{i:05d}")) for i in todo]):
                    bar.update(cfg.frames)
    return {"rendered": len(todo), "skipped": skipped, "seconds": time.perf_counter() - started}
