"""video.iter_video_frames_at: the frame on screen at each timestamp, whatever it skips decoding."""

import av
import numpy as np
import pytest
from lerobot_arvrm.human.video import (
    PAST_VIDEO_END,
    DecodeCounts,
    VideoReadError,
    iter_video_frames_at,
    read_frames_at,
    resize_frame,
    resize_video_frame,
    sample_timestamps,
)

VIDEO_FPS, SECONDS = 30, 4.0


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """H.264 as x264 makes it by default (B-frames, half of them non-reference, which the reader
    may skip) with a keyframe a second; frame f: a square at x = 2f on grey 40 + f."""
    path = tmp_path_factory.mktemp("video") / "v.mp4"
    width, height = 96, 64
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=VIDEO_FPS)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"g": str(VIDEO_FPS), "bf": "3", "b-pyramid": "normal"}
        for f in range(int(SECONDS * VIDEO_FPS)):
            image = np.full((height, width, 3), 40 + f, dtype=np.uint8)
            x = 2 * f % (width - 8)
            image[20:28, x : x + 8] = 255
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _every_frame(path) -> tuple[np.ndarray, np.ndarray]:
    """Presentation times (s) and RGB pixels of all frames, decoded without skipping anything."""
    with av.open(str(path)) as container:
        frames = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    frames.sort(key=lambda f: f[0])
    return np.array([t for t, _ in frames]), np.stack([rgb for _, rgb in frames])


@pytest.mark.parametrize(
    "start, end, fps",
    [(0.0, 3.5, 3), (0.37, 3.9, 3), (1.0, 2.0, 7), (0.5, 1.5, 30), (2.0, 3.0, 60), (-0.2, 0.5, 3)],
)
def test_frames_are_those_on_screen_bit_for_bit(video, start, end, fps):
    times, pixels = _every_frame(video)
    timestamps = sample_timestamps(start, end, fps)
    # the last frame shown at or before t; before the first frame, the first frame
    expected = np.maximum(np.searchsorted(times, timestamps + 1e-6, side="right") - 1, 0)
    np.testing.assert_array_equal(read_frames_at(video, timestamps), pixels[expected])


def test_frames_shown_at_no_timestamp_are_not_decoded_unless_referenced(video):
    counts = DecodeCounts()
    list(iter_video_frames_at(video, sample_timestamps(0.0, 3.5, 3), counts))
    # at 3 fps of a 30 fps video nine frames in ten are shown at no timestamp; x264 makes about
    # half of its frames non-reference, and those the decoder drops
    assert counts.packets >= 3.5 * VIDEO_FPS
    assert counts.decoded < 0.75 * counts.packets


def test_a_frame_shown_at_several_timestamps_is_yielded_once_decoded(video):
    frames = list(iter_video_frames_at(video, np.array([1.0, 1.01, 1.02, 1.04])))
    assert frames[0] is frames[1] is frames[2] and frames[3] is not frames[2]


def test_past_the_end_after_the_frames_before_it(video):
    last_frame = (SECONDS * VIDEO_FPS - 1) / VIDEO_FPS
    within_last = np.array([last_frame - 0.5, last_frame + 0.5 / VIDEO_FPS])
    assert len(list(iter_video_frames_at(video, within_last))) == 2
    frames = iter_video_frames_at(video, np.array([last_frame - 0.5, last_frame + 0.1]))
    next(frames)
    with pytest.raises(VideoReadError) as error:
        next(frames)
    assert error.value.reason == PAST_VIDEO_END


@pytest.mark.parametrize("size", [32, 64, 160])
def test_resized_from_the_decoder_is_the_frame_squeezed_as_pil_resizes_it(video, size):
    frame = next(iter_video_frames_at(video, np.array([1.0])))
    resized = resize_video_frame(frame, size)
    assert resized.shape == (size, size, 3) and resized.dtype == np.uint8
    reference = resize_frame(frame.to_ndarray(format="rgb24"), size).astype(int)
    # the whole frame squeezed, no crop: pixel for pixel within rounding of the filters
    assert np.abs(resized.astype(int) - reference).mean() < 2.0
