"""An articulated instance: the cleaned rest mesh in the SPEC frame, its skeleton and weights.

`prepare_instance` is the whole foundation pipeline for a user's mesh:
load -> normalise to the SPEC frame -> clean (pymeshlab) -> skeleton heuristic
-> skinning weights. The instance keeps the map back to the input's vertices,
so `pose_input` poses the user's own mesh, vertex count and order unchanged.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ponymitsuba.mesh.clean import CleanOptions, CleanResult, clean_mesh
from ponymitsuba.mesh.io import load_mesh, save_mesh
from ponymitsuba.mesh.normalise import Similarity, normalise
from ponymitsuba.mesh.types import TriMesh
from ponymitsuba.rig.skeleton import Skeleton, build_skeleton
from ponymitsuba.rig.skinning import pose, skinning_weights

BUILTIN = "builtin"


@dataclass
class Instance:
    """One animal ready to pose.

    Attributes:
        mesh: cleaned rest mesh in the SPEC frame (centred, longest side 2, y up, head +z).
        skeleton: 20 bones + root from the heuristic.
        weights: (V, 20) skinning weights of `mesh`'s vertices.
        skinning_mode: 'supp' (Eq. 2, squared distance, tau 0.5) or 'public'.
        input_mesh: the mesh as the user gave it (their frame and vertex order).
        similarity: input frame -> SPEC frame.
        clean: what cleaning did, with the vertex maps.
    """

    mesh: TriMesh
    skeleton: Skeleton
    weights: torch.Tensor
    skinning_mode: str
    input_mesh: TriMesh
    similarity: Similarity
    clean: CleanResult

    @property
    def rest_vertices(self) -> torch.Tensor:
        return torch.as_tensor(self.mesh.vertices, dtype=torch.float32)

    def pose(self, rotations: torch.Tensor, root_rotation: torch.Tensor | None = None, root_translation: torch.Tensor | None = None) -> torch.Tensor:
        """Posed cleaned-mesh vertices [..., V, 3] from bone Euler angles [..., 20, 3]
        and a root pose (axis-angle [..., 3], translation [..., 3]) in the SPEC frame."""
        rest = self.rest_vertices.to(rotations.dtype)
        return pose(rest, self.skeleton, rotations, root_rotation, root_translation, weights=self.weights.to(rotations.dtype), root_format="axis_angle")

    def input_weights(self) -> torch.Tensor:
        """(V_in, 20) skinning weights of the user's vertices (barycentric transfer)."""
        return self.clean.transfer_to_input(self.weights)

    def pose_input(self, rotations: torch.Tensor, root_rotation: torch.Tensor | None = None, root_translation: torch.Tensor | None = None) -> torch.Tensor:
        """Posed user-mesh vertices [..., V_in, 3] (SPEC frame), in the input's vertex order."""
        rest = torch.as_tensor(self.similarity.apply(self.input_mesh.vertices), dtype=rotations.dtype)
        weights = self.input_weights().to(rotations.dtype)
        return pose(rest, self.skeleton, rotations, root_rotation, root_translation, weights=weights, root_format="axis_angle")


def builtin_seed(source: str | os.PathLike) -> int | None:
    """The seed of a 'builtin[:SEED]' source (0 for plain 'builtin'); None for anything else (a path)."""
    head, colon, seed = os.fspath(source).partition(":")
    if head != BUILTIN:
        return None
    if not colon:
        return 0
    return int(seed) if seed.lstrip("-").isdigit() else None


def _load_source(source: str | os.PathLike) -> TriMesh:
    text = os.fspath(source)
    seed = builtin_seed(text)
    if seed is not None:
        from ponymitsuba.mesh.procedural import make_quadruped

        mesh = make_quadruped(seed=seed)
        mesh.name = f"builtin:{seed}"
        return mesh
    return load_mesh(text)


