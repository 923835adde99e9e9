"""RGB frames to a video file: GIF through Pillow, MP4 through PyAV (the optional ``video`` extra).

Frames are encoded as they come, so no episode's frames are ever held in memory.
GIF needs nothing beyond Pillow; it merges consecutive identical frames into one
longer frame.  Its colours are exact up to 256 a frame (a walk has about a dozen; a
grid's scaled tiles have more, which are approximated).  MP4 is H.264 (libx264, in
PyAV's wheels; MPEG-4 part 2 where a build lacks it) in yuv420p at a constant frame
rate: every frame is kept, and frame sizes must be even (600x400 and the grids' are).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image

from analysis.run import AnalysisError, check_output, write_atomically

VIDEO_SUFFIXES = (".gif", ".mp4")
VIDEO_EXTRA = "pip install 'poet-zenoh[video]' (PyAV)"
MP4_CODECS = ("libx264", "mpeg4")
GIF_MAX_FPS = 100  # frame times are whole hundredths of a second
GIF_LONGEST_FRAME_S = 655.35  # and at most 65,535 of them


def check_video_output(out: Path) -> Path:
    """``out`` if a video can be written there: a .gif, or a .mp4 with the extra installed."""
    check_output(out, VIDEO_SUFFIXES, "a video")
    if out.suffix.lower() == ".mp4" and importlib.util.find_spec("av") is None:
        raise AnalysisError(f"{out}: MP4 needs the video extra: {VIDEO_EXTRA}; or write a .gif")
    return out


def write_video(frames: Iterable[np.ndarray], out: Path, fps: Fraction) -> int:
    """Encode ``frames`` (each (H, W, 3) uint8) into ``out`` by its suffix; returns how many there were."""
    check_video_output(out)
    if out.suffix.lower() == ".gif":
        _check_gif_rate(fps)
    counted = _Counted(frames)
    write = _write_mp4 if out.suffix.lower() == ".mp4" else _write_gif
    write_atomically(out, lambda path: write(iter(counted), path, fps))
    return counted.count


class _Counted:
    """An iterable of frames that counts what it hands out."""

    def __init__(self, frames: Iterable[np.ndarray]) -> None:
        self.frames = frames
        self.count = 0

    def __iter__(self) -> Iterator[np.ndarray]:
        for frame in self.frames:
            self.count += 1
            yield frame


def _check_gif_rate(fps: Fraction) -> None:
    """A GIF frame lasts a whole number of hundredths of a second, at most 65,535 of them."""
    if fps > GIF_MAX_FPS:
        raise AnalysisError(
            f"a GIF shows at most {GIF_MAX_FPS} frames a second, not {float(fps):g}: lower --fps"
        )
    if 1 / fps > GIF_LONGEST_FRAME_S:
        raise AnalysisError(
            f"a GIF frame lasts at most {GIF_LONGEST_FRAME_S} s, not {float(1 / fps):g}: "
            "raise --fps or lower --every"
        )


def _write_gif(frames: Iterator[np.ndarray], path: Path, fps: Fraction) -> None:
    # Fast octree quantization: a walk's frames have a dozen colours, which it keeps
    # exactly, in a sixth of the time of Pillow's default median cut (2.4 against 14 ms).
    images = (
        Image.fromarray(frame).quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
        for frame in frames
    )
    first = next(images)
    duration = round(1000 / fps)
    first.save(path, format="GIF", save_all=True, append_images=images, duration=duration, loop=0)


def _write_mp4(frames: Iterator[np.ndarray], path: Path, fps: Fraction) -> None:
    import av

    first = next(frames)
    codec = next(name for name in MP4_CODECS if name in av.codecs_available)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = first.shape[:2]
        stream.pix_fmt = "yuv420p"
        for frame in _chain(first, frames):
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode(None))  # the frames the encoder still holds


def _chain(first: np.ndarray, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    yield first
    yield from rest
