"""Rigged, animated glTF 2.0 binary (.glb) export of an articulated animal (docs/export.md).

What the file holds (all in the SPEC frame, which is glTF's too: y up, the
head towards +z, metres = mesh units):

* one mesh: POSITION (the rest mesh), NORMAL, COLOR_0 (linear RGB, the albedo)
  and, per vertex, ``influences`` joint influences (JOINTS_0 / WEIGHTS_0, and
  JOINTS_1 / WEIGHTS_1 ... for more than 4): the largest skinning weights,
  renormalised to sum to 1 (:func:`limit_influences`);
* one skin: joint 0 the root node, joints 1..B the bones in the skeleton's
  bone order, each bone's node a child of its parent bone's node (root-attached
  bones hang from the root node); inverse bind matrices from the rest frames;
* one animation per motion: per bone a rotation channel (unit quaternions,
  x y z w), and the root node's translation and rotation (the motion's root
  pose), keyed at t / fps, LINEAR (slerp).

The joint nodes (``rest_frames``: A_b, origin at the bone's first joint,
local z along the bone) are posed so that glTF skinning reproduces
``ponymitsuba.rig.skinning.pose`` exactly for weights that fit in the
influences:

    root node:  world = Root(t) F_r,   F_r = translate(p_r), p_r the joint the
                root-attached bones turn about; TRS = (R_root p_r + t_root, R_root)
    bone node:  local = F_p^-1 A_b R(xi_b(t)),  F_p the parent's rest frame (A_p or F_r)
    inverse bind matrices: F_r^-1 and A_b^-1

so that world_b(t) IBM_b = Root(t) S_b(t), the project's skinning transform
with the root pose applied (by induction over the bone tree).

A mesh may carry joints beyond the skeleton's bones (``ExtraJoint``: a fitted
tail strand's bend, ``rig.tail.StrandBend``), each under a bone p, turning
about a rest point c by a per-frame rotation R_e(t)
(``MotionClip.extra_rotations``) made in a rest space stretched by D (a
diagonal: the fit's proportions, which it applies after the bend): T_e =
translate(c) D R_e D^-1 translate(-c). Its skinning weights are the mesh's
columns after the bones'. Two nodes carry it, a still frame node under the
bone's and the joint under that:

    frame node: local = F_p^-1 translate(c) D;  joint node: local = R_e(t);  inverse bind: D^-1 translate(-c)

so that world_e(t) IBM_e = Root(t) S_p(t) T_e(t) exactly, stretch and all.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ponymitsuba.errors import InputError

__all__ = ["ExtraJoint", "MotionClip", "SkinnedMesh", "glb_bytes", "limit_influences", "matrix_to_quaternion", "write_glb"]

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass
class ExtraJoint:
    """A joint beyond the skeleton's bones: under bone `parent`, it turns about `pivot` [3] (its rest position,
    SPEC frame) by a rotation per frame (`MotionClip.extra_rotations`) made in the rest space stretched by
    `stretch` [3] per axis (None: unstretched), e.g. a fitted tail strand's bend under the fit's proportions."""

    name: str
    parent: int
    pivot: np.ndarray
    stretch: np.ndarray | None = None

    def stretch_per_axis(self) -> np.ndarray:
        """The stretch [3] as float64, ones where none is given."""
        return np.ones(3) if self.stretch is None else np.asarray(self.stretch, dtype=np.float64)


@dataclass
class SkinnedMesh:
    """A rest mesh with its rig.

    vertices [V, 3] rest positions (SPEC frame); faces [F, 3] (counter-clockwise from outside); skeleton (bone
    tree); weights [V, B + E] skinning weights (rows sum to 1; a column per bone, then per extra joint); joints
    [J, 3] rest joints (None: the skeleton's); colors [V, 3] linear RGB in [0, 1] (None: grey); normals [V, 3]
    (None: computed); name for messages (the file); extra_joints the E `ExtraJoint`s (none by default).
    """

    vertices: np.ndarray
    faces: np.ndarray
    skeleton: object
    weights: np.ndarray
    joints: np.ndarray | None = None
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    name: str = "<mesh>"
    extra_joints: tuple[ExtraJoint, ...] = ()


@dataclass
class MotionClip:
    """One motion: angles [T, B, 3] (Euler XYZ radians, each bone's local frame), root_axis_angle [T, 3] and
    root_translation [T, 3] (SPEC frame, applied after the articulation), fps (frames per second of its keys),
    extra_rotations [T, E, 3, 3] (rest-space rotations of the mesh's extra joints about their pivots; None: at rest)."""

    name: str
    angles: np.ndarray
    root_axis_angle: np.ndarray | None = None
    root_translation: np.ndarray | None = None
    fps: float = 10.0
    source: str = field(default="<motion>")
    extra_rotations: np.ndarray | None = None


# --------------------------------------------------------------------------- maths (numpy, float64)


def limit_influences(weights, influences: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(indices [V, k], weights [V, k]) of each vertex's k largest weights, renormalised to sum to 1 (float64).

    Slots beyond a vertex's non-zero weights get weight 0 (and the index of its largest weight's bone)."""
    w = np.asarray(weights, dtype=np.float64)
    k = min(int(influences), w.shape[1])
    order = np.argsort(-w, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(w, order, axis=1)
    top = np.where(top > 0.0, top, 0.0)
    total = top.sum(1, keepdims=True)
    top = top / np.where(total > 0.0, total, 1.0)
    order = np.where(top > 0.0, order, order[:, :1])
    if k < influences:  # fewer bones than slots
        pad = influences - k
        order = np.concatenate([order, np.repeat(order[:, :1], pad, 1)], 1)
        top = np.concatenate([top, np.zeros((len(top), pad))], 1)
    return order, top


def _euler_xyz(angles: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3), R = Rx(a) Ry(b) Rz(c) (ponymitsuba.rig.rotations)."""
    a, b, c = np.moveaxis(angles, -1, 0)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    out = np.empty(angles.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = cb * cc, -cb * sc, sb
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = sa * sb * cc + ca * sc, -sa * sb * sc + ca * cc, -sa * cb
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = -ca * sb * cc + sa * sc, ca * sb * sc + sa * cc, ca * cb
    return out


def _axis_angle(v: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) (Rodrigues)."""
    theta = np.linalg.norm(v, axis=-1)
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = v / safe[..., None]
    x, y, z = np.moveaxis(k, -1, 0)
    zero = np.zeros_like(x)
    kx = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(v.shape[:-1] + (3, 3))
    s, c = np.sin(theta)[..., None, None], (1.0 - np.cos(theta))[..., None, None]
    return np.eye(3) + s * kx + c * (kx @ kx)


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, glTF order (x, y, z, w), w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    t = np.stack([1.0 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], 1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                  1.0 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1.0 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = np.argmax(t, -1)
    q = np.empty(m.shape[:-2] + (4,))
    for case in range(4):
        sel = best == case
        if not sel.any():
            continue
        r = m[sel]
        s = np.sqrt(np.maximum(t[sel, case], 1e-300)) * 2.0  # 4 |component|
        if case == 0:
            val = [(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s, 0.25 * s]
        elif case == 1:
            val = [0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 2, 1] - r[:, 1, 2]) / s]
        elif case == 2:
            val = [(r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s, (r[:, 1, 2] + r[:, 2, 1]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s]
        else:
            val = [(r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s, (r[:, 1, 0] - r[:, 0, 1]) / s]
        q[sel] = np.stack(val, -1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def _continuous(q: np.ndarray) -> np.ndarray:
    """Quaternions [T, ..., 4] with each key's sign flipped to the hemisphere of the previous (short slerps)."""
    q = q.copy()
    for t in range(1, len(q)):
        flip = (q[t] * q[t - 1]).sum(-1) < 0.0
        q[t][flip] *= -1.0
    return q


def _rest_frames(skeleton, joints: np.ndarray) -> np.ndarray:
    """[B, 4, 4] rest frames A_b (ponymitsuba.rig.skeleton.rest_frames, computed by the project's own code)."""
    import torch

    from ponymitsuba.rig.skeleton import rest_frames

    j = torch.as_tensor(joints, dtype=torch.float64)
    heads, tails = skeleton.segments(j)
    return rest_frames(heads, tails).numpy()


def _root_pivot(skeleton, joints: np.ndarray) -> np.ndarray:
    """The point the root-attached bones turn about (their common first joint; else the origin)."""
    firsts = {int(skeleton.bones[b, 0]) for b in range(skeleton.num_bones) if skeleton.parents[b] < 0}
    return joints[firsts.pop()].copy() if len(firsts) == 1 else np.zeros(3)


def rig_nodes(skeleton, joints: np.ndarray) -> dict:
    """The skin's rest layout: {"pivot" [3], "frames" [B, 4, 4] (A_b), "parent_frames" [B, 4, 4] (F_p of each bone),
    "local_rest" [B, 4, 4] (F_p^-1 A_b), "inverse_bind" [1 + B, 4, 4]}."""
    frames = _rest_frames(skeleton, joints)
    pivot = _root_pivot(skeleton, joints)
    root_frame = np.eye(4)
    root_frame[:3, 3] = pivot
    parents = np.stack([root_frame if p < 0 else frames[p] for p in skeleton.parents])
    local_rest = np.linalg.inv(parents) @ frames
    inverse_bind = np.concatenate([np.linalg.inv(root_frame)[None], np.linalg.inv(frames)])
    return {"pivot": pivot, "frames": frames, "parent_frames": parents, "local_rest": local_rest, "inverse_bind": inverse_bind}


# --------------------------------------------------------------------------- checks


def _check_mesh(mesh: SkinnedMesh) -> tuple[np.ndarray, ...]:
    name = mesh.name
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"vertices must be [V, 3], got shape {v.shape}", name)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"faces must be [F, 3], got shape {f.shape}", name)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"face indices must lie in 0..{len(v) - 1}, got {f.min()}..{f.max()}", name)
    if not np.isfinite(v).all():
        raise InputError("vertices hold NaN or infinite values", name)
    nb = mesh.skeleton.num_bones
    for e, extra in enumerate(mesh.extra_joints):
        pivot = np.asarray(extra.pivot, dtype=np.float64)
        stretch = extra.stretch_per_axis()
        if not 0 <= int(extra.parent) < nb or pivot.shape != (3,) or not np.isfinite(pivot).all():
            raise InputError(f"extra joint {e} ({extra.name}): its parent must be a bone 0..{nb - 1} and its pivot a finite [3], "
                             f"got parent {extra.parent} and pivot shape {pivot.shape}", name)
        if stretch.shape != (3,) or not (np.isfinite(stretch).all() and (stretch > 0).all()):
            raise InputError(f"extra joint {e} ({extra.name}): its stretch must be a positive finite [3], got {stretch.tolist()}", name)
    columns = nb + len(mesh.extra_joints)
    w = np.asarray(mesh.weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != columns:
        raise InputError(f"skinning weights must be [V, {columns}] (one column per bone, then per extra joint), got shape {w.shape}", name)
    if len(w) != len(v):
        raise InputError(f"vertex-count mismatch: {len(w)} rows of skinning weights for {len(v)} vertices", name)
    if not np.isfinite(w).all() or (w < 0).any() or (w.sum(1) <= 0).any():
        raise InputError("skinning weights must be finite, non-negative and not all zero for a vertex", name)
    joints = np.asarray(mesh.skeleton.joints if mesh.joints is None else mesh.joints, dtype=np.float64)
    if joints.shape != (mesh.skeleton.num_joints, 3) or not np.isfinite(joints).all():
        raise InputError(f"rest joints must be finite [{mesh.skeleton.num_joints}, 3], got shape {joints.shape}", name)
    extras = []
    for key in ("colors", "normals"):
        a = getattr(mesh, key)
        if a is not None:
            a = np.asarray(a, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 3:
                raise InputError(f"{key} must be [V, 3], got shape {a.shape}", name)
            if len(a) != len(v):
                raise InputError(f"vertex-count mismatch: {len(a)} {key} for {len(v)} vertices", name)
            if not np.isfinite(a).all():
                raise InputError(f"{key} hold NaN or infinite values", name)
        extras.append(a)
    return v, f, w, joints, extras[0], extras[1]


def _check_motion(motion: MotionClip, bones: int, extras: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(angles [T, B, 3], root rotation [T, 3], root translation [T, 3], extra rotations [T, E, 3, 3]) of a motion."""
    where = f"{motion.source} ({motion.name})" if motion.source != motion.name else motion.name
    a = np.asarray(motion.angles, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (bones, 3) or len(a) == 0:
        raise InputError(f"bone rotations must be [T, {bones}, 3] with T >= 1, got shape {a.shape}", where)
    t = len(a)
    r = np.zeros((t, 3)) if motion.root_axis_angle is None else np.asarray(motion.root_axis_angle, dtype=np.float64)
    p = np.zeros((t, 3)) if motion.root_translation is None else np.asarray(motion.root_translation, dtype=np.float64)
    for key, values in (("bone rotations", a), ("root rotation", r), ("root translation", p)):
        if key != "bone rotations" and values.shape != (t, 3):
            raise InputError(f"{key} must be [{t}, 3] (one per frame), got shape {values.shape}", where)
        bad = np.argwhere(~np.isfinite(values))
        if len(bad):
            raise InputError(f"frame {int(bad[0][0])}: {key} hold NaN or infinite values", where)
    if not (isinstance(motion.fps, (int, float)) and math.isfinite(motion.fps) and motion.fps > 0):
        raise InputError(f"fps must be a positive number, got {motion.fps!r}", where)
    if motion.extra_rotations is None:
        e = np.broadcast_to(np.eye(3), (t, extras, 3, 3))
    else:
        e = np.asarray(motion.extra_rotations, dtype=np.float64)
        if e.shape != (t, extras, 3, 3):
            raise InputError(f"extra joint rotations must be [{t}, {extras}, 3, 3] (the mesh has {extras} extra joints), got shape {e.shape}", where)
        if not np.isfinite(e).all() or np.abs(e @ np.swapaxes(e, -1, -2) - np.eye(3)).max() > 1e-5 or (np.linalg.det(e) <= 0).any():
            raise InputError("extra joint rotations must be finite rotation matrices", where)
    return a, r, p, e


# --------------------------------------------------------------------------- the file


class _Buffer:
    def __init__(self):
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None, bounds: bool = False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        pad = (-self.size) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        self.chunks.append(data)
        self.size += len(data)
        count = int(array.shape[0])
        accessor = {"bufferView": len(self.views) - 1, "componentType": component, "count": count, "type": kind}
        if bounds:
            flat = np.asarray(array, dtype=np.float64).reshape(count, -1)
            accessor["min"] = [float(x) for x in flat.min(0)]
            accessor["max"] = [float(x) for x in flat.max(0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        data = b"".join(self.chunks)
        return data + b"\0" * ((-len(data)) % 4)


def _translation(offset) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset
    return m


def _linear(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = m
    return out


def _column_major(m: np.ndarray) -> np.ndarray:
    """[N, 4, 4] matrices -> [N, 16] float32 in glTF's column-major order."""
    return np.ascontiguousarray(np.swapaxes(m, -1, -2).reshape(len(m), 16), dtype=np.float32)


def glb_bytes(mesh: SkinnedMesh, motions: list[MotionClip], influences: int = 4, name: str = "ponymitsuba") -> bytes:
    """The .glb file (bytes) of `mesh` animated by `motions` (see the module docstring).

    influences: joint influences per vertex, a multiple of 4 (glTF sets of 4; three.js reads the first set only).
    Raises InputError (naming the mesh or motion) on bad input."""
    if influences < 4 or influences % 4:
        raise InputError(f"influences must be a positive multiple of 4, got {influences}")
    v, f, w, joints, colors, normals = _check_mesh(mesh)
    skeleton = mesh.skeleton
    nb = skeleton.num_bones
    extra_joints = list(mesh.extra_joints)
    checked = [_check_motion(m, nb, len(extra_joints)) for m in motions]
    if normals is None:
        from ponymitsuba.mesh.types import vertex_normals

        normals = vertex_normals(v, f)
    if colors is None:
        colors = np.full((len(v), 3), 0.6)
    rig = rig_nodes(skeleton, joints)
    buf = _Buffer()
    attributes = {
        "POSITION": buf.add(v.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True),
        "NORMAL": buf.add(normals.astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER),
        "COLOR_0": buf.add(np.clip(colors, 0.0, 1.0).astype(np.float32), _FLOAT, "VEC3", _ARRAY_BUFFER),
    }
    index, weight = limit_influences(w, influences)
    joint_type, joint_dtype = (_UBYTE, np.uint8) if nb + len(extra_joints) + 1 < 256 else (_USHORT, np.uint16)
    for s in range(influences // 4):
        slot_weights = weight[:, 4 * s:4 * s + 4].astype(np.float32)
        slot_joints = np.where(slot_weights > 0.0, index[:, 4 * s:4 * s + 4] + 1, 0)  # an empty slot names joint 0 (glTF 2.0, 3.7.3.1)
        attributes[f"JOINTS_{s}"] = buf.add(slot_joints.astype(joint_dtype), joint_type, "VEC4", _ARRAY_BUFFER)
        attributes[f"WEIGHTS_{s}"] = buf.add(slot_weights, _FLOAT, "VEC4", _ARRAY_BUFFER)
    indices = buf.add(f.reshape(-1).astype(np.uint32), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER, bounds=True)
    # an extra joint's frame node: translate(pivot) D under the parent's rest frame A_p (the module docstring)
    stretches = [np.diag(x.stretch_per_axis()) for x in extra_joints]
    extra_frames = [np.linalg.inv(rig["frames"][int(x.parent)]) @ _translation(x.pivot) @ _linear(d) for x, d in zip(extra_joints, stretches)]
    extra_bind = [_linear(np.linalg.inv(d)) @ _translation(-np.asarray(x.pivot, dtype=np.float64)) for x, d in zip(extra_joints, stretches)]
    ibm = buf.add(_column_major(np.concatenate([rig["inverse_bind"], np.reshape(extra_bind, (-1, 4, 4))])), _FLOAT, "MAT4")

    # nodes: 0 the mesh, 1 the root joint, 2 + b bone b, 2 + B + 2e extra joint e's frame node, 3 + B + 2e its joint
    local = rig["local_rest"]
    nodes = [{"name": mesh_name(mesh), "mesh": 0, "skin": 0}, {"name": "root", "translation": rig["pivot"].tolist(), "children": []}]
    rest_q = matrix_to_quaternion(local[:, :3, :3])
    for b in range(nb):
        nodes.append({"name": skeleton.names[b], "translation": local[b, :3, 3].tolist(), "rotation": rest_q[b].tolist()})
    for e, (extra, frame, d) in enumerate(zip(extra_joints, extra_frames, stretches)):
        rotation = frame[:3, :3] @ np.linalg.inv(d)  # the parent's rest rotation, the stretch taken out: TRS
        nodes.append({"name": f"{extra.name}_frame", "translation": frame[:3, 3].tolist(),
                      "rotation": matrix_to_quaternion(rotation[None])[0].tolist(), "scale": np.diag(d).tolist(), "children": [3 + nb + 2 * e]})
        nodes.append({"name": extra.name})
    for b in range(nb):
        parent = 1 if skeleton.parents[b] < 0 else 2 + int(skeleton.parents[b])
        nodes[parent].setdefault("children", []).append(2 + b)
    for e, extra in enumerate(extra_joints):
        nodes[2 + int(extra.parent)].setdefault("children", []).append(2 + nb + 2 * e)
    for node in nodes:
        if node.get("children") == []:
            del node["children"]

    animations = []
    for motion, (angles, root_aa, root_t, extra_r) in zip(motions, checked):
        frames = len(angles)
        times = buf.add((np.arange(frames, dtype=np.float64) / float(motion.fps)).astype(np.float32), _FLOAT, "SCALAR", bounds=True)
        samplers, channels = [], []

        def channel(node: int, path: str, values: np.ndarray, kind: str) -> None:
            samplers.append({"input": times, "output": buf.add(values.astype(np.float32), _FLOAT, kind), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

        root_r = _axis_angle(root_aa)  # [T, 3, 3]
        channel(1, "translation", (root_r @ rig["pivot"]) + root_t, "VEC3")
        channel(1, "rotation", _continuous(matrix_to_quaternion(root_r)), "VEC4")
        bone_r = local[None, :, :3, :3] @ _euler_xyz(angles)  # [T, B, 3, 3]
        quats = _continuous(matrix_to_quaternion(bone_r))
        for b in range(nb):
            channel(2 + b, "rotation", quats[:, b], "VEC4")
        for e in range(len(extra_joints)):
            channel(3 + nb + 2 * e, "rotation", _continuous(matrix_to_quaternion(extra_r[:, e])), "VEC4")
        animations.append({"name": motion.name, "samplers": samplers, "channels": channels,
                           "extras": {"fps": float(motion.fps), "frames": frames, "source": str(motion.source)}})

    doc = {
        "asset": {"version": "2.0", "generator": "ponymitsuba"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0, 1]}],
        "nodes": nodes,
        "meshes": [{"name": mesh_name(mesh), "primitives": [{"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}],
        "materials": [{"name": "albedo", "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
                                                                  "roughnessFactor": 0.8}, "doubleSided": True}],
        "skins": [{"name": "skeleton", "inverseBindMatrices": ibm, "skeleton": 1,
                   "joints": list(range(1, nb + 2)) + [3 + nb + 2 * e for e in range(len(extra_joints))]}],
        "animations": animations,
        "accessors": buf.accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": 0}],
        "extras": {"frame": "SPEC: y up, head +z, the animal's left +x", "influences": influences,
                   "bone_names": list(skeleton.names), "extra_joint_names": [x.name for x in extra_joints],
                   "joint_nodes": "skin joint 0 is the root, joint 1 + b bone b, joint 1 + B + e extra joint e (node 3 + B + 2e)"},
    }
    binary = buf.blob()
    doc["buffers"][0]["byteLength"] = len(binary)
    return _pack_glb(doc, binary)


def mesh_name(mesh: SkinnedMesh) -> str:
    return Path(str(mesh.name)).stem or "animal"


def _pack_glb(doc: dict, binary: bytes) -> bytes:
    """The GLB container of a glTF document and its one binary buffer, by pygltflib."""
    import pygltflib

    gltf = pygltflib.GLTF2.from_dict(doc)
    gltf.set_binary_blob(binary)
    return b"".join(gltf.save_to_bytes())


def write_glb(path: str | os.PathLike, mesh: SkinnedMesh, motions: list[MotionClip], influences: int = 4) -> Path:
    """Write the .glb atomically (a temporary name beside `path`, renamed); returns the path."""
    from ponymitsuba.io.atomic import write_bytes_atomic

    data = glb_bytes(mesh, motions, influences)
    path = Path(path)
    write_bytes_atomic(path, data)
    return path
