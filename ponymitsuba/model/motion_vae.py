"""The spatio-temporal transformer motion VAE (SPEC section 4, supp 3.1 and Table 4).

Shapes follow Table 4 with a batch axis N in front (K frames, B = 20 bones,
D the stage-1 bone feature width, d = `width`, 256 in the public code):

    bone features v_tkb                       [N, K, B, D]
    Linear(D, d) -> GELU -> LayerNorm          [N, K, B, d]
    concat the BoneFeatQuery token             [N K, B + 1, d]
    E_s (spatial encoder), keep the query      [N, K, d]
    concat muQuery, sigmaQuery; + sinusoidal   [N, K + 2, d]
    E_t (temporal encoder), keep the queries   mu, logvar [N, d]
    z = mu + exp(logvar / 2) eps               [N, d]
    D_t: K sinusoidal time queries attend z    [N, K, d]
    D_s: B bone queries attend their frame     [N K, B, d]
    Linear(d, 3) -> constraint map             angles [N, K, B, 3] (Euler XYZ, radians)

Every transformer has `layers` layers of `heads` heads, feed-forward
`feedforward`, GELU (public code: 4, 4, 1024). The constraint map is stage 1's
(`rig.rotations.constrain_articulation` with its `max_angle_deg`), so the VAE
and the teacher share one range.

Variants (`variant`, the ablations of supp Table 1):

* ``"vae"``: the model above.
* ``"no_spatial"``: no spatial transformers: each frame's *global* image
  feature (`global_features` [N, K, G]) goes straight into E_t, and D_t's
  frame tokens are decoded by one Linear(d, B x 3) (a fixed bone set).
* ``"per_frame"``: no VAE: a per-bone MLP maps each frame's bone features to
  angles (stage 1's articulation network; no latent, so it cannot generate).

The decoder depends on z alone, so generation (`decode(sample_latents(...))`)
needs no image; the image sets the instance, not the motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn

from ponymitsuba.rig.rotations import constrain_articulation

__all__ = ["MotionVAE", "MotionVAEConfig", "sinusoidal_encoding", "VARIANTS"]

VARIANTS = ("vae", "no_spatial", "per_frame")


@dataclass
class MotionVAEConfig:
    """The motion VAE and its ablation switches (supp Tables 1-4)."""

    variant: str = "vae"
    """"vae" (the model of Table 4), "no_spatial" (no spatial transformers: global features into E_t, a fixed bone
    set decoded from D_t) or "per_frame" (no VAE: a per-bone MLP on each frame's bone features)."""

    frames: int = 10
    """K: frames of one motion sequence (supp Table 2: 10, 20, 50)."""

    width: int = 256
    """d: token width and latent size (public code: 256)."""

    layers: int = 4
    """Transformer layers of each of E_s, E_t, D_t, D_s (public code: 4)."""

    heads: int = 4
    """Attention heads (public code: 4)."""

    feedforward: int = 1024
    """Feed-forward width of the transformer layers (public code: 1024)."""

    dropout: float = 0.0
    """Dropout inside the transformer layers."""

    sample_scale: float = 1.5
    """Generation draws z ~ N(0, I) times this (public code: 1.5)."""

    per_frame_hidden: int = 256
    """Hidden width of the "per_frame" variant's MLP."""


def sinusoidal_encoding(length: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """[length, width] transformer position code: sin(p / 10000^(2i/d)) at even i, cos at odd (Vaswani et al.)."""
    position = torch.arange(length, dtype=dtype, device=device)[:, None]
    rate = torch.exp(torch.arange(0, width, 2, dtype=dtype, device=device) * (-math.log(10000.0) / width))
    code = torch.zeros(length, width, dtype=dtype, device=device)
    code[:, 0::2] = torch.sin(position * rate)
    code[:, 1::2] = torch.cos(position * rate)[:, : width // 2]
    return code


def _encoder(cfg: MotionVAEConfig) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, cfg.feedforward, cfg.dropout, activation="gelu", batch_first=True)
    return nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)


def _decoder(cfg: MotionVAEConfig) -> nn.TransformerDecoder:
    layer = nn.TransformerDecoderLayer(cfg.width, cfg.heads, cfg.feedforward, cfg.dropout, activation="gelu", batch_first=True)
    return nn.TransformerDecoder(layer, cfg.layers)


class MotionVAE(nn.Module):
    """Bone features of a K-frame clip -> a latent motion code -> bone Euler angles of K frames.

    Args:
        config: sizes and the variant.
        feature_dim: D, width of the stage-1 bone features (or G, of the global features, for "no_spatial").
        bones: B (20).
        max_angle_deg: the constraint map's range (stage 1's articulation config).
    """

    def __init__(self, config: MotionVAEConfig, feature_dim: int, bones: int = 20, max_angle_deg: float = 60.0):
        super().__init__()
        if config.variant not in VARIANTS:
            raise ValueError(f"model.variant must be one of {', '.join(VARIANTS)}, got {config.variant!r}")
        if config.width % config.heads:
            raise ValueError(f"model.width ({config.width}) must be a multiple of model.heads ({config.heads})")
        self.config, self.feature_dim, self.bones, self.max_angle_deg = config, int(feature_dim), int(bones), float(max_angle_deg)
        d = config.width
        if config.variant == "per_frame":
            self.per_frame = nn.Sequential(nn.Linear(feature_dim, config.per_frame_hidden), nn.GELU(),
                                           nn.Linear(config.per_frame_hidden, config.per_frame_hidden), nn.GELU(),
                                           nn.Linear(config.per_frame_hidden, 3))
            self._start_at_rest(self.per_frame[-1])
            return
        self.embed = nn.Sequential(nn.Linear(feature_dim, d), nn.GELU(), nn.LayerNorm(d))
        if config.variant == "vae":
            self.bone_feature_query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
            self.spatial_encoder = _encoder(config)
            self.bone_queries = nn.Parameter(torch.randn(1, bones, d) * 0.02)
            self.spatial_decoder = _decoder(config)
            self.to_angles = nn.Linear(d, 3)
        else:  # no spatial transformers: one token per frame carries every bone
            self.to_angles = nn.Linear(d, bones * 3)
        self.mu_query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.sigma_query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.temporal_encoder = _encoder(config)
        self.temporal_decoder = _decoder(config)
        self._start_at_rest(self.to_angles)

    @staticmethod
    def _start_at_rest(linear: nn.Linear) -> None:
        with torch.no_grad():  # start near the rest pose, as stage 1's articulation network does
            linear.weight.mul_(0.01)
            linear.bias.zero_()

    @property
    def generative(self) -> bool:
        """Whether the model has a latent space to sample (not the "per_frame" ablation)."""
        return self.config.variant != "per_frame"

    def _constrain(self, raw: torch.Tensor) -> torch.Tensor:
        return constrain_articulation(raw, max_angle_deg=self.max_angle_deg)

    # ----------------------------------------------------------------- encoder

    def encode(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """features [N, K, B, D] ("vae") or [N, K, G] ("no_spatial") -> (mu, logvar), each [N, d]."""
        if not self.generative:
            raise TypeError("the 'per_frame' variant has no latent space (no VAE)")
        d = self.config.width
        tokens = self.embed(features)  # [N, K, B, d] or [N, K, d]
        if self.config.variant == "vae":
            clips, frames, bones = tokens.shape[:3]
            per_frame = tokens.reshape(clips * frames, bones, d)
            query = self.bone_feature_query.expand(clips * frames, 1, d)
            frame_tokens = self.spatial_encoder(torch.cat([query, per_frame], 1))[:, 0].view(clips, frames, d)  # [N, K, d]
        else:
            frame_tokens = tokens
        clips, frames = frame_tokens.shape[:2]
        sequence = torch.cat([self.mu_query.expand(clips, 1, d), self.sigma_query.expand(clips, 1, d), frame_tokens], 1)
        sequence = sequence + sinusoidal_encoding(frames + 2, d, sequence.dtype, sequence.device)
        out = self.temporal_encoder(sequence)  # [N, K + 2, d]
        return out[:, 0], out[:, 1]

    @staticmethod
    def reparameterise(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """z = mu + exp(logvar / 2) eps, eps ~ N(0, I) (from `generator` when given)."""
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return mu + torch.exp(0.5 * logvar) * eps

    def sample_latents(self, count: int, generator: torch.Generator | None = None, scale: float | None = None) -> torch.Tensor:
        """[count, d] latents z ~ N(0, I) x scale (default `sample_scale`)."""
        scale = self.config.sample_scale if scale is None else scale
        return torch.randn((count, self.config.width), generator=generator) * scale

    # ----------------------------------------------------------------- decoder

    def decode(self, z: torch.Tensor, frames: int | None = None) -> torch.Tensor:
        """z [N, d] -> bone Euler angles [N, K, B, 3] (K = `frames`, default config.frames)."""
        if not self.generative:
            raise TypeError("the 'per_frame' variant has no latent space (no VAE)")
        d, frames = self.config.width, int(frames or self.config.frames)
        clips = z.shape[0]
        time_queries = sinusoidal_encoding(frames, d, z.dtype, z.device).expand(clips, frames, d)
        frame_tokens = self.temporal_decoder(time_queries, z[:, None, :])  # [N, K, d]
        if self.config.variant == "vae":
            memory = frame_tokens.reshape(clips * frames, 1, d)
            bone_tokens = self.spatial_decoder(self.bone_queries.expand(clips * frames, self.bones, d), memory)  # [N K, B, d]
            raw = self.to_angles(bone_tokens).view(clips, frames, self.bones, 3)
        else:
            raw = self.to_angles(frame_tokens).view(clips, frames, self.bones, 3)
        return self._constrain(raw)

    # ----------------------------------------------------------------- training forward

    def forward(self, features: torch.Tensor, generator: torch.Generator | None = None, sample: bool = True) -> dict[str, torch.Tensor]:
        """features [N, K, B, D] (or [N, K, G] for "no_spatial") -> {"angles" [N, K, B, 3], "mu", "logvar" [N, d]}.

        sample: draw z from the posterior (training); False decodes mu (reconstruction at evaluation).
        The "per_frame" variant returns angles only (mu and logvar absent)."""
        if not self.generative:
            return {"angles": self._constrain(self.per_frame(features))}
        mu, logvar = self.encode(features)
        z = self.reparameterise(mu, logvar, generator) if sample else mu
        return {"angles": self.decode(z, features.shape[1]), "mu": mu, "logvar": logvar}
