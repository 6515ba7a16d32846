"""Fault probes of the dataset tools: stale inputs, concurrent tools, outputs that hold inputs,
bad files, dying workers and signals. Each one was a silent data loss or a late traceback.

The conversion is probed on the small manifest corpus of ``human_synthetic`` (each test makes
its own copy, since several edit it); ``slow`` ones start the console script in a subprocess.
"""

import contextlib
import json
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from human_synthetic import (
    MANIFEST_FIELDS,
    assert_same_dataset,
    convert_config,
    make_ego4d_corpus,
    make_manifest_corpus,
    make_video,
    sampled_frames,
    write_keypoints,
)
from kill import Kill, kill_after
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from processes import alive, children, descendants, parent

from lerobot_arvrm.human.convert import ConvertError, convert, main

REPO = "local/human_faults"


@pytest.fixture
def corpus(tmp_path):
    return make_manifest_corpus(tmp_path / "corpus")


def _cfg(corpus, output, **overrides):
    return convert_config(corpus, output, **{"repo_id": REPO, "resolution": 32, **overrides})


# ---------------------------------------------------------------------------------------------
# stale resume (item 1)


def test_resume_reconverts_clips_whose_video_changed(corpus, tmp_path):
    """Re-rendering a video under the same name after a kill: the journaled clips of that video
    are converted again, so the dataset equals an uninterrupted run on the new video."""
    root = tmp_path / "ds"
    with pytest.raises(Kill):
        convert(_cfg(corpus, root), on_event=kill_after(2))  # c0 and c1, both of v0.mp4
    make_video(corpus["manifest"].parent / "videos" / "v0.mp4", size=(96, 72))  # other resolution
    result = convert(_cfg(corpus, root))
    assert result.clips_resumed == 0  # both journaled clips were of the changed video
    convert(_cfg(corpus, tmp_path / "fresh"))
    assert_same_dataset(tmp_path / "fresh", root, REPO)