def prepare_instance(
    source: str | os.PathLike,
    options: CleanOptions | None = None,
    *,
    up: str = "+y",
    forward: str = "+z",
    normalise_frame: bool = True,
    skinning: str = "supp",
    normalise: bool | None = None,
) -> Instance:
    """Load (a path, or 'builtin[:SEED]'), normalise, clean, rig."""
    if normalise is not None:  # CLI spelling
        normalise_frame = normalise
    input_mesh = _load_source(source)
    if normalise_frame:
        normalised, similarity = _normalise(input_mesh, up, forward)
    else:
        normalised, similarity = input_mesh.copy(), Similarity(np.eye(3), np.zeros(3), 1.0)
    cleaned = clean_mesh(normalised, options)
    mesh = cleaned.mesh
    if normalise_frame:  # cleaning can move the bounding box a little (removed debris)
        mesh, extra = _normalise(mesh, "+y", "+z")
        mesh.name = input_mesh.name
        similarity = Similarity(similarity.rotation, similarity.centre + similarity.rotation.T @ extra.centre / similarity.scale, similarity.scale * extra.scale)
        cleaned.mesh = mesh
    skeleton = build_skeleton(mesh.vertices, name=input_mesh.name)
    rest = torch.as_tensor(mesh.vertices, dtype=torch.float64)
    weights = skinning_weights(rest, skeleton.joints, skeleton, None, skinning).float()
    return Instance(mesh, skeleton, weights, skinning, input_mesh, similarity, cleaned)


def load_normalised_clean(source: str | os.PathLike, options: CleanOptions | None = None, *, up: str = "+y", forward: str = "+z") -> TriMesh:
    """A mesh (path or 'builtin[:SEED]') cleaned and in the SPEC frame, without rigging it."""
    mesh, _ = _normalise(_load_source(source), up, forward)
    return clean_mesh(mesh, options).mesh


def _normalise(mesh: TriMesh, up: str, forward: str):
    return normalise(mesh, up=up, forward=forward)


def builtin_instance(seed: int = 0, skinning: str = "supp") -> Instance:
    """The embedded default animal, rigged."""
    return prepare_instance(f"{BUILTIN}:{seed}", skinning=skinning)


def describe_skeleton(skeleton: Skeleton) -> str:
    """A table of bones: index, name, parent, length."""
    heads, tails = skeleton.segments()
    lengths = (tails - heads).norm(dim=-1)
    lines = [f"skeleton: {skeleton.num_bones} bones + root, {skeleton.num_joints} joints", "bone  name                  parent  length"]
    for b in range(skeleton.num_bones):
        parent = int(skeleton.parents[b])
        lines.append(f"{b:>4}  {skeleton.names[b]:<20}  {('root' if parent < 0 else skeleton.names[parent]):<20}  {float(lengths[b]):.3f}")
    return "\n".join(lines)


def skeleton_to_dict(skeleton: Skeleton) -> dict:
    return {
        "joints": skeleton.joints.tolist(),
        "bones": skeleton.bones.tolist(),
        "parents": skeleton.parents.tolist(),
        "names": list(skeleton.names),
        "leg_attachment": list(skeleton.leg_attachment),
    }


def write_rig(instance: Instance, out_dir: str | os.PathLike) -> list[Path]:
    """mesh.ply, skeleton.json (with the input->SPEC similarity), weights.npy, rig.png."""
    from ponymitsuba.io.atomic import atomic_path, write_text_atomic
    from ponymitsuba.io.rig_picture import draw_rig

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "mesh.ply", out / "skeleton.json", out / "weights.npy", out / "rig.png"]
    save_mesh(paths[0], instance.mesh)
    meta = skeleton_to_dict(instance.skeleton)
    meta.update(
        skinning_mode=instance.skinning_mode,
        input=instance.input_mesh.name,
        input_to_spec_frame=instance.similarity.to_dict(),
        bone_order_doc="ponymitsuba.rig.skeleton",
    )
    write_text_atomic(paths[1], json.dumps(meta, indent=2))
    with atomic_path(paths[2]) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, instance.weights.numpy())
    draw_rig(instance.mesh, instance.skeleton, paths[3])
    return paths
