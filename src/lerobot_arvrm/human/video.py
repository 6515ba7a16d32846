"""Frames of a clip at a fixed sampling rate, decoded with PyAV (a LeRobot dependency).

Sampling rule (:func:`sample_timestamps`): a clip ``[start, end)`` sampled at ``fps`` has the
``T = ceil((end - start) * fps)`` timestamps ``start + k / fps``, ``k = 0 .. T-1``. A 3.5 s clip
at 3 fps gives 11 frames, a 1 s clip 3 (``ClipWindowRule``'s numbers). Precomputed keypoint
files must hold one row per such timestamp.

The frame taken for timestamp ``t`` is the one on screen at ``t``: the last frame whose
presentation time is ``<= t`` (times relative to the stream's start, as players show them; a
microsecond of slack absorbs float rounding). For a constant-rate video with frame ``i`` at
``i / video_fps`` that is frame ``floor(t * video_fps)``. A timestamp before the first frame takes
the first frame; one later than the last frame's time plus one frame duration is past the end of
the video (:data:`PAST_VIDEO_END`).

:func:`iter_frames_at` seeks once, to the keyframe before the first timestamp, and decodes forward
to the last one, so a clip costs the decoding of its own span plus at most one GOP; it yields the
frames one by one, so memory does not grow with the clip's length (:func:`read_frames_at` stacks
them).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "PAST_VIDEO_END",
    "UNREADABLE",
    "VideoReadError",
    "iter_frames_at",
    "read_frames_at",
    "resize_frame",
    "resize_frames",
    "sample_timestamps",
]

# Why a clip's frames could not be read (skip reasons of arvrm-convert-human).
UNREADABLE = "video_unreadable"
PAST_VIDEO_END = "window_past_video_end"

_SLACK_SEC = 1e-6


class VideoReadError(Exception):
    """Unreadable clip frames; ``reason`` is :data:`UNREADABLE` or :data:`PAST_VIDEO_END`."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


def sample_timestamps(start_sec: float, end_sec: float, fps: float) -> np.ndarray:
    """float64 ``(T,)``: ``start + k / fps`` for ``k < ceil((end - start) * fps)``."""
    if not end_sec > start_sec:
        raise ValueError(f"need end_sec > start_sec, got [{start_sec}, {end_sec})")
    # round() first: a 3.0 s clip at 3 fps is 9 frames even when 3.0 * 3 comes out as 9.000...1
    count = math.ceil(round((end_sec - start_sec) * fps, 6))
    return start_sec + np.arange(count, dtype=np.float64) / fps


def read_frames_at(path: str | Path, timestamps: np.ndarray) -> np.ndarray:
    """uint8 ``(T, H, W, 3)`` RGB: :func:`iter_frames_at`'s frames, stacked."""
    return np.stack(list(iter_frames_at(path, timestamps)))


def iter_frames_at(path: str | Path, timestamps: np.ndarray) -> Iterator[np.ndarray]:
    """uint8 ``(H, W, 3)`` RGB frames, one per ascending timestamp (s): the frame on screen then.

    Frames keep the video's resolution. Raises :class:`VideoReadError` when the file cannot be
    opened or decoded, has no video stream, or ends before the last timestamp (then after the
    frames before the end were yielded).
    """
    import av

    timestamps = np.asarray(timestamps, dtype=np.float64)
    if timestamps.ndim != 1 or len(timestamps) == 0 or np.any(np.diff(timestamps) < 0):
        raise ValueError(f"timestamps must be a non-empty ascending 1-d array, got {timestamps}")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoReadError(UNREADABLE, f"{path}: no video stream")
            stream = container.streams.video[0]
            yield from _decode_at(container, stream, timestamps, path)
    except av.FFmpegError as e:
        # strerror only: str(e) appends FFmpeg's last log line when av logging is on, and the
        # detail must not depend on the process's logging set-up (runs are compared exactly)
        raise VideoReadError(UNREADABLE, f"{path}: {e.strerror}") from e


def _decode_at(container, stream, timestamps: np.ndarray, path) -> Iterator[np.ndarray]:
    time_base = float(stream.time_base)
    stream_start = (stream.start_time or 0) * time_base
    container.seek(int((stream_start + timestamps[0]) / time_base), stream=stream, backward=True)
    picked = 0  # timestamps served so far
    shown = shown_rgb = None  # the frame on screen before the current one, and its pixels
    shown_time = -math.inf
    for frame in container.decode(stream):
        if frame.time is None:
            continue  # no presentation time: cannot be placed on the timeline
        frame_time = frame.time - stream_start
        while picked < len(timestamps) and frame_time > timestamps[picked] + _SLACK_SEC:
            # `frame` comes after this timestamp, so the frame on screen at it is `shown`
            # (before the first frame: the first frame).
            if shown is None:
                shown, shown_time = frame, frame_time
            if shown_rgb is None:
                shown_rgb = shown.to_ndarray(format="rgb24")
            picked += 1
            yield shown_rgb
        if picked == len(timestamps):
            return
        if shown is not frame:
            shown, shown_rgb, shown_time = frame, None, frame_time
    if shown is None:
        raise VideoReadError(
            UNREADABLE, f"{path}: no decodable frame at or after {timestamps[0]:.3f} s"
        )
    # End of stream: the last frame stays on screen for one frame duration.
    rate = stream.average_rate or stream.guessed_rate
    frame_duration = 1.0 / float(rate) if rate else 0.0
    last_shown_until = shown_time + frame_duration + _SLACK_SEC
    if timestamps[-1] > last_shown_until:
        raise VideoReadError(
            PAST_VIDEO_END,
            f"{path}: the clip needs a frame at {timestamps[-1]:.3f} s but the video ends at "
            f"{last_shown_until:.3f} s",
        )
    last_rgb = shown_rgb if shown_rgb is not None else shown.to_ndarray(format="rgb24")
    for _ in range(len(timestamps) - picked):
        yield last_rgb


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``(T, H, W, 3)`` -> ``(T, size, size, 3)``: each frame as :func:`resize_frame`."""
    return np.stack([resize_frame(frame, size) for frame in frames])


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``(H, W, 3)`` -> ``(size, size, 3)``: the whole frame, squeezed (no crop).

    Keypoint fractions of the frame (``x = u / W``, ``y = v / H``) therefore hold on the
    resized frame too. Antialiased bilinear (PIL), so downscaling by 5x or more does not alias.
    """
    from PIL import Image

    return np.asarray(Image.fromarray(frame).resize((size, size), Image.Resampling.BILINEAR))
