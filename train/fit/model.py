"""`ClipModel`: every parameter of one clip's fit, and its starting values."""

from __future__ import annotations

import math

import numpy as np
import torch

from ponymitsuba.train.fit.context import Targets


class ClipModel(torch.nn.Module):
    """Every parameter of one clip's fit: per frame the root pose and the bone rotations (raw,
    through the constraint map); per clip the rig refinement, the proportions, light and albedo,
    and (`roughness` given: the "pbr" fit with the principled BSDF) the BSDF's roughness."""

    def __init__(self, instance, frames: int, refine: bool, proportions: bool, max_angle_deg: float = 60.0, roughness: float | None = None,
                 tail_strand=None, tail_max_angle_deg: float | None = None, symmetric_rig: bool = False, tail_bend_deg: float = 0.0,
                 tail_bend_multiplier: float = 1.0):
        from ponymitsuba.rig.refine import RigRefinement
        from ponymitsuba.rig.skeleton import TAIL_TIP

        super().__init__()
        self.instance = instance
        self.max_angle_deg = float(max_angle_deg)
        self.tail_max_angle_deg = self.max_angle_deg if tail_max_angle_deg is None else float(tail_max_angle_deg)
        self.range_factor = torch.ones(instance.skeleton.num_bones, 3)  # [20, 3] of the constraint map's range
        self.range_factor[TAIL_TIP, 0] = self.tail_max_angle_deg / self.max_angle_deg
        self.root_rotation = torch.nn.Parameter(torch.zeros(frames, 3))  # axis-angle
        self.root_translation = torch.nn.Parameter(torch.zeros(frames, 3))
        self.articulation = torch.nn.Parameter(torch.zeros(frames, instance.skeleton.num_bones, 3))  # raw, constraint map
        self.rig = RigRefinement(instance.skeleton, mode="public", learn_temperature=refine, symmetric=symmetric_rig)
        self.rig.joint_offsets.requires_grad_(refine)
        self.tail_strand = None  # bool [V]: the fit mesh's vertices bound to the tail bone alone (`rig.tail`)
        if tail_strand is not None:  # a `rig.tail.TailStrand`: the tail bone pivots where the strand leaves the body
            self.tail_strand = tail_strand.mask(len(instance.rest_vertices))
            self.rig.base_joints[int(instance.skeleton.bones[TAIL_TIP][0])] = torch.as_tensor(tail_strand.attachment, dtype=self.rig.base_joints.dtype)
        self.tail_bend, self.tail_bend_raw = None, None  # the strand's second joint (`FitConfig.tail_bend_deg`) and its raw angles [T, 2]
        self.tail_bend_range = math.radians(float(tail_bend_deg))
        self.tail_bend_multiplier = float(tail_bend_multiplier)  # raw -> angle: range tanh(multiplier raw)
        if tail_strand is not None and tail_bend_deg > 0:
            from ponymitsuba.rig.tail import strand_bend

            self.tail_bend = strand_bend(instance.rest_vertices.detach().numpy(), tail_strand)
            self.tail_bend_raw = torch.nn.Parameter(torch.zeros(frames, 2))
        self.log_scale = torch.nn.Parameter(torch.zeros(3), requires_grad=proportions)
        self.light_direction = torch.nn.Parameter(torch.tensor([0.3, 0.8, 0.5]))  # towards the light, world
        self.light_raw = torch.nn.Parameter(torch.tensor([0.0, 0.0]))  # ambient, diffuse before their range maps
        self.albedo_raw = torch.nn.Parameter(torch.zeros(3))
        self.roughness_raw = None  # logit of the principled roughness, when it is fitted
        if roughness is not None:
            r = min(max(float(roughness), 0.02), 0.98)
            self.roughness_raw = torch.nn.Parameter(torch.tensor(math.log(r / (1.0 - r))))

    def to_angles(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw articulation [..., 20, 3] -> Euler angles through the constraint map (this fit's range; the tail
        bone's flexion `tail_max_angle_deg`)."""
        from ponymitsuba.rig.rotations import constrain_articulation

        return constrain_articulation(raw, max_angle_deg=self.max_angle_deg) * self.range_factor

    def to_raw(self, angles: torch.Tensor) -> torch.Tensor:
        """Inverse of `to_angles` (angles clipped just inside the range)."""
        from ponymitsuba.rig.rotations import unconstrain_articulation

        return unconstrain_articulation(angles / self.range_factor, max_angle_deg=self.max_angle_deg)

    def rotations(self) -> torch.Tensor:
        return self.to_angles(self.articulation)

    def tail_bend_angles(self) -> torch.Tensor | None:
        """[T, 2] radians (flexion, side) of the tail strand's bend, each within `FitConfig.tail_bend_deg`; None without one."""
        return None if self.tail_bend_raw is None else self.tail_bend_range * torch.tanh(self.tail_bend_multiplier * self.tail_bend_raw)

    def lights(self):
        from ponymitsuba.render import Lights

        ambient = torch.sigmoid(self.light_raw[0])  # [0, 1], SPEC section 5
        diffuse = 0.5 + 0.5 * torch.sigmoid(self.light_raw[1])  # [0.5, 1]
        return Lights(direction=self.light_direction, ambient=ambient, diffuse=diffuse)

    def material(self):
        """The "pbr" mode's `PbrMaterial` (the fitted roughness), or None where no roughness is fitted."""
        if self.roughness_raw is None:
            return None
        from ponymitsuba.render import PbrMaterial

        return PbrMaterial(roughness=torch.sigmoid(self.roughness_raw))

    def albedo(self) -> torch.Tensor:
        return torch.sigmoid(self.albedo_raw)

    def weights(self, rest: torch.Tensor) -> torch.Tensor:
        """Skinning weights [V, B] of the fit mesh's rest vertices `rest` [V, 3]: the refined rig's, with the
        tail strand (where there is one) bound to the tail bone alone."""
        from ponymitsuba.rig.tail import strand_weights

        weights = self.rig.weights(rest)
        return weights if self.tail_strand is None else strand_weights(weights, self.tail_strand)

    def vertices(self, rest: torch.Tensor, weights: torch.Tensor | None = None, rotations: torch.Tensor | None = None,
                 bend_weight: torch.Tensor | None = None) -> torch.Tensor:
        """Posed vertices [T, V, 3] of `rest` [V, 3] (weights [V, B] default: `weights(rest)`, `rest` the fit mesh's;
        with a tail bend, `bend_weight` [V] for a mesh other than the fit mesh, e.g. the input mesh)."""
        from ponymitsuba.rig.skinning import pose

        scale = self.log_scale.exp()
        if weights is None:
            weights = self.weights(rest)
        rotations = self.rotations() if rotations is None else rotations
        joints = self.rig.joints() * scale

        def posed(points: torch.Tensor, point_weights: torch.Tensor) -> torch.Tensor:
            return pose(points * scale, self.instance.skeleton, rotations, self.root_rotation, self.root_translation,
                        weights=point_weights, joints=joints, root_format="axis_angle")

        whole = posed(rest, weights)  # one rest mesh for every frame: skinning's shared fast path
        if self.tail_bend is None:
            return whole
        if bend_weight is None and len(rest) != len(self.tail_bend.weight):
            raise ValueError(f"rest vertices [{len(rest)}, 3] are not the fit mesh's ({len(self.tail_bend.weight)}): pass their bend_weight")
        bend_weight = self.tail_bend.weight if bend_weight is None else bend_weight
        moved = torch.nonzero(bend_weight > 0)[:, 0]  # the strand's far part: bent in rest space per frame, then carried rigidly
        bent = self.tail_bend.bend(rest[moved], self.tail_bend_angles(), bend_weight[moved])  # [T, M, 3]
        return whole.index_copy(-2, moved, posed(bent, weights[moved]))


def depth_flipped_root(root_rotation: torch.Tensor, world_to_camera: np.ndarray) -> torch.Tensor:
    """Axis-angle root rotations [T, 3] mirrored through the camera's image plane (the package docstring's twin).

    In camera space the pose R becomes F R M, with F = diag(1, 1, -1) (depth) and M = diag(-1, 1, 1)
    (the animal's left-right axis x): two reflections, so a rotation again.
    """
    from scipy.spatial.transform import Rotation

    camera = world_to_camera[:3, :3]
    flip = camera.T @ np.diag([1.0, 1.0, -1.0]) @ camera
    mirror = np.diag([-1.0, 1.0, 1.0])
    matrices = Rotation.from_rotvec(root_rotation.detach().double().numpy()).as_matrix()
    flipped = np.einsum("ij,tjk,kl->til", flip, matrices, mirror)
    return torch.tensor(Rotation.from_matrix(flipped).as_rotvec(), dtype=root_rotation.dtype)


def camera_elevation_sine(root_rotation: torch.Tensor, world_to_camera: np.ndarray) -> torch.Tensor:
    """Per frame [T], the sine of how far above the animal the camera looks down on it (negative: from
    below), differentiable in `root_rotation` [T, 3]: the posed animal's up axis (the rest's +y) dotted
    with the direction towards the camera."""
    from ponymitsuba.rig.rotations import axis_angle_to_matrix

    towards_camera = -torch.as_tensor(np.asarray(world_to_camera, dtype=np.float64)[2, :3], dtype=root_rotation.dtype)  # minus the camera's z (viewing) axis, in world space
    return axis_angle_to_matrix(root_rotation)[..., :, 1] @ towards_camera


def camera_elevation_deg(root_rotation: torch.Tensor, world_to_camera: np.ndarray) -> np.ndarray:
    """Per frame [T], how far above the animal the camera looks down on it (degrees; negative: from
    below; `camera_elevation_sine`). `schedule.heading_root` starts it at
    `FitConfig.heading_elevation_deg`; `depth_flipped_root` negates it."""
    sine = camera_elevation_sine(root_rotation.detach().double(), world_to_camera)
    return np.degrees(np.arcsin(np.clip(sine.numpy(), -1.0, 1.0)))


def initial_albedo(targets: Targets) -> torch.Tensor:
    """Raw albedo whose sigmoid is the mean target colour inside the mask, brightened for the shading."""
    inside = targets.masks > 0.5
    colour = targets.images[inside].mean(0) / 0.8 if inside.any() else torch.full((3,), 0.5)
    colour = colour.clamp(0.02, 0.98)
    return torch.log(colour / (1.0 - colour))
