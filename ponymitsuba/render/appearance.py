"""Appearance around the renderer, in torch: backgrounds, compositing, textures.

The renderer returns premultiplied colour and coverage over a black
background, so compositing over any background is one differentiable line
(`composite`). Textures are sampled at the vertices (`texture_to_vertex_albedo`):
the renderer interpolates per-vertex albedo, so a texture's detail is
limited by the mesh's vertex density, and the texture gets gradients through
torch's bilinear sampling.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from ponymitsuba.errors import InputError


def composite(images: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """[B, H, W, 4] premultiplied RGBA over a background -> [B, H, W, 3].

    background: [3] flat colour, [H, W, 3] image or [B, H, W, 3] per frame (linear RGB).
    """
    background = torch.as_tensor(background, dtype=images.dtype, device=images.device)
    if background.shape[-1] != 3 or background.dim() not in (1, 3, 4):
        raise InputError(f"background must be [3], [H, W, 3] or [B, H, W, 3], got {tuple(background.shape)}")
    if background.dim() >= 3 and tuple(background.shape[-3:-1]) != tuple(images.shape[1:3]):
        raise InputError(f"background is {tuple(background.shape[-3:-1])} pixels, images are {tuple(images.shape[1:3])}")
    return images[..., :3] + (1.0 - images[..., 3:4]) * background


def vertical_gradient(height: int, width: int, top, bottom) -> torch.Tensor:
    """[H, W, 3] linear RGB blending from `top` (first row) to `bottom` (last row)."""
    t = torch.linspace(0.0, 1.0, height)[:, None, None]
    return ((1.0 - t) * torch.as_tensor(top, dtype=torch.float32) + t * torch.as_tensor(bottom, dtype=torch.float32)).expand(height, width, 3).contiguous()


def load_background(path: str | os.PathLike, height: int, width: int) -> torch.Tensor:
    """An image file (sRGB PNG/JPEG, or linear EXR) as [H, W, 3] linear RGB, resized to H x W."""
    from PIL import Image, UnidentifiedImageError

    from ponymitsuba.io.images import srgb8_to_linear

    if not os.path.isfile(path):
        raise InputError("background image not found", path)
    try:
        with Image.open(path) as image:
            rgb = np.asarray(image.convert("RGB").resize((width, height), Image.BILINEAR))
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"cannot read the background image ({exc})", path) from exc
    return torch.tensor(srgb8_to_linear(rgb), dtype=torch.float32)


def texture_to_vertex_albedo(texture: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of an [Ht, Wt, 3] linear texture at per-vertex uv [V, 2] -> [V, 3].

    uv in [0, 1]^2 with v = 0 at the top row (image convention); differentiable
    w.r.t. the texture (and the uvs).
    """
    if texture.dim() != 3 or texture.shape[-1] != 3:
        raise InputError(f"texture must be [H, W, 3], got {tuple(texture.shape)}")
    if uv.dim() != 2 or uv.shape[-1] != 2:
        raise InputError(f"uv must be [V, 2], got {tuple(uv.shape)}")
    grid = (uv.to(texture.dtype) * 2.0 - 1.0)[None, :, None, :]  # [1, V, 1, 2], x then y in [-1, 1]
    sampled = torch.nn.functional.grid_sample(texture.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return sampled[0, :, :, 0].T  # [V, 3]
