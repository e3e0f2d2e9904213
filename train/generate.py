"""Generation of new articulated motion from a trained motion VAE (`ponymitsuba generate`).

    ponymitsuba generate --run STAGE2_RUN --out DIR [--clip CLIP [--frame I] | --image IMG [--mask M] | --mesh MESH]
                         [--motions N] [--frames T] [--scale 1.5] [--seed S]

The motion: z ~ N(0, I) x scale, decoded by the VAE into K frames of bone
angles (K = the run's `model.frames`). The animal (`Subject`): the stage-1
instance at its rest shape (default); the shape, albedo, light and viewpoint
that stage 1 reconstructs from one frame of a clip or from one image with its
mask (refined as stage 2's "refined" teacher is); or a user's mesh, rigged
by the skeleton heuristic and posed in its own vertex order.

Longer motions (T > K), supp 1.1 (`chain`): sample latents z_1 .. z_m, decode
m sequences, and between each pair optimise a transition latent z_t (Adam on
z_t from (z_a + z_b) / 2) so that its first frame matches the last frame of
sequence a and its last frame the first frame of sequence b:

    min_zt |D(z_t)[0] - S_a[K-1]|^2 + |D(z_t)[K-1] - S_b[0]|^2 + prior |z_t|^2 / d

The two end residuals left after the optimisation are spread linearly over
the transition (frame k gets (1 - k/(K-1)) r_0 + k/(K-1) r_1, clipped to the
joint limits), so the seams are exact, and the transition's end frames (the
copies of S_a's last and S_b's first frame) are dropped. A chain of m
sequences has m K + (m - 1)(K - 2) frames; it is cut to T.

Outputs (every file written to a temporary name and renamed):

    DIR/motions.json                schema "ponymitsuba motions v1" (docs/formats.md)
    DIR/meshes/<motion>/<frame:07d>.ply   the posed mesh (a user mesh in its own vertex order)
    DIR/<motion>.mp4                shaded by Mitsuba over a ground plane

A motion whose PLYs and MP4 exist is not rendered again (a killed run
resumes); motions.json is written last.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

__all__ = [
    "MotionRun", "Subject", "chain", "load_motion_run", "read_motions", "sample_motions", "subject_from_clip",
    "subject_from_image", "subject_from_instance", "subject_from_mesh", "transition_latent", "write_motions",
]

SCHEMA = "ponymitsuba motions v1"


# --------------------------------------------------------------------------- the trained run


@dataclass
class MotionRun:
    """A trained stage-2 run: its task (frozen stage 1 inside), the VAE (eval mode) and where it came from."""

    task: object
    model: torch.nn.Module
    run_dir: Path
    step: int


def load_motion_run(run: str | os.PathLike) -> MotionRun:
    """The stage-2 run in folder `run` (config.json + checkpoints/last.pt), ready to generate."""
    from ponymitsuba.config import load_config
    from ponymitsuba.train.checkpoint import load_checkpoint
    from ponymitsuba.train.task import task_for

    run_dir = Path(run)
    if not (run_dir / "config.json").is_file():
        raise InputError("not a training run (no config.json)", run_dir)
    config = load_config(run_dir)
    if config.stage != "stage2":
        raise InputError(f"is a {config.stage} run; generation needs a stage-2 (motion VAE) run", run_dir)
    checkpoint = run_dir / "checkpoints" / "last.pt"
    if not checkpoint.is_file():
        raise InputError("the run has no checkpoint (checkpoints/last.pt) yet", run_dir)
    task = task_for(config)
    task.run_dir = run_dir
    model = task.build_model()
    state = load_checkpoint(checkpoint)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise InputError(f"the checkpoint does not fit the run's config: {str(err).splitlines()[0]}", checkpoint) from None
    model.eval()
    return MotionRun(task, model, run_dir, int(state.get("step", 0)))


# --------------------------------------------------------------------------- motion


def sample_motions(model, count: int, generator: torch.Generator, scale: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(latents [count, d], angles [count, K, B, 3]) of `count` motions drawn from the prior."""
    if not model.generative:
        raise InputError("this run's model is the 'per_frame' ablation (no VAE): it has no latent space to sample")
    z = model.sample_latents(count, generator, scale)
    with torch.no_grad():
        return z, model.decode(z)


