"""`ponymitsuba render turntable`: N views of one (posed) animal on an orbit.

Output folder layout:

    job.json            the resolved job (resuming needs the same job)
    exr/NNNN.exr        linear R G B A (premultiplied) + Z (camera depth) + N.X N.Y N.Z (world normal)
    images/NNNN.png     sRGB RGBA (straight alpha), or RGB over --background
    masks/NNNN.png      8-bit coverage
    transforms.json     NeRF / nerfstudio cameras (camera_angle_x, fl_x, cx, ..., OpenGL transform_matrix)
    ground_truth.json   cameras (OpenCV), root pose, bone rotations, 3D joints, per-view 2D keypoints

View v is elevation v // azimuth_steps, azimuth step v % azimuth_steps,
rendered with seed (seed * 1000003 + v): any shard or worker renders the
same bytes for the same view.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ponymitsuba.dataset.jobs import Shard, prepare_job_dir, progress_bar, single_threaded_torch
from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

OWNED = ["exr", "images", "masks", "transforms.json", "ground_truth.json"]


@dataclass
class TurntableConfig:
    """A turntable job.

    Attributes:
        mesh: mesh file, or None for the built-in animal (`builtin_seed`).
        builtin_seed: seed of the built-in animal.
        up: the mesh's up axis; forward: its head direction.
        pose: motion/pose JSON (ponymitsuba.data.gaits format); frame `pose_frame` is used.
        azimuth_steps: views per elevation, evenly spaced over 360 degrees.
        elevations: elevation angles in degrees.
        radius: camera distance from the origin.
        fov_deg: horizontal field of view.
        resolution: image width and height in pixels.
        spp: samples per pixel.
        integrator: "shading" (fast Lambertian) or "path" (Mitsuba prb_projective, shadows).
        light_direction / ambient / diffuse: the light, world space.
        envmap: EXR/HDR environment map for "path".
        albedo: linear RGB of the animal.
        background: linear RGB behind the animal in the PNGs, or None for transparent PNGs.
        seed: base seed of the sample patterns.
    """

    mesh: str | None = None
    builtin_seed: int = 0
    up: str = "+y"
    forward: str = "+z"
    pose: str | None = None
    pose_frame: int = 0
    azimuth_steps: int = 12
    elevations: list[float] = field(default_factory=lambda: [15.0])
    radius: float = 10.0
    fov_deg: float = 25.0
    resolution: int = 256
    spp: int = 64
    integrator: str = "shading"
    light_direction: list[float] = field(default_factory=lambda: [0.4, 0.8, 0.5])
    ambient: float = 0.3
    diffuse: float = 0.7
    envmap: str | None = None
    albedo: list[float] = field(default_factory=lambda: [0.55, 0.4, 0.28])
    background: list[float] | None = None
    seed: int = 0

    def validate(self) -> None:
        if self.resolution <= 0:
            raise InputError(f"resolution must be positive, got {self.resolution}")
        if self.azimuth_steps <= 0 or not self.elevations:
            raise InputError("need at least one azimuth step and one elevation")
        if self.spp <= 0:
            raise InputError(f"spp must be positive, got {self.spp}")
        if self.radius <= 0:
            raise InputError(f"radius must be positive, got {self.radius}")
        if self.integrator not in ("shading", "path"):
            raise InputError(f"integrator must be 'shading' or 'path', got {self.integrator!r}")
        if self.mesh is not None and not Path(self.mesh).is_file():
            raise InputError("mesh file not found", self.mesh)
        if self.envmap is not None:
            from ponymitsuba.scenes.pbr import check_environment_map

            check_environment_map(self.envmap)

    @property
    def num_views(self) -> int:
        return self.azimuth_steps * len(self.elevations)


def _cameras(cfg: TurntableConfig):
    from ponymitsuba.scenes.camera import Camera

    cams = []
    for elevation in cfg.elevations:
        for k in range(cfg.azimuth_steps):
            cams.append(Camera.orbit(360.0 * k / cfg.azimuth_steps, float(elevation), cfg.radius, fov_deg=cfg.fov_deg, width=cfg.resolution, height=cfg.resolution))
    return cams


class _Subject:
    """The posed animal of a job, built identically in every process."""

    def __init__(self, cfg: TurntableConfig):
        from ponymitsuba.dataset.jobs import single_threaded_torch

        with single_threaded_torch():
            self._build(cfg)

    def _build(self, cfg: TurntableConfig) -> None:
        from ponymitsuba.errors import RigError
        from ponymitsuba.instance import load_normalised_clean, prepare_instance
        from ponymitsuba.rig.skinning import posed_joints

        source = cfg.mesh if cfg.mesh is not None else f"builtin:{cfg.builtin_seed}"
        try:
            self.instance = prepare_instance(source, up=cfg.up, forward=cfg.forward, skinning="public")
        except RigError as exc:
            if cfg.pose is not None:
                raise InputError(f"cannot pose this mesh: {exc}", cfg.mesh) from exc
            # Not a quadruped (a prop, a calibration plane): render it unrigged, no joints.
            self.instance = None
            mesh = load_normalised_clean(source, up=cfg.up, forward=cfg.forward)
            self.vertices, self.faces, self.joints, self.rotations = mesh.vertices, mesh.faces, None, None
            return
        rotations = torch.zeros(1, 20, 3)
        if cfg.pose is not None:
            from ponymitsuba.data.gaits import load_motion

            motion = load_motion(cfg.pose)
            if not 0 <= cfg.pose_frame < motion.rotations.shape[0]:
                raise InputError(f"pose frame {cfg.pose_frame} out of range (the motion has {motion.rotations.shape[0]} frames)", cfg.pose)
            rotations = motion.rotations[cfg.pose_frame : cfg.pose_frame + 1].float()
        self.rotations = rotations[0]
        zero = torch.zeros(1, 3)
        self.vertices = self.instance.pose(rotations, zero, zero)[0].detach().numpy()
        self.joints = posed_joints(self.instance.skeleton.joints.float(), self.instance.skeleton, rotations, zero, zero, root_format="axis_angle")[0].numpy()
        self.faces = self.instance.mesh.faces


def _settings(cfg: TurntableConfig, view: int):
    from ponymitsuba.render import RenderSettings
    from ponymitsuba.scenes.pbr import PbrOptions

    mode = "shading" if cfg.integrator == "shading" else "pbr"
    return RenderSettings(mode=mode, spp=cfg.spp, seed=cfg.seed * 1000003 + view, pbr=PbrOptions(envmap=cfg.envmap), deterministic=True)


def _paths(out: Path, view: int) -> tuple[Path, Path, Path]:
    name = f"{view:04d}"
    return out / "exr" / f"{name}.exr", out / "images" / f"{name}.png", out / "masks" / f"{name}.png"


_worker_state: dict = {}


def _render_one(cfg: TurntableConfig, out: Path, view: int, subject: _Subject | None = None) -> None:
    from ponymitsuba.dataset.writers import write_view
    from ponymitsuba.render import Lights
    from ponymitsuba.render.views import render_view

    subject = subject or _worker_state.setdefault("subject", _Subject(cfg))
    camera = _cameras(cfg)[view]
    lights = Lights(torch.tensor(cfg.light_direction), torch.tensor(cfg.ambient), torch.tensor(cfg.diffuse))
    with single_threaded_torch():  # see single_threaded_torch: bytes must not depend on the machine's load
        result = render_view(subject.vertices, subject.faces, camera, lights, torch.tensor(cfg.albedo), _settings(cfg, view))
    write_view(result, *_paths(out, view), background=cfg.background)


def _done(out: Path, view: int) -> bool:
    return all(path.is_file() for path in _paths(out, view))


def _write_metadata(cfg: TurntableConfig, out: Path, subject: _Subject) -> None:
    from ponymitsuba.dataset.writers import camera_record, nerfstudio_transforms

    cameras = _cameras(cfg)
    files = [f"images/{v:04d}.png" for v in range(cfg.num_views)]
    write_text_atomic(out / "transforms.json", json.dumps(nerfstudio_transforms(cameras, files), indent=2))
    truth = {
        "schema": "ponymitsuba turntable ground truth v1",
        "frame": "SPEC: y up, head +z, world units of the normalised rest mesh",
        "bone_names": list(subject.instance.skeleton.names) if subject.instance else None,
        "bone_rotations_euler_xyz": subject.rotations.tolist() if subject.rotations is not None else None,
        "root_pose": {"axis_angle": [0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]},
        "joints_3d": subject.joints.tolist() if subject.joints is not None else None,
        "views": [
            {"index": v, "image": files[v], "camera": camera_record(cam), "keypoints_2d": cam.project(subject.joints).tolist() if subject.joints is not None else None}
            for v, cam in enumerate(cameras)
        ],
    }
    write_text_atomic(out / "ground_truth.json", json.dumps(truth, indent=2))


def _init_worker(cfg: TurntableConfig) -> None:
    torch.set_num_threads(1)
    _worker_state["subject"] = _Subject(cfg)


def _render_view_task(args) -> int:
    cfg, out, view = args
    _render_one(cfg, Path(out), view)
    return view


def run_turntable(cfg: TurntableConfig, out_dir, shard: Shard = Shard(), workers: int = 1, overwrite: bool = False, show_progress: bool = True) -> dict:
    """Render this shard's missing views; returns {"rendered": n, "skipped": n, "seconds": s}."""
    cfg.validate()
    out = prepare_job_dir(out_dir, "turntable", asdict(cfg), OWNED, overwrite)
    subject = _Subject(cfg)
    _write_metadata(cfg, out, subject)
    todo = [v for v in shard.items(cfg.num_views) if not _done(out, v)]
    skipped = len(shard.items(cfg.num_views)) - len(todo)
    started = time.perf_counter()
    with progress_bar(len(todo), "turntable", disable=not show_progress) as bar:
        if workers <= 1:
            for view in todo:
                _render_one(cfg, out, view, subject)
                bar.update(1)
        else:
            import multiprocessing

            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=(cfg,)) as pool:
                for _ in pool.map(_render_view_task, [(cfg, str(out), v) for v in todo]):
                    bar.update(1)
    return {"rendered": len(todo), "skipped": skipped, "seconds": time.perf_counter() - started}
