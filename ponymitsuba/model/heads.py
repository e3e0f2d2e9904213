"""Per-frame heads on the global image feature: viewpoint hypotheses, light, albedo.

Frame of reference. Every crop is seen by the SPEC camera (fov 25 degrees,
at distance 10 on +z looking at the origin, y up: `scenes.camera.Camera`),
as in the public code; what moves is the animal. A viewpoint is the root pose
x_world = R x_object + t that makes the fixed camera see the animal as a
camera at (azimuth, elevation) on an orbit around it would:

    R = Rz(roll) Rx(elevation) Ry(-azimuth)

(azimuth 0: the camera in front of the head, +z; 90: on the animal's left,
+x; elevation: the camera above), and t puts the animal at the depth where
it fills the crop as the data's crops do.

Viewpoint hypotheses (SPEC section 6, the public code's "quadlookat"): the
head predicts H poses, hypothesis k restricted to the azimuth sector centred
on (k + 1/2) 360/H degrees, and for each a *predicted loss*: the
reconstruction loss the hypothesis is expected to get. The best hypothesis is
the one with the lowest predicted loss; training regresses the predictions to
the losses the hypotheses got (`losses.hypothesis_score_loss`). Sector
centres avoid the front and back views, where the silhouette is symmetric in
azimuth and the gradient would vanish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn

from ponymitsuba.errors import InputError
from ponymitsuba.model.encoding import harmonic_encoding, harmonic_size

__all__ = ["AlbedoConfig", "AlbedoHead", "Light", "LightHead", "Viewpoint", "ViewpointConfig", "ViewpointHead", "viewpoint_rotation"]


def _mlp(inputs: int, hidden: int, outputs: int, layers: int = 2) -> nn.Sequential:
    modules: list[nn.Module] = []
    width = inputs
    for _ in range(layers - 1):
        modules += [nn.Linear(width, hidden), nn.LeakyReLU(0.2)]
        width = hidden
    modules.append(nn.Linear(width, outputs))
    return nn.Sequential(*modules)


def _small_last_layer(mlp: nn.Sequential, scale: float = 0.01) -> None:
    """Start near the output's prior (zero raw output) without a dead layer."""
    last = mlp[-1]
    with torch.no_grad():
        last.weight.mul_(scale)
        last.bias.zero_()


def _rotation(axis: str, angle: torch.Tensor) -> torch.Tensor:
    cos, sin = angle.cos(), angle.sin()
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {
        "x": (one, zero, zero, zero, cos, -sin, zero, sin, cos),
        "y": (cos, zero, sin, zero, one, zero, -sin, zero, cos),
        "z": (cos, -sin, zero, sin, cos, zero, zero, zero, one),
    }[axis]
    return torch.stack(rows, -1).reshape(angle.shape + (3, 3))


