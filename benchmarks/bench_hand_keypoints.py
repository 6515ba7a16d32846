"""MediaPipe HandLandmarker vs exact ground truth, on the generated egocentric corpus.

Usage (CPU; the throughput numbers are for the cores the process may use, so pin it):

    MUJOCO_GL=egl taskset -c 0 nice .venv/bin/python benchmarks/bench_hand_keypoints.py

If ``--corpus`` (default ``outputs/hand_keypoints_corpus``) holds no corpus, the default demo
corpus (all tasks, 3 variants, 256x256, 30 fps, ``--seed``) is generated there first with
``arvrm-make-human-corpus``'s code, ``--workers`` processes.

The clips are what ``arvrm-convert-human`` would read (``read_ego4d``, default +-1.75 s window);
each clip is sampled at ``--sample-fps`` (the paper samples Ego4D at 3 fps; 30 is every frame),
decoded with the converter's ``read_frames_at`` and run through ``MediaPipeHandEstimator``
(defaults: confidences 0.5, a fresh VIDEO-mode tracker per clip), at the corpus resolution and
with the frames resized to ``--eval-size`` (224). Ground truth is the corpus's
``ground_truth/<video_uid>.npz`` row of the frame on screen at each timestamp.

Metrics, per hand-frame (one hand in one frame):

* detection rate: GT-present hand-frames whose hand (same slot, left/right) MediaPipe reports;
  "any label": reported in either slot at the right place.
* false detections: reported hands at no GT hand's place (mean joint distance over 20% of the
  image side), per 100 frames.
* handedness accuracy: reported hands at a GT hand's place whose slot is that hand.
* 2-D error: per joint, pixels between MediaPipe's landmark and ground truth, over reported
  hands at a GT hand's place (either label); also as % of the image side.
* throughput: sampled frames per second of decode + estimate in this single process; the
  projection for Ego4D's 8M sampled frames assumes clips spread over N such workers with no
  other cost. ``--big-size`` repeats the throughput with frames upscaled to a 1080p H.264 stream
  (Ego4D's full-scale videos are ~1080p; decoding them costs more than the corpus's 256x256).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's per-landmarker log lines

EGO4D_FRAMES = 8_000_000  # the paper's pretraining set: 800k clips, 8M frames at 3 fps
WORKERS = (1, 8, 64, 256)
MATCH_RADIUS = 0.2  # of the image side: a reported hand farther from every GT hand is false


def _score(hands, present, pixels, width, height) -> dict:
    """Counts and per-joint errors of one clip. ``pixels`` (T, 2, 21, 2) GT at this size."""
    from lerobot_arvrm.human.keypoints import HANDS, NUM_HANDS

    counts = defaultdict(int)
    errors = []
    est_px = hands.keypoints[..., :2] * [width, height]
    side = max(width, height)
    for t in range(len(present)):
        counts["frames"] += 1
        counts["gt_hands"] += int(present[t].sum())
        counts["detected_same_label"] += int((present[t] & hands.present[t]).sum())
        for hand, name in enumerate(HANDS):
            counts[f"gt_{name}"] += int(present[t, hand])
            counts[f"detected_{name}"] += int(present[t, hand] & hands.present[t, hand])
        # each reported hand goes to the nearest GT hand, if it is near enough
        matched_gt = set()
        for e in range(NUM_HANDS):
            if not hands.present[t, e]:
                continue
            counts["reported"] += 1
            distances = {
                g: np.linalg.norm(est_px[t, e] - pixels[t, g], axis=-1).mean()
                for g in range(NUM_HANDS)
                if present[t, g]
            }
            g = min(distances, key=distances.get) if distances else None
            if g is None or distances[g] > MATCH_RADIUS * side or g in matched_gt:
                counts["false"] += 1
                continue
            matched_gt.add(g)
            counts["matched"] += 1
            counts["label_correct"] += int(g == e)
            errors.append(np.linalg.norm(est_px[t, e] - pixels[t, g], axis=-1))
        counts["detected_any_label"] += len(matched_gt)
    return {"counts": dict(counts), "errors": errors}


def _summary(scores: list[dict], side: int) -> dict:
    counts = defaultdict(int)
    for s in scores:
        for k, v in s["counts"].items():
            counts[k] += v
    errors = np.concatenate([np.concatenate(s["errors"]) for s in scores if s["errors"]] or [[]])

    def ratio(a, b):
        return round(counts[a] / counts[b], 4) if counts[b] else None

    out = {
        **counts,
        "detection_rate": ratio("detected_same_label", "gt_hands"),
        "detection_rate_any_label": ratio("detected_any_label", "gt_hands"),
        "detection_rate_left": ratio("detected_left", "gt_left"),
        "detection_rate_right": ratio("detected_right", "gt_right"),
        "false_per_100_frames": round(100 * counts["false"] / counts["frames"], 2),
        "handedness_accuracy": ratio("label_correct", "matched"),
    }
    if errors.size:
        stats = {
            "median": float(np.median(errors)),
            "mean": float(errors.mean()),
            "p90": float(np.percentile(errors, 90)),
        }
        out["error_px"] = {k: round(v, 2) for k, v in stats.items()}
        out["error_pct_of_side"] = {k: round(100 * v / side, 2) for k, v in stats.items()}
    return out


def _ground_truth(root: Path, clip, timestamps) -> tuple[np.ndarray, np.ndarray]:
    """GT present (T, 2) and canonical x, y (T, 2, 21, 2) of the frames on screen at timestamps."""
    with np.load(root / "ground_truth" / f"{clip.video_path.stem}.npz") as gt:
        rows = np.floor(timestamps * float(gt["fps"]) + 1e-6).astype(int)
        rows = np.minimum(rows, len(gt["present"]) - 1)
        return gt["present"][rows], gt["keypoints"][rows][..., :2]


def evaluate(root: Path, clips, sample_fps: float, size: int | None, estimator) -> dict:
    """Run the estimator on every clip at ``sample_fps``; ``size``: resize frames (None: keep)."""
    from lerobot_arvrm.human.video import read_frames_at, resize_frames, sample_timestamps

    scores, per_task = [], defaultdict(list)
    frames_total, decode_s, estimate_s = 0, 0.0, 0.0
    tasks = _video_tasks(root)
    width = height = None
    for clip in clips:
        timestamps = sample_timestamps(clip.start_sec, clip.end_sec, sample_fps)
        t0 = time.perf_counter()
        frames = read_frames_at(clip.video_path, timestamps)
        t1 = time.perf_counter()
        if size is not None:
            frames = resize_frames(frames, size)
        t2 = time.perf_counter()
        hands = estimator.estimate(frames, sample_fps, clip_id=clip.clip_id)
        t3 = time.perf_counter()
        decode_s += t1 - t0
        estimate_s += t3 - t2
        frames_total += len(frames)
        height, width = frames.shape[1:3]
        present, xy = _ground_truth(root, clip, timestamps)
        score = _score(hands, present, xy * [width, height], width, height)
        scores.append(score)
        per_task[tasks[clip.video_path.stem]].append(score)
    result = {
        "sample_fps": sample_fps,
        "resolution": f"{width}x{height}",
        "clips": len(clips),
        **_summary(scores, max(width, height)),
        "decode_s": round(decode_s, 2),
        "estimate_s": round(estimate_s, 2),
        "frames_per_s": round(frames_total / (decode_s + estimate_s), 1),
    }
    result["per_task"] = {
        task: _summary(s, max(width, height))["detection_rate"] for task, s in per_task.items()
    }
    return result


def _video_tasks(root: Path) -> dict[str, str]:
    with open(root / "ego4d.json") as f:
        return {v["video_uid"]: v["arvrm_corpus"]["task"] for v in json.load(f)["videos"]}


BIG_LEAD_IN_SEC = 0.5


def write_big_copy(clip, size: tuple[int, int], path: Path) -> Path:
    """``clip``'s span re-encoded upscaled to ``size`` (H.264, crf 23, a keyframe a second).

    The copy starts :data:`BIG_LEAD_IN_SEC` before the clip (on average a reader decodes half a
    GOP before a clip's first frame), so the clip is ``[BIG_LEAD_IN_SEC, + duration)`` in it.
    """
    import av
    from PIL import Image

    with av.open(str(clip.video_path)) as src, av.open(str(path), "w") as dst:
        rate = src.streams.video[0].average_rate
        stream = dst.add_stream("libx264", rate=rate)
        stream.width, stream.height, stream.pix_fmt = *size, "yuv420p"
        stream.options = {"crf": "23", "preset": "veryfast", "g": str(round(float(rate)))}
        for frame in src.decode(video=0):
            if frame.time < clip.start_sec - BIG_LEAD_IN_SEC:
                continue
            if frame.time > clip.end_sec + 0.1:
                break
            image = Image.fromarray(frame.to_ndarray(format="rgb24")).resize(size)
            for packet in stream.encode(av.VideoFrame.from_image(image)):
                dst.mux(packet)
        for packet in stream.encode():
            dst.mux(packet)
    return path


def big_video_throughput(clips, sample_fps: float, size: tuple[int, int], estimator, tmp: Path):
    """Decode + estimate frames/s on ``clips`` re-encoded at ``size`` (:func:`write_big_copy`)."""
    from lerobot_arvrm.human.video import read_frames_at, sample_timestamps

    frames_total, seconds = 0, 0.0
    for clip in clips:
        path = write_big_copy(clip, size, tmp / f"{clip.clip_id}.mp4")
        timestamps = sample_timestamps(
            BIG_LEAD_IN_SEC, BIG_LEAD_IN_SEC + clip.duration_sec, sample_fps
        )
        t0 = time.perf_counter()
        frames = read_frames_at(path, timestamps)
        estimator.estimate(frames, sample_fps)
        seconds += time.perf_counter() - t0
        frames_total += len(frames)
        path.unlink()
    return frames_total / seconds


def _markdown(report: dict) -> str:
    lines = [
        "# MediaPipe HandLandmarker vs ground truth (generated egocentric corpus)",
        "",
        f"Command: `{report['command']}`",
        "",
        (
            f"Machine: {report['machine']['cpu']}, {report['machine']['cores_used']} core(s) used "
            f"(affinity {report['machine']['affinity']}, niceness "
            f"{report['machine']['niceness']}), load average at start "
            f"{report['machine']['load_average']} (a shared machine: slower than an idle core); "
            f"mediapipe {report['versions']['mediapipe']}, default confidences 0.5, VIDEO mode, "
            "a fresh tracker per clip."
        ),
        "",
        (
            f"Corpus: {report['corpus']['videos']} videos, {report['corpus']['frames']} frames, "
            f"{report['corpus']['resolution']} at {report['corpus']['fps']:g} fps, "
            f"{report['corpus']['clips']} clips (read_ego4d, +-1.75 s windows)."
        ),
    ]
    if "generation" in report:
        g = report["generation"]
        lines.append(
            f"Generated here with {g['workers']} worker(s) in {g['wall_s']} s "
            f"({g['frames_per_s']} frames/s)."
        )
    lines += [
        "",
        (
            "| sample fps @ size | frames | GT hand-frames | detected (label ok) | left / right | "
            "detected (any label) | false / 100 frames | handedness acc. | "
            "2-D err px median / mean / p90 | % of side median / p90 | decode+estimate frames/s |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---:|",
    ]
    for r in report["results"]:
        e, p = r.get("error_px", {}), r.get("error_pct_of_side", {})
        lines.append(
            f"| {r['sample_fps']:g} @ {r['resolution']} | {r['frames']} | {r['gt_hands']} | "
            f"{100 * r['detection_rate']:.1f}% | {100 * r['detection_rate_left']:.0f}% / "
            f"{100 * r['detection_rate_right']:.0f}% | {100 * r['detection_rate_any_label']:.1f}% | "
            f"{r['false_per_100_frames']:.1f} | {100 * (r['handedness_accuracy'] or 0):.1f}% | "
            f"{e.get('median', 'n/a')} / {e.get('mean', 'n/a')} / {e.get('p90', 'n/a')} | "
            f"{p.get('median', 'n/a')}% / {p.get('p90', 'n/a')}% | {r['frames_per_s']} |"
        )
    t = report["throughput"]
    lines += [
        "",
        (
            f"Throughput for the projection: {t['frames_per_s_per_core']} sampled frames/s per core "
            f"({t['basis']})."
        ),
    ]
    if "big_frames_per_s" in t:
        lines.append(
            f"At {t['big_size']} (the clips re-encoded upscaled, H.264): "
            f"{t['big_frames_per_s']} frames/s per core."
        )
    lines += [
        "",
        (
            f"Projected wall time for Ego4D's {EGO4D_FRAMES / 1e6:.0f}M sampled frames (perfect "
            "scaling over independent clips):"
        ),
        "",
        "| workers | at the corpus resolution | "
        + (f"at {t['big_size']} |" if "big_size" in t else "|"),
        "|---:|---:|" + ("---:|" if "big_size" in t else ""),
    ]
    for row in report["projection"]:
        big = f" {row['big_hours']:.2f} h |" if "big_hours" in row else ""
        lines.append(f"| {row['workers']} | {row['hours']:.2f} h |{big}")
    first = report["results"][0]
    lines += [
        "",
        f"Detection rate per task ({first['sample_fps']:g} fps @ {first['resolution']}): "
        + ", ".join(f"{k} {100 * v:.0f}%" for k, v in sorted(first["per_task"].items())),
        "",
        (
            "Handedness: MediaPipe's own labels, unswapped (`mirrored=False`); swapping them gives "
            "100% minus the accuracy above."
        ),
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--corpus", type=Path, default=Path("outputs/hand_keypoints_corpus"))
    p.add_argument("--seed", type=int, default=0, help="seed of a corpus generated here")
    p.add_argument("--workers", type=int, default=2, help="processes generating the corpus")
    p.add_argument("--sample-fps", default="3,30", help="comma list (default %(default)s)")
    p.add_argument("--eval-size", type=int, default=224, help="also evaluate resized frames")
    p.add_argument("--big-size", default="1920x1080", help="throughput at this size ('' skips)")
    p.add_argument("--big-clips", type=int, default=6, help="clips for the --big-size throughput")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/hand_keypoints"))
    args = p.parse_args()

    from importlib.metadata import version

    from provenance import cpu_name

    from lerobot_arvrm.human import MediaPipeHandEstimator, read_ego4d
    from lerobot_arvrm.human.corpus import CorpusConfig, make_corpus

    # The machine may be shared: its load says how far the timings are from an idle core's.
    load_at_start = [round(x, 2) for x in os.getloadavg()]
    report = {}
    if not (args.corpus / "ego4d.json").is_file():
        cfg = CorpusConfig(root=args.corpus, seed=args.seed, workers=args.workers)
        result = make_corpus(cfg)
        report["generation"] = {
            "workers": args.workers,
            "wall_s": round(result.wall_s, 1),
            "frames_per_s": round(result.rendered_frames / result.wall_s, 1),
        }
    clips, skips = read_ego4d(args.corpus)
    with open(args.corpus / "ego4d.json") as f:
        videos = json.load(f)["videos"]
    meta = videos[0]["video_metadata"]
    corpus_side = max(meta["display_resolution_width"], meta["display_resolution_height"])
    estimator = MediaPipeHandEstimator()

    results = []
    for fps in (float(x) for x in args.sample_fps.split(",")):
        for size in (None, args.eval_size):
            if size == corpus_side:
                continue
            r = evaluate(args.corpus, clips, fps, size, estimator)
            results.append(r)
            print(json.dumps({k: v for k, v in r.items() if k != "per_task"}), flush=True)

    affinity = sorted(os.sched_getaffinity(0))
    # The projection's basis: the paper's sampling rate if it was run, at the corpus resolution.
    basis = min((r for r in results if r["resolution"] == f"{meta['display_resolution_width']}x"
                 f"{meta['display_resolution_height']}"), key=lambda r: r["sample_fps"])  # fmt: skip
    per_core = basis["frames_per_s"] / len(affinity)
    throughput = {
        "frames_per_s_per_core": round(per_core, 1),
        "basis": f"decode + estimate at {basis['sample_fps']:g} fps sampling, "
        f"{basis['resolution']}, on {len(affinity)} core(s)",
    }
    if args.big_size:
        import tempfile

        big = tuple(int(v) for v in args.big_size.split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            fps = basis["sample_fps"]
            big_fps = big_video_throughput(clips[: args.big_clips], fps, big, estimator, Path(tmp))
        throughput.update(
            big_size=args.big_size, big_frames_per_s=round(big_fps / len(affinity), 1)
        )
    projection = []
    for n in WORKERS:
        row = {"workers": n, "hours": EGO4D_FRAMES / (per_core * n) / 3600}
        if args.big_size:
            row["big_hours"] = EGO4D_FRAMES / (throughput["big_frames_per_s"] * n) / 3600
        projection.append(row)

    restricted = len(affinity) < os.cpu_count()
    niceness = os.nice(0)
    command = " ".join(
        (["taskset", "-c", ",".join(map(str, affinity))] if restricted else [])
        + (["nice", "-n", str(niceness)] if niceness else [])
        + [
            ".venv/bin/python",
            "benchmarks/bench_hand_keypoints.py",
            *map(shlex.quote, sys.argv[1:]),
        ]
    )
    report.update(
        command=command,
        machine={
            "cpu": cpu_name(),
            "affinity": affinity,
            "cores_used": len(affinity),
            "load_average": load_at_start,
            "niceness": niceness,
        },
        versions={pkg: version(pkg) for pkg in ("mediapipe", "mujoco", "av")},
        corpus={
            "root": str(args.corpus),
            "videos": len(videos),
            "frames": sum(v["video_metadata"]["num_frames"] for v in videos),
            "resolution": f"{meta['display_resolution_width']}x{meta['display_resolution_height']}",
            "fps": meta["fps"],
            "clips": len(clips),
            "skipped": skips.to_dict(),
        },
        results=results,
        throughput=throughput,
        projection=projection,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    markdown = _markdown(report)
    args.out.with_suffix(".md").write_text(markdown)
    print(markdown)


if __name__ == "__main__":
    main()
