"""``arvrm-make-human-corpus``: egocentric hand videos in Ego4D's layout, with exact keypoints.

Ego4D cannot be downloaded here, so this renders a stand-in offline: table-top manipulation
videos seen from a head-mounted camera, with a procedural human hand doing Meta-World-like tasks
(:mod:`.scenes`), narrated the way Ego4D is, and the ground-truth keypoints of both hands for
every frame. ``lerobot_arvrm.human.read_ego4d(root)`` reads the output with its default paths.

Layout under ``--root``::

    v2/annotations/narration.json  {video_uid: {"narration_pass_1": {"narrations": [...],
                                   "summaries": [...]}, "narration_pass_2": {...}}}; a narration
                                   is {"timestamp_sec", "timestamp_frame", "narration_text",
                                   "annotation_uid"}: one per action, inside it
    ego4d.json                     {"version": "v2", "videos": [{"video_uid", "duration_sec",
                                   "video_metadata": {"fps", "num_frames", "video_duration_sec",
                                   "display_resolution_width", "display_resolution_height",
                                   "video_codec"}, "arvrm_corpus": {"task", "variant", "acting",
                                   "idle_hand"}}, ...]}
    v2/full_scale/<video_uid>.mp4  H.264 (yuv420p, CRF 18), ``--fps``, ``--resolution``
    ground_truth/<video_uid>.npz   per video frame i (time i / fps):
                                     keypoints float32 (N, 2, 21, 3)  canonical (A3) coordinates
                                     present   bool    (N, 2)         hand in view
                                     pixels    float32 (N, 2, 21, 2)  (u, v) pixel positions
                                     fps, width, height               scalars
                                   hands (left, right), MediaPipe joint order; absent hands are
                                   zeros (lerobot_arvrm.human.keypoints)
    .arvrm-corpus/                 the generator's lock, argument fingerprint and summary

Narration pass 1 is what ``read_ego4d`` reads by default; pass 2 narrates the same actions in
other words, as Ego4D's second annotator does. One in seven pass-1 narrations is written as Ego4D
narrations the reader drops (``#O ...`` other person, ``... #unsure``), at positions fixed by the
task, variant and index (:func:`~.scenes.is_dropped_narration`), so drop counting is exercised.
Each action lasts about 3.5 s with its narration near its middle, so the default clip window
(``ClipWindowRule``, +-1.75 s) holds one action.

Everything is a function of the arguments: the same ``--seed`` gives the same videos and ground
truth. A rerun resumes: each video's ground truth and then its MP4 are written atomically
(temp file + rename), finished videos are skipped, leftover temp files of a killed run are
removed, and the two metadata files are written last. A rerun with other arguments is refused
(``--overwrite`` replaces the corpus).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import io
import json
import multiprocessing
import os
import shutil
import sys
import time
import uuid
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from ...resumable import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_npz,
    fingerprint_diff,
    locked_work_dir,
)
from .scenes import (
    ACTIONS_PER_VIDEO,
    MT10_TASKS,
    TASKS,
    VideoSpec,
    draw_video_spec,
    resolve_tasks,
)

__all__ = ["CorpusConfig", "CorpusError", "CorpusResult", "main", "make_corpus", "parse_resolution"]

FORMAT_VERSION = 1
NARRATION_FILE = "v2/annotations/narration.json"
METADATA_FILE = "ego4d.json"
VIDEOS_DIR = "v2/full_scale"
GROUND_TRUTH_DIR = "ground_truth"
WORK_DIR = ".arvrm-corpus"
VIDEO_CRF = 18  # visually lossless for these flat-shaded scenes, ~0.5 MB per 10 s at 256x256


class CorpusError(RuntimeError):
    """A user-facing error (bad arguments, an output directory that cannot be used)."""


@dataclass
class CorpusConfig:
    """Arguments of :func:`make_corpus` (the CLI flags, with ``-`` for ``_``)."""

    root: str | Path = "human_corpus"
    tasks: str = "all"
    """``all``, ``mt10`` or a comma list of task names (see ``--list-tasks``)."""
    variants_per_task: int = 3
    actions_per_video: int = ACTIONS_PER_VIDEO
    resolution: str = "256"
    """``N`` (square) or ``WxH``; both even (H.264 4:2:0)."""
    fps: float = 30.0
    seed: int = 0
    workers: int = 1
    overwrite: bool = False
    progress: bool = True


@dataclass
class VideoStats:
    video_uid: str
    frames: int
    render_s: float
    encode_s: float


@dataclass
class CorpusResult:
    root: Path
    videos: int  # in the corpus
    frames: int  # in the corpus
    rendered: list[VideoStats]  # the videos this run rendered (the others were finished)
    wall_s: float

    @property
    def rendered_frames(self) -> int:
        return sum(v.frames for v in self.rendered)


def parse_resolution(text: str) -> tuple[int, int]:
    """``"256"`` -> (256, 256); ``"320x240"`` -> (320, 240) (width, height)."""
    parts = str(text).lower().split("x")
    try:
        width, height = (int(parts[0]), int(parts[0])) if len(parts) == 1 else map(int, parts)
    except ValueError:
        raise CorpusError(f"--resolution must be N or WxH, got {text!r}") from None
    if len(parts) > 2 or min(width, height) < 64 or width % 2 or height % 2:
        raise CorpusError(
            f"--resolution must be N or WxH with even sides >= 64 (H.264 4:2:0), got {text!r}"
        )
    return width, height


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {pkg: version(pkg) for pkg in ("mujoco", "av")}


def _fingerprint(cfg: CorpusConfig, tasks: list[str], size: tuple[int, int]) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "tasks": tasks,
        "variants_per_task": int(cfg.variants_per_task),
        "actions_per_video": int(cfg.actions_per_video),
        "resolution": list(size),
        "fps": float(cfg.fps),
        "seed": int(cfg.seed),
        "crf": VIDEO_CRF,
        "versions": _versions(),
    }


# ---------------------------------------------------------------------------------------------
# one video (runs in a worker process)


def _encoder(buffer: io.BytesIO, width: int, height: int, fps: float):
    import av

    container = av.open(buffer, mode="w", format="mp4")
    stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    # One keyframe a second, like camera footage, so readers can seek to a clip cheaply; one
    # thread, because the corpus runs one video per worker process.
    stream.options = {"crf": str(VIDEO_CRF), "preset": "veryfast", "g": str(max(round(fps), 1))}
    stream.codec_context.thread_count = 1
    return container, stream


def render_video(spec: VideoSpec, width: int, height: int, fps: float, root: Path) -> VideoStats:
    """Render one video to ``root``: its ground truth, then its MP4 (each written atomically)."""
    import av

    from .render import VideoRenderer

    renderer = VideoRenderer(spec, width, height)
    buffer = io.BytesIO()
    container, stream = _encoder(buffer, width, height, fps)
    truths, encode_s = [], 0.0
    start = time.perf_counter()
    try:
        for frame, truth in renderer.frames(fps):
            truths.append(truth)
            t0 = time.perf_counter()
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
            encode_s += time.perf_counter() - t0
        for packet in stream.encode():
            container.mux(packet)
        container.close()
    finally:
        renderer.close()
    render_s = time.perf_counter() - start - encode_s
    atomic_write_npz(
        root / GROUND_TRUTH_DIR / f"{spec.video_uid}.npz",
        {
            "keypoints": np.stack([t.keypoints for t in truths]),
            "present": np.stack([t.present for t in truths]),
            "pixels": np.stack([t.pixels for t in truths]),
            "fps": np.float64(fps),
            "width": np.int64(width),
            "height": np.int64(height),
        },
    )
    # The MP4 last: a video is finished when its MP4 exists.
    atomic_write_bytes(root / VIDEOS_DIR / f"{spec.video_uid}.mp4", buffer.getvalue())
    return VideoStats(spec.video_uid, len(truths), render_s, encode_s)


def _is_finished(root: Path, spec: VideoSpec) -> bool:
    return (root / VIDEOS_DIR / f"{spec.video_uid}.mp4").is_file() and (
        root / GROUND_TRUTH_DIR / f"{spec.video_uid}.npz"
    ).is_file()


# ---------------------------------------------------------------------------------------------
# metadata


def _narrations(spec: VideoSpec, fps: float) -> dict:
    duration = spec.num_frames(fps) / fps
    passes = {}
    for pass_name, entries in spec.narrations.items():
        passes[pass_name] = {
            "narrations": [
                {
                    "timestamp_sec": round(t, 4),
                    "timestamp_frame": round(t * fps),
                    "narration_text": text,
                    "annotation_uid": str(
                        uuid.uuid5(uuid.NAMESPACE_URL, f"{spec.video_uid}/{pass_name}/{i}")
                    ),
                }
                for i, (t, text) in enumerate(entries)
            ],
            "summaries": [
                {
                    "start_sec": 0.0,
                    "end_sec": round(duration, 4),
                    "summary_text": "#summary C works with objects on a table",
                }
            ],
        }
    return passes


def _metadata(spec: VideoSpec, width: int, height: int, fps: float) -> dict:
    frames = spec.num_frames(fps)
    return {
        "video_uid": spec.video_uid,
        "duration_sec": round(frames / fps, 4),
        "video_metadata": {
            "fps": fps,
            "num_frames": frames,
            "video_duration_sec": round(frames / fps, 4),
            "display_resolution_width": width,
            "display_resolution_height": height,
            "video_codec": "h264",
        },
        "arvrm_corpus": {
            "task": spec.task,
            "variant": spec.variant,
            "acting": spec.acting,
            "idle_hand": spec.idle_hand,
        },
    }


# ---------------------------------------------------------------------------------------------
# the corpus


def _owned_outputs(root: Path) -> list[Path]:
    return [root / p for p in (NARRATION_FILE, METADATA_FILE, VIDEOS_DIR, GROUND_TRUTH_DIR)]


def _check_root(root: Path, fingerprint: dict, overwrite: bool) -> None:
    """Refuse (or, with ``overwrite``, clear) a root holding another corpus."""
    config = root / WORK_DIR / "config.json"
    old = None
    if config.is_file():
        try:
            old = json.loads(config.read_text())
        except ValueError:
            old = "unreadable"
    has_outputs = any(p.exists() for p in _owned_outputs(root))
    if old == fingerprint or (old is None and not has_outputs):
        return
    if not overwrite:
        why = (
            f"it holds a corpus made with other arguments ({fingerprint_diff(old, fingerprint)})"
            if isinstance(old, dict)
            else "it holds files that arvrm-make-human-corpus did not make"
        )
        raise CorpusError(
            f"{root}: {why}. Rerun with the same arguments to resume, use another --root, or "
            "pass --overwrite to replace it."
        )
    for path in _owned_outputs(root):
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _remove_temp_files(root: Path) -> None:
    """Delete the temp files (``.<name>.tmp<pid>``) of writes that a kill interrupted."""
    for directory in (VIDEOS_DIR, GROUND_TRUTH_DIR):
        for path in (root / directory).glob(".*.tmp*"):
            path.unlink()


def _tqdm(enabled: bool, **kwargs):
    from tqdm.auto import tqdm

    return tqdm(disable=not enabled, **kwargs)


def make_corpus(cfg: CorpusConfig) -> CorpusResult:
    """Write (or finish) the corpus of ``cfg`` under ``cfg.root``."""
    try:
        tasks = resolve_tasks(cfg.tasks)
    except ValueError as e:
        raise CorpusError(str(e)) from None
    width, height = parse_resolution(cfg.resolution)
    for name, value, low in (
        ("--variants-per-task", cfg.variants_per_task, 1),
        ("--actions-per-video", cfg.actions_per_video, 1),
        ("--workers", cfg.workers, 1),
    ):
        if value < low:
            raise CorpusError(f"{name} must be >= {low}, got {value}")
    if not 0 < cfg.fps <= 120:
        raise CorpusError(f"--fps must be in (0, 120], got {cfg.fps}")
    fps = float(cfg.fps)
    root = Path(cfg.root).absolute()
    start = time.perf_counter()
    specs = [
        draw_video_spec(task, variant, cfg.seed, num_actions=cfg.actions_per_video)
        for task in tasks
        for variant in range(cfg.variants_per_task)
    ]
    fingerprint = _fingerprint(cfg, tasks, (width, height))
    _check_root(root, fingerprint, cfg.overwrite)
    with locked_work_dir(
        root / WORK_DIR,
        fingerprint,
        overwrite=cfg.overwrite,
        what="corpus generation",
        error=CorpusError,
    ):
        _remove_temp_files(root)
        todo = [spec for spec in specs if not _is_finished(root, spec)]
        rendered = _render_all(todo, width, height, fps, root, cfg.workers, cfg.progress)
        # Metadata last: a reader never sees a video listed before its file exists.
        atomic_write_json(root / NARRATION_FILE, {s.video_uid: _narrations(s, fps) for s in specs})
        atomic_write_json(
            root / METADATA_FILE,
            {"version": "v2", "videos": [_metadata(s, width, height, fps) for s in specs]},
        )
        result = CorpusResult(
            root=root,
            videos=len(specs),
            frames=sum(s.num_frames(fps) for s in specs),
            rendered=rendered,
            wall_s=time.perf_counter() - start,
        )
        atomic_write_json(
            root / WORK_DIR / "summary.json",
            {
                "videos": result.videos,
                "frames": result.frames,
                "last_run": {
                    "rendered_videos": len(rendered),
                    "rendered_frames": result.rendered_frames,
                    "wall_s": round(result.wall_s, 2),
                    "workers": cfg.workers,
                },
            },
        )
    return result


def _render_all(todo, width, height, fps, root, workers, progress) -> list[VideoStats]:
    bar = _tqdm(progress, total=sum(s.num_frames(fps) for s in todo), desc="rendering", unit="fr")
    done: list[VideoStats] = []
    try:
        if workers == 1 or len(todo) <= 1:
            for spec in todo:
                done.append(render_video(spec, width, height, fps, root))
                bar.update(done[-1].frames)
        else:
            # fork: workers start at once, without importing the package again, and safely,
            # because this process only plans (GL contexts are opened in the workers).
            context = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
                jobs = [pool.submit(render_video, s, width, height, fps, root) for s in todo]
                for job in concurrent.futures.as_completed(jobs):
                    done.append(job.result())
                    bar.update(done[-1].frames)
    finally:
        bar.close()
    return done


# ---------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    d = CorpusConfig()
    p = argparse.ArgumentParser(
        prog="arvrm-make-human-corpus",
        description="Render an egocentric hand-video corpus in Ego4D's layout, with exact "
        "ground-truth keypoints (offline, MuJoCo). Rerun with the same arguments to resume.",
    )
    p.add_argument("--root", default=d.root, help="output directory (default %(default)s)")
    p.add_argument("--tasks", default=d.tasks, help="all, mt10 or a comma list (default all)")
    p.add_argument(
        "--variants-per-task",
        type=int,
        default=d.variants_per_task,
        help="videos per task (default %(default)s)",
    )
    p.add_argument(
        "--actions-per-video",
        type=int,
        default=d.actions_per_video,
        help="narrated actions per video, ~3.8 s each (default %(default)s)",
    )
    p.add_argument(
        "--resolution", default=d.resolution, help="N or WxH pixels (default %(default)s)"
    )
    p.add_argument("--fps", type=float, default=d.fps, help="frame rate (default %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument(
        "--workers",
        type=int,
        default=min(4, len(os.sched_getaffinity(0))),
        help="rendering processes, one video each (default: CPUs, at most 4)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace a corpus made with other arguments"
    )
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--list-tasks", action="store_true", help="print the task names and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.list_tasks:
        print("mt10: " + ",".join(MT10_TASKS))
        print("all: " + ",".join(TASKS))
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; workers inherit it
    kwargs = {k: v for k, v in vars(args).items() if k != "list_tasks"}
    cfg = CorpusConfig(**kwargs)
    try:
        result = make_corpus(cfg)
    except CorpusError as e:
        print(f"arvrm-make-human-corpus: error: {e}", file=sys.stderr)
        return 2
    rendered = result.rendered_frames
    print(
        f"{result.root}: {result.videos} videos, {result.frames} frames "
        f"({result.frames / cfg.fps / 60:.1f} min at {cfg.fps:g} fps); this run rendered "
        f"{len(result.rendered)} videos in {result.wall_s:.1f} s"
        + (
            f" ({rendered / result.wall_s:.0f} frames/s with {cfg.workers} workers; "
            f"{rendered / max(sum(v.render_s + v.encode_s for v in result.rendered), 1e-9):.0f} "
            "frames/s per worker, rendering + encoding)"
            if rendered
            else ""
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
