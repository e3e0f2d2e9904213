"""Video clips for training: frames, masks and square crops (SPEC sections 1 and 8).

Two folder layouts are read:

* the project's / public code's layout (SPEC section 8)::

      <seq>/0000000_rgb.png|jpg   the frame, or a crop of it
      <seq>/0000000_mask.png      8-bit mask, >= 128 is foreground
      <seq>/0000000_box.txt       optional: "frame_id x0 y0 w h full_w full_h [sharpness]"

  A file whose size is (full_w, full_h) is a full frame (the project writes
  these; its box is then the mask's bounding box). Otherwise it is a crop of
  the original frame covering the box (x0, y0, w, h) (the public 3DAnimals
  data): at its own size (w, h), or resized with the box's aspect ratio.
  Without a box file the rgb is the full frame.

* the DAVIS layout: ``<seq>/JPEGImages/NNNNN.jpg`` and ``<seq>/Annotations/NNNNN.png``
  (0/255 grey masks, or palette PNGs where any index > 0 is foreground).

Every frame is cropped to a square around its mask's bounding box: side
``max(w, h) * (1 + 2 * margin)``, centred on the box, in full-frame pixels,
extending past the image where needed (padded with 0, which is background for
the mask and black for the image), then resampled to R x R.

Crop-box convention. Pixel coordinates are (u right, v down) with pixel
centres at half-integers, in the crop and in the full frame alike. A crop box
``(x0, y0, side)`` maps crop point (u, v) to the full-frame point
``(x0 + u * side / R, y0 + v * side / R)`` (`crop_to_full`; `full_to_crop` is
its inverse). A horizontally flipped frame (`Frame.flipped`, ``is_flipped``)
keeps the same crop box; mapping back first mirrors ``u -> R - u``
(``flipped=True`` in the helpers).

Image values are linear RGB in [0, 1] (sRGB decoded with colour-science);
masks are {0, 1}; ``dt`` is the distance transform of the target mask's
background: for each background pixel the Euclidean distance, in crop
pixels, to the nearest foreground pixel, divided by R; 0 on the foreground.
``dt_inside`` is its mirror image: each foreground pixel's distance to the
nearest background pixel (the padding past the frame counts as background),
/ R; 0 on the background. The inverse-DT loss (`ponymitsuba.losses`) uses
both: predicted foreground is penalised by ``dt``, missed foreground by
``dt_inside``.

Bad input (missing folder, no frames, an rgb without mask or a mask without
rgb, a corrupt image, mismatched sizes, an empty mask, a malformed box file)
raises `InputError` naming the file; with ``skip_bad=True`` the frame is
skipped with a `SkippedFrameWarning` instead and clips never include it.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from scipy import ndimage

from ponymitsuba.errors import InputError
from ponymitsuba.io.images import srgb8_to_linear

__all__ = [
    "BoxFile",
    "ClipDataConfig",
    "ClipDataset",
    "Frame",
    "FrameFiles",
    "Sequence",
    "SkippedFrameWarning",
    "crop_to_full",
    "full_to_crop",
    "load_sequence",
    "read_box_file",
    "sequence_folders",
    "square_crop_box",
]

_RGB_RE = re.compile(r"^(\d+)_rgb\.(png|jpe?g)$", re.IGNORECASE)
_MASK_RE = re.compile(r"^(\d+)_mask\.png$", re.IGNORECASE)
_BOX_RE = re.compile(r"^(\d+)_box\.txt$", re.IGNORECASE)
_DAVIS_RGB_RE = re.compile(r"^(\d+)\.(jpe?g|png)$", re.IGNORECASE)
_DAVIS_MASK_RE = re.compile(r"^(\d+)\.png$", re.IGNORECASE)

BOX_FORMAT = "frame_id x0 y0 w h full_w full_h [sharpness]"

# sRGB 8-bit -> linear, decoded once by colour-science (the same values, without
# running the transfer function over every pixel of every frame).
_SRGB8_TO_LINEAR = srgb8_to_linear(np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1))[:, 0].astype(np.float32)


class SkippedFrameWarning(UserWarning):
    """A bad frame was skipped (``skip_bad=True``); the message names the file and the reason."""


@dataclass
class ClipDataConfig:
    """How sequences are cropped and cut into clips."""

    resolution: int = 128
    """R: the side of the square crop, in pixels."""

    margin: float = 0.2
    """Crop margin as a fraction of the mask box: side = max(w, h) * (1 + 2 * margin)."""

    clip_length: int = 10
    """K: frames in one clip."""

    stride: int = 1
    """Frame step inside a clip (in units of the folder's frame-index step)."""

    clip_step: int | None = None
    """Step between the first frames of consecutive clips; None = clip_length (no overlap)."""

    flip: float = 0.0
    """Probability of a random horizontal flip of a whole clip (`ClipDataset`)."""

    skip_bad: bool = False
    """Skip bad frames with a warning (and drop the clips that need them) instead of raising."""

    seed: int = 0
    """Clip `i` of a `ClipDataset` draws its flip from a torch Generator seeded with seed + i."""

    verify: bool = True
    """Decode every rgb once at load time, so truncated files are found (and skipped) upfront;
    False only reads the headers, and a truncated rgb then raises when its frame is decoded."""

    def __post_init__(self) -> None:
        if int(self.resolution) != self.resolution or self.resolution < 1:
            raise InputError(f"resolution must be a positive integer, not {self.resolution!r}")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise InputError(f"margin must be >= 0, not {self.margin!r}")
        for name in ("clip_length", "stride"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InputError(f"{name} must be a positive integer, not {value!r}")
        if self.clip_step is not None and (int(self.clip_step) != self.clip_step or self.clip_step < 1):
            raise InputError(f"clip_step must be a positive integer or None, not {self.clip_step!r}")
        if not 0.0 <= self.flip <= 1.0:
            raise InputError(f"flip must be a probability in [0, 1], not {self.flip!r}")
        self.resolution, self.clip_length, self.stride = int(self.resolution), int(self.clip_length), int(self.stride)

    @property
    def start_step(self) -> int:
        """The step between clip starts (clip_step, or clip_length when None)."""
        return int(self.clip_step) if self.clip_step is not None else self.clip_length


# --------------------------------------------------------------------------- geometry


def square_crop_box(box: Iterable[float], margin: float) -> np.ndarray:
    """(x0, y0, w, h) mask box -> (x0, y0, side) square crop centred on it, side = max(w, h) * (1 + 2 margin)."""
    x0, y0, w, h = (float(v) for v in box)
    side = max(w, h) * (1.0 + 2.0 * margin)
    return np.array([x0 + w / 2 - side / 2, y0 + h / 2 - side / 2, side], dtype=np.float64)


def crop_to_full(points_uv, crop_box, resolution: int, flipped: bool = False) -> np.ndarray:
    """Crop pixel coordinates (..., 2) (u, v) -> full-frame (x, y): (x0 + u side / R, y0 + v side / R).

    With ``flipped=True`` the points are in a horizontally flipped crop: u is
    first mirrored to R - u.
    """
    p = np.asarray(points_uv, dtype=np.float64)
    x0, y0, side = (float(v) for v in np.asarray(crop_box, dtype=np.float64).reshape(3))
    u, v = p[..., 0], p[..., 1]
    if flipped:
        u = resolution - u
    scale = side / resolution
    return np.stack([x0 + u * scale, y0 + v * scale], axis=-1)


def full_to_crop(points_xy, crop_box, resolution: int, flipped: bool = False) -> np.ndarray:
    """Full-frame (x, y) (..., 2) -> crop pixel coordinates (u, v); the inverse of `crop_to_full`."""
    p = np.asarray(points_xy, dtype=np.float64)
    x0, y0, side = (float(v) for v in np.asarray(crop_box, dtype=np.float64).reshape(3))
    scale = resolution / side
    u, v = (p[..., 0] - x0) * scale, (p[..., 1] - y0) * scale
    if flipped:
        u = resolution - u
    return np.stack([u, v], axis=-1)


# --------------------------------------------------------------------------- files


@dataclass(frozen=True)
class BoxFile:
    """One parsed ``_box.txt``."""

    path: Path
    source_frame: int
    x0: float
    y0: float
    w: float
    h: float
    full_w: int
    full_h: int
    sharpness: float | None


def read_box_file(path: str | os.PathLike) -> BoxFile:
    """Parse ``frame_id x0 y0 w h full_w full_h [sharpness]`` (one line); InputError naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the box file ({err})", path) from err
    lines = [line for line in text.splitlines() if line.strip()]
    if len(lines) != 1:
        raise InputError(f"malformed box file: expected one line '{BOX_FORMAT}', found {len(lines)} lines", path)
    parts = lines[0].replace(",", " ").split()
    if len(parts) not in (7, 8):
        raise InputError(f"malformed box file: expected 7 or 8 numbers '{BOX_FORMAT}', found {len(parts)}", path)
    values = []
    for part in parts:
        try:
            value = float(part)
        except ValueError:
            raise InputError(f"malformed box file: {part!r} is not a number ('{BOX_FORMAT}')", path) from None
        if not math.isfinite(value):
            raise InputError(f"malformed box file: {part!r} is not finite", path)
        values.append(value)
    fid, x0, y0, w, h, full_w, full_h = values[:7]
    if w <= 0 or h <= 0:
        raise InputError(f"malformed box file: box width and height must be positive, got {w:g} x {h:g}", path)
    if full_w != int(full_w) or full_h != int(full_h) or full_w < 1 or full_h < 1:
        raise InputError(f"malformed box file: full_w, full_h must be positive integers, got {full_w:g} x {full_h:g}", path)
    if fid != int(fid):
        raise InputError(f"malformed box file: frame_id {fid:g} is not an integer", path)
    return BoxFile(path, int(fid), x0, y0, w, h, int(full_w), int(full_h), values[7] if len(values) == 8 else None)


@dataclass(frozen=True)
class FrameFiles:
    """One checked frame: its files, sizes and where its pixels sit in the full frame.

    ``rgb_to_full`` / ``mask_to_full`` are (ox, oy, sx, sy): file pixel
    coordinates (a, b) lie at full-frame (ox + sx a, oy + sy b).
    """

    index: int
    """The frame index from the file name."""
    rgb: Path
    mask: Path
    box: Path | None
    full_size: tuple[int, int]
    """(W, H) of the original frame."""
    rgb_size: tuple[int, int]
    mask_size: tuple[int, int]
    rgb_to_full: tuple[float, float, float, float]
    mask_to_full: tuple[float, float, float, float]
    mask_box: tuple[float, float, float, float]
    """(x0, y0, w, h): the bounding box of the foreground pixels, in full-frame pixels."""
    source_frame: int | None = None
    """frame_id of the box file (the frame in the original video), if any."""
    sharpness: float | None = None


def _image_error(kind: str, err: Exception) -> str:
    return f"cannot decode {kind} ({type(err).__name__}: {err})"


def _image_size(path: Path, decode: bool, kind: str = "image") -> tuple[int, int]:
    try:
        with Image.open(path) as im:
            if decode:
                im.load()
            return tuple(int(v) for v in im.size)
    except Exception as err:  # PIL raises many types for corrupt data
        raise InputError(_image_error(kind, err), path) from err


def _decode_rgb8(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im.convert("RGB"))
    except Exception as err:
        raise InputError(_image_error("image", err), path) from err


def _decode_mask(path: Path) -> np.ndarray:
    """Boolean foreground: >= 128 for grey/RGB masks, index > 0 for palette PNGs, >= 32768 for 16-bit."""
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode == "P":
                return np.asarray(im) > 0
            if im.mode == "1":
                return np.asarray(im).astype(bool)
            if im.mode.startswith("I"):
                return np.asarray(im).astype(np.int64) >= 32768
            return np.asarray(im.convert("L")) >= 128
    except Exception as err:
        raise InputError(_image_error("mask", err), path) from err


def _file_map(size: tuple[int, int], box: BoxFile):
    """(ox, oy, sx, sy) of a file of this size under the box file's rule, or None when it fits neither."""
    if size == (box.full_w, box.full_h):
        return (0.0, 0.0, 1.0, 1.0)
    if size == (round(box.w), round(box.h)):
        return (box.x0, box.y0, box.w / size[0], box.h / size[1])
    return None


def _inspect_frame(index: int, rgb: Path, mask: Path, box_path: Path | None, verify: bool) -> FrameFiles:
    box = read_box_file(box_path) if box_path is not None else None
    rgb_size = _image_size(rgb, verify)
    fg = _decode_mask(mask)
    mask_size = (fg.shape[1], fg.shape[0])
    if not fg.any():
        raise InputError("empty mask (no foreground pixel)", mask)
    if box is None:
        if mask_size != rgb_size:
            raise InputError(f"mask is {mask_size[0]}x{mask_size[1]} but its image {rgb.name} is {rgb_size[0]}x{rgb_size[1]}", mask)
        full_size = rgb_size
        rgb_map = mask_map = (0.0, 0.0, 1.0, 1.0)
    else:
        full_size = (box.full_w, box.full_h)
        rgb_map, mask_map = _file_map(rgb_size, box), _file_map(mask_size, box)
        if rgb_size == mask_size:
            if rgb_map is None:
                # A crop resized to another size, keeping the box's aspect ratio.
                if abs(rgb_size[0] * box.h / box.w - rgb_size[1]) > 1.0:
                    raise InputError(
                        f"image is {rgb_size[0]}x{rgb_size[1]}: neither the full frame {box.full_w}x{box.full_h} "
                        f"nor a crop of the box {box.w:g}x{box.h:g} of {box.path.name}",
                        rgb,
                    )
                rgb_map = (box.x0, box.y0, box.w / rgb_size[0], box.h / rgb_size[1])
            mask_map = rgb_map
        elif rgb_map is None or mask_map is None:
            raise InputError(
                f"mask is {mask_size[0]}x{mask_size[1]} but its image {rgb.name} is {rgb_size[0]}x{rgb_size[1]} "
                f"(and {box.path.name} gives a full frame of {box.full_w}x{box.full_h}, a crop of {box.w:g}x{box.h:g})",
                mask,
            )
    ys, xs = np.nonzero(fg)
    ox, oy, sx, sy = mask_map
    mask_box = (ox + sx * xs.min(), oy + sy * ys.min(), sx * (xs.max() + 1 - xs.min()), sy * (ys.max() + 1 - ys.min()))
    return FrameFiles(
        index=index,
        rgb=rgb,
        mask=mask,
        box=box_path,
        full_size=tuple(int(v) for v in full_size),
        rgb_size=rgb_size,
        mask_size=mask_size,
        rgb_to_full=tuple(float(v) for v in rgb_map),
        mask_to_full=tuple(float(v) for v in mask_map),
        mask_box=tuple(float(v) for v in mask_box),
        source_frame=None if box is None else box.source_frame,
        sharpness=None if box is None else box.sharpness,
    )


def _scan(folder: Path, pattern: re.Pattern, kind: str) -> dict[int, Path]:
    found: dict[int, Path] = {}
    for path in sorted(folder.iterdir()):
        match = pattern.match(path.name)
        if match is None or not path.is_file():
            continue
        index = int(match.group(1))
        if index in found:
            raise InputError(f"two {kind} files for frame {index}: {found[index].name} and {path.name}", path)
        found[index] = path
    return found


def _detect(folder: Path):
    """(layout, rgb files, mask files, box files) by frame index."""
    if not folder.exists():
        raise InputError("no such folder", folder)
    if not folder.is_dir():
        raise InputError("not a folder", folder)
    rgbs = _scan(folder, _RGB_RE, "rgb")
    masks = _scan(folder, _MASK_RE, "mask")
    if rgbs or masks:
        return "frames", rgbs, masks, _scan(folder, _BOX_RE, "box")
    images, annotations = folder / "JPEGImages", folder / "Annotations"
    if images.is_dir() or annotations.is_dir():
        rgbs = _scan(images, _DAVIS_RGB_RE, "rgb") if images.is_dir() else {}
        masks = _scan(annotations, _DAVIS_MASK_RE, "mask") if annotations.is_dir() else {}
        if rgbs or masks:
            return "davis", rgbs, masks, {}
    raise InputError(
        "no frames found (expected NNNNNNN_rgb.png|jpg with NNNNNNN_mask.png, or JPEGImages/NNNNN.jpg with Annotations/NNNNN.png)",
        folder,
    )


# --------------------------------------------------------------------------- frames and sequences


@dataclass
class Frame:
    """One decoded, cropped frame (see the module docstring for the conventions)."""

    image: np.ndarray
    """(R, R, 3) float32 linear RGB in [0, 1]."""
    mask: np.ndarray
    """(R, R) float32 in {0, 1}."""
    dt: np.ndarray
    """(R, R) float32: distance of each background pixel to the nearest foreground pixel / R; 0 on the foreground."""
    dt_inside: np.ndarray
    """(R, R) float32: distance of each foreground pixel to the nearest background pixel / R; 0 on the background."""
    crop_box: np.ndarray
    """(3,) float64 (x0, y0, side) in full-frame pixels: crop (u, v) -> (x0 + u side / R, y0 + v side / R)."""
    full_size: tuple[int, int]
    """(W, H) of the original frame."""
    index: int
    """Frame index from the file name."""
    path: Path
    """The rgb file."""
    mask_path: Path | None = None
    is_flipped: bool = False
    """True when image, mask and dt are mirrored left-right; map crop points back with flipped=True."""

    @property
    def resolution(self) -> int:
        return int(self.mask.shape[0])

    def flipped(self) -> Frame:
        """The horizontally mirrored frame (same crop box; `is_flipped` toggled)."""
        return replace(
            self,
            image=np.ascontiguousarray(self.image[:, ::-1]),
            mask=np.ascontiguousarray(self.mask[:, ::-1]),
            dt=np.ascontiguousarray(self.dt[:, ::-1]),
            dt_inside=np.ascontiguousarray(self.dt_inside[:, ::-1]),
            is_flipped=not self.is_flipped,
        )

    def to_full(self, points_uv) -> np.ndarray:
        """Crop points (u, v) of this frame (flipped or not) -> full-frame (x, y)."""
        return crop_to_full(points_uv, self.crop_box, self.resolution, flipped=self.is_flipped)

    def to_crop(self, points_xy) -> np.ndarray:
        """Full-frame (x, y) -> crop points (u, v) of this frame (flipped or not)."""
        return full_to_crop(points_xy, self.crop_box, self.resolution, flipped=self.is_flipped)


def _region(array: np.ndarray, rect, resolution: int):
    """Cut the pixels around rect = (a0, b0, aw, bh) (file pixels) from array, zero outside it.

    Returns (region, rect relative to the region). The region has a border of
    the resampling filter's support so crop edges see the real neighbours.
    """
    a0, b0, aw, bh = rect
    pad = int(math.ceil(max(aw, bh) / resolution)) + 2
    ix0, iy0 = math.floor(a0) - pad, math.floor(b0) - pad
    ix1, iy1 = math.ceil(a0 + aw) + pad, math.ceil(b0 + bh) + pad
    height, width = array.shape[:2]
    region = np.zeros((iy1 - iy0, ix1 - ix0) + array.shape[2:], dtype=array.dtype)
    sx0, sy0, sx1, sy1 = max(ix0, 0), max(iy0, 0), min(ix1, width), min(iy1, height)
    if sx1 > sx0 and sy1 > sy0:
        region[sy0 - iy0 : sy1 - iy0, sx0 - ix0 : sx1 - ix0] = array[sy0:sy1, sx0:sx1]
    return region, (a0 - ix0, b0 - iy0, a0 - ix0 + aw, b0 - iy0 + bh)


def _resize(channel: np.ndarray, box, resolution: int, resample) -> np.ndarray:
    image = Image.fromarray(np.ascontiguousarray(channel, dtype=np.float32))
    return np.asarray(image.resize((resolution, resolution), resample=resample, box=box), dtype=np.float32)


def _file_rect(crop_box: np.ndarray, to_full) -> tuple[float, float, float, float]:
    x0, y0, side = crop_box
    ox, oy, sx, sy = to_full
    return ((x0 - ox) / sx, (y0 - oy) / sy, side / sx, side / sy)


@dataclass
class Sequence:
    """A checked folder of frames; frames are decoded one at a time by `frame`.

    Positions 0 .. len - 1 index the good frames in frame-index order;
    `indices` gives their frame indices.
    """

    folder: Path
    layout: str
    """Either "frames" (the project's / public code's layout) or "davis"."""
    files: list[FrameFiles]
    config: ClipDataConfig
    timeline: tuple[int, int, int]
    """(first, last, step) of the frame indices found on disk (bad frames included)."""
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    """(file, reason) of the frames skipped with skip_bad."""
    missing: list[int] = field(default_factory=list)
    """Frame indices in the timeline with no file at all."""

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def indices(self) -> list[int]:
        return [f.index for f in self.files]

    def __len__(self) -> int:
        return len(self.files)

    def crop_box(self, i: int, config: ClipDataConfig | None = None) -> np.ndarray:
        """(x0, y0, side) of frame position i, without decoding the image."""
        cfg = config or self.config
        return square_crop_box(self.files[i].mask_box, cfg.margin)

    def frame(self, i: int, config: ClipDataConfig | None = None) -> Frame:
        """Decode, crop and resample the frame at position i."""
        cfg = config or self.config
        files = self.files[i]
        R = cfg.resolution
        box = self.crop_box(i, cfg)

        rgb8 = _decode_rgb8(files.rgb)
        if (rgb8.shape[1], rgb8.shape[0]) != files.rgb_size:
            raise InputError(f"image changed size since the sequence was loaded (now {rgb8.shape[1]}x{rgb8.shape[0]})", files.rgb)
        region, rect = _region(rgb8, _file_rect(box, files.rgb_to_full), R)
        linear = _SRGB8_TO_LINEAR[region]
        image = np.stack([_resize(linear[..., c], rect, R, Image.Resampling.BILINEAR) for c in range(3)], axis=-1)
        image = np.clip(image, 0.0, 1.0)

        fg = _decode_mask(files.mask)
        region, rect = _region(fg.astype(np.float32), _file_rect(box, files.mask_to_full), R)
        coverage = _resize(region, rect, R, Image.Resampling.BOX)
        mask = coverage >= 0.5
        if not mask.any():  # a sliver thinner than a crop pixel: keep its densest pixel
            mask.flat[int(np.argmax(coverage))] = True
        dt = (ndimage.distance_transform_edt(~mask) / R).astype(np.float32)
        # The crop is padded past the frame's border, so the interior distance is to the nearest
        # background pixel of the crop (the padding counts as background).
        dt_inside = (ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1] / R).astype(np.float32)
        return Frame(
            image=image.astype(np.float32),
            mask=mask.astype(np.float32),
            dt=dt,
            dt_inside=dt_inside,
            crop_box=box,
            full_size=files.full_size,
            index=files.index,
            path=files.rgb,
            mask_path=files.mask,
        )

    def clips(self, config: ClipDataConfig | None = None) -> list[list[int]]:
        """Clips as lists of K positions (arguments of `frame`).

        Clip starts run from the first frame index every clip_step index steps;
        a clip holds K frames `stride` index steps apart. A clip that needs a
        missing or skipped frame is dropped (the others keep their places).
        """
        cfg = config or self.config
        first, last, unit = self.timeline
        position = {f.index: p for p, f in enumerate(self.files)}
        step = cfg.stride * unit
        span = (cfg.clip_length - 1) * step
        clips = []
        start = first
        while start + span <= last:
            ids = [start + k * step for k in range(cfg.clip_length)]
            if all(i in position for i in ids):
                clips.append([position[i] for i in ids])
            start += cfg.start_step * unit
        return clips


def load_sequence(folder: str | os.PathLike, config: ClipDataConfig | None = None) -> Sequence:
    """Find, pair and check the frames of one folder (masks are read; rgbs decoded when config.verify)."""
    cfg = config or ClipDataConfig()
    folder = Path(folder)
    layout, rgbs, masks, boxes = _detect(folder)
    all_ids = sorted(set(rgbs) | set(masks))
    files: list[FrameFiles] = []
    skipped: list[tuple[Path, str]] = []
    for index in all_ids:
        try:
            if index not in masks:
                expected = f"{index:07d}_mask.png" if layout == "frames" else f"Annotations/{rgbs[index].stem}.png"
                raise InputError(f"no mask for this frame (expected {expected})", rgbs[index])
            if index not in rgbs:
                raise InputError("mask without an rgb frame", masks[index])
            files.append(_inspect_frame(index, rgbs[index], masks[index], boxes.get(index), cfg.verify))
        except InputError as err:
            if not cfg.skip_bad:
                raise
            warnings.warn(f"skipping frame {index}: {err}", SkippedFrameWarning, stacklevel=2)
            skipped.append((Path(err.path) if err.path else folder, err.problem))
    if not files:
        raise InputError(f"no usable frame ({len(skipped)} bad frames skipped)", folder)

    unit = int(np.gcd.reduce(np.diff(all_ids))) if len(all_ids) > 1 else 1
    first, last = all_ids[0], all_ids[-1]
    present = set(all_ids)
    missing = [i for i in range(first, last + 1, unit) if i not in present]
    if missing:
        shown = ", ".join(map(str, missing[:20])) + (" ..." if len(missing) > 20 else "")
        warnings.warn(f"{folder}: {len(missing)} missing frames (no rgb or mask): {shown}; clips will not span them", stacklevel=2)
    return Sequence(folder, layout, files, cfg, (first, last, unit), skipped, missing)


def sequence_folders(root: str | os.PathLike) -> list[Path]:
    """The folder itself if it holds frames, else its sub-folders that do (sorted)."""
    root = Path(root)
    try:
        _detect(root)
        return [root]
    except InputError:
        if not root.is_dir():
            raise
    found = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        try:
            _detect(sub)
        except InputError:
            continue
        found.append(sub)
    if not found:
        raise InputError("no sequence folder found (neither here nor in its sub-folders)", root)
    return found


# --------------------------------------------------------------------------- dataset


class ClipDataset(torch.utils.data.Dataset):
    """All clips of all sequences, as dicts of stacked tensors.

    Item keys: ``images`` [K, 3, R, R] float32, ``masks`` / ``dts`` / ``dts_inside`` [K, 1, R, R]
    float32 (``dts``: background pixels' distance to the mask; ``dts_inside``: mask pixels' distance
    to the background; both / R), ``crop_boxes`` [K, 3] float32 (x0, y0, side), ``full_sizes`` [K, 2]
    int64 (W, H), ``frame_indices`` [K] int64, ``flipped`` bool scalar (the
    whole clip is mirrored; map crop points back with flipped=True),
    ``sequence`` (folder name) and ``clip`` (the item's index).
    """

    def __init__(self, folders, config: ClipDataConfig | None = None):
        self.config = config or ClipDataConfig()
        if isinstance(folders, (str, os.PathLike)):
            folders = [folders]
        folders = [Path(f) for f in folders]
        if not folders:
            raise InputError("no sequence folders given")
        self.sequences = [load_sequence(f, self.config) for f in folders]
        self.items: list[tuple[int, list[int]]] = []
        cfg = self.config
        for s, sequence in enumerate(self.sequences):
            clips = sequence.clips(cfg)
            if not clips:
                problem = (
                    f"no complete clip of {cfg.clip_length} frames with stride {cfg.stride} "
                    f"({len(sequence)} usable frames, {len(sequence.skipped)} skipped, {len(sequence.missing)} missing)"
                )
                if not cfg.skip_bad:
                    raise InputError(problem, sequence.folder)
                warnings.warn(f"{sequence.folder}: {problem}", SkippedFrameWarning, stacklevel=2)
            self.items.extend((s, clip) for clip in clips)
        if not self.items:
            raise InputError(f"no clip of {cfg.clip_length} frames in any of the {len(folders)} folders", folders[0] if len(folders) == 1 else None)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        if index < 0:
            index += len(self.items)
        if not 0 <= index < len(self.items):
            raise IndexError(f"clip {index} out of range (0 .. {len(self.items) - 1})")
        s, clip = self.items[index]
        sequence = self.sequences[s]
        generator = torch.Generator().manual_seed(int(self.config.seed) + index)
        flip = bool(torch.rand((), generator=generator).item() < self.config.flip)
        frames = [sequence.frame(p, self.config) for p in clip]
        if flip:
            frames = [f.flipped() for f in frames]
        return {
            "images": torch.from_numpy(np.stack([f.image.transpose(2, 0, 1) for f in frames])),
            "masks": torch.from_numpy(np.stack([f.mask[None] for f in frames])),
            "dts": torch.from_numpy(np.stack([f.dt[None] for f in frames])),
            "dts_inside": torch.from_numpy(np.stack([f.dt_inside[None] for f in frames])),
            "crop_boxes": torch.from_numpy(np.stack([f.crop_box for f in frames]).astype(np.float32)),
            "full_sizes": torch.tensor([f.full_size for f in frames], dtype=torch.int64),
            "frame_indices": torch.tensor([f.index for f in frames], dtype=torch.int64),
            "flipped": torch.tensor(flip),
            "sequence": sequence.name,
            "clip": index,
        }
