"""arvrm-convert-human: dataset contract, skipped clips, resume after a kill, workers, errors."""

import json
import zipfile

import numpy as np
import pytest
import torch
from human_synthetic import (
    CONVERTED,
    TASKS,
    VIDEO_FPS,
    assert_same_dataset,
    convert_config,
    make_ego4d_corpus,
    make_manifest_corpus,
)
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_arvrm.human.clips import read_manifest
from lerobot_arvrm.human.convert import (
    ClipSettings,
    ConvertConfig,
    ConvertError,
    convert,
    convert_clip,
    main,
    make_estimator,
    stage_path,
)
from lerobot_arvrm.human.keypoints import keypoints_from_feature
from lerobot_arvrm.human.video import sample_timestamps
from lerobot_arvrm.resumable import quiet_video_encoders

REPO = "local/human_test"
RES = 64  # the 64 x 48 test videos are squeezed to 64 x 64: columns keep their positions


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_manifest_corpus(tmp_path_factory.mktemp("corpus"))


def _cfg(corpus, output, **overrides) -> ConvertConfig:
    return convert_config(corpus, output, **{"repo_id": REPO, "resolution": RES, **overrides})


@pytest.fixture(scope="module")
def reference(corpus, tmp_path_factory):
    """An uninterrupted conversion of the manifest corpus in the main process."""
    root = tmp_path_factory.mktemp("reference") / "ds"
    return root, convert(_cfg(corpus, root))


def _episodes(ds):
    by_episode = {}
    for i in range(len(ds)):
        item = ds[i]
        by_episode.setdefault(int(item["episode_index"]), []).append(item)
    return [by_episode[e] for e in sorted(by_episode)]


def test_dataset_contract(corpus, reference):
    root, result = reference
    assert (result.num_episodes, result.clips_requested) == (3, 6)
    assert not (root.parent / f".{root.name}.convert-work").exists()
    ds = LeRobotDataset(REPO, root=root)
    assert ds.meta.fps == 3 and ds.meta.robot_type == "human" and ds.num_episodes == 3
    features = ds.meta.features
    assert features["observation.images.ego"]["shape"] == (RES, RES, 3)
    assert features["observation.hand_keypoints"]["shape"] == (126,)  # flat: lerobot-edit-dataset handles it
    names = features["observation.hand_keypoints"]["names"]
    assert names[:4] == ["left_wrist_x", "left_wrist_y", "left_wrist_z", "left_thumb_cmc_x"]
    assert names[63] == "right_wrist_x" and names[-1] == "right_pinky_tip_z" and len(set(names)) == 126
    assert features["observation.hand_present"]["names"] == ["left", "right"]
    assert np.asarray(ds.meta.stats["observation.hand_keypoints"]["mean"]).shape == (126,)

    info = json.loads((root / "meta" / "arvrm_human.json").read_text())
    assert [e["clip_id"] for e in info["episodes"]] == CONVERTED  # the manifest's order
    for episode, frames, clip in zip(info["episodes"], _episodes(ds), CONVERTED, strict=True):
        keypoints, present = corpus["keypoints"][clip]
        assert episode["length"] == len(frames) == len(keypoints)
        assert {f["task"] for f in frames} == {TASKS[clip]}
        stored = keypoints_from_feature(torch.stack([f["observation.hand_keypoints"] for f in frames]).numpy())
        mask = torch.stack([f["observation.hand_present"] for f in frames]).numpy()
        assert stored.dtype == np.float32 and mask.dtype == np.float32
        np.testing.assert_array_equal(mask, present.astype(np.float32))
        np.testing.assert_array_equal(stored[present], keypoints[present])
        np.testing.assert_array_equal(stored[~present], 0.0)
        # the frame on screen at start + k / fps: video frame f has a white bar f pixels wide
        for frame, t in zip(frames, sample_timestamps(episode["start_sec"], episode["end_sec"], 3)):
            image = frame["observation.images.ego"]
            assert image.shape == (3, RES, RES)
            bar_width = int((image.mean(dim=(0, 1)) > 0.9).sum())
            assert abs(bar_width - int(np.floor(t * VIDEO_FPS + 1e-6))) <= 1, (clip, t)

    reasons = info["skipped"]["reasons"]
    assert {r: d["count"] for r, d in reasons.items()} == {
        "video_unreadable": 1,
        "no_hands": 1,
        "video_missing": 1,
        "window_past_video_end": 1,
    }
    assert reasons["video_unreadable"]["examples"][0].startswith("c2: ")
    assert reasons["no_hands"]["examples"] == ["c3: hands in 0/6 frames"]
    assert info["source"]["reader"] == "manifest"
    assert info["estimator"]["name"] == "precomputed"
    assert (info["fps"], info["resolution"]) == (3, RES)


