"""Harmonic (Fourier) positional encoding, as PyTorch3D's `HarmonicEmbedding` in the public code."""

from __future__ import annotations

import torch

__all__ = ["harmonic_encoding", "harmonic_size"]


def harmonic_size(inputs: int, harmonics: int, include_input: bool = False) -> int:
    """Width of `harmonic_encoding` of `inputs` numbers."""
    return inputs * (2 * harmonics + (1 if include_input else 0))


def harmonic_encoding(x: torch.Tensor, harmonics: int, include_input: bool = False) -> torch.Tensor:
    """[..., d] -> [..., d * 2 * harmonics] (+ d with include_input).

    Frequencies 2^0 .. 2^(harmonics - 1) (omega_0 = 1); the layout is
    [sin(x_1 f_0), ..., sin(x_d f_{n-1}), cos(...)]: all sines, then all cosines,
    each grouped by input number then frequency.
    """
    frequencies = 2.0 ** torch.arange(harmonics, dtype=x.dtype, device=x.device)  # [n]
    angles = (x[..., :, None] * frequencies).flatten(-2)  # [..., d * n]
    parts = [angles.sin(), angles.cos()] + ([x] if include_input else [])
    return torch.cat(parts, -1)
