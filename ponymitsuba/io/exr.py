"""Linear OpenEXR images: RGBA plus depth and normal channels."""

from __future__ import annotations

import os

import numpy as np
import OpenEXR

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import atomic_path

CHANNELS_DOC = """\
R, G, B, A  linear colour, premultiplied by coverage A (A = soft mask)
Z           camera-space depth (distance along the optical axis, OpenCV z), 0 where no surface
N.X N.Y N.Z world-space unit surface normal, 0 where no surface"""


def write_exr(path: str | os.PathLike, rgba: np.ndarray, depth: np.ndarray | None = None, normal: np.ndarray | None = None) -> None:
    """Write (H, W, 4) RGBA and optional (H, W) depth and (H, W, 3) normals as float32 EXR, atomically."""
    channels = {"RGBA": np.ascontiguousarray(rgba, dtype=np.float32)}
    if depth is not None:
        channels["Z"] = np.ascontiguousarray(depth, dtype=np.float32)
    if normal is not None:
        for k, axis in enumerate("XYZ"):
            channels[f"N.{axis}"] = np.ascontiguousarray(normal[..., k], dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(tmp))


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every channel of an EXR file by name (R, G, B, A, Z, N.X, ...) as (H, W) float arrays."""
    if not os.path.isfile(path):
        raise InputError("EXR file not found", path)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            return {name: np.array(channel.pixels) for name, channel in exr.channels().items()}
    except Exception as exc:
        raise InputError(f"cannot read as OpenEXR ({exc})", path) from exc