def viewpoint_rotation(azimuth: torch.Tensor, elevation: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] object-to-world rotation Rz(roll) Rx(elevation) Ry(-azimuth) (radians, see the module docstring)."""
    return _rotation("z", roll) @ _rotation("x", elevation) @ _rotation("y", -azimuth)


@dataclass
class ViewpointConfig:
    """Viewpoint hypotheses and the ranges of the root pose."""

    hypotheses: int = 4
    """H: azimuth sectors, one pose hypothesis each (the public code's quadrants: 4)."""

    sector_overlap: float = 1.2
    """Each hypothesis reaches this many half-sectors either side of its centre (> 1: sectors overlap)."""

    elevation_centre_deg: float = 15.0
    """Elevation of a zero output (degrees, camera above the animal)."""

    elevation_range_deg: float = 35.0
    """Elevation = centre + range * tanh(raw)."""

    roll_range_deg: float = 20.0
    """Roll about the viewing axis = range * tanh(raw)."""

    translation_xy_range: float = 0.4
    """Sideways / vertical root offset = range * tanh(raw), world units (the rest mesh's longest side is 2)."""

    depth_range: float = 0.25
    """Depth = nominal * (1 + range * tanh(raw)); the nominal depth makes a 2-unit animal fill the crop."""

    hidden: int = 128
    """Width of the head's hidden layer."""


@dataclass
class Viewpoint:
    """H root-pose hypotheses per frame."""

    predicted_loss: torch.Tensor
    """[F, H] the reconstruction loss each hypothesis is expected to get (lower is better)."""

    rotation: torch.Tensor
    """[F, H, 3, 3] object-to-world rotation."""

    translation: torch.Tensor
    """[F, H, 3] world translation of the object origin."""

    azimuth: torch.Tensor
    """[F, H] radians."""

    elevation: torch.Tensor
    """[F, H] radians."""

    roll: torch.Tensor
    """[F, H] radians."""


class ViewpointHead(nn.Module):
    """Global feature -> H viewpoint hypotheses with predicted losses.

    Args:
        global_dim: size of the global feature.
        config: hypotheses and ranges.
        camera_distance: the crop camera's distance from the world origin (SPEC: 10).
        nominal_depth: camera-to-animal depth at which a zero output puts the animal.
    """

    def __init__(self, global_dim: int, config: ViewpointConfig, camera_distance: float, nominal_depth: float):
        super().__init__()
        if config.hypotheses < 1:
            raise InputError(f"viewpoint hypotheses must be >= 1, got {config.hypotheses}")
        self.config = config
        self.camera_distance, self.nominal_depth = float(camera_distance), float(nominal_depth)
        self.mlp = _mlp(global_dim, config.hidden, config.hypotheses * 7)
        _small_last_layer(self.mlp)
        sector = 2.0 * math.pi / config.hypotheses
        self.register_buffer("sector_centres", (torch.arange(config.hypotheses) + 0.5) * sector, persistent=False)

    def forward(self, global_feature: torch.Tensor) -> Viewpoint:
        cfg = self.config
        raw = self.mlp(global_feature).view(global_feature.shape[0], cfg.hypotheses, 7)  # [F, H, 7]
        half_sector = math.pi / cfg.hypotheses
        azimuth = self.sector_centres + cfg.sector_overlap * half_sector * torch.tanh(raw[..., 1])
        elevation = math.radians(cfg.elevation_centre_deg) + math.radians(cfg.elevation_range_deg) * torch.tanh(raw[..., 2])
        roll = math.radians(cfg.roll_range_deg) * torch.tanh(raw[..., 3])
        xy = cfg.translation_xy_range * torch.tanh(raw[..., 4:6])
        depth = self.nominal_depth * (1.0 + cfg.depth_range * torch.tanh(raw[..., 6]))
        # the camera sits at z = distance looking towards -z: depth d means world z = distance - d
        translation = torch.cat([xy, (self.camera_distance - depth)[..., None]], -1)
        return Viewpoint(raw[..., 0], viewpoint_rotation(azimuth, elevation, roll), translation, azimuth, elevation, roll)


@dataclass
class Light:
    """A directional light plus ambient per frame (`render.Lights` in world space)."""

    direction: torch.Tensor
    """[F, 3] unit vector towards the light."""

    ambient: torch.Tensor
    """[F] in [0, 1]."""

    diffuse: torch.Tensor
    """[F] in [0.5, 1]."""


class LightHead(nn.Module):
    """Global feature -> light direction, ambient in [0, 1], diffuse in [0.5, 1] (SPEC section 5).

    A zero output lights the animal from above and in front (direction
    (0, 0.6, 0.8), towards the camera), ambient 0.5 and diffuse 0.75.
    """

    def __init__(self, global_dim: int, hidden: int = 64):
        super().__init__()
        self.mlp = _mlp(global_dim, hidden, 5)
        _small_last_layer(self.mlp)
        self.register_buffer("prior_direction", torch.tensor([0.0, 0.6, 0.8]), persistent=False)

    def forward(self, global_feature: torch.Tensor) -> Light:
        raw = self.mlp(global_feature)  # [F, 5]
        direction = torch.nn.functional.normalize(raw[:, :3] + self.prior_direction, dim=-1)
        return Light(direction, torch.sigmoid(raw[:, 3]), 0.5 + 0.5 * torch.sigmoid(raw[:, 4]))


@dataclass
class AlbedoConfig:
    """How albedo is predicted."""

    mode: str = "uniform"
    """"uniform": one linear RGB colour per frame; "field": a colour per vertex from an MLP on the rest position and the frame's feature."""

    hidden: int = 64
    """Hidden width of the albedo MLP."""

    harmonics: int = 6
    """Field mode: harmonics of the positional encoding of rest positions."""


class AlbedoHead(nn.Module):
    """Global feature (and rest positions) -> linear RGB albedo in (0, 1) per vertex [F, V, 3]."""

    def __init__(self, global_dim: int, config: AlbedoConfig):
        super().__init__()
        if config.mode not in ("uniform", "field"):
            raise InputError(f"albedo mode must be 'uniform' or 'field', got {config.mode!r}")
        self.config = config
        self.colour = _mlp(global_dim, config.hidden, 3)
        _small_last_layer(self.colour)
        if config.mode == "field":
            self.field = _mlp(harmonic_size(3, config.harmonics, True) + config.hidden, config.hidden, 3, layers=3)
            self.condition = nn.Linear(global_dim, config.hidden)
            _small_last_layer(self.field)

    def forward(self, global_feature: torch.Tensor, rest_vertices: torch.Tensor) -> torch.Tensor:
        # global_feature [F, G], rest_vertices [V, 3] -> [F, V, 3]
        logits = self.colour(global_feature)[:, None, :]  # [F, 1, 3] the frame's base colour
        if self.config.mode == "field":
            code = harmonic_encoding(rest_vertices, self.config.harmonics, include_input=True)  # [V, P]
            condition = self.condition(global_feature)  # [F, hidden]
            frames, vertices = global_feature.shape[0], rest_vertices.shape[0]
            inputs = torch.cat([code.expand(frames, -1, -1), condition[:, None].expand(-1, vertices, -1)], -1)
            logits = logits + self.field(inputs)
        return torch.sigmoid(logits).expand(-1, rest_vertices.shape[0], -1)
