"""Video input: the sharpest frame of every short window, written as an image folder so that the rest of the chain
reads photos as usual (``WS/images/frame_000123.jpg``, the number being the frame's index in the video).

A window is ``video fps / fps`` frames, fractional so that the rate is the one asked for (frame ``i`` is in window
``floor(i / window)``; ``fps`` defaults to :data:`DEFAULT_FPS`, a few frames per second of hand-held motion), widened
so that at most ``max_frames`` windows cover the video. Sharpness is the variance of the
Laplacian of the grey image, the usual blur test; the first frame wins a tie, so a video gives the same frames every
time. Decoding is OpenCV's.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from twoxplat import console
from twoxplat.errors import UsageError, bad_input
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.layout import FRAMES

VIDEO_EXTENSIONS = frozenset({".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"})
DEFAULT_FPS = 3.0  #: frames kept per second of video
DEFAULT_MAX_FRAMES = 300  #: at most this many frames (SfM's cost grows with them)
JPEG_QUALITY = 95
#: Sharpness is judged on a copy whose long side is at most this (blur shows at any scale; decoding dominates).
SHARPNESS_PX = 640


def is_video(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a file with a video extension (:data:`VIDEO_EXTENSIONS`)."""
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of the grey ``frame`` ``[H, W, 3]`` uint8 BGR (higher: sharper)."""
    import cv2

    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    scale = SHARPNESS_PX / max(gray.shape)
    if scale < 1:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def window_length(video_fps: float, video_frames: int, fps: float, max_frames: int) -> float:
    """Frames per window, fractional so that the rate is the one asked for: ``video_fps / fps``, at least 1, and
    at least ``video_frames / max_frames`` so that no more than ``max_frames`` windows cover the video (a frame
    count of 0, unknown, widens nothing; the cap on kept frames still holds). Frame ``i`` is in window
    ``floor(i / window)``."""
    window = max(1.0, video_fps / fps)
    return max(window, video_frames / max_frames) if video_frames > 0 else window


def check_options(fps: float | None, max_frames: int) -> None:
    """Refuse a non-positive or non-finite ``--fps`` and a ``--max-frames`` below 2 (exit 2)."""
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"--fps {fps:g}: must be a positive number of frames per second")
    if max_frames < 2:
        raise UsageError(f"--max-frames {max_frames}: need at least 2 frames")


def extract_frames(video: str | os.PathLike, output: str | os.PathLike, fps: float | None = None,
                   max_frames: int = DEFAULT_MAX_FRAMES, overwrite: bool = False) -> dict:
    """Write the sharpest frame of each window of ``video`` into the folder ``output`` (replaced as a whole, only
    with ``overwrite`` and only if this function wrote it). Returns ``frames`` (names), ``window``, ``video_fps``,
    ``video_frames`` (decoded), ``fps`` (the rate asked for)."""
    import cv2

    check_options(fps, max_frames)
    fps = DEFAULT_FPS if fps is None else fps
    output = check_writable(output, overwrite, is_dir=True, inputs=[video], by=FRAMES)
    cap = cv2.VideoCapture(str(video))
    try:
        ok, frame = cap.read() if cap.isOpened() else (False, None)
        if not ok:
            raise bad_input(video, "cannot decode a frame of this video (not a video, or a codec OpenCV lacks)")
        video_fps = float(cap.get(cv2.CAP_PROP_FPS)) or 30.0  # as the container states them
        video_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        window = window_length(video_fps, video_frames, fps, max_frames)
        names: list[str] = []
        decoded = 0
        with atomic_path(output, overwrite, is_dir=True, by=FRAMES) as tmp, \
                console.progress("reading video", total=video_frames or None, unit="frames") as advance:
            best: tuple[float, int, np.ndarray] | None = None

            def keep(candidate: tuple[float, int, np.ndarray]) -> None:
                name = f"frame_{candidate[1]:06d}.jpg"
                if not cv2.imwrite(str(tmp / name), candidate[2], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
                    raise bad_input(output, f"cannot write {name}")
                names.append(name)

            current = 0  # the window of the frame being read
            while ok and len(names) < max_frames:
                if math.floor(decoded / window) != current:
                    keep(best)
                    best, current = None, math.floor(decoded / window)
                score = sharpness(frame)
                if best is None or score > best[0]:
                    best = (score, decoded, frame)
                decoded += 1
                advance()
                ok, frame = cap.read()
            if best is not None and len(names) < max_frames:
                keep(best)  # the last window (possibly shorter)
            if len(names) < 2:
                raise bad_input(video, f"gives {len(names)} frame at --fps {fps:g}; poses need at least 2")
    finally:
        cap.release()
    console.log(f"{video}: kept the sharpest of every {window:.4g} frames: {len(names)} of {decoded} "
                f"({video_fps:g} fps video) -> {output}")
    return {"frames": names, "window": window, "video_fps": video_fps, "video_frames": decoded, "fps": fps}
