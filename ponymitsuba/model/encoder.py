"""Image encoders: frames -> a feature map (for bone features) and a global feature.

Two encoders share one output (`EncoderOutput`):

* `ConvEncoder` (default): a small convolutional network trained from
  scratch, fast on a CPU.
* `DinoEncoder`: a Vision Transformer whose parameter names match
  facebookresearch/dino and timm ViTs (`patch_embed.proj`, `cls_token`,
  `pos_embed`, `blocks.N.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1,
  mlp.fc2}`, `norm`), so the released DINO checkpoints (e.g.
  `dino_deitsmall8_pretrain.pth`, ViT-S/8) load unchanged. Weights come only
  from a local file named in the config; nothing is downloaded. The patch
  tokens are the feature map, the class token the global feature; the
  positional embedding (trained at 224 px) is interpolated bicubically for
  other input sizes, as DINO does.

Inputs are linear RGB in [0, 1] (`ClipDataset`); both encoders see them sRGB
encoded (the DINO one also ImageNet normalised, as it was trained). With
`input="image+mask"` the conv encoder also takes the frame's mask [F, 1, R, R].
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from ponymitsuba.errors import InputError

__all__ = [
    "ConvEncoder",
    "DinoEncoder",
    "EncoderConfig",
    "EncoderOutput",
    "VIT_ARCHS",
    "VisionTransformer",
    "build_encoder",
    "load_vit_weights",
    "srgb_encode",
]

VIT_ARCHS = {
    # name: (embed_dim, depth, num_heads)
    "vit_tiny": (192, 12, 3),
    "vit_small": (384, 12, 6),
    "vit_base": (768, 12, 12),
}
"""DINO's ViT sizes (vision_transformer.py); the MLP ratio is 4 and qkv has a bias in all."""

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class EncoderConfig:
    """Which image encoder, and its sizes."""

    kind: str = "conv"
    """"conv" (small CNN from scratch) or "dino_vit" (a DINO / timm ViT, optionally pretrained)."""

    input: str = "image"
    """"image": the RGB crop (the public code); "image+mask": the conv encoder also sees the frame's mask as a fourth
    channel (the masks already choose the crops; on small data the silhouette generalises far better across clips)."""

    feature_dim: int = 64
    """Channels of the feature map that bone features sample (after a 1x1 projection)."""

    global_dim: int = 128
    """Size of the global (per-frame) feature."""

    conv_channels: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    """Conv encoder: widths of its stride-2 stages; the feature map comes from the third stage (stride 8)."""

    vit_arch: str = "vit_small"
    """ViT size: one of VIT_ARCHS (vit_tiny, vit_small, vit_base), unless vit_dims overrides it."""

    vit_dims: list[int] | None = None
    """[embed_dim, depth, num_heads] overriding vit_arch (tests use tiny ViTs)."""

    patch_size: int = 8
    """ViT patch size in pixels (DINO ViT-S/8: 8)."""

    vit_base_size: int = 224
    """Input size the ViT's positional embedding was trained at (DINO: 224); other sizes interpolate it."""

    weights: str | None = None
    """Local path of a DINO / timm checkpoint (.pth state dict); None: random initialisation. Never downloaded."""

    freeze: bool = True
    """Keep the ViT's weights fixed (the public code's frozen DINO features); its projections still train."""


@dataclass
class EncoderOutput:
    """What an encoder gives per frame."""

    feature_map: torch.Tensor
    """[F, feature_dim, h, w] spatial features covering the whole crop."""

    global_feature: torch.Tensor
    """[F, global_dim]."""


def srgb_encode(linear: torch.Tensor) -> torch.Tensor:
    """The sRGB transfer function (IEC 61966-2-1) of linear values in [0, 1], differentiable."""
    linear = linear.clamp(0.0, 1.0)
    return torch.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear.clamp_min(0.0031308) ** (1.0 / 2.4) - 0.055)


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


