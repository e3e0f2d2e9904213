"""Instance shape deformation: per-vertex offsets of the rest mesh, predicted per clip.

The animals of a data set differ in proportions (the built-in animal's are
drawn per clip), so one fixed rest mesh cannot match them all. As in
MagicPony, the deformation is conditioned on the image: an MLP maps the
harmonic code of a rest position and the clip's feature (the mean of its
frames' global features: one animal per clip) to an offset

    dV(x) = max_offset * tanh(MLP([PE(x), c]))

It is a field over space, so the skeleton's joints are deformed with the
same field as the vertices, and the legs keep their bones. With `symmetric`
the field is mirror-symmetric about the animal's sagittal plane x = 0
(evaluated at (|x|, y, z), its x component flipped with the sign of x), as
the animal is. The last layer starts at zero: no deformation at first.
Its SPEC regulariser is `losses.deformation_regulariser` (mean dV^2, weight 10).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ponymitsuba.model.encoding import harmonic_encoding, harmonic_size

__all__ = ["DeformationConfig", "ShapeDeformation"]


@dataclass
class DeformationConfig:
    """The shape deformation field."""

    enabled: bool = True
    """Predict a deformation (False: every clip uses the rest mesh as it is)."""

    hidden: int = 128
    """Hidden width of the field's MLP."""

    layers: int = 3
    """Linear layers of the MLP."""

    harmonics: int = 6
    """Harmonics of the positional code of rest positions."""

    condition_dim: int = 64
    """Width the clip feature is projected to before it joins the positional code."""

    max_offset: float = 0.3
    """Largest offset per coordinate (world units; the rest mesh's longest side is 2)."""

    symmetric: bool = True
    """Mirror-symmetric about x = 0 (the animal's sagittal plane)."""


class ShapeDeformation(nn.Module):
    """(points [P, 3], clip features [N, G]) -> offsets [N, P, 3]."""

    def __init__(self, condition_in: int, config: DeformationConfig):
        super().__init__()
        self.config = config
        self.condition = nn.Linear(condition_in, config.condition_dim)
        layers: list[nn.Module] = []
        width = harmonic_size(3, config.harmonics, include_input=True) + config.condition_dim
        for _ in range(max(config.layers, 1) - 1):
            layers += [nn.Linear(width, config.hidden), nn.LeakyReLU(0.2)]
            width = config.hidden
        layers.append(nn.Linear(width, 3))
        self.mlp = nn.Sequential(*layers)
        with torch.no_grad():
            self.mlp[-1].weight.zero_()
            self.mlp[-1].bias.zero_()

    def forward(self, points: torch.Tensor, clip_features: torch.Tensor) -> torch.Tensor:
        clips, count = clip_features.shape[0], points.shape[0]
        query = points
        if self.config.symmetric:
            query = torch.cat([points[:, :1].abs(), points[:, 1:]], -1)
        code = harmonic_encoding(query, self.config.harmonics, include_input=True)  # [P, code]
        condition = self.condition(clip_features)  # [N, condition_dim]
        inputs = torch.cat([code.expand(clips, -1, -1), condition[:, None].expand(-1, count, -1)], -1)
        offsets = self.config.max_offset * torch.tanh(self.mlp(inputs))  # [N, P, 3]
        if self.config.symmetric:
            offsets = torch.cat([offsets[..., :1] * torch.sign(points[:, :1]), offsets[..., 1:]], -1)
        return offsets
