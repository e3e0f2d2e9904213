"""Image files: linear float inside, sRGB-encoded 8-bit PNG on disk (colour-science)."""

from __future__ import annotations

import os
import warnings

with warnings.catch_warnings():
    # colour-science warns at import that matplotlib (plotting only) is absent.
    warnings.filterwarnings("ignore", message=".*Matplotlib.*")
    import colour
import numpy as np
from PIL import Image

from ponymitsuba.io.atomic import atomic_path


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB(A) floats -> sRGB-encoded uint8; alpha (4th channel) stays linear."""
    linear = np.asarray(linear, dtype=np.float64)
    rgb = np.clip(linear[..., :3], 0.0, 1.0)
    encoded = colour.cctf_encoding(rgb, function="sRGB")
    out = [encoded]
    if linear.shape[-1] == 4:
        out.append(np.clip(linear[..., 3:4], 0.0, 1.0))
    return np.round(np.concatenate(out, axis=-1) * 255.0).astype(np.uint8)


def srgb8_to_linear(encoded: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> linear float64 RGB in [0, 1]."""
    return colour.cctf_decoding(np.asarray(encoded, dtype=np.float64)[..., :3] / 255.0, function="sRGB")


def write_png_srgb(path: str | os.PathLike, linear: np.ndarray) -> None:
    """Write a linear RGB or RGBA float image (H, W, 3|4) as an sRGB PNG, atomically."""
    data = linear_to_srgb8(linear)
    mode = "RGBA" if data.shape[-1] == 4 else "RGB"
    with atomic_path(path) as tmp:
        Image.fromarray(data, mode=mode).save(tmp, format="PNG")


def write_png_u8(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an already-encoded uint8 image (H, W[, C]) as PNG, atomically."""
    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(tmp, format="PNG")
