"""`ponymitsuba export`: a generated or fitted motion, on its animal or on a user's mesh, as a rigged .glb.

    ponymitsuba export SOURCE --out FILE.glb                      SOURCE: a generate folder / motions.json, a fit folder / poses.json
    ponymitsuba export --mesh MESH --motion MOTION --out FILE.glb  MESH in its own vertex order; MOTION: motions.json, poses.json
                                                                   or a gait motion file

The animal is rebuilt the way the command that made the motion posed it, by
the same functions (so the .glb's skinning reproduces its posed meshes, up to
the 4-influence truncation, docs/export.md):

* motions.json, subject "mesh": `prepare_instance(MESH, skinning="public")`
  and the user's vertices in their order (generate's `subject_from_mesh` /
  `Instance.pose_input`); subject "instance": the stage-1 instance
  (`model.instance`, `model.skinning` of the stage-1 run behind the stage-2
  run); "clip" / "image": stage 1's reconstruction, re-run from the run
  (`subject_from_clip` / `subject_from_image`);
* poses.json: the fit's instance (`train.fit.prepare_fit_instance`) with its refined rig
  (the written rest joints, skinning temperature and proportions);
* `--mesh MESH --motion F`: MESH rigged by the heuristic (as `generate
  --mesh`), unless F is a fit of that very mesh (then as poses.json above).

Every motion of the file becomes one animation (root pose per frame included).
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.gltf import MotionClip, SkinnedMesh, write_glb

__all__ = ["export_glb", "export_motions", "read_motion_source", "user_mesh"]

_INSTANCE_ALBEDO = (0.55, 0.38, 0.24)  # generate's subject_from_instance
_MESH_ALBEDO = (0.6, 0.6, 0.6)  # generate's subject_from_mesh


# --------------------------------------------------------------------------- motion files


def _motion_file(path: str | os.PathLike) -> Path:
    """The motion JSON named by `path`: the file, or a folder's motions.json / poses.json."""
    p = Path(path)
    if p.is_dir():
        for name in ("motions.json", "poses.json"):
            if (p / name).is_file():
                return p / name
        raise InputError("no motions.json (ponymitsuba generate) or poses.json (ponymitsuba fit) in this folder", p)
    if not p.exists():
        raise InputError("no such file or folder", p)
    return p


