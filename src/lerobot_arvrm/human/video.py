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

:func:`iter_video_frames_at` seeks once, to the keyframe before the first timestamp, and decodes
forward to the last one, so a clip costs the decoding of its own span plus at most one GOP. Of
that span it decodes only what the sampled frames need: before decoding, it reads the span's
packets (cheap: no decoding) and marks the frames on screen at the timestamps; every other packet
goes to the decoder with ``skip_frame = NONREF``, so the decoder drops it if no other frame
references it (H.264/HEVC non-reference B-frames: about half of x264's frames). Reference frames
are always decoded, so the sampled frames are bit-identical to a full decode. It yields the frames
one by one, so decoded frames do not pile up (only the span's compressed packets are held); :func:`iter_frames_at` converts them
to RGB arrays and :func:`read_frames_at` stacks those.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import av

__all__ = [
    "PAST_VIDEO_END",
    "UNREADABLE",
    "DecodeCounts",
    "VideoReadError",
    "iter_frames_at",
    "iter_video_frames_at",
    "read_frames_at",
    "resize_frame",
    "resize_frames",
    "resize_video_frame",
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


@dataclass
class DecodeCounts:
    """What :func:`iter_video_frames_at` sent to the decoder and got back, summed over calls."""

    packets: int = 0  # compressed frames sent to the decoder
    decoded: int = 0  # frames it decoded (the others it dropped as not shown and not referenced)


def read_frames_at(path: str | Path, timestamps: np.ndarray) -> np.ndarray:
    """uint8 ``(T, H, W, 3)`` RGB: :func:`iter_frames_at`'s frames, stacked."""
    return np.stack(list(iter_frames_at(path, timestamps)))


def iter_frames_at(path: str | Path, timestamps: np.ndarray) -> Iterator[np.ndarray]:
    """uint8 ``(H, W, 3)`` RGB frames: :func:`iter_video_frames_at`'s, at the video's resolution."""
    previous = previous_rgb = None
    for frame in iter_video_frames_at(path, timestamps):
        if frame is not previous:  # a frame on screen at several timestamps converts once
            previous, previous_rgb = frame, frame.to_ndarray(format="rgb24")
        yield previous_rgb


def iter_video_frames_at(
    path: str | Path, timestamps: np.ndarray, counts: DecodeCounts | None = None
) -> Iterator[av.VideoFrame]:
    """One decoded ``av.VideoFrame`` per ascending timestamp (s): the frame on screen then.

    The frames are the decoder's (pixel format and resolution of the video), not converted, so
    a caller converts each to the sizes it needs in one swscale pass (``frame.to_ndarray``,
    ``frame.reformat``); a frame on screen at several timestamps is yielded as the same object.
    ``counts``, if given, is increased by the packets sent and frames decoded. Raises
    :class:`VideoReadError` when the file cannot be opened or decoded, has no video stream, or
    ends before the last timestamp (then after the frames before the end were yielded).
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
            yield from _decode_at(container, stream, timestamps, path, counts or DecodeCounts())
    except av.FFmpegError as e:
        # strerror only: str(e) appends FFmpeg's last log line when av logging is on, and the
        # detail must not depend on the process's logging set-up (runs are compared exactly)
        raise VideoReadError(UNREADABLE, f"{path}: {e.strerror}") from e


def _read_span(packets: Iterator, timestamps: np.ndarray, time_base: float, stream_start: float):
    """The packets up to the last timestamp, and the pts of the frames on screen at timestamps.

    Reads ``packets`` (demuxed, not decoded) until one decodes after ``timestamps[-1]``: since a
    frame is never shown before it is decoded (pts >= dts), every frame that could be on screen
    at a timestamp is then among those read. Returns ``(read, shown_pts)``; ``shown_pts`` is
    None when a packet lacks a pts or dts (then nothing may be skipped).
    """
    read, pts = [], []
    last = timestamps[-1] + _SLACK_SEC
    for packet in packets:
        read.append(packet)
        if packet.size == 0:  # the end-of-stream packet that flushes the decoder
            break
        if packet.pts is None or packet.dts is None:
            return read, None
        pts.append(packet.pts)
        if packet.dts * time_base - stream_start > last:
            break
    if not pts:
        return read, None
    pts = np.unique(pts)
    times = pts * time_base - stream_start
    # the last frame shown at or before each timestamp; before the first frame, the first frame
    on_screen = np.searchsorted(times, timestamps + _SLACK_SEC, side="right") - 1
    return read, set(pts[np.maximum(on_screen, 0)].tolist())


def _decode_at(
    container, stream, timestamps: np.ndarray, path, counts: DecodeCounts
) -> Iterator[av.VideoFrame]:
    time_base = float(stream.time_base)
    stream_start = (stream.start_time or 0) * time_base
    container.seek(int((stream_start + timestamps[0]) / time_base), stream=stream, backward=True)
    packets = container.demux(stream)
    span, shown_pts = _read_span(packets, timestamps, time_base, stream_start)
    codec = stream.codec_context
    picked = 0  # timestamps served so far
    shown = None  # the frame on screen before the current one
    shown_time = -math.inf
    for packet in itertools.chain(span, packets):
        # A frame shown at no timestamp may be dropped, unless another frame references it.
        skippable = shown_pts is not None and packet.pts is not None and packet.pts not in shown_pts
        codec.skip_frame = "NONREF" if skippable else "DEFAULT"
        counts.packets += packet.size > 0
        for frame in packet.decode():
            counts.decoded += 1
            if frame.time is None:
                continue  # no presentation time: cannot be placed on the timeline
            frame_time = frame.time - stream_start
            while picked < len(timestamps) and frame_time > timestamps[picked] + _SLACK_SEC:
                # `frame` comes after this timestamp, so the frame on screen at it is `shown`
                # (before the first frame: the first frame).
                if shown is None:
                    shown, shown_time = frame, frame_time
                picked += 1
                yield shown
            if picked == len(timestamps):
                return
            shown, shown_time = frame, frame_time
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
    for _ in range(len(timestamps) - picked):
        yield shown


def resize_video_frame(frame: av.VideoFrame, size: int) -> np.ndarray:
    """A decoded frame -> uint8 ``(size, size, 3)`` RGB: the whole frame, squeezed (no crop).

    :func:`resize_frame`'s picture (mean absolute difference ~1 grey level, measured on 1080p and
    256 px H.264 frames) in one swscale pass from the decoder's pixels, without the full-size RGB
    frame: 0.8 ms for a 1080p frame against 9 ms for PIL on its RGB conversion. swscale's bilinear
    filter widens with the downscaling factor, so it does not alias either.
    """
    return frame.reformat(width=size, height=size, format="rgb24", interpolation="BILINEAR").to_ndarray()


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
