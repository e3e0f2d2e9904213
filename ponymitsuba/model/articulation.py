"""Bone-specific features and the per-frame articulation network (SPEC sections 1 and 3).

For every bone b of frame t (and viewpoint hypothesis h) the feature is

    v_tb = [ bilinear(F_t, proj(bone midpoint)),  g_t,  embed(PE(bone)) ]

* bilinear(F_t, .): the encoder's feature map sampled at the bone's midpoint
  projected into the crop (the rest skeleton under the hypothesis' root pose:
  the articulation is what is being predicted);
* g_t: the frame's global feature;
* PE(bone): 8 harmonics (sin and cos) of 9 numbers: the midpoint in
  normalised crop coordinates [-1, 1] (2), both end points in camera space
  relative to the nominal animal centre (3 + 3), and the bone index mapped to
  [-1, 1] (1): 144 numbers, embedded linearly to `pe_dim`.

With the full preset (256-d local, 256-d global, 128-d position) that is the
SPEC's 640-d bone feature. An MLP shared by all bones maps it to 3 raw
numbers, and the public code's constraint map (`constrain_articulation`)
turns them into Euler angles.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ponymitsuba.model.encoding import harmonic_encoding, harmonic_size
from ponymitsuba.rig.rotations import constrain_articulation

__all__ = ["ArticulationConfig", "ArticulationNetwork", "BoneFeatures", "bone_position_inputs", "project_to_pixels", "sample_feature_map"]

POSITION_INPUTS = 9
"""Numbers per bone in its positional encoding: 2D midpoint, two 3D end points, bone index."""


@dataclass
class ArticulationConfig:
    """The bone features and the network on them."""

    harmonics: int = 8
    """Harmonics of the bone positional encoding (public code: 8)."""

    pe_dim: int = 64
    """Width the 9 x 2 x harmonics positional code is embedded to (full preset: 128, for 640-d features)."""

    hidden: int = 256
    """Hidden width of the per-bone MLP."""

    layers: int = 3
    """Linear layers of the per-bone MLP."""

    max_angle_deg: float = 60.0
    """Constraint map: maximum angle (SPEC: 60 degrees; leg side and twist a further x0.3)."""


def project_to_pixels(points_cam: torch.Tensor, focal_px: float, width: int, height: int) -> torch.Tensor:
    """Camera-space points [..., 3] (OpenCV: x right, y down, z forward) -> pixel (u, v) [..., 2].

    u = f x / z + W / 2, v = f y / z + H / 2 (pixel centres at half-integers, `scenes.camera`).
    """
    z = points_cam[..., 2:3].clamp_min(1e-6)
    centre = torch.tensor([width / 2.0, height / 2.0], dtype=points_cam.dtype, device=points_cam.device)
    return focal_px * points_cam[..., :2] / z + centre


def sample_feature_map(feature_map: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear samples of a feature map covering a W x H image at pixel points.

    feature_map [F, C, h, w]; uv [F, P, 2] pixel coordinates of the W x H image
    -> [F, P, C]. Feature cell (i, j) covers the image area
    [j W/w, (j+1) W/w) x [i H/h, (i+1) H/h) and sits at its centre, so pixel
    u maps to the continuous column u w / W - 1/2 (grid_sample with
    align_corners=False); points outside take the border's value.
    """
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=uv.dtype, device=uv.device)
    grid = (uv * scale - 1.0)[:, :, None, :]  # [F, P, 1, 2] in [-1, 1]
    samples = F.grid_sample(feature_map, grid.to(feature_map.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return samples[..., 0].transpose(1, 2)  # [F, P, C]


def bone_position_inputs(heads_cam: torch.Tensor, tails_cam: torch.Tensor, mid_uv: torch.Tensor, image_size: int, centre_cam: torch.Tensor) -> torch.Tensor:
    """The 9 numbers of each bone's positional encoding [..., B, 9].

    heads_cam, tails_cam [..., B, 3] camera space; mid_uv [..., B, 2] pixels of
    the image_size crop; centre_cam [3]: the nominal animal centre (subtracted
    so that the numbers are of order 1).
    """
    bones = heads_cam.shape[-2]
    mid_ndc = mid_uv / image_size * 2.0 - 1.0
    index = torch.linspace(-1.0, 1.0, bones, dtype=heads_cam.dtype, device=heads_cam.device)
    index = index.expand(heads_cam.shape[:-1])[..., None]
    return torch.cat([mid_ndc, heads_cam - centre_cam, tails_cam - centre_cam, index], -1)


class BoneFeatures(nn.Module):
    """(feature map, global feature, bones in camera space) -> bone features [F, H, B, D].

    D = feature_dim + global_dim + pe_dim (`out_dim`).
    """

    def __init__(self, feature_dim: int, global_dim: int, config: ArticulationConfig, image_size: int, focal_px: float, centre_cam):
        super().__init__()
        self.harmonics, self.image_size, self.focal_px = config.harmonics, int(image_size), float(focal_px)
        self.embed_position = nn.Linear(harmonic_size(POSITION_INPUTS, config.harmonics), config.pe_dim)
        self.register_buffer("centre_cam", torch.as_tensor(centre_cam, dtype=torch.float32), persistent=False)
        self.out_dim = feature_dim + global_dim + config.pe_dim

    def forward(self, feature_map: torch.Tensor, global_feature: torch.Tensor, heads_cam: torch.Tensor, tails_cam: torch.Tensor) -> torch.Tensor:
        # feature_map [F, C, h, w], global_feature [F, G], heads_cam / tails_cam [F, H, B, 3]
        frames, hypotheses, bones = heads_cam.shape[:3]
        mid_uv = project_to_pixels(0.5 * (heads_cam + tails_cam), self.focal_px, self.image_size, self.image_size)  # [F, H, B, 2]
        local = sample_feature_map(feature_map, mid_uv.reshape(frames, hypotheses * bones, 2), self.image_size, self.image_size)
        local = local.reshape(frames, hypotheses, bones, -1)  # [F, H, B, C]
        position = bone_position_inputs(heads_cam, tails_cam, mid_uv, self.image_size, self.centre_cam)  # [F, H, B, 9]
        position = self.embed_position(harmonic_encoding(position, self.harmonics))  # [F, H, B, pe_dim]
        glob = global_feature[:, None, None, :].expand(-1, hypotheses, bones, -1)
        return torch.cat([local, glob, position], -1)


class ArticulationNetwork(nn.Module):
    """Bone features [..., B, D] -> bone Euler angles [..., B, 3] through the SPEC constraint map.

    Returns (angles, raw): raw are the network outputs before the map.
    """

    def __init__(self, in_dim: int, config: ArticulationConfig):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(max(config.layers, 1) - 1):
            layers += [nn.Linear(width, config.hidden), nn.LeakyReLU(0.2)]
            width = config.hidden
        layers.append(nn.Linear(width, 3))
        self.mlp = nn.Sequential(*layers)
        self.max_angle_deg = float(config.max_angle_deg)
        with torch.no_grad():  # start at the rest pose
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.zero_()

    def forward(self, bone_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.mlp(bone_features)
        return constrain_articulation(raw, max_angle_deg=self.max_angle_deg), raw
