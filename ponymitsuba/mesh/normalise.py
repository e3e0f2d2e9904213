"""Bring a mesh into the SPEC frame: centred, longest side 2, y up, body along +z."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ponymitsuba.errors import MeshError
from ponymitsuba.mesh.types import TriMesh

_AXES = {
    "x": (1.0, 0.0, 0.0), "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "z": (0.0, 0.0, 1.0), "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}


def axis_vector(name: str) -> np.ndarray:
    """'+y', 'y', '-z', ... -> unit vector. Raises ValueError on anything else."""
    key = name.strip().lower()
    if key not in _AXES:
        raise ValueError(f"unknown axis {name!r}: use one of x, y, z with an optional sign, e.g. '-z'")
    return np.asarray(_AXES[key])


@dataclass(frozen=True)
class Similarity:
    """x_normalised = scale * rotation @ (x_input - centre).

    Kept so that results in the SPEC frame map back to the user's frame.
    """

    rotation: np.ndarray  # (3, 3), rows are the input's directions of new x, y, z
    centre: np.ndarray  # (3,) in input coordinates
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(points, dtype=np.float64) - self.centre) @ self.rotation.T

    def invert(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.rotation / self.scale + self.centre

    def to_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "centre": self.centre.tolist(), "scale": self.scale}


def frame_rotation(up: str = "+y", forward: str = "+z") -> np.ndarray:
    """Rotation taking the input's `up` to +y and its `forward` (head direction) to +z."""
    u, f = axis_vector(up), axis_vector(forward)
    if abs(float(u @ f)) > 0.5:
        raise ValueError(f"up axis {up!r} and forward axis {forward!r} must be perpendicular")
    x = np.cross(u, f)  # right-handed: x = y cross z
    return np.stack([x, u, f])


def normalise(mesh: TriMesh, up: str = "+y", forward: str = "+z") -> tuple[TriMesh, Similarity]:
    """Rotate (input up -> +y, input forward -> +z), centre the bounding box at
    the origin and scale its longest side to 2.

    Returns the normalised copy and the similarity that made it.
    """
    if mesh.num_vertices == 0:
        raise MeshError("cannot normalise a mesh with no vertices", mesh.name)
    rotation = frame_rotation(up, forward)
    rotated = mesh.vertices @ rotation.T
    lo, hi = rotated.min(0), rotated.max(0)
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0:
        raise MeshError(f"degenerate bounding box (extent {extent}); cannot normalise", mesh.name)
    centre_rotated = 0.5 * (lo + hi)
    centre = centre_rotated @ rotation  # back to input coordinates
    sim = Similarity(rotation=rotation, centre=centre, scale=2.0 / extent)
    return TriMesh(sim.apply(mesh.vertices), mesh.faces.copy(), mesh.name), sim