def read_motion_source(path: str | os.PathLike, fps: float | None = None) -> tuple[str, Path, dict, list[MotionClip]]:
    """(kind "motions" | "fit" | "gait", the file, its JSON document, its motions) of a motion file or folder.

    Refuses (InputError naming the file) a missing or unreadable file, an unknown format, wrong shapes, NaN."""
    from ponymitsuba.data.gaits import MOTION_FORMAT, load_motion
    from ponymitsuba.train.generate import read_motions

    p = _motion_file(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the motion file: {err}", p) from None
    if not isinstance(doc, dict):
        raise InputError("not a motion file (expected a JSON object)", p)
    if isinstance(doc.get("motions"), list):
        rate = 10.0 if fps is None else fps  # generate writes its MP4s at 10 fps
        clips = [MotionClip(m["name"], m["angles"].double().numpy(), m["root_axis_angle"].double().numpy(),
                            m["root_translation"].double().numpy(), rate, str(p)) for m in read_motions(p)]
        return "motions", p, doc, clips
    if doc.get("format") == MOTION_FORMAT:
        motion = load_motion(p)
        clip = MotionClip(motion.gait, motion.rotations.double().numpy(), motion.root_rotation.double().numpy(),
                          motion.root_translation.double().numpy(), motion.fps if fps is None else fps, str(p))
        return "gait", p, doc, [clip]
    if isinstance(doc.get("frames"), list) and doc["frames"] and isinstance(doc["frames"][0], dict) and "bone_rotations_euler_xyz" in doc["frames"][0]:
        frames = doc["frames"]
        try:
            angles = np.array([f["bone_rotations_euler_xyz"] for f in frames], dtype=np.float64)
            axis = np.array([f["root_pose"]["axis_angle"] for f in frames], dtype=np.float64)
            translation = np.array([f["root_pose"]["translation"] for f in frames], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"fit frames need 'bone_rotations_euler_xyz' [20][3] and 'root_pose': {err!r}", p) from None
        if angles.ndim != 3 or angles.shape[1:] != (20, 3) or axis.shape != (len(frames), 3) or translation.shape != (len(frames), 3):
            raise InputError(f"bone_rotations_euler_xyz must be [T][20][3] and root_pose axis_angle / translation [3], got {angles.shape}", p)
        for name, values in (("bone_rotations_euler_xyz", angles), ("root_pose axis_angle", axis), ("root_pose translation", translation)):
            bad = np.argwhere(~np.isfinite(values))
            if len(bad):
                raise InputError(f"frame {int(bad[0][0])}: {name} holds NaN or infinite values", p)
        rate = float((doc.get("config") or {}).get("video_fps", 10.0)) if fps is None else fps
        return "fit", p, doc, [MotionClip(p.parent.name or "fit", angles, axis, translation, rate, str(p))]
    raise InputError("unknown motion format: expected generate's motions.json, fit's poses.json or a gait motion file", p)


# --------------------------------------------------------------------------- animals


def _ply_vertex_count(path: Path) -> int | None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(2048)
    except OSError:
        return None
    for line in head.split(b"\n"):
        if line.startswith(b"element vertex "):
            return int(line.split()[2])
        if line.startswith(b"end_header"):
            break
    return None


def _check_against_written(mesh: SkinnedMesh, ply: Path | None, motion_file: Path) -> None:
    """A vertex-count mismatch between the rebuilt mesh and the posed meshes its motion file wrote is an error."""
    if ply is None or not ply.is_file():
        return
    count = _ply_vertex_count(ply)
    if count is not None and count != len(mesh.vertices):
        raise InputError(f"vertex-count mismatch: {len(mesh.vertices)} vertices, but the posed meshes of {motion_file} "
                         f"({ply}) have {count}; the mesh changed since the motion was made, or it is another mesh", mesh.name)


def _file_colors(path: str, count: int) -> np.ndarray | None:
    """Linear RGB [count, 3] from the mesh file's vertex colours or texture (trimesh), if it has them for each vertex."""
    from ponymitsuba.instance import builtin_seed

    if builtin_seed(path) is not None or not Path(path).is_file():
        return None
    try:
        import trimesh

        loaded = trimesh.load(path, process=False, force="mesh")
        visual = loaded.visual
        if visual.kind == "texture":
            visual = visual.to_color()
        if visual.kind != "vertex":
            return None
        rgb = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
    except Exception:  # no colours to take: the albedo stays grey
        return None
    if len(rgb) != count:
        return None
    return np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)  # sRGB -> linear


def user_mesh(instance, weights: torch.Tensor | None = None, joints=None, scale=None, albedo=_MESH_ALBEDO, name: str | None = None) -> SkinnedMesh:
    """The user's mesh of an Instance, in its own vertex order and the SPEC frame, as `Instance.pose_input` poses it.

    weights: [V, B] on the cleaned mesh (default the instance's); joints [J, 3] rest joints and scale [3] (a fit's
    refined rig and proportions; default the heuristic's, 1)."""
    rest = instance.similarity.apply(instance.input_mesh.vertices)
    if scale is not None:
        rest = rest * np.asarray(scale, dtype=np.float64)
    w = instance.input_weights() if weights is None else instance.clean.transfer_to_input(weights)
    name = name or instance.input_mesh.name
    colors = _file_colors(name, len(rest))
    if colors is None:
        colors = np.tile(np.asarray(albedo, dtype=np.float64), (len(rest), 1))
    return SkinnedMesh(rest, instance.input_mesh.faces, instance.skeleton, w.double().numpy(),
                       None if joints is None else np.asarray(joints, dtype=np.float64), colors, None, name)


