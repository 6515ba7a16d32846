"""A tiny human-video corpus generated on the fly: PyAV videos, a manifest, precomputed keypoints.

Video ``i`` shows frame ``f`` as a solid colour with a white bar ``f`` pixels wide, so a test can
tell which frame was decoded. Keypoints are random image fractions with some hands absent.
"""

import json
from pathlib import Path

import numpy as np

VIDEO_FPS = 10
VIDEO_SIZE = (64, 48)  # width, height
SAMPLE_FPS = 3


def make_video(path: Path, seconds: float = 4.0, fps: int = VIDEO_FPS, size=VIDEO_SIZE) -> Path:
    """An H.264 video of ``seconds * fps`` frames; frame ``f`` has a white bar ``f`` px wide."""
    import av

    width, height = size
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for f in range(int(seconds * fps)):
            image = np.zeros((height, width, 3), dtype=np.uint8)
            image[...] = (40 + 3 * f, 90, 160)
            image[:, :f] = 255
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def sampled_frames(start: float, end: float, fps: int = SAMPLE_FPS) -> int:
    """Frames of a clip ``[start, end)`` at ``fps`` (the converter's rule)."""
    from lerobot_arvrm.human.video import sample_timestamps

    return len(sample_timestamps(start, end, fps))


def write_keypoints(directory: Path, clip_id: str, frames: int, seed: int, hands: str = "some"):
    """``<clip_id>.npz``: random canonical keypoints; ``hands`` is "some", "none" or "all"."""
    rng = np.random.default_rng(seed)
    keypoints = rng.uniform(0.05, 0.95, size=(frames, 2, 21, 3)).astype(np.float32)
    if hands == "some":
        present = rng.uniform(size=(frames, 2)) < 0.7
        present[:, 1] = True  # the right hand in every frame: the clip passes the detection rate
    else:
        present = np.full((frames, 2), hands == "all")
    directory.mkdir(parents=True, exist_ok=True)
    np.savez(directory / f"{clip_id}.npz", keypoints=keypoints, present=present)
    return keypoints, present


MANIFEST_FIELDS = ("clip_id", "video_path", "start_sec", "end_sec", "text")
# (clip_id, video, start, end, text, hands): the manifest's clips, in order
MANIFEST_CLIPS = [
    ("c0", "videos/v0.mp4", 0.0, 2.0, "#C C picks up the cup", "some"),
    ("c1", "videos/v0.mp4", 1.5, 3.5, "open the drawer", "all"),
    ("c2", "videos/corrupt.mp4", 0.0, 2.0, "wipe the table", "all"),
    ("c3", "videos/v1.mp4", 0.5, 2.5, "close the drawer", "none"),
    ("c4", "videos/v1.mp4", 1.0, 3.4, "#C C puts the cup on the table", "some"),
    ("c5", "videos/missing.mp4", 0.0, 2.0, "stir the soup", "all"),
    ("c6", "videos/v1.mp4", 3.0, 5.0, "wash the cup", "all"),
]
# c2: video_unreadable, c3: no_hands, c5: video_missing (the reader's), c6: window_past_video_end
CONVERTED = ["c0", "c1", "c4"]
TASKS = {"c0": "pick up the cup", "c1": "open the drawer", "c4": "put the cup on the table"}


def make_manifest_corpus(root: Path) -> dict:
    """Videos, ``manifest.jsonl`` and ``keypoints/`` under ``root``; returns paths and keypoints."""
    make_video(root / "videos" / "v0.mp4")
    make_video(root / "videos" / "v1.mp4")
    (root / "videos" / "corrupt.mp4").write_bytes(b"this is not a video " * 50)
    lines, keypoints = [], {}
    for i, (clip_id, video, start, end, text, hands) in enumerate(MANIFEST_CLIPS):
        values = (clip_id, video, start, end, text)
        lines.append(json.dumps(dict(zip(MANIFEST_FIELDS, values, strict=True))))
        frames = sampled_frames(start, end)
        keypoints[clip_id] = write_keypoints(
            root / "keypoints", clip_id, frames, seed=i, hands=hands
        )
    (root / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    return {
        "manifest": root / "manifest.jsonl",
        "keypoints_dir": root / "keypoints",
        "keypoints": keypoints,
    }


def convert_config(corpus: dict, output: Path, **overrides):
    """The ``ConvertConfig`` of a test conversion of ``corpus``'s clips with their precomputed
    keypoints: PNG frames (lossless, so runs compare pixel for pixel), no progress bars. The
    manifest's clips unless ``corpus`` has an Ego4D ``root``."""
    from lerobot_arvrm.human.convert import ConvertConfig

    source = {"ego4d_root": corpus["root"]} if "root" in corpus else {"manifest": corpus["manifest"]}
    fields = dict(estimator="precomputed", keypoints_dir=corpus["keypoints_dir"], output=output,
                  video=False, progress=False)  # fmt: skip
    return ConvertConfig(**{**source, **fields, **overrides})


def make_ego4d_corpus(root: Path) -> dict:
    """An Ego4D-layout directory: two 4 s videos narrated, a third video without its file."""
    for uid in ("vid_a", "vid_b"):
        make_video(root / "v2" / "full_scale" / f"{uid}.mp4")
    narrations = {
        "vid_a": [(2.0, "#C C picks up a knife"), (3.0, "#O man X hands C a cup")],
        "vid_b": [(1.5, "#C C opens the fridge with his left hand")],
        "vid_c": [(1.0, "#C C closes the door")],
    }
    narration_json = {
        uid: {
            "narration_pass_1": {
                "narrations": [
                    {"timestamp_sec": t, "timestamp_frame": int(t * 30), "narration_text": text}
                    for t, text in entries
                ]
            }
        }
        for uid, entries in narrations.items()
    }
    metadata = {"videos": [{"video_uid": uid, "duration_sec": 4.0} for uid in narrations]}
    (root / "v2" / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "v2" / "annotations" / "narration.json").write_text(json.dumps(narration_json))
    (root / "ego4d.json").write_text(json.dumps(metadata))
    # the default 3.5 s window around t: [0.25, 3.75) for vid_a, [0, 3.25) for vid_b
    clips = {"vid_a_p1_00000": (0.25, 3.75), "vid_b_p1_00000": (0.0, 3.25)}
    keypoints = {
        clip_id: write_keypoints(root / "keypoints", clip_id, sampled_frames(*span), seed=i)
        for i, (clip_id, span) in enumerate(clips.items())
    }
    return {"root": root, "keypoints_dir": root / "keypoints", "keypoints": keypoints}


def assert_same_dataset(a: Path, b: Path, repo_id: str) -> None:
    """Same frames, values and tasks, same metadata and the same meta/arvrm_human.json."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_arvrm.resumable import fingerprint_diff

    da, db = LeRobotDataset(repo_id, root=a), LeRobotDataset(repo_id, root=b)
    assert da.num_episodes == db.num_episodes and len(da) == len(db)
    for i in range(len(da)):
        x, y = da[i], db[i]
        assert x.keys() == y.keys()
        for key in x:
            if isinstance(x[key], torch.Tensor):
                assert torch.equal(x[key], y[key]), (i, key)
            else:
                assert x[key] == y[key], (i, key)
    for name in ("info.json", "stats.json", "arvrm_human.json"):
        meta_a = json.loads((a / "meta" / name).read_text())
        meta_b = json.loads((b / "meta" / name).read_text())
        assert meta_a == meta_b, f"{name}: {fingerprint_diff(meta_a, meta_b)}"