def test_staged_clip_files_store_the_encoded_frames_uncompressed(corpus, tmp_path):
    """The frames are JPEG/PNG already: deflating them again cost more than it saved."""
    clips, _ = read_manifest(corpus["manifest"])
    spec = {"name": "precomputed", "keypoints_dir": str(corpus["keypoints_dir"]), "joint_order": "mediapipe"}
    settings = ClipSettings(fps=3, resolution=RES, min_detection_rate=0.0, image_format="JPEG",
                            clips_dir=str(tmp_path), estimator=spec)  # fmt: skip
    entry = convert_clip(clips[0], make_estimator(spec), settings)
    assert entry["status"] == "converted" and entry["source_size"] == [64, 48]
    with zipfile.ZipFile(stage_path(tmp_path, clips[0].clip_id)) as staged:
        assert {m.compress_type for m in staged.infolist()} == {zipfile.ZIP_STORED}


def test_video_storage(corpus, tmp_path, capfd):
    root = tmp_path / "video"
    quiet_video_encoders()  # as the CLI does
    result = convert(_cfg(corpus, root, video=True, resolution=32, max_clips=2))
    assert result.num_episodes == 2
    # no per-episode muxer chatter, although LeRobot hands logging back to libav's callback
    assert "Starting second pass" not in capfd.readouterr().err
    ds = LeRobotDataset(REPO, root=root)
    assert ds.meta.video_keys == ["observation.images.ego"]
    assert ds[0]["observation.images.ego"].shape == (3, 32, 32)


def test_two_workers_equal_one(corpus, reference, tmp_path):
    root = tmp_path / "ds"
    convert(_cfg(corpus, root, workers=2))
    assert_same_dataset(reference[0], root, REPO)


class Kill(Exception):
    pass


def test_resume_after_kill_gives_identical_dataset(corpus, reference, tmp_path):
    root = tmp_path / "ds"
    work = tmp_path / ".ds.convert-work"
    journaled = []

    def kill_after_two_clips(kind, info):
        journaled.append(info["clip_id"])
        if len(journaled) == 2:
            raise Kill

    with pytest.raises(Kill):
        convert(_cfg(corpus, root), on_event=kill_after_two_clips)
    assert not root.exists()
    journal = work / "journal.jsonl"
    assert len(journal.read_text().splitlines()) == 2
    with open(journal, "ab") as f:  # a torn line, as a kill in the middle of a write leaves
        f.write(b'{"clip_id": "c2", "sta')

    with pytest.raises(
        ConvertError, match=r"interrupted conversion.*fps: 3 \(there\) != 2 \(now\)"
    ):
        convert(_cfg(corpus, root, fps=2))

    def kill_during_build(kind, info):
        if kind == "build_episode":
            raise Kill

    with pytest.raises(Kill):
        convert(_cfg(corpus, root), on_event=kill_during_build)
    assert not root.exists() and (work / "dataset").exists()

    result = convert(_cfg(corpus, root))
    assert (result.clips_run, result.clips_resumed) == (0, 6)
    assert not work.exists()
    assert_same_dataset(reference[0], root, REPO)


def test_existing_output(corpus, reference):
    root, _ = reference
    again = convert(_cfg(corpus, root))
    assert again.already_complete and again.num_episodes == 3
    with pytest.raises(ConvertError, match=r"already exists.*min_detection_rate: 0\.5 \(there\)"):
        convert(_cfg(corpus, root, min_detection_rate=0.9))
    assert LeRobotDataset(REPO, root=root).num_episodes == 3


