"""Pinhole cameras in one convention, with the conversion to Mitsuba's.

Canonical form (OpenCV): camera x right, y down, z forward; pixel (u, v) with
u right and v down, pixel centres at half-integers, so that
``u = f * x / z + W / 2`` and ``v = f * y / z + H / 2``. Mitsuba's sensor frame
has x left and y up; `to_world_mitsuba` flips those two axes. The field of view
is horizontal, as Mitsuba's default ``fov_axis='x'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEFAULT_FOV_DEG = 25.0
"""SPEC section 2: perspective camera, 25 degree field of view..."""
DEFAULT_DISTANCE = 10.0
"""...looking at the origin from distance 10 (public code)."""

_FLIP_XY = np.diag([-1.0, -1.0, 1.0, 1.0])


def look_at(origin, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-camera 4x4 (OpenCV axes) of a camera at `origin` looking at `target`."""
    origin, target, up = (np.asarray(a, dtype=np.float64) for a in (origin, target, up))
    forward = target - origin
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)  # x right = z forward cross y up... with y down below
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError(f"camera up {up.tolist()} is parallel to the viewing direction")
    right /= norm
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    w2c = np.eye(4)
    w2c[:3, :3] = rotation
    w2c[:3, 3] = -rotation @ origin
    return w2c


def orbit_position(azimuth_deg: float, elevation_deg: float, distance: float) -> np.ndarray:
    """A point on a sphere around the origin: azimuth 0 on +z, 90 on +x; elevation up from the xz plane."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])


@dataclass
class Camera:
    """A pinhole camera.

    Attributes:
        world_to_camera: 4x4 rigid transform, OpenCV camera axes.
        fov_deg: horizontal field of view in degrees.
        width: image width in pixels.
        height: image height in pixels.
    """

    world_to_camera: np.ndarray = field(default_factory=lambda: look_at((0.0, 0.0, DEFAULT_DISTANCE)))
    fov_deg: float = DEFAULT_FOV_DEG
    width: int = 128
    height: int = 128

    def __post_init__(self) -> None:
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64).reshape(4, 4)
        if not (0.0 < self.fov_deg < 180.0):
            raise ValueError(f"field of view must be in (0, 180) degrees, got {self.fov_deg}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height}")

    @classmethod
    def orbit(cls, azimuth_deg=0.0, elevation_deg=0.0, distance=DEFAULT_DISTANCE, **kwargs) -> Camera:
        return cls(look_at(orbit_position(azimuth_deg, elevation_deg, distance)), **kwargs)

    @property
    def focal_px(self) -> float:
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 K matrix in pixels."""
        f = self.focal_px
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    @property
    def camera_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_camera)

    def to_world_mitsuba(self) -> np.ndarray:
        """The sensor's `to_world` for Mitsuba (x left, y up, z forward)."""
        return self.camera_to_world @ _FLIP_XY

    def projection(self) -> np.ndarray:
        """3x4 matrix P with [u*w, v*w, w] = P @ [x, y, z, 1] (pixels)."""
        return self.intrinsics @ self.world_to_camera[:3, :]

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> pixel coordinates (..., 2)."""
        points = np.asarray(points, dtype=np.float64)
        homo = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1) @ self.projection().T
        return homo[..., :2] / homo[..., 2:3]


def training_cameras(root_rotation, root_translation, distance: float = DEFAULT_DISTANCE):
    """[B, 4, 4] torch world-to-camera matrices of the SPEC training rig, differentiable.

    The camera is the SPEC default (distance 10 on +z looking at the origin,
    y up); the per-frame root pose xi_1 (axis-angle [B, 3], translation
    [B, 3]) moves the animal in front of it: x_cam = C (R x + t).
    """
    import torch

    from ponymitsuba.rig.rotations import axis_angle_to_matrix

    rotation = axis_angle_to_matrix(root_rotation)  # [B, 3, 3]
    batch = rotation.shape[:-2]
    pose = torch.zeros(batch + (4, 4), dtype=rotation.dtype, device=rotation.device)
    pose[..., :3, :3] = rotation
    pose[..., :3, 3] = root_translation
    pose[..., 3, 3] = 1.0
    camera = torch.as_tensor(look_at((0.0, 0.0, distance)), dtype=rotation.dtype, device=rotation.device)
    return camera @ pose