def _fit_mesh(doc: dict, poses: Path) -> tuple[SkinnedMesh, np.ndarray | None]:
    """(the fitted animal of a poses.json, its tail bend's rotations [T, 1, 3, 3] or None): the fit's instance with its
    refined joints, temperature and proportions, a hanging tail's strand bound to the tail bone alone and, where
    the fit bent it (`tail_bend_deg` per frame), the bend as an extra joint of the tail bone."""
    from ponymitsuba.rig.skinning import skinning_weights
    from ponymitsuba.rig.tail import hanging_tail_strand, strand_weights
    from ponymitsuba.train.fit import FitConfig, prepare_fit_instance

    mesh = doc.get("mesh")
    clip = doc.get("clip") or {}
    if not isinstance(mesh, str):
        raise InputError("the fit names no mesh ('mesh')", poses)
    cfg = FitConfig.from_record(doc.get("config") or {})
    instance, _ = prepare_fit_instance(mesh, cfg)
    try:
        scale = np.asarray(clip.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64).reshape(3)
        joints = np.asarray(clip.get("rest_joints", instance.skeleton.joints.tolist()), dtype=np.float64).reshape(instance.skeleton.num_joints, 3)
        temperature = float(clip.get("skinning_temperature", 0.05))
    except (TypeError, ValueError) as err:
        raise InputError(f"the fit's clip.scale / rest_joints / skinning_temperature are malformed: {err}", poses) from None
    if not (np.isfinite(scale).all() and np.isfinite(joints).all() and np.isfinite(temperature) and temperature > 0):
        raise InputError("the fit's rig (clip.scale, rest_joints, skinning_temperature) holds NaN, infinite or non-positive values", poses)
    weights = skinning_weights(instance.rest_vertices, torch.as_tensor(joints / scale, dtype=torch.float32), instance.skeleton,
                               temperature, "public")
    strand = hanging_tail_strand(instance) if cfg.tail_strand else None
    if strand is not None:
        weights = strand_weights(weights, strand.mask(len(weights)))
    albedo = clip.get("albedo", _MESH_ALBEDO)
    animal = user_mesh(instance, weights, joints, scale, albedo, name=mesh)
    bends = [f.get("tail_bend_deg") for f in doc["frames"]]
    if strand is None or cfg.tail_bend_deg <= 0 or all(b is None for b in bends):
        return animal, None
    return _with_tail_bend(animal, instance, strand, scale, bends, poses)


def _fit_animal(doc: dict, poses: Path, clips: list[MotionClip]) -> tuple[SkinnedMesh, Path | None, list[MotionClip]]:
    """(the fitted animal, the first of the fit's posed meshes (the vertex-count check), `clips` with its tail bend)."""
    animal, bend = _fit_mesh(doc, poses)
    written = next(iter(sorted((poses.parent / "meshes").glob("*.ply"))), None)
    return animal, written, [replace(c, extra_rotations=bend) for c in clips]


