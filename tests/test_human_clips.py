"""Clip readers: the Ego4D layout with its window rule, and CSV/JSONL manifests."""

import csv
import json
import re

import pytest

from lerobot_arvrm.human.clips import ClipWindowRule, SkipReport, read_ego4d, read_manifest

UID_A, UID_B, UID_NO_META, UID_NO_VIDEO = "aaaa-1111", "bbbb-2222", "cccc-3333", "dddd-4444"


def narration(t, text):
    return {
        "timestamp_sec": t,
        "timestamp_frame": round(t * 30),
        "narration_text": text,
        "annotation_uid": "x",
    }


@pytest.fixture
def ego4d_root(tmp_path):
    """A tiny Ego4D download: 4 videos, 2 of them usable, in the CLI's v2 layout."""
    (tmp_path / "v2" / "annotations").mkdir(parents=True)
    (tmp_path / "v2" / "full_scale").mkdir()
    for uid in (UID_A, UID_B, UID_NO_META):
        (tmp_path / "v2" / "full_scale" / f"{uid}.mp4").write_bytes(b"")
    narrations = {
        UID_A: {
            "narration_pass_1": {
                "narrations": [
                    narration(0.2, "#C C picks up a knife"),  # near the start: clipped
                    narration(5.0, "#C C opens the drawer with his left hand"),
                    narration(6.0, "#O man X hands C a cup"),
                    narration(7.0, "#C C moves #unsure"),
                    narration(8.0, ""),
                    narration(9.9, "#C C closes the drawer."),  # near the end: clipped
                    narration(12.0, "#C C walks"),  # past the 10 s video
                ]
            },
            "narration_pass_2": {"narrations": [narration(5.1, "#C C pulls the drawer open")]},
        },
        UID_B: {"narration_pass_1": {"narrations": [narration(2.0, "#C C washes the plate")]}},
        UID_NO_META: {
            "narration_pass_1": {"narrations": [narration(1.0, "#C C cuts an onion")] * 2}
        },
        UID_NO_VIDEO: {"narration_pass_1": {"narrations": [narration(1.0, "#C C stirs the pot")]}},
        "eeee-5555": {"status": "redacted"},  # no narration passes at all
    }
    (tmp_path / "v2" / "annotations" / "narration.json").write_text(json.dumps(narrations))
    videos = [
        {"video_uid": UID_A, "duration_sec": 10.0, "video_metadata": {"fps": 30.0}},
        {"video_uid": UID_B, "video_metadata": {"fps": 30.0, "video_duration_sec": 60.0}},
        {"video_uid": UID_NO_VIDEO, "duration_sec": 30.0},
        {"video_uid": "eeee-5555", "duration_sec": 30.0},
    ]
    (tmp_path / "ego4d.json").write_text(json.dumps({"version": "v2", "videos": videos}))
    return tmp_path


def test_ego4d_clips_texts_and_skip_counts(ego4d_root):
    clips, report = read_ego4d(ego4d_root)
    by_id = {c.clip_id: c for c in clips}
    assert list(by_id) == [
        f"{UID_A}_p1_00000",
        f"{UID_A}_p1_00001",
        f"{UID_A}_p1_00005",
        f"{UID_B}_p1_00000",
    ]
    assert [c.text for c in clips] == [
        "pick up a knife",
        "open the drawer with the left hand",
        "close the drawer",
        "wash the plate",
    ]
    middle = by_id[f"{UID_A}_p1_00001"]
    assert (middle.start_sec, middle.end_sec) == (3.25, 6.75)
    assert middle.raw_text == "#C C opens the drawer with his left hand"
    assert middle.source == "ego4d/narration_pass_1"
    assert middle.video_path == ego4d_root / "v2" / "full_scale" / f"{UID_A}.mp4"
    assert report.kept == 4
    assert dict(report.counts) == {
        "other_person": 1,
        "unsure": 1,
        "empty": 1,
        "timestamp_outside_video": 1,
        "metadata_missing": 2,  # counted per narration
        "video_missing": 1,
        "no_narration_pass": 1,
    }
    assert any(UID_NO_VIDEO in e for e in report.examples["video_missing"])
    assert report.to_dict()["reasons"]["unsure"] == {
        "count": 1,
        "examples": [f"{UID_A}_p1_00003: '#C C moves #unsure'"],
    }
    assert "kept 4 clips, skipped 8" in str(report)