def _angle_limits(model) -> torch.Tensor:
    from ponymitsuba.rig.rotations import constrain_articulation

    return constrain_articulation(torch.full((model.bones, 3), 1e4), max_angle_deg=model.max_angle_deg)


def transition_latent(model, end_of_a: torch.Tensor, start_of_b: torch.Tensor, init: torch.Tensor, steps: int = 200,
                      lr: float = 0.05, prior: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """The supp 1.1 transition: (z_t [d], its decoded frames [K, B, 3]) whose first frame matches `end_of_a` [B, 3]
    and last frame `start_of_b`, by Adam on z_t from `init` [d] (the residuals are not yet spread; see `chain`)."""
    z = init.detach().clone().requires_grad_(True)
    optimiser = torch.optim.Adam([z], lr=lr)
    for _ in range(steps):
        frames = model.decode(z[None])[0]
        loss = (frames[0] - end_of_a).square().sum() + (frames[-1] - start_of_b).square().sum() + prior * z.square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        return z.detach(), model.decode(z[None])[0]


def chain(model, frames: int, generator: torch.Generator, scale: float | None = None, steps: int = 200) -> dict:
    """One motion of `frames` frames: sampled sequences joined by optimised transitions (supp 1.1).

    -> {"angles" [T, B, 3], "segments": [{"kind": "sample" | "transition", "start", "stop"}] (frame ranges in the
    chained motion before the cut to T), "seams": [frame indices t where frame t-1 -> t crosses a segment border]}.
    """
    k = model.config.frames
    if frames <= k:
        _, angles = sample_motions(model, 1, generator, scale)
        return {"angles": angles[0, :frames], "segments": [{"kind": "sample", "start": 0, "stop": frames}], "seams": []}
    if k < 3:
        raise InputError(f"chaining needs sequences of at least 3 frames (model.frames is {k})")
    count = 1
    while count * k + (count - 1) * (k - 2) < frames:
        count += 1
    latents, sequences = sample_motions(model, count, generator, scale)
    limits = _angle_limits(model)
    parts, segments, position = [], [], 0
    ramp = torch.linspace(0.0, 1.0, k)[:, None, None]
    for i in range(count):
        if i > 0:
            a_end, b_start = sequences[i - 1, -1], sequences[i, 0]
            _, transition = transition_latent(model, a_end, b_start, 0.5 * (latents[i - 1] + latents[i]), steps=steps)
            residual_start, residual_end = a_end - transition[0], b_start - transition[-1]
            transition = transition + (1.0 - ramp) * residual_start + ramp * residual_end
            transition = torch.maximum(torch.minimum(transition, limits), -limits)[1:-1]  # its ends are S_a's last and S_b's first
            parts.append(transition)
            segments.append({"kind": "transition", "start": position, "stop": position + k - 2})
            position += k - 2
        parts.append(sequences[i])
        segments.append({"kind": "sample", "start": position, "stop": position + k})
        position += k
    angles = torch.cat(parts)[:frames]
    seams = [s["start"] for s in segments[1:] if s["start"] < frames]
    return {"angles": angles.detach(), "segments": segments, "seams": seams}


def seam_report(angles: torch.Tensor, seams: list[int]) -> dict:
    """Largest frame-to-frame step (mean absolute angle change, degrees) across the seams and inside the segments."""
    steps = torch.rad2deg((angles[1:] - angles[:-1]).abs()).mean((1, 2))  # step t -> t+1 at index t
    seam_steps = [float(steps[t - 1]) for t in seams if 0 < t < angles.shape[0]]
    inside = [float(s) for t, s in enumerate(steps.tolist(), start=1) if t not in seams]
    return {"max_seam_step_deg": max(seam_steps) if seam_steps else 0.0, "max_inside_step_deg": max(inside) if inside else 0.0,
            "seams": len(seam_steps)}


# --------------------------------------------------------------------------- the animal


@dataclass
class Subject:
    """The animal a motion is put on: shape, skinning, appearance, root pose and camera.

    rest_vertices [V, 3] and rest_joints [J, 3] in the SPEC frame; weights [V, B]; faces [F, 3]; albedo [V, 3];
    root_rotation (axis-angle) and root_translation [3]; world_to_camera [4, 4] (OpenCV axes); resolution of its
    renders; kind and source name what it is.
    """

    kind: str
    source: str
    skeleton: object
    rest_vertices: torch.Tensor
    rest_joints: torch.Tensor
    weights: torch.Tensor
    faces: torch.Tensor
    albedo: torch.Tensor
    root_rotation: torch.Tensor
    root_translation: torch.Tensor
    world_to_camera: torch.Tensor
    light_direction: torch.Tensor
    ambient: float = 0.35
    diffuse: float = 0.75

    def vertices(self, angles: torch.Tensor) -> torch.Tensor:
        """[T, V, 3] posed vertices (root pose applied) of bone angles [T, B, 3]."""
        from ponymitsuba.rig.skinning import pose

        return pose(self.rest_vertices, self.skeleton, angles, self.root_rotation, self.root_translation,
                    weights=self.weights, joints=self.rest_joints, root_format="axis_angle")

    def joints(self, angles: torch.Tensor) -> torch.Tensor:
        """[T, J, 3] posed joints (root pose applied)."""
        from ponymitsuba.rig.skinning import posed_joints

        return posed_joints(self.rest_joints, self.skeleton, angles, self.root_rotation, self.root_translation, root_format="axis_angle")


def _three_quarter_camera(resolution: int):
    from ponymitsuba.scenes.camera import Camera

    return torch.tensor(Camera.orbit(0.0, 15.0, width=resolution, height=resolution).world_to_camera, dtype=torch.float32)


def subject_from_instance(frozen, resolution: int = 256) -> Subject:
    """The stage-1 run's own instance at its rest shape, turned 60 degrees for a three-quarter view."""
    model = frozen.model
    return Subject("instance", str(model.config.instance), model.skeleton, model.rest_vertices.clone(), model.rest_joints.clone(),
                   model.skin_weights.clone(), model.faces.clone(), torch.tensor([0.55, 0.38, 0.24]).expand(model.rest_vertices.shape[0], 3).clone(),
                   torch.tensor([0.0, math.radians(60.0), 0.0]), torch.zeros(3), _three_quarter_camera(resolution),
                   torch.tensor([0.4, 0.8, 0.6]))


def subject_from_mesh(path: str | os.PathLike, resolution: int = 256) -> tuple[Subject, object]:
    """(a Subject of the cleaned, rigged mesh, the Instance: its `pose_input` poses the user's own vertex order)."""
    from ponymitsuba.instance import prepare_instance

    instance = prepare_instance(path, skinning="public")
    if instance.skeleton.num_bones != 20:
        raise InputError(f"the rig has {instance.skeleton.num_bones} bones; the motion VAE drives 20", path)
    vertices = instance.rest_vertices
    subject = Subject("mesh", str(path), instance.skeleton, vertices, instance.skeleton.joints.float().clone(), instance.weights.float(),
                      torch.as_tensor(instance.mesh.faces, dtype=torch.int64), torch.tensor([0.6, 0.6, 0.6]).expand(vertices.shape[0], 3).clone(),
                      torch.tensor([0.0, math.radians(60.0), 0.0]), torch.zeros(3), _three_quarter_camera(resolution), torch.tensor([0.4, 0.8, 0.6]))
    return subject, instance


def subject_from_clip(frozen, folder: str | os.PathLike, frame: int | None = None) -> Subject:
    """The animal stage 1 reconstructs from one frame of a clip folder (SPEC or DAVIS layout): shape, albedo, light
    and viewpoint of the frame (`frame`: its number in the folder; None: the first)."""
    from ponymitsuba.data.clips import ClipDataConfig, ClipDataset
    from ponymitsuba.rig.rotations import matrix_to_axis_angle
    from ponymitsuba.train.stage2 import teacher_record

    s1 = frozen.task.config.data
    clips = ClipDataset([folder], ClipDataConfig(resolution=s1.resolution, margin=s1.margin, clip_length=1))
    numbers = [int(clips.sequences[0].indices[ids[0]]) for _, ids in clips.items]
    if frame is None:
        index = 0
    elif int(frame) in numbers:
        index = numbers.index(int(frame))
    else:
        raise InputError(f"no usable frame {frame} (frames: {numbers[:5]}{' ...' if len(numbers) > 5 else ''})", folder)
    record = teacher_record(frozen, clips[index], "refined")
    model = frozen.model
    return Subject("clip", f"{folder}#{numbers[index]}", model.skeleton, record["rest_vertices"], record["rest_joints"], model.skin_weights.clone(),
                   model.faces.clone(), record["albedo"][0], matrix_to_axis_angle(record["rotation"][0]), record["translation"][0],
                   model.world_to_camera.clone(), record["light_direction"][0], float(record["ambient"][0]), float(record["diffuse"][0]))


def subject_from_image(frozen, image: str | os.PathLike, mask: str | os.PathLike | None = None) -> Subject:
    """The animal stage 1 reconstructs from one image and its animal mask (`mask`, else IMG's `_mask.png` twin)."""
    from PIL import Image, UnidentifiedImageError

    image = Path(image)
    if not image.is_file():
        raise InputError("no such image", image)
    if mask is None:
        stem = image.stem[:-4] if image.stem.endswith("_rgb") else image.stem
        candidates = [image.with_name(f"{stem}_mask.png"), image.with_name(f"{stem}_mask{image.suffix}")]
        mask = next((c for c in candidates if c.is_file()), None)
        if mask is None:
            raise InputError(f"no animal mask for the image: pass --mask MASK (looked for {candidates[0].name})", image)
    mask = Path(mask)
    try:
        mask_pixels = np.asarray(Image.open(mask).convert("L"))
        rgb = Image.open(image).convert("RGB")
    except (OSError, UnidentifiedImageError) as err:
        raise InputError(f"cannot read the image or its mask: {err}", mask) from None
    if mask_pixels.shape != (rgb.height, rgb.width):
        raise InputError(f"the mask is {mask_pixels.shape[1]}x{mask_pixels.shape[0]}, the image {rgb.width}x{rgb.height}", mask)
    if not (mask_pixels >= 128).any():
        raise InputError("the mask is empty: no animal in it", mask)
    with tempfile.TemporaryDirectory(prefix="ponymitsuba_image_") as tmp:
        rgb.save(Path(tmp) / "0000000_rgb.png")
        Image.fromarray(((mask_pixels >= 128) * 255).astype(np.uint8)).save(Path(tmp) / "0000000_mask.png")
        subject = subject_from_clip(frozen, tmp)
    subject.kind, subject.source = "image", str(image)
    return subject


# --------------------------------------------------------------------------- files


def read_motions(path: str | os.PathLike) -> list[dict]:
    """The motions of a motions.json (schema v1), each {"name", "angles" [T, 20, 3], "root_axis_angle" [T, 3],
    "root_translation" [T, 3]}; a file with missing keys, wrong shapes or non-finite numbers is refused."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the motion file: {err}", path) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("motions"), list) or not doc["motions"]:
        raise InputError('not a motion file: expected {"motions": [{"frames": [...]}, ...]}', path)
    motions = []
    for m, motion in enumerate(doc["motions"]):
        frames = motion.get("frames") if isinstance(motion, dict) else None
        if not frames:
            raise InputError(f"motion {m} has no frames", path)
        try:
            angles = np.array([f["bone_rotations"] for f in frames], dtype=np.float64)
            roots = [f.get("root") or {} for f in frames]
            axis = np.array([r.get("axis_angle", [0.0, 0.0, 0.0]) for r in roots], dtype=np.float64)
            translation = np.array([r.get("translation", [0.0, 0.0, 0.0]) for r in roots], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"motion {m}: frames need 'bone_rotations' [20][3] (and optionally 'root'): {err!r}", path) from None
        if angles.ndim != 3 or angles.shape[1:] != (20, 3) or axis.shape != (len(frames), 3) or translation.shape != (len(frames), 3):
            raise InputError(f"motion {m}: bone_rotations must be [T][20][3] and root axis_angle / translation [3], got {angles.shape}", path)
        for name, values in (("bone_rotations", angles), ("root axis_angle", axis), ("root translation", translation)):
            bad = np.argwhere(~np.isfinite(values))
            if len(bad):
                raise InputError(f"motion {m} frame {int(bad[0][0])}: {name} holds NaN or infinite values", path)
        motions.append({"name": motion.get("name", f"motion_{m:03d}"), "angles": torch.tensor(angles, dtype=torch.float32),
                        "root_axis_angle": torch.tensor(axis, dtype=torch.float32), "root_translation": torch.tensor(translation, dtype=torch.float32)})
    return motions


def _ground_quad(vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A square ground plane under every frame of `vertices` [T, V, 3] facing up: (corners [4, 3], faces [2, 3])."""
    low = float(vertices[..., 1].min()) - 0.005
    centre = vertices.mean((0, 1))
    half = 3.0
    corners = torch.tensor([[-half, 0.0, -half], [half, 0.0, -half], [half, 0.0, half], [-half, 0.0, half]]) + torch.stack([centre[0], torch.tensor(low), centre[2]])
    return corners, torch.tensor([[0, 2, 1], [0, 3, 2]])


def render_motion_frames(subject: Subject, vertices: torch.Tensor, resolution: int = 256, spp: int = 16, seed: int = 0) -> list[np.ndarray]:
    """sRGB uint8 frames [H, W, 3] of posed vertices [T, V, 3] (SPEC frame) shaded by Mitsuba over a ground plane."""
    from ponymitsuba.io.images import linear_to_srgb8
    from ponymitsuba.render import Lights, RenderSettings, render

    corners, quad = _ground_quad(vertices)
    faces = torch.cat([subject.faces, quad + vertices.shape[1]])
    albedo = torch.cat([subject.albedo, torch.full((4, 3), 0.5)])
    settings = RenderSettings(width=resolution, height=resolution, mode="shading", spp=spp, seed=seed, deterministic=True)
    frames = []
    for start in range(0, vertices.shape[0], 10):
        chunk = vertices[start:start + 10]
        scene = torch.cat([chunk, corners.expand(chunk.shape[0], 4, 3)], 1)
        lights = Lights(subject.light_direction, torch.tensor(subject.ambient), torch.tensor(subject.diffuse))
        cameras = subject.world_to_camera.expand(chunk.shape[0], 4, 4)
        with torch.no_grad():
            images = render(scene.float(), faces, cameras, lights, albedo, settings).numpy()
        background = np.array([0.82, 0.86, 0.9])
        for image in images:
            frames.append(linear_to_srgb8(image[..., :3] + (1.0 - image[..., 3:4]) * background))
    return frames


def write_motions(out_dir: str | os.PathLike, subject: Subject, motions: list[dict], header: dict, *, pose_input=None,
                  resolution: int = 256, spp: int = 16, fps: float = 10.0, show_progress: bool = True) -> Path:
    """Write DIR/motions.json, DIR/meshes/<motion>/<frame:07d>.ply and DIR/<motion>.mp4 (see the module docstring).

    motions: [{"name", "angles" [T, B, 3], ...extra keys copied into the record}]; pose_input: a function angles ->
    [T, V_in, 3] vertices in the user's vertex order (a `--mesh` subject), else the subject's own mesh is written."""
    from tqdm import tqdm

    from ponymitsuba.io.video import write_mp4
    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    faces_out = None
    for motion in tqdm(motions, desc="generate", unit="motion", disable=not show_progress, dynamic_ncols=True):
        name, angles = motion["name"], motion["angles"]
        with torch.no_grad():
            vertices = subject.vertices(angles)
            joints = subject.joints(angles)
            written = pose_input(angles) if pose_input is not None else vertices
        if faces_out is None:
            faces_out = motion.get("faces") if motion.get("faces") is not None else subject.faces.numpy()
        mesh_dir, video = out / "meshes" / name, out / f"{name}.mp4"
        done = video.is_file() and all((mesh_dir / f"{t:07d}.ply").is_file() for t in range(angles.shape[0]))
        if not done:
            for t in range(angles.shape[0]):
                save_mesh(mesh_dir / f"{t:07d}.ply", TriMesh(written[t].double().numpy(), faces_out))
            write_mp4(video, render_motion_frames(subject, vertices, resolution, spp), fps=fps)
        frames = [{"bone_rotations": angles[t].tolist(),
                   "root": {"axis_angle": subject.root_rotation.tolist(), "translation": subject.root_translation.tolist()},
                   "joints": joints[t].tolist()} for t in range(angles.shape[0])]
        record = {"name": name, "frames": frames, "video": video.name, "meshes": f"meshes/{name}"}
        record.update({k: v for k, v in motion.items() if k not in ("name", "angles", "faces")})
        records.append(record)
    doc = {"schema": SCHEMA, **header, "subject": {"kind": subject.kind, "source": subject.source},
           "bone_names": list(subject.skeleton.names), "convention": "bone_rotations: Euler XYZ radians in each bone's local frame "
           "(poses.json and gait motion files); root: axis-angle and translation of the SPEC frame; joints: 3D, root applied",
           "motions": records}
    path = out / "motions.json"
    write_text_atomic(path, json.dumps(doc))
    return path


def generate(run: str | os.PathLike, out_dir: str | os.PathLike, *, image=None, mask=None, clip=None, frame=None, mesh=None,
             motions: int = 4, frames: int | None = None, scale: float | None = None, seed: int = 0, resolution: int = 256,
             spp: int = 16, show_progress: bool = True) -> Path:
    """`ponymitsuba generate`: N motions of T frames on the chosen animal, written to `out_dir`; returns motions.json."""
    if sum(x is not None for x in (image, clip, mesh)) > 1:
        raise InputError("give at most one of --image, --clip and --mesh")
    if motions < 1:
        raise InputError(f"--motions must be >= 1, got {motions}")
    loaded = load_motion_run(run)
    model, frozen = loaded.model, loaded.task.frozen
    k = model.config.frames
    frames = k if frames is None else int(frames)
    if frames < 1:
        raise InputError(f"--frames must be >= 1, got {frames}")
    pose_input = None
    if mesh is not None:
        subject, instance = subject_from_mesh(mesh, resolution)

        def pose_input(angles):  # the user's vertices, their order, the same root pose
            return instance.pose_input(angles, subject.root_rotation.expand(angles.shape[0], 3), subject.root_translation.expand(angles.shape[0], 3))
    elif clip is not None:
        subject = subject_from_clip(frozen, clip, frame)
    elif image is not None:
        subject = subject_from_image(frozen, image, mask)
    else:
        subject = subject_from_instance(frozen, resolution)
    generator = torch.Generator().manual_seed(int(seed))
    made = []
    for m in range(motions):
        motion = chain(model, frames, generator, scale)
        made.append({"name": f"motion_{m:03d}", "angles": motion["angles"], "segments": motion["segments"], "seams": motion["seams"]})
    header = {"run": str(loaded.run_dir), "checkpoint_step": loaded.step, "frames_per_sequence": k, "frames": frames,
              "scale": model.config.sample_scale if scale is None else float(scale), "seed": int(seed)}
    faces = None
    if mesh is not None:
        faces = instance.input_mesh.faces
        for m in made:
            m["faces"] = faces
    return write_motions(out_dir, subject, made, header, pose_input=pose_input, resolution=resolution, spp=spp, show_progress=show_progress)