class ConvEncoder(nn.Module):
    """A small CNN: stride-2 conv stages, a stride-8 feature map and a global feature.

    The global feature keeps the spatial layout of the last stage (flattened,
    not pooled): where the parts of the animal are is what tells its viewpoint.
    """

    def __init__(self, config: EncoderConfig, image_size: int):
        super().__init__()
        channels = list(config.conv_channels)
        if len(channels) < 3:
            raise InputError(f"conv_channels needs at least 3 stages (the feature map is at stride 8), got {channels}")
        if config.input not in ("image", "image+mask"):
            raise InputError(f"encoder input must be 'image' or 'image+mask', got {config.input!r}")
        self.uses_mask = config.input == "image+mask"
        stages, previous = [], 4 if self.uses_mask else 3
        for width in channels:
            stages.append(nn.Sequential(
                nn.Conv2d(previous, width, 4, stride=2, padding=1), _group_norm(width), nn.LeakyReLU(0.2),
                nn.Conv2d(width, width, 3, padding=1), _group_norm(width), nn.LeakyReLU(0.2),
            ))
            previous = width
        self.stages = nn.ModuleList(stages)
        self.to_feature_map = nn.Conv2d(channels[2], config.feature_dim, 1)
        last_size = image_size // 2 ** len(channels)
        if last_size < 1:
            raise InputError(f"image size {image_size} is too small for {len(channels)} stride-2 stages")
        self.squeeze = nn.Sequential(nn.Conv2d(channels[-1], 32, 1), nn.LeakyReLU(0.2))
        self.to_global = nn.Sequential(nn.Linear(32 * last_size * last_size, config.global_dim), nn.LeakyReLU(0.2), nn.Linear(config.global_dim, config.global_dim))

    def forward(self, images: torch.Tensor, masks: torch.Tensor | None = None) -> EncoderOutput:
        # images: [F, 3, R, R] linear RGB; masks: [F, 1, R, R] in {0, 1} (input "image+mask")
        x = srgb_encode(images) - 0.5
        if self.uses_mask:
            if masks is None:
                raise InputError("this encoder takes the frames' masks as input (encoder input 'image+mask'); none were given")
            x = torch.cat([x, masks.to(x.dtype) - 0.5], 1)
        feature_map = None
        for index, stage in enumerate(self.stages):
            x = stage(x)
            if index == 2:
                feature_map = self.to_feature_map(x)  # [F, feature_dim, R/8, R/8]
        global_feature = self.to_global(self.squeeze(x).flatten(1))  # [F, global_dim]
        return EncoderOutput(feature_map, global_feature)


# --------------------------------------------------------------------------- ViT (DINO / timm names)


class _PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, embed_dim, patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)  # [F, D, H/p, W/p]