def test_ego4d_window_is_clipped_at_video_start_and_end(ego4d_root):
    clips, _ = read_ego4d(ego4d_root)
    first, last = clips[0], clips[2]
    assert (first.start_sec, first.end_sec) == (0.0, pytest.approx(1.95))
    assert (last.start_sec, last.end_sec) == (pytest.approx(8.15), 10.0)


def test_ego4d_both_passes_and_explicit_paths(ego4d_root, tmp_path_factory):
    other = tmp_path_factory.mktemp("elsewhere")
    (other / "n.json").write_text(
        (ego4d_root / "v2" / "annotations" / "narration.json").read_text()
    )
    (other / "meta.json").write_text((ego4d_root / "ego4d.json").read_text())
    clips, report = read_ego4d(
        "/nonexistent",
        narration_path=other / "n.json",
        metadata_path=other / "meta.json",
        videos_dir=ego4d_root / "v2" / "full_scale",
        passes=("narration_pass_1", "narration_pass_2"),
    )
    assert f"{UID_A}_p2_00000" in {c.clip_id for c in clips}
    assert (
        next(c for c in clips if c.clip_id == f"{UID_A}_p2_00000").source
        == "ego4d/narration_pass_2"
    )
    # Counted per video and pass: pass 2 is missing in 3 videos, the redacted one has neither.
    assert report.counts["no_narration_pass"] == 5
    with pytest.raises(ValueError, match="narration_pass_1"):
        read_ego4d(ego4d_root, passes=("pass_1",))