def _with_tail_bend(animal: SkinnedMesh, instance, strand, scale: np.ndarray, bends: list, poses: Path) -> tuple[SkinnedMesh, np.ndarray]:
    """`animal` (the fit's input mesh, strand bound) with the fit's tail bend (`rig.tail.StrandBend`) as an extra joint
    under the tail bone, and its rotation per frame from the fit's (flexion, side) degrees `bends` [T][2].

    The fit bends the rest mesh before its proportions `scale` stretch it: the joint turns in the unstretched
    rest space (`ExtraJoint.stretch`), so the .glb bends the tail as the fit's meshes do."""
    from scipy.spatial.transform import Rotation

    from ponymitsuba.io.gltf import ExtraJoint
    from ponymitsuba.rig.skeleton import TAIL_TIP
    from ponymitsuba.rig.tail import strand_bend

    try:
        degrees = np.array(bends, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(f"the fit's tail_bend_deg must be [flexion, side] in every frame: {err}", poses) from None
    if degrees.shape != (len(bends), 2) or not np.isfinite(degrees).all():
        raise InputError(f"the fit's tail_bend_deg must be finite [flexion, side] in every frame, got shape {degrees.shape}", poses)
    bend = strand_bend(instance.rest_vertices.detach().numpy(), strand)
    turns = Rotation.from_rotvec(np.radians(degrees) @ bend.axes.double().numpy()).as_matrix()  # [T, 3, 3]
    w_bend = np.clip(instance.clean.transfer_to_input(bend.weight[:, None].double())[:, 0].numpy(), 0.0, 1.0)  # (rounding past 1)
    weights = np.concatenate([animal.weights * (1.0 - w_bend)[:, None], w_bend[:, None]], 1)
    joint = ExtraJoint("tail_bend", TAIL_TIP, bend.pivot.double().numpy() * scale, scale)
    return replace(animal, weights=weights, extra_joints=(joint,)), turns[:, None]


def _stage1_instance_spec(run: str | None) -> tuple[str | None, str]:
    """(the stage-1 instance source, its skinning mode) of the stage-1 run behind stage-2 run `run` (configs only)."""
    from ponymitsuba.config import load_config

    try:
        stage2 = load_config(run)
        init = Path(stage2.init)
        stage1 = load_config(init if init.is_dir() else init.parent.parent)
        return str(stage1.model.instance), str(stage1.model.skinning)
    except Exception:  # the run is gone or unreadable: the motion file's own record, the model's default skinning
        return None, "public"


def _motions_mesh(doc: dict, path: Path) -> SkinnedMesh:
    """The animal a motions.json was generated on, rebuilt as `generate` built it."""
    from ponymitsuba.instance import prepare_instance

    subject = doc.get("subject") or {}
    kind, source = subject.get("kind"), subject.get("source")
    if kind == "mesh":
        return user_mesh(prepare_instance(source, skinning="public"), name=source)
    if kind == "instance":
        recorded, skinning = _stage1_instance_spec(doc.get("run"))
        source = recorded or source
        instance = prepare_instance(source, skinning=skinning)
        return SkinnedMesh(instance.mesh.vertices, instance.mesh.faces, instance.skeleton, instance.weights.double().numpy(),
                           None, np.tile(_INSTANCE_ALBEDO, (instance.mesh.num_vertices, 1)), None, str(source))
    if kind in ("clip", "image"):
        from ponymitsuba.train.generate import load_motion_run, subject_from_clip, subject_from_image

        frozen = load_motion_run(doc.get("run")).task.frozen
        if kind == "clip":
            folder, _, frame = str(source).rpartition("#")
            s = subject_from_clip(frozen, folder, int(frame))
        else:
            s = subject_from_image(frozen, source)
        return SkinnedMesh(s.rest_vertices.double().numpy(), s.faces.numpy(), s.skeleton, s.weights.double().numpy(),
                           s.rest_joints.double().numpy(), s.albedo.double().numpy(), None, str(source))
    raise InputError(f"unknown subject kind {kind!r} (expected instance, clip, image or mesh)", path)


# --------------------------------------------------------------------------- the command


def export_glb(source: str | os.PathLike | None = None, out: str | os.PathLike | None = None, *, mesh: str | None = None,
               motion: str | os.PathLike | None = None, fps: float | None = None, influences: int = 4) -> dict:
    """`ponymitsuba export`: write the .glb `out`; -> {"path", "mesh", "vertices", "motions": [names], "frames": [counts]}.

    Either `source` (a generate or fit output, folder or JSON) or `mesh` with `motion`."""
    from ponymitsuba.instance import builtin_seed, prepare_instance

    if out is None:
        raise InputError("--out FILE.glb is required")
    if Path(out).suffix.lower() != ".glb":
        raise InputError("the output must be a .glb file", out)
    if fps is not None and not fps > 0:
        raise InputError(f"--fps must be positive, got {fps}")
    if source is not None and (mesh is not None or motion is not None):
        raise InputError("give either SOURCE or --mesh with --motion, not both")
    if source is None and (mesh is None or motion is None):
        raise InputError("give SOURCE (a generate or fit output) or both --mesh MESH and --motion MOTION")
    if mesh is not None and builtin_seed(mesh) is None and not Path(mesh).is_file():
        raise InputError("no such mesh file", mesh)
    kind, path, doc, clips = read_motion_source(source if source is not None else motion, fps)
    written = None
    if mesh is not None:
        same = kind == "fit" and isinstance(doc.get("mesh"), str) and (
            doc["mesh"] == mesh or (builtin_seed(mesh) is None and Path(doc["mesh"]).resolve() == Path(mesh).resolve()))
        if same:
            animal, written, clips = _fit_animal(doc, path, clips)
        else:
            animal = user_mesh(prepare_instance(mesh, skinning="public"), name=mesh)
    elif kind == "gait":
        raise InputError("a gait motion file has no animal of its own: pass --mesh MESH (or builtin) with --motion", path)
    elif kind == "fit":
        animal, written, clips = _fit_animal(doc, path, clips)
    else:
        animal = _motions_mesh(doc, path)
        first = (doc["motions"][0] or {}).get("meshes") if isinstance(doc["motions"][0], dict) else None
        written = path.parent / first / "0000000.ply" if isinstance(first, str) else None
    _check_against_written(animal, written, path)
    target = write_glb(out, animal, clips, influences)
    return {"path": str(target), "mesh": animal.name, "vertices": int(len(animal.vertices)),
            "motions": [c.name for c in clips], "frames": [int(len(c.angles)) for c in clips]}


def export_motions(source: str | os.PathLike, out: str | os.PathLike, *, fps: float | None = None, influences: int = 4) -> Path:
    """A generate or fit output (folder or JSON) on its own animal as the .glb `out`; returns its path."""
    return Path(export_glb(source, out, fps=fps, influences=influences)["path"])
