"""Keypoint extraction end to end (decode, detect, write): today's code against this tree's.

Usage (one core; the machine may be shared, so the variants run interleaved, round by round):

    OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python \\
        benchmarks/bench_keypoint_extraction.py --baseline-ref fd8206c

Every variant is ``convert_clip`` (``arvrm-convert-human``'s per-clip work: decode the frames
sampled at 3 fps, MediaPipe, resize to 256 x 256 + JPEG, atomic npz write) over the same clips, in
a fresh process whose ``PYTHONPATH`` is that variant's source tree: ``today`` is
``git archive --baseline-ref``'s ``src``, ``new video`` / ``new image`` this tree's with
``--mediapipe_mode video`` / ``image``. Clips: the generated corpus (``bench_hand_keypoints``'s,
256 x 256 H.264, 30 fps; generated first if missing), and ``--big-clips`` of them re-encoded at
1920 x 1080 (``bench_hand_keypoints.write_big_copy``). The 256 px runs are scored against the
corpus's ground truth as ``bench_hand_keypoints`` scores them (detection rate, 2-D error).

Also measured, in the same run: a profile of today's path per stage (open + seek, decode, RGB
conversion, landmarker creation, detect, resize + encode, npz write: the same calls as
``convert_clip``, timed one by one) and MediaPipe alone on frames decoded beforehand (the
ceiling of any pipeline around it). The load average is recorded before and after each
measurement.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("GLOG_minloglevel", "2")

SAMPLE_FPS = 3
RESOLUTION = 256
BIG_SIZE = (1920, 1080)
EGO4D_FRAMES = 8_000_000
CORES_PER_NODE = 16
RAY_NODES = (1, 4, 16, 64)
VARIANTS = {  # name: (source tree, MediaPipe running mode; None: today's estimator, no such option)
    "today": ("baseline", None),
    "new video": ("current", "video"),
    "new image": ("current", "image"),
}
STAGES = ("open_seek", "decode", "rgb", "landmarker_create", "detect", "resize_encode", "npz_write")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ---------------------------------------------------------------------------------------------
# worker side: runs with one variant's source tree on sys.path


def _clip_sets(corpus: Path, big_dir: Path, big_clips: int) -> dict[str, list]:
    from bench_hand_keypoints import BIG_LEAD_IN_SEC

    from lerobot_arvrm.human import read_ego4d

    clips, _ = read_ego4d(corpus)
    big = [
        dataclasses.replace(
            c,
            video_path=big_dir / f"{c.clip_id}.mp4",
            start_sec=BIG_LEAD_IN_SEC,
            end_sec=BIG_LEAD_IN_SEC + c.duration_sec,
        )
        for c in clips[:big_clips]
    ]
    return {"256": clips, "1080": big}


def _estimator_spec(running_mode: str | None) -> dict:
    spec = {
        "name": "mediapipe",
        "model_path": None,
        "min_detection_confidence": 0.5,
        "min_presence_confidence": 0.5,
        "min_tracking_confidence": 0.5,
        "mirrored": False,
    }
    return spec if running_mode is None else {**spec, "running_mode": running_mode}


def run_convert(clips, running_mode: str | None, work: Path) -> dict:
    """``convert_clip`` on every clip; seconds, frames and the staged keypoints per clip."""
    from lerobot_arvrm.human.convert import ClipSettings, convert_clip, make_estimator, stage_path

    spec = _estimator_spec(running_mode)
    settings = ClipSettings(SAMPLE_FPS, RESOLUTION, 0.0, "JPEG", str(work / "clips"), spec)
    estimator = make_estimator(spec)
    frames, keypoints = 0, {}
    load_before = _load()
    start = time.perf_counter()
    for clip in clips:
        entry = convert_clip(clip, estimator, settings)
        assert entry["status"] == "converted", entry
        frames += entry["frames"]
    seconds = time.perf_counter() - start
    load_after = _load()
    for clip in clips:
        with np.load(stage_path(settings.clips_dir, clip.clip_id)) as staged:
            keypoints[clip.clip_id] = (staged["keypoints"].tolist(), staged["present"].tolist())
    return {
        "seconds": seconds,
        "frames": frames,
        "frames_per_s": frames / seconds,
        "load_before": load_before,
        "load_after": load_after,
        "keypoints": keypoints,
    }


def profile_today(clips) -> dict:
    """Today's ``convert_clip`` (full decode, PIL resize, a landmarker per clip, deflated npz),
    stage by stage: seconds per stage and frames decoded."""
    import av
    import mediapipe

    from lerobot_arvrm.human.convert import _encode_image, _pack_images, make_estimator
    from lerobot_arvrm.human.video import resize_frame, sample_timestamps
    from lerobot_arvrm.resumable import atomic_write_npz

    estimator = make_estimator(_estimator_spec(None))
    vision = estimator._vision
    seconds = dict.fromkeys(STAGES, 0.0)
    sampled = decoded = 0
    load_before = _load()
    with tempfile.TemporaryDirectory() as tmp:
        for clip in clips:
            timestamps = sample_timestamps(clip.start_sec, clip.end_sec, SAMPLE_FPS)
            t = time.perf_counter()
            container = av.open(str(clip.video_path))
            stream = container.streams.video[0]
            container.seek(int(timestamps[0] / float(stream.time_base)), stream=stream, backward=True)
            seconds["open_seek"] += time.perf_counter() - t
            picked, shown, rgb = 0, None, []
            frames = container.decode(stream)
            while picked < len(timestamps):
                t = time.perf_counter()
                frame = next(frames, None)
                seconds["decode"] += time.perf_counter() - t
                if frame is None:
                    break
                decoded += 1
                while picked < len(timestamps) and frame.time > timestamps[picked] + 1e-6:
                    t = time.perf_counter()
                    rgb.append((shown or frame).to_ndarray(format="rgb24"))
                    seconds["rgb"] += time.perf_counter() - t
                    picked += 1
                shown = frame
            container.close()
            rgb += [shown.to_ndarray(format="rgb24")] * (len(timestamps) - picked)
            t = time.perf_counter()
            landmarker = vision.HandLandmarker.create_from_options(
                vision.HandLandmarkerOptions(**estimator._options)
            )
            seconds["landmarker_create"] += time.perf_counter() - t
            for i, frame in enumerate(rgb):
                t = time.perf_counter()
                image = mediapipe.Image(image_format=mediapipe.ImageFormat.SRGB, data=frame)
                landmarker.detect_for_video(image, round(1000 * i / SAMPLE_FPS))
                seconds["detect"] += time.perf_counter() - t
            t = time.perf_counter()
            landmarker.close()
            seconds["landmarker_create"] += time.perf_counter() - t
            t = time.perf_counter()
            files = [_encode_image(resize_frame(frame, RESOLUTION), "JPEG") for frame in rgb]
            seconds["resize_encode"] += time.perf_counter() - t
            t = time.perf_counter()
            staged = _pack_images(files)
            staged.update(keypoints=np.zeros((len(rgb), 2, 21, 3), np.float32))
            atomic_write_npz(Path(tmp) / f"{clip.clip_id}.npz", staged)
            seconds["npz_write"] += time.perf_counter() - t
            sampled += len(rgb)
    return {
        "ms_per_frame": {k: 1000 * v / sampled for k, v in seconds.items()},
        "frames": sampled,
        "decoded_per_sampled_frame": decoded / sampled,
        "load_before": load_before,
        "load_after": _load(),
    }


def mediapipe_alone(clips) -> dict:
    """MediaPipe on frames decoded beforehand: video mode (a landmarker per clip, as
    ``convert_clip`` uses it) and image mode (one landmarker), frames/s."""
    from lerobot_arvrm.human import MediaPipeHandEstimator
    from lerobot_arvrm.human.video import DecodeCounts, iter_video_frames_at, read_frames_at
    from lerobot_arvrm.human.video import sample_timestamps

    per_clip = [read_frames_at(c.video_path, sample_timestamps(c.start_sec, c.end_sec, SAMPLE_FPS))
                for c in clips]  # fmt: skip
    frames = sum(len(f) for f in per_clip)
    out = {"frames": frames}
    for mode in ("video", "image"):
        estimator = MediaPipeHandEstimator(running_mode=mode)
        estimator.estimate(per_clip[0][:1], SAMPLE_FPS)  # image mode: its landmarker is made
        load_before = _load()
        start = time.perf_counter()
        for clip_frames in per_clip:
            estimator.estimate(clip_frames, SAMPLE_FPS)
        out[mode] = {
            "frames_per_s": frames / (time.perf_counter() - start),
            "load_before": load_before,
            "load_after": _load(),
        }
    counts = DecodeCounts()
    for clip in clips:
        timestamps = sample_timestamps(clip.start_sec, clip.end_sec, SAMPLE_FPS)
        list(iter_video_frames_at(clip.video_path, timestamps, counts))
    out["new_decode"] = {
        "packets_per_sampled_frame": counts.packets / frames,
        "decoded_per_sampled_frame": counts.decoded / frames,
    }
    return out


def worker(task: dict) -> dict:
    sets = _clip_sets(Path(task["corpus"]), Path(task["big_dir"]), task["big_clips"])
    clips = sets[task["set"]]
    if task["kind"] == "convert":
        with tempfile.TemporaryDirectory() as tmp:
            return run_convert(clips, task["running_mode"], Path(tmp))
    if task["kind"] == "profile":
        return profile_today(clips)
    return mediapipe_alone(clips)


# ---------------------------------------------------------------------------------------------
# parent side


def _run_task(src: Path, task: dict) -> dict:
    """``task`` in a new process on ``src`` (same affinity, niceness and environment)."""
    env = {**os.environ, "PYTHONPATH": f"{src}{os.pathsep}{Path(__file__).parent}"}
    done = subprocess.run(
        [sys.executable, __file__, "--worker", json.dumps(task)],
        env=env,
        capture_output=True,
        text=True,
    )
    if done.returncode:
        raise RuntimeError(f"{task}: exit {done.returncode}\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _accuracy(corpus: Path, clips, keypoints: dict) -> dict:
    from bench_hand_keypoints import _ground_truth, _score, _summary

    from lerobot_arvrm.human.estimators import HandKeypoints
    from lerobot_arvrm.human.video import sample_timestamps

    scores = []
    for clip in clips:
        points, present = (np.array(a) for a in keypoints[clip.clip_id])
        hands = HandKeypoints(
            keypoints=points.astype(np.float32),
            present=present.astype(bool),
            confidence=present.astype(np.float32),
        )
        timestamps = sample_timestamps(clip.start_sec, clip.end_sec, SAMPLE_FPS)
        gt_present, xy = _ground_truth(corpus, clip, timestamps)
        scores.append(_score(hands, gt_present, xy * RESOLUTION, RESOLUTION, RESOLUTION))
    summary = _summary(scores, RESOLUTION)
    keep = ("frames", "gt_hands", "detection_rate", "detection_rate_any_label",
            "false_per_100_frames", "handedness_accuracy", "error_px")  # fmt: skip
    return {k: summary[k] for k in keep}


def _hours(frames_per_s_per_core: float, cores: int) -> float:
    return EGO4D_FRAMES / (frames_per_s_per_core * cores) / 3600


def _markdown(report: dict) -> str:
    m = report["machine"]
    lines = [
        "# Keypoint extraction end to end (decode, detect, write), one core",
        "",
        f"Command: `{report['command']}`",
        "",
        (
            f"Machine: {m['cpu']}, affinity {m['affinity']} (one core), a shared machine: load "
            f"average {m['load_start']} at the start, {m['load_end']} at the end (per "
            "measurement in the JSON). "
            f"Baseline (`today`): `{report['baseline_ref']}`; `new`: this tree. mediapipe "
            f"{report['versions']['mediapipe']}, av {report['versions']['av']}. Sampling "
            f"{SAMPLE_FPS} fps, staged frames {RESOLUTION} x {RESOLUTION} JPEG, "
            f"{report['rounds']} interleaved rounds; frames/s is the median over rounds."
        ),
        "",
        "## End to end (`convert_clip`), sampled frames/s per core",
        "",
        "| clips | " + " | ".join(VARIANTS) + " | MediaPipe alone (video / image) |",
        "|---|" + "---:|" * (len(VARIANTS) + 1),
    ]
    for name, r in report["sets"].items():
        ceiling = r["mediapipe_alone"]
        lines.append(
            f"| {r['label']} | "
            + " | ".join(f"{r['convert'][v]['median_frames_per_s']:.1f}" for v in VARIANTS)
            + f" | {ceiling['video']['frames_per_s']:.1f} / {ceiling['image']['frames_per_s']:.1f} |"
        )
    lines += ["", "Per round (frames/s, load average before the run):", ""]
    for name, r in report["sets"].items():
        for v in VARIANTS:
            rounds = ", ".join(
                f"{x['frames_per_s']:.1f} ({x['load_before'][0]})" for x in r["convert"][v]["rounds"]
            )
            lines.append(f"- {r['label']}, {v}: {rounds}")
    lines += [
        "",
        "## Today's path per stage (ms per sampled frame)",
        "",
        "| clips | " + " | ".join(STAGES) + " | total | frames decoded per sampled frame |",
        "|---|" + "---:|" * (len(STAGES) + 2),
    ]
    for name, r in report["sets"].items():
        p = r["profile_today"]
        total = sum(p["ms_per_frame"].values())
        lines.append(
            f"| {r['label']} | "
            + " | ".join(f"{p['ms_per_frame'][s]:.2f}" for s in STAGES)
            + f" | {total:.2f} | {p['decoded_per_sampled_frame']:.1f} |"
        )
    lines += [""]
    for name, r in report["sets"].items():
        d = r["mediapipe_alone"]["new_decode"]
        lines.append(
            f"New decode, {r['label']}: {d['packets_per_sampled_frame']:.1f} packets sent and "
            f"{d['decoded_per_sampled_frame']:.1f} frames decoded per sampled frame."
        )
    acc = report["sets"]["256"]["accuracy"]
    lines += [
        "",
        "## Accuracy against ground truth (256 px corpus, 3 fps)",
        "",
        "| variant | frames | detected (label ok) | detected (any label) | false / 100 frames | "
        "handedness acc. | 2-D err px median / mean / p90 |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for v in VARIANTS:
        a = acc[v]
        e = a["error_px"]
        lines.append(
            f"| {v} | {a['frames']} | {100 * a['detection_rate']:.1f}% | "
            f"{100 * a['detection_rate_any_label']:.1f}% | {a['false_per_100_frames']:.2f} | "
            f"{100 * a['handedness_accuracy']:.1f}% | {e['median']} / {e['mean']} / {e['p90']} |"
        )
    lines += [
        "",
        f"## Projected wall time for Ego4D's {EGO4D_FRAMES / 1e6:.0f}M sampled frames",
        "",
        (
            "Per-core rate x cores, perfect scaling over independent clips (each worker converts "
            "whole clips; nothing is shared but the journal). `--backend local --workers 16`: 16 "
            "processes on one machine. `--backend ray --workers W`: a Ray Data actor pool of W "
            "actors (`num_cpus=1` each), each building one estimator and running `convert_clip` "
            "clip by clip, so a node of C cores runs C actors: N nodes of 16 cores = 16 N workers. "
            "Not included: reading the clip list, the driver's journal, and the final dataset "
            "build (one process, after the conversion)."
        ),
        "",
        "| clips | variant | 16 cores | " + " | ".join(f"Ray, {n} x 16 cores" for n in RAY_NODES) + " |",
        "|---|---|---:|" + "---:|" * len(RAY_NODES),
    ]
    for name, r in report["sets"].items():
        for v in VARIANTS:
            rate = r["convert"][v]["median_frames_per_s"]
            lines.append(
                f"| {r['label']} | {v} | {_hours(rate, CORES_PER_NODE):.1f} h | "
                + " | ".join(f"{_hours(rate, CORES_PER_NODE * n):.2f} h" for n in RAY_NODES)
                + " |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--corpus", type=Path, default=Path("outputs/hand_keypoints_corpus"))
    p.add_argument("--baseline-ref", default="fd8206c", help="git ref of today's code")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--big-clips", type=int, default=6)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/keypoint_extraction"))
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return

    from importlib.metadata import version

    from bench_hand_keypoints import write_big_copy
    from provenance import cpu_name, src_at

    from lerobot_arvrm.human import read_ego4d

    load_start = _load()
    if not (args.corpus / "ego4d.json").is_file():
        from lerobot_arvrm.human.corpus import CorpusConfig, make_corpus

        make_corpus(CorpusConfig(root=args.corpus, workers=1))
    clips, _ = read_ego4d(args.corpus)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sources = {"baseline": src_at(args.baseline_ref, tmp), "current": Path(__file__).resolve().parents[1] / "src"}
        big_dir = tmp / "big"
        big_dir.mkdir()
        for clip in clips[: args.big_clips]:
            write_big_copy(clip, BIG_SIZE, big_dir / f"{clip.clip_id}.mp4")
        base_task = {"corpus": str(args.corpus.absolute()), "big_dir": str(big_dir), "big_clips": args.big_clips}
        labels = {"256": f"256 x 256, {len(clips)} clips", "1080": f"1920 x 1080, {args.big_clips} clips"}
        sets = {}
        for name in ("256", "1080"):
            task = {**base_task, "set": name}
            sets[name] = {
                "label": labels[name],
                "profile_today": _run_task(sources["baseline"], {**task, "kind": "profile"}),
                "mediapipe_alone": _run_task(sources["current"], {**task, "kind": "mediapipe_alone"}),
                "convert": {v: {"rounds": []} for v in VARIANTS},
            }
            print(name, json.dumps(sets[name]["profile_today"]), json.dumps(sets[name]["mediapipe_alone"]), flush=True)
        for round_index in range(args.rounds):
            for name in ("256", "1080"):
                for v, (source, mode) in VARIANTS.items():
                    task = {**base_task, "set": name, "kind": "convert", "running_mode": mode}
                    r = _run_task(sources[source], task)
                    keypoints = r.pop("keypoints")
                    if round_index == 0 and name == "256":
                        sets[name].setdefault("accuracy", {})[v] = _accuracy(args.corpus, clips, keypoints)
                    sets[name]["convert"][v]["rounds"].append(r)
                    print(round_index, name, v, json.dumps(r), flush=True)
        for r in sets.values():
            for v in VARIANTS:
                c = r["convert"][v]
                c["median_frames_per_s"] = float(np.median([x["frames_per_s"] for x in c["rounds"]]))
    affinity = sorted(os.sched_getaffinity(0))
    report = {
        "command": " ".join(
            ["OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1 taskset -c", ",".join(map(str, affinity)),
             ".venv/bin/python benchmarks/bench_keypoint_extraction.py", *map(shlex.quote, sys.argv[1:])]
        ),  # fmt: skip
        "machine": {"cpu": cpu_name(), "affinity": affinity, "load_start": load_start, "load_end": _load()},
        "versions": {pkg: version(pkg) for pkg in ("mediapipe", "av")},
        "baseline_ref": args.baseline_ref,
        "rounds": args.rounds,
        "sets": sets,
        "projection_hours": {
            name: {
                v: {
                    "16_cores": _hours(r["convert"][v]["median_frames_per_s"], CORES_PER_NODE),
                    **{f"ray_{n}x16": _hours(r["convert"][v]["median_frames_per_s"], CORES_PER_NODE * n)
                       for n in RAY_NODES},  # fmt: skip
                }
                for v in VARIANTS
            }
            for name, r in sets.items()
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    markdown = _markdown(report)
    args.out.with_suffix(".md").write_text(markdown)
    print(markdown)


if __name__ == "__main__":
    main()