def test_ego4d_missing_files_say_which_argument_fixes_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="narration_path="):
        read_ego4d(tmp_path)
    (tmp_path / "narration.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="metadata_path="):
        read_ego4d(tmp_path)


def test_clip_ids_are_stable_unique_and_file_name_safe(ego4d_root):
    first, _ = read_ego4d(ego4d_root, passes=("narration_pass_1", "narration_pass_2"))
    again, _ = read_ego4d(
        ego4d_root, passes=("narration_pass_1", "narration_pass_2"), window=ClipWindowRule(2.0, 3.0)
    )
    assert [c.clip_id for c in first] == [
        c.clip_id for c in again
    ]  # the window does not rename clips
    ids = [c.clip_id for c in first]
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", i) for i in ids)


@pytest.mark.parametrize(
    "rule, t, duration, expected",
    [
        (ClipWindowRule(), 5.0, 10.0, (3.25, 6.75)),
        (ClipWindowRule(), 0.5, 10.0, (0.0, 2.25)),  # clipped at the start
        (ClipWindowRule(), 9.5, 10.0, (7.75, 10.0)),  # clipped at the end
        (ClipWindowRule(boundary="shift"), 0.5, 10.0, (0.0, 3.5)),  # shifted, same length
        (ClipWindowRule(boundary="shift"), 9.5, 10.0, (6.5, 10.0)),
        (ClipWindowRule(boundary="shift"), 1.0, 2.0, (0.0, 2.0)),  # longer than the video
        (ClipWindowRule(1.0, 2.0), 5.0, 10.0, (4.0, 7.0)),
        (ClipWindowRule(0.0, 2.0), 0.0, 10.0, (0.0, 2.0)),
    ],
)
def test_window_rule(rule, t, duration, expected):
    span, reason = rule.window(t, duration)
    assert reason is None
    assert span == pytest.approx(expected)


def test_window_rule_skips():
    assert ClipWindowRule().window(10.5, 10.0) == (None, "timestamp_outside_video")
    assert ClipWindowRule().window(-0.1, 10.0) == (None, "timestamp_outside_video")
    assert ClipWindowRule(0.0, 2.0).window(9.5, 10.0) == (None, "window_too_short")
    assert ClipWindowRule(min_duration_sec=0.5).window(0.1, 0.4) == (None, "window_too_short")
    with pytest.raises(ValueError, match="boundary"):
        ClipWindowRule(boundary="pad")
    with pytest.raises(ValueError, match="before_sec"):
        ClipWindowRule(-1.0, 1.0)


ROWS = [
    {"video_path": "videos/a.mp4", "start_sec": "0", "end_sec": "2.5", "text": "Pick up the cup."},
    {
        "video_path": "videos/a.mp4",
        "start_sec": "2.5",
        "end_sec": "4",
        "text": "#C C opens the drawer",
    },
    {
        "video_path": "videos/a.mp4",
        "start_sec": "0.0",
        "end_sec": "2.5",
        "text": "Pick up the cup.",
    },  # repeat
    {
        "video_path": "videos/missing.mp4",
        "start_sec": "0",
        "end_sec": "1",
        "text": "push the button",
    },
    {"video_path": "videos/a.mp4", "start_sec": "3", "end_sec": "1", "text": "turn the dial"},
    {"video_path": "videos/a.mp4", "start_sec": "x", "end_sec": "1", "text": "turn the dial"},
    {"video_path": "videos/a.mp4", "start_sec": "5", "end_sec": "6", "text": "#unsure"},
    {"video_path": "ABSOLUTE", "start_sec": "1", "end_sec": "2", "text": "press the button"},
]


def write_manifest(directory, kind, rows):
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"manifest.{kind}"
    if kind == "csv":
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    else:
        path.write_text("".join(json.dumps(r) + "\n" for r in rows) + "\n")
    return path


@pytest.fixture
def corpus(tmp_path):
    (tmp_path / "corpus" / "videos").mkdir(parents=True)
    (tmp_path / "corpus" / "videos" / "a.mp4").write_bytes(b"")
    (tmp_path / "abs").mkdir()
    (tmp_path / "abs" / "b.mp4").write_bytes(b"")
    rows = [
        dict(r, video_path=str(tmp_path / "abs" / "b.mp4")) if r["video_path"] == "ABSOLUTE" else r
        for r in ROWS
    ]
    return tmp_path, rows


@pytest.mark.parametrize("kind", ["csv", "jsonl"])
def test_manifest(corpus, kind, monkeypatch):
    tmp_path, rows = corpus
    path = write_manifest(tmp_path / "corpus", kind, rows)
    monkeypatch.chdir(tmp_path / "abs")  # relative paths are the manifest's, not the cwd's
    clips, report = read_manifest(path)
    assert [c.text for c in clips] == ["pick up the cup", "open the drawer", "press the button"]
    assert clips[0].video_path == tmp_path / "corpus" / "videos" / "a.mp4"
    assert clips[2].video_path == tmp_path / "abs" / "b.mp4"
    assert (clips[1].start_sec, clips[1].end_sec) == (2.5, 4.0)
    assert all(c.source == "manifest" for c in clips)
    assert dict(report.counts) == {"duplicate": 1, "video_missing": 1, "bad_row": 2, "unsure": 1}
    assert any(f"manifest.{kind}:" in e for e in report.examples["bad_row"])

    ids = [c.clip_id for c in clips]
    assert len(set(ids)) == len(ids) and ids[0].startswith("a-")
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", i) for i in ids)
    # Stable: the same rows in another order, in a moved corpus, give the same ids.
    moved = write_manifest(tmp_path / "moved", kind, rows[::-1])
    (tmp_path / "moved" / "videos").mkdir()
    (tmp_path / "moved" / "videos" / "a.mp4").write_bytes(b"")
    again, _ = read_manifest(moved)
    assert sorted(c.clip_id for c in again) == sorted(ids)


def test_manifest_clip_id_column_and_format_errors(tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"")
    row = {"video_path": "v.mp4", "start_sec": 0, "end_sec": 1, "text": "reach the cup"}
    path = write_manifest(
        tmp_path, "jsonl", [dict(row, clip_id="mine_01"), dict(row, clip_id="bad/id")]
    )
    with open(path, "a") as f:
        f.write("not json\n")
    clips, report = read_manifest(path)
    assert [c.clip_id for c in clips] == ["mine_01"]
    assert report.counts["bad_row"] == 2

    bad_header = tmp_path / "bad.csv"
    bad_header.write_text("video,start,end,text\nv.mp4,0,1,reach\n")
    with pytest.raises(ValueError, match="missing columns.*video_path"):
        read_manifest(bad_header)
    with pytest.raises(ValueError, match=".csv or .jsonl"):
        read_manifest(tmp_path / "m.txt")


def test_skip_report_keeps_a_few_examples():
    report = SkipReport(max_examples=2)
    for i in range(5):
        report.add("empty", f"clip {i}")
    assert report.counts["empty"] == 5 and report.examples["empty"] == ["clip 0", "clip 1"]