class _Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        frames, tokens, dim = x.shape
        qkv = self.qkv(x).reshape(frames, tokens, 3, self.num_heads, dim // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # [F, heads, T, D/heads]
        return self.proj(out.transpose(1, 2).reshape(frames, tokens, dim))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class VisionTransformer(nn.Module):
    """DINO's `VisionTransformer` without a head: the same parameter names and shapes."""

    def __init__(self, patch_size: int = 8, embed_dim: int = 384, depth: int = 12, num_heads: int = 6, mlp_ratio: float = 4.0, base_size: int = 224):
        super().__init__()
        if embed_dim % num_heads:
            raise InputError(f"ViT embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.patch_size, self.embed_dim = patch_size, embed_dim
        self.base_grid = base_size // patch_size
        self.patch_embed = _PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.base_grid ** 2, embed_dim))
        self.blocks = nn.ModuleList([_Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.trunc_normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def interpolated_pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """[1, 1 + grid_h * grid_w, D]: the positional embedding resampled (bicubic) to a patch grid."""
        if grid_h == grid_w == self.base_grid:
            return self.pos_embed
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        patch_pos = patch_pos.reshape(1, self.base_grid, self.base_grid, self.embed_dim).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos, size=(grid_h, grid_w), mode="bicubic", align_corners=False)
        return torch.cat([cls_pos, patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, self.embed_dim)], 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [F, 3, H, W] (normalised) -> (class token [F, D], patch tokens [F, D, H/p, W/p]), both after the final norm."""
        frames, _, height, width = x.shape
        if height % self.patch_size or width % self.patch_size:
            raise InputError(f"ViT input {height}x{width} is not a multiple of the patch size {self.patch_size}")
        patches = self.patch_embed(x)  # [F, D, h, w]
        grid_h, grid_w = patches.shape[-2:]
        tokens = torch.cat([self.cls_token.expand(frames, -1, -1), patches.flatten(2).transpose(1, 2)], 1)
        tokens = tokens + self.interpolated_pos_embed(grid_h, grid_w)
        for block in self.blocks:
            tokens = block(tokens)
        tokens = self.norm(tokens)
        patch_map = tokens[:, 1:].transpose(1, 2).reshape(frames, self.embed_dim, grid_h, grid_w)
        return tokens[:, 0], patch_map


_WRAPPER_KEYS = ("teacher", "student", "state_dict", "model")
_PREFIXES = ("module.", "backbone.")
_IGNORED_PREFIXES = ("head.", "fc_norm.")  # classification heads of timm / DeiT checkpoints: not part of the features


def _checkpoint_state(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise InputError("ViT weights file not found (weights are only read from a local path, never downloaded)", path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a corrupt file, or not a torch checkpoint
        raise InputError(f"cannot read the ViT weights as a torch state dict ({type(err).__name__}: {err})", path) from err
    for key in _WRAPPER_KEYS:  # a full DINO training checkpoint keeps the weights under 'teacher' / 'student'
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
            break
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError("not a state dict of tensors (expected a DINO / timm ViT .pth)", path)
    cleaned = {}
    for key, value in state.items():
        for prefix in _PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix):]
        cleaned[key] = value
    return cleaned


def load_vit_weights(vit: VisionTransformer, path: str | os.PathLike) -> None:
    """Load a DINO / timm checkpoint into `vit` with a strict key and shape check.

    Accepts a plain state dict, or one wrapped under 'teacher' / 'student' /
    'state_dict' / 'model' with 'module.' / 'backbone.' prefixes (DINO's
    training checkpoints); classification-head keys ('head.*', 'fc_norm.*')
    are ignored. Raises InputError naming the file and listing the missing,
    unexpected and mis-shaped keys.
    """
    path = Path(path)
    state = _checkpoint_state(path)
    state = {k: v for k, v in state.items() if not k.startswith(_IGNORED_PREFIXES)}
    expected = vit.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = sorted(f"{k} (file {tuple(state[k].shape)}, model {tuple(expected[k].shape)})" for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or mismatched:

        def listed(keys):
            return ", ".join(keys[:12]) + (f", ... ({len(keys)} in all)" if len(keys) > 12 else "")

        parts = [f"{name}: {listed(keys)}" for name, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", mismatched)) if keys]
        dims = f"embed_dim {vit.embed_dim}, depth {len(vit.blocks)}, patch {vit.patch_size}"
        raise InputError(f"ViT checkpoint does not match the configured ViT ({dims}): " + "; ".join(parts), path)
    vit.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()}, strict=True)


class DinoEncoder(nn.Module):
    """A DINO / timm ViT: patch tokens -> feature map, class token -> global feature (both projected)."""

    def __init__(self, config: EncoderConfig):
        super().__init__()
        if config.input != "image":
            raise InputError(f"the ViT encoder takes RGB images only (encoder input 'image'), got {config.input!r}")
        if config.vit_dims is not None:
            if len(config.vit_dims) != 3:
                raise InputError(f"vit_dims must be [embed_dim, depth, num_heads], got {config.vit_dims}")
            embed_dim, depth, heads = (int(v) for v in config.vit_dims)
        elif config.vit_arch in VIT_ARCHS:
            embed_dim, depth, heads = VIT_ARCHS[config.vit_arch]
        else:
            raise InputError(f"unknown ViT arch {config.vit_arch!r}; one of {', '.join(VIT_ARCHS)} or set vit_dims")
        self.vit = VisionTransformer(config.patch_size, embed_dim, depth, heads, base_size=config.vit_base_size)
        if config.weights:
            load_vit_weights(self.vit, config.weights)
        self.frozen = bool(config.freeze)
        if self.frozen:
            self.vit.requires_grad_(False)
        self.to_feature_map = nn.Conv2d(embed_dim, config.feature_dim, 1)
        self.to_global = nn.Sequential(nn.Linear(embed_dim, config.global_dim), nn.LeakyReLU(0.2), nn.Linear(config.global_dim, config.global_dim))
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.vit.eval()  # frozen features do not depend on the training mode
        return self

    def forward(self, images: torch.Tensor, masks: torch.Tensor | None = None) -> EncoderOutput:
        # images: [F, 3, R, R] linear RGB -> sRGB -> ImageNet normalised, as DINO was trained (masks unused)
        x = (srgb_encode(images) - self.mean) / self.std
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            cls_token, patch_map = self.vit(x)  # [F, D], [F, D, R/p, R/p]
        return EncoderOutput(self.to_feature_map(patch_map), self.to_global(cls_token))


def build_encoder(config: EncoderConfig, image_size: int) -> nn.Module:
    """The encoder named by `config.kind`, for square inputs of `image_size` pixels."""
    if config.kind == "conv":
        return ConvEncoder(config, image_size)
    if config.kind == "dino_vit":
        if image_size % config.patch_size:
            raise InputError(f"image size {image_size} is not a multiple of the ViT patch size {config.patch_size}")
        return DinoEncoder(config)
    raise InputError(f"unknown encoder kind {config.kind!r}: use 'conv' or 'dino_vit'")
