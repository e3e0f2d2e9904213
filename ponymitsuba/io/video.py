"""MP4 previews: uint8 RGB frames -> H.264 through the ffmpeg binary that imageio-ffmpeg ships.

Written atomically (a temporary .mp4 beside the target, renamed on success).
Frame sizes are padded to even numbers, which yuv420p needs.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import atomic_path

__all__ = ["write_mp4"]


def write_mp4(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 10.0) -> None:
    """Write `frames` ([H, W, 3] uint8 each, one size) as an H.264 MP4 at `fps`."""
    import imageio_ffmpeg

    if len(frames) == 0:
        raise InputError("an MP4 needs at least one frame", path)
    height, width = frames[0].shape[:2]
    for i, frame in enumerate(frames):
        if frame.shape != (height, width, 3) or frame.dtype != np.uint8:
            raise InputError(f"frame {i} is {frame.shape} {frame.dtype}, expected ({height}, {width}, 3) uint8", path)
    pad_h, pad_w = height % 2, width % 2
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (width + pad_w, height + pad_h), fps=float(fps), codec="libx264",
            pix_fmt_out="yuv420p", quality=8, macro_block_size=1, ffmpeg_log_level="error",
        )
        writer.send(None)  # start the ffmpeg process
        try:
            for frame in frames:
                writer.send(np.ascontiguousarray(np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")))
        finally:
            writer.close()