def test_ego4d_layout(tmp_path):
    ego = make_ego4d_corpus(tmp_path / "ego4d")
    root = tmp_path / "ds"
    result = convert(convert_config(ego, root, repo_id=REPO, resolution=32))
    assert result.num_episodes == 2
    info = json.loads((root / "meta" / "arvrm_human.json").read_text())
    assert [
        (e["clip_id"], e["start_sec"], e["end_sec"], e["length"]) for e in info["episodes"]
    ] == [
        ("vid_a_p1_00000", 0.25, 3.75, 11),
        ("vid_b_p1_00000", 0.0, 3.25, 10),
    ]
    assert [e["task"] for e in info["episodes"]] == [
        "pick up a knife",
        "open the fridge with the left hand",
    ]
    assert {r: d["count"] for r, d in info["skipped"]["reasons"].items()} == {
        "other_person": 1,
        "video_missing": 1,
    }
    ds = LeRobotDataset(REPO, root=root)
    keypoints, present = ego["keypoints"]["vid_b_p1_00000"]
    last = ds[len(ds) - 1]
    np.testing.assert_array_equal(
        keypoints_from_feature(last["observation.hand_keypoints"])[present[-1]], keypoints[-1][present[-1]]
    )


def test_bad_inputs_name_the_file_and_the_fix(corpus, tmp_path, capsys):
    out = ["--output", str(tmp_path / "ds"), "--no-progress", "--estimator", "precomputed"]
    keypoints = ["--keypoints-dir", str(corpus["keypoints_dir"])]

    assert main(["--ego4d-root", str(tmp_path / "nowhere"), *out, *keypoints]) == 2
    assert (
        "--ego4d-root" in (err := capsys.readouterr().err) and "nowhere: no such directory" in err
    )

    (tmp_path / "empty").mkdir()
    assert main(["--ego4d-root", str(tmp_path / "empty"), *out, *keypoints]) == 2
    assert "narration.json" in (err := capsys.readouterr().err) and "--narration-path" in err

    assert main(["--manifest", str(tmp_path / "missing.csv"), *out, *keypoints]) == 2
    err = capsys.readouterr().err
    assert "missing.csv: no such file" in err and "video_path, start_sec, end_sec, text" in err

    bad = tmp_path / "bad.csv"
    bad.write_text("video,start,end\nv.mp4,0,1\n")
    assert main(["--manifest", str(bad), *out, *keypoints]) == 2
    assert "bad.csv: missing columns" in capsys.readouterr().err

    assert main(["--manifest", str(corpus["manifest"]), *out]) == 2
    assert "--keypoints-dir" in capsys.readouterr().err

    # no clip survives: an error that lists why, not an empty dataset
    empty_keypoints = tmp_path / "no_keypoints"
    empty_keypoints.mkdir()
    with pytest.raises(ConvertError, match=r"(?s)No clip was converted.*keypoints_missing: 4"):
        convert(_cfg(corpus, tmp_path / "none", keypoints_dir=empty_keypoints))
    assert not (tmp_path / "ds").exists() and not (tmp_path / "none").exists()


@pytest.mark.slow
def test_sigkill_of_a_ray_run_then_resume_gives_identical_dataset(corpus, reference, tmp_path):
    """The CLI with --backend ray, SIGKILLed once clips are journaled, then rerun: same dataset.

    Workers and backend are not part of the run's fingerprint, so the rerun finishes with the
    local backend; the clips Ray converted must therefore equal the local ones.
    """
    import os
    import signal
    import subprocess
    import sys
    import time

    pytest.importorskip("ray.data")
    root = tmp_path / "ds"
    journal = tmp_path / ".ds.convert-work" / "journal.jsonl"
    args = [
        sys.executable, "-m", "lerobot_arvrm.human.convert", "--manifest", str(corpus["manifest"]),
        "--estimator", "precomputed", "--keypoints-dir", str(corpus["keypoints_dir"]),
        "--output", str(root), "--repo-id", REPO, "--resolution", str(RES), "--no-video",
        "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(
        [*args, "--backend", "ray", "--workers", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if journal.exists() and journal.read_text().count("\n") >= 1:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the conversion ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert not root.exists()
    rerun = subprocess.run(args, capture_output=True, text=True, check=False)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "from the journal" in rerun.stdout
    assert_same_dataset(reference[0], root, REPO)