def test_resume_reconverts_clips_whose_keypoint_file_changed(corpus, tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(Kill):
        convert(_cfg(corpus, root), on_event=kill_after(2))
    write_keypoints(corpus["keypoints_dir"], "c1", sampled_frames(1.5, 3.5), seed=99, hands="all")
    result = convert(_cfg(corpus, root))
    assert result.clips_resumed == 1  # c0 only
    convert(_cfg(corpus, tmp_path / "fresh"))
    assert_same_dataset(tmp_path / "fresh", root, REPO)


def test_finished_output_with_changed_inputs_is_not_nothing_to_do(corpus, tmp_path):
    root = tmp_path / "ds"
    convert(_cfg(corpus, root))
    assert convert(_cfg(corpus, root)).already_complete
    write_keypoints(corpus["keypoints_dir"], "c0", sampled_frames(0.0, 2.0), seed=7)
    with pytest.raises(ConvertError, match=r"inputs that changed since \(1: .*c0\.npz.*--overwrite"):
        convert(_cfg(corpus, root))
    rebuilt = convert(_cfg(corpus, root, overwrite=True))
    assert not rebuilt.already_complete and rebuilt.clips_run == 6


def test_overwrite_discards_the_journal(corpus, tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(Kill):
        convert(_cfg(corpus, root), on_event=kill_after(2))
    result = convert(_cfg(corpus, root, overwrite=True))
    assert (result.clips_run, result.clips_resumed) == (6, 0)


# ---------------------------------------------------------------------------------------------
# tools that delete each other's data (item 4), --overwrite deleting inputs (item 6)


def test_a_second_tool_on_the_same_root_is_refused(corpus, tmp_path):
    """The human corpus generator started on the root a conversion is writing."""
    from lerobot_arvrm.human.corpus import CorpusConfig, CorpusError, make_corpus

    root = tmp_path / "ds"
    refused = []

    def start_the_generator_on_the_same_root(kind, info):
        if not refused:
            cfg = CorpusConfig(root=root, tasks="reach", variants_per_task=1, actions_per_video=1,
                               resolution="64", fps=5.0, workers=1, progress=False)  # fmt: skip
            with pytest.raises(CorpusError, match=r"being written by arvrm-convert-human") as e:
                make_corpus(cfg)
            refused.append(e)

    convert(_cfg(corpus, root), on_event=start_the_generator_on_the_same_root)
    assert refused and LeRobotDataset(REPO, root=root).num_episodes == 3


def test_publish_keeps_a_directory_that_appeared_during_the_run(corpus, tmp_path):
    root = tmp_path / "ds"

    def someone_else_writes_the_root(kind, info):
        if kind == "build_episode" and not root.exists():
            (root / "meta").mkdir(parents=True)
            (root / "meta" / "info.json").write_text("{}")

    with pytest.raises(ConvertError, match="appeared or changed while this job ran"):
        convert(_cfg(corpus, root), on_event=someone_else_writes_the_root)
    assert (root / "meta" / "info.json").read_text() == "{}"


def test_overwrite_never_deletes_the_inputs(corpus, tmp_path):
    corpus_dir = corpus["manifest"].parent
    for output in (corpus_dir, tmp_path):  # the corpus itself, a directory holding it
        with pytest.raises(ConvertError, match="contains the input"):
            convert(_cfg(corpus, output, overwrite=True))
    assert corpus["manifest"].is_file() and (corpus_dir / "videos" / "v0.mp4").is_file()


def test_overwrite_never_deletes_a_foreign_directory(corpus, tmp_path):
    foreign = tmp_path / "thesis"
    foreign.mkdir()
    (foreign / "chapter1.tex").write_text("...")
    with pytest.raises(ConvertError, match="not an arvrm-convert-human output.*even with --overwrite"):
        convert(_cfg(corpus, foreign, overwrite=True))
    assert (foreign / "chapter1.tex").is_file()


# ---------------------------------------------------------------------------------------------
# named errors before the work (item 9)


def _ego4d_args(root, tmp_path):
    return ["--ego4d-root", str(root), "--output", str(tmp_path / "ds"), "--no-progress",
            "--estimator", "precomputed", "--keypoints-dir", str(root / "keypoints")]  # fmt: skip


@pytest.mark.parametrize(
    ("narration", "expected"),
    [
        ('["a list, not an object"]', r"top level must be an object"),
        ('{"vid_a": {"narration_pass_1": ["not", "an", "object"]}}', r"'vid_a' narration_pass_1 must be an object"),
        ('{"vid_a": {"narration_pass_1": {"narrations": [1, 2]}}}', r"narrations\[0\] must be an object"),
        ('{"vid_a": {', r"not a valid Ego4D narration file"),
        ('{"vid_a": {}, "vid_a": {}}', r"duplicate key\(s\) \['vid_a'\]"),
    ],
)
def test_bad_narration_file_is_named(tmp_path, capsys, narration, expected):
    ego = make_ego4d_corpus(tmp_path / "ego4d")
    path = ego["root"] / "v2" / "annotations" / "narration.json"
    path.write_text(narration)
    assert main(_ego4d_args(ego["root"], tmp_path)) == 2
    err = capsys.readouterr().err
    assert str(path) in err
    assert re.search(expected, err), err


def test_latin1_manifest_is_named(corpus, tmp_path, capsys):
    manifest = tmp_path / "clips.csv"
    manifest.write_bytes("video_path,start_sec,end_sec,text\nvideos/v0.mp4,0,2,caf\xe9\n".encode("latin-1"))
    args = ["--manifest", str(manifest), "--output", str(tmp_path / "ds"), "--no-progress",
            "--estimator", "precomputed", "--keypoints-dir", str(corpus["keypoints_dir"])]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(manifest) in err and "not UTF-8" in err


def test_unwritable_output_is_named_before_any_work(corpus, tmp_path):
    if os.getuid() == 0:  # root writes through permission bits; sysfs refuses new files to all
        parent = Path("/sys")
    else:
        parent = tmp_path / "ro"
        parent.mkdir(mode=0o555)
    with pytest.raises(ConvertError, match=r"cannot create the lock file.*must be writable"):
        convert(_cfg(corpus, parent / "ds"))


def test_symlinked_output_is_refused_before_any_work(corpus, tmp_path):
    real = tmp_path / "real"
    convert(_cfg(corpus, real))
    (tmp_path / "link").symlink_to(real)
    work = []
    with pytest.raises(ConvertError, match="symbolic link"):
        convert(_cfg(corpus, tmp_path / "link", fps=2, overwrite=True), on_event=lambda k, i: work.append(i))
    assert work == [] and LeRobotDataset(REPO, root=real).num_episodes == 3


def test_a_killed_pool_worker_is_a_named_error_and_the_rerun_resumes(corpus, tmp_path):
    root = tmp_path / "ds"
    killed = []

    def kill_a_worker(kind, info):
        if not killed:  # the pool's workers are the children of the forkserver, our child
            me = os.getpid()
            workers = {p for p in descendants(me) if parent(p) in children(me)}
            killed.append(min(workers))
            os.kill(killed[0], signal.SIGKILL)

    manifest = _long_manifest(corpus, 60)  # workers still busy when the first clip is in
    with pytest.raises(ConvertError, match=r"a worker process died.*rerun to resume"):
        convert(_cfg(corpus, root, manifest=manifest, workers=2), on_event=kill_a_worker)
    assert killed
    result = convert(_cfg(corpus, root, manifest=manifest, workers=2))
    assert result.clips_resumed >= 1 and result.num_episodes == 60


# ---------------------------------------------------------------------------------------------
# orphaned workers (item 7)


def _long_manifest(corpus, clips: int) -> Path:
    """``clips`` distinct clips of the two good videos (with their keypoint files): far more
    work than the time it takes to signal the conversion."""
    rows = [
        {"clip_id": f"long{i:04d}", "video_path": f"videos/v{i % 2}.mp4", "start_sec": 0.0,
         "end_sec": 3.9, "text": "pick up the cup"}
        for i in range(clips)
    ]  # fmt: skip
    for i, row in enumerate(rows):
        write_keypoints(corpus["keypoints_dir"], row["clip_id"], sampled_frames(0.0, 3.9), seed=i)
    path = corpus["manifest"].parent / "long.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_workers_die_with_the_conversion(corpus, tmp_path, sig):
    """``arvrm-convert-human --workers 2`` signalled mid-run (only its main process, as Slurm or
    the OOM killer do): the forkserver, the resource tracker and the workers all end too."""
    manifest = _long_manifest(corpus, 400)
    journal = tmp_path / ".ds.convert-work" / "journal.jsonl"
    args = [sys.executable, "-m", "lerobot_arvrm.human.convert", "--manifest", str(manifest),
            "--estimator", "precomputed", "--keypoints-dir", str(corpus["keypoints_dir"]),
            "--output", str(tmp_path / "ds"), "--resolution", "32", "--no-video", "--no-progress",
            "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    helpers: set[int] = set()
    try:
        deadline = time.monotonic() + 300
        while proc.poll() is None and time.monotonic() < deadline:
            if journal.exists() and journal.read_text().count("\n") >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the conversion ended before it could be signalled"
        helpers = descendants(proc.pid)
        assert len(helpers) >= 3  # forkserver, resource tracker, workers
        os.kill(proc.pid, sig)
        proc.wait(timeout=120)
        deadline = time.monotonic() + 60  # a bound, not a timing: they exit as soon as they see it
        while any(alive(p) for p in helpers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in helpers if alive(p)], "processes outlived the conversion"
    finally:  # whatever the outcome, leave nothing running (orphans are no descendants)
        for pid in {proc.pid, *helpers, *descendants(proc.pid)}:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


# ---------------------------------------------------------------------------------------------
# readers (items 8, 10) and precomputed keypoints (item 3)


def test_unsafe_ego4d_video_uids_are_skipped(tmp_path):
    from lerobot_arvrm.human.clips import read_ego4d

    ego = make_ego4d_corpus(tmp_path / "ego4d")
    root = ego["root"]
    narration = root / "v2" / "annotations" / "narration.json"
    data = json.loads(narration.read_text())
    metadata = json.loads((root / "ego4d.json").read_text())
    for uid in ("../../escape", "has space", "emoji\U0001f600"):
        data[uid] = data["vid_a"]
        metadata["videos"].append({"video_uid": uid, "duration_sec": 4.0})
        target = root / "v2" / "full_scale" / f"{uid}.mp4"
        target.parent.mkdir(parents=True, exist_ok=True)
        make_video(target)  # the file exists: only the uid itself is the problem
    narration.write_text(json.dumps(data))
    (root / "ego4d.json").write_text(json.dumps(metadata))
    clips, report = read_ego4d(root)
    assert [c.clip_id for c in clips] == ["vid_a_p1_00000", "vid_b_p1_00000"]
    assert report.counts["unsafe_video_uid"] == 3  # one kept narration per unsafe video


def test_true_is_not_a_timestamp(tmp_path):
    from lerobot_arvrm.human.clips import read_ego4d, read_manifest

    ego = make_ego4d_corpus(tmp_path / "ego4d")
    narration = ego["root"] / "v2" / "annotations" / "narration.json"
    data = json.loads(narration.read_text())
    data["vid_b"]["narration_pass_1"]["narrations"][0]["timestamp_sec"] = True
    narration.write_text(json.dumps(data))
    clips, report = read_ego4d(ego["root"])
    assert [c.clip_id for c in clips] == ["vid_a_p1_00000"] and report.counts["bad_narration"] == 1

    corpus = make_manifest_corpus(tmp_path / "m")
    manifest = corpus["manifest"].parent / "bools.jsonl"
    manifest.write_text(json.dumps({"video_path": "videos/v0.mp4", "start_sec": True, "end_sec": 2.0, "text": "x"}) + "\n")
    clips, report = read_manifest(manifest)
    assert clips == [] and report.counts["bad_row"] == 1


def test_control_characters_leave_task_strings():
    from lerobot_arvrm.human.narration import clean_narration

    assert clean_narration("#C C picks\x00 up the\x07 cup\n").text == "pick up the cup"


@pytest.mark.parametrize("z", [1e30, 35.0], ids=["huge", "millimetres"])
def test_precomputed_keypoints_with_bad_z_are_refused(tmp_path, z):
    from lerobot_arvrm.human.estimators import PrecomputedKeypoints

    keypoints, present = write_keypoints(tmp_path, "clip", 4, seed=0, hands="all")
    keypoints[2, 1, 5, 2] = z
    np.savez(tmp_path / "clip.npz", keypoints=keypoints, present=present)
    with pytest.raises(ValueError, match=r"clip\.npz: field 'keypoints' z range .*divide metres by 0\.4"):
        PrecomputedKeypoints(tmp_path).load("clip")


def test_precomputed_non_finite_confidence_is_refused(tmp_path):
    from lerobot_arvrm.human.estimators import PrecomputedKeypoints

    keypoints, present = write_keypoints(tmp_path, "clip", 4, seed=0, hands="all")
    confidence = np.ones((4, 2), dtype=np.float32)
    confidence[1, 0] = np.nan
    np.savez(tmp_path / "clip.npz", keypoints=keypoints, present=present, confidence=confidence)
    with pytest.raises(ValueError, match=r"clip\.npz: field 'confidence' must be in \[0, 1\]"):
        PrecomputedKeypoints(tmp_path).load("clip")


def test_a_long_clip_is_streamed_not_held(tmp_path):
    """A 60 s clip of 640 x 480 video is 180 frames (166 MB) at 3 fps; converting it holds one."""
    import av
    import tracemalloc

    from lerobot_arvrm.human.clips import HumanClip
    from lerobot_arvrm.human.convert import ClipSettings, convert_clip
    from lerobot_arvrm.human.estimators import PrecomputedKeypoints

    video = tmp_path / "long.mp4"
    with av.open(str(video), "w") as container:  # 5 fps keeps the encoding short
        stream = container.add_stream("libx264", rate=5)
        stream.width, stream.height, stream.pix_fmt = 640, 480, "yuv420p"
        for f in range(300):
            image = np.full((480, 640, 3), f % 200, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    write_keypoints(tmp_path / "kp", "long", sampled_frames(0.0, 60.0), seed=0, hands="all")
    spec = {"name": "precomputed", "keypoints_dir": str(tmp_path / "kp"), "joint_order": "mediapipe"}
    settings = ClipSettings(fps=3, resolution=32, min_detection_rate=0.5, image_format="PNG",
                            clips_dir=str(tmp_path / "clips"), estimator=spec)  # fmt: skip
    clip = HumanClip("long", video, 0.0, 60.0, "wave", "wave", "manifest")
    tracemalloc.start()
    try:
        entry = convert_clip(clip, PrecomputedKeypoints(tmp_path / "kp"), settings)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert entry["status"] == "converted" and entry["frames"] == 180
    assert peak < 30 * 2**20, f"{peak / 2**20:.0f} MB held for the clip"


def test_overwrite_never_replaces_another_tools_output_that_shares_its_info_file(tmp_path):
    """Two tools that write the same info file (meta/arvrm_collect.json): one's --overwrite must not
    take the other's finished output for its own."""
    from lerobot_arvrm.job import JobConfig, JobError, ResumableJob
    from lerobot_arvrm.resumable import atomic_write_json

    class Tool(ResumableJob):
        what, error, config_class, info_path, work_suffix, format_version = "output", JobError, JobConfig, "meta/info.json", "work", 1

        def prepare(self):
            return tmp_path / "out"

        def settings(self):
            return {}

        def unit_key(self, entry):
            return entry["unit"]

        def execute(self, work, journal):
            build = work / "build"
            atomic_write_json(build / "data.json", {"made by": self.tool})
            return build, {}, None

        def result_from_info(self, info):
            return None

        def print_summary(self, result, elapsed):
            pass

    class First(Tool):
        tool = "tool-a"

    class Second(Tool):
        tool = "tool-b"

    First(JobConfig(progress=False)).run()
    with pytest.raises(JobError, match=r"is an output of tool-a, not of tool-b.*even with --overwrite"):
        Second(JobConfig(overwrite=True, progress=False)).run()
    assert json.loads((tmp_path / "out" / "data.json").read_text()) == {"made by": "tool-a"}


# ---------------------------------------------------------------------------------------------
# video writing under load


def _long_clip_corpus(root: Path, seconds: float = 20.0) -> dict:
    """One clip of ``seconds`` of video: at the conversion's 5 fps, more frames than LeRobot's
    streaming encoder queues by default (30)."""
    import av

    (root / "videos").mkdir(parents=True)
    with av.open(str(root / "videos" / "long.mp4"), "w") as container:
        stream = container.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for f in range(int(10 * seconds) + 10):
            image = np.full((48, 64, 3), f % 200, dtype=np.uint8)
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())
    write_keypoints(root / "keypoints", "long", sampled_frames(0.0, seconds, fps=5), seed=0, hands="all")
    values = ("long", "videos/long.mp4", 0.0, seconds, "open the drawer")
    (root / "manifest.jsonl").write_text(json.dumps(dict(zip(MANIFEST_FIELDS, values, strict=True))) + "\n")
    return {"manifest": root / "manifest.jsonl", "keypoints_dir": root / "keypoints"}


def _stored_frames(root: Path) -> int:
    import av

    (video,) = root.glob("videos/*/*/*.mp4")
    with av.open(str(video)) as container:
        return sum(1 for packet in container.demux(video=0) if packet.size)


def test_a_stalled_video_encoder_loses_no_frame(tmp_path, monkeypatch):
    """The encoder thread stalls 3 s at an episode's start, as on a loaded machine. LeRobot's
    default queue (30 frames, 0.1 s per put) then dropped about 30 of the clip's 100 frames,
    with only a warning, and the short video was published."""
    from lerobot.datasets import video_utils

    run = video_utils._CameraEncoderThread.run

    def stalled_run(thread):
        time.sleep(3.0)
        run(thread)

    monkeypatch.setattr(video_utils._CameraEncoderThread, "run", stalled_run)
    corpus = _long_clip_corpus(tmp_path / "corpus")
    root = tmp_path / "ds"
    result = convert(_cfg(corpus, root, video=True, fps=5))
    assert result.num_frames == 100
    assert _stored_frames(root) == 100


def test_a_video_that_lost_frames_is_a_named_error_and_is_not_published(tmp_path, monkeypatch):
    """Whatever loses frames on the way to the video file, the dataset is not published with a
    video shorter than its episodes; the error names the file, and the rerun publishes it whole."""
    from lerobot.datasets import video_utils

    feed = video_utils.StreamingVideoEncoder.feed_frame
    calls = iter(range(10**6))

    def lossy_feed(encoder, key, image):
        if next(calls) % 10 != 9:  # every tenth frame lost
            feed(encoder, key, image)

    corpus = _long_clip_corpus(tmp_path / "corpus")
    root = tmp_path / "ds"
    with monkeypatch.context() as patch:
        patch.setattr(video_utils.StreamingVideoEncoder, "feed_frame", lossy_feed)
        with pytest.raises(ConvertError, match=r"frames were lost .*file-000\.mp4: 90 frames, its episodes have 100"):
            convert(_cfg(corpus, root, video=True, fps=5))
    assert not root.exists()
    convert(_cfg(corpus, root, video=True, fps=5))
    assert _stored_frames(root) == 100
