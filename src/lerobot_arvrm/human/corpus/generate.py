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
                                   "idle_hand", "actions": [{"performs", "name", "start_sec",
                                   "contact_sec", "release_sec", "end_sec"}, ...]}}, ...]}: the
                                   ground truth of each narrated action (``performs``: the
                                   Meta-World task its motion is; :func:`action_at`)
    v2/full_scale/<video_uid>.mp4  H.264 (yuv420p, CRF 18), ``--fps``, ``--resolution``
    ground_truth/<video_uid>.npz   per video frame i (time i / fps):
                                     keypoints float32 (N, 2, 21, 3)  canonical coordinates
                                     present   bool    (N, 2)         hand in view
                                     pixels    float32 (N, 2, 21, 2)  (u, v) pixel positions
                                     fps, width, height               scalars
                                   hands (left, right), MediaPipe joint order; absent hands are
                                   zeros (lerobot_arvrm.human.keypoints)
    .arvrm-corpus/info.json        the generator's argument fingerprint and summary

Narration pass 1 is what ``read_ego4d`` reads by default; pass 2 narrates the same actions in
other words, as Ego4D's second annotator does. One in seven pass-1 narrations is written as Ego4D
narrations the reader drops (``#O ...`` other person, ``... #unsure``), at positions fixed by the
task, variant and index (:func:`~.scenes.is_dropped_narration`), so drop counting is exercised.
Each action lasts about 3.5 s with its narration near its middle, so the default clip window
(``ClipWindowRule``, +-1.75 s) holds one action.

Everything is a function of the arguments: the same ``--seed`` gives the same videos and ground
truth. The generator is a :class:`~lerobot_arvrm.job.ResumableJob` (lock, fingerprint, journal,
publication as the other dataset tools): the corpus is written into
``<root>/../.<root name>.corpus-work/corpus``, each video's ground truth and then its MP4
atomically (temp file + rename) and then journaled; the two metadata files are written last, and
the finished corpus is renamed to ``--root``. A rerun resumes with the videos that are not
journaled (leftover temp files of a killed run are removed); a rerun with other arguments is
refused (``--overwrite`` rebuilds the generator's own corpus, never another directory).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import io
import json
import multiprocessing
import os
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from ...job import JobConfig, JobError, ResumableJob, die_with
from ...resumable import Journal, atomic_write_bytes, atomic_write_json, atomic_write_npz
from .scenes import (
    ACTIONS_PER_VIDEO,
    TASK_GROUPS,
    VideoSpec,
    draw_video_spec,
    resolve_tasks,
)

__all__ = [
    "ACTION_PHASES",
    "CorpusConfig",
    "CorpusError",
    "CorpusJob",
    "CorpusResult",
    "action_at",
    "corpus_actions",
    "main",
    "make_corpus",
    "parse_resolution",
]

FORMAT_VERSION = 2  # 2: ego4d.json records each action's ground truth (arvrm_corpus.actions)
NARRATION_FILE = "v2/annotations/narration.json"
METADATA_FILE = "ego4d.json"
VIDEOS_DIR = "v2/full_scale"
GROUND_TRUTH_DIR = "ground_truth"
INFO_FILE = ".arvrm-corpus/info.json"
VIDEO_CRF = 18  # visually lossless for these flat-shaded scenes, ~0.5 MB per 10 s at 256x256
# The moments of an action that ego4d.json records (``<phase>_sec``), ``VideoSpec.timeline``'s order.
ACTION_PHASES = ("start", "contact", "release", "end")


class CorpusError(JobError):
    """A user-facing error (bad arguments, an output directory that cannot be used)."""


def _default_workers() -> int:
    return min(4, len(os.sched_getaffinity(0)))


@dataclass
class CorpusConfig(JobConfig):
    """Arguments of :func:`make_corpus` (the CLI flags, with ``-`` or ``_``)."""

    root: str | Path = "human_corpus"
    """Output directory."""
    tasks: str = "metaworld"
    """A comma list of task names and groups (``--list-tasks``): ``metaworld`` (the twelve
    Meta-World tasks, the default), ``mt10``, ``libero`` (LIBERO's basket motions) or ``all``."""
    variants_per_task: int = 3
    """Videos per task."""
    actions_per_video: int = ACTIONS_PER_VIDEO
    """Narrated actions per video, ~3.8 s each."""
    resolution: str = "256"
    """``N`` (square) or ``WxH``; both even (H.264 4:2:0)."""
    fps: float = 30.0
    seed: int = 0
    workers: int = field(default_factory=_default_workers)
    """Rendering processes, one video each (default: CPUs, at most 4)."""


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


def _settings(cfg: CorpusConfig, tasks: list[str], size: tuple[int, int]) -> dict:
    return {
        "tasks": tasks,
        "variants_per_task": int(cfg.variants_per_task),
        "actions_per_video": int(cfg.actions_per_video),
        "resolution": list(size),
        "fps": float(cfg.fps),
        "seed": int(cfg.seed),
        "crf": VIDEO_CRF,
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


def _is_finished(root: Path, spec: VideoSpec, entry: dict | None) -> bool:
    """Journaled, with both of its files in ``root``."""
    return (
        entry is not None
        and (root / VIDEOS_DIR / f"{spec.video_uid}.mp4").is_file()
        and (root / GROUND_TRUTH_DIR / f"{spec.video_uid}.npz").is_file()
    )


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
            "actions": [
                {
                    "performs": action.performs,
                    "name": action.name,
                    **{f"{phase}_sec": round(t, 4) for phase, t in zip(ACTION_PHASES, times, strict=True)},
                }
                for action, times in zip(spec.actions, spec.timeline, strict=True)
            ],
        },
    }


def corpus_actions(root: Path | str) -> dict[str, list[dict]]:
    """Each video's narrated actions (``arvrm_corpus.actions`` of ``ego4d.json``), by video uid.

    Raises:
        CorpusError: ``root`` is not a corpus of this generator, or one written before the
            actions were recorded.
    """
    path = Path(root) / METADATA_FILE
    try:
        videos = json.loads(path.read_text())["videos"]
        return {v["video_uid"]: v["arvrm_corpus"]["actions"] for v in videos}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CorpusError(
            f"{path}: no action ground truth ({type(err).__name__}: {err}); it is read from a corpus made by "
            "arvrm-make-human-corpus (format 2 or later): make the corpus again with it."
        ) from None


def action_at(actions: list[dict], t: float) -> tuple[dict, float] | None:
    """The action on screen at time ``t`` (seconds) of a video whose ``corpus_actions`` are
    ``actions``, and how far the hand is through it: 0 when it sets off toward the part, 1 when it
    lets go (release), above 1 while it retreats. None between actions.

    The scale matches a Meta-World expert episode's progress to its first success (frame / the
    first success's step, as oracle retrieval measures it): the robot too sets off at 0 and has
    done the task at 1.
    """
    for action in actions:
        if action["start_sec"] <= t <= action["end_sec"]:
            return action, (t - action["start_sec"]) / (action["release_sec"] - action["start_sec"])
    return None


# ---------------------------------------------------------------------------------------------
# the corpus


def _remove_temp_files(root: Path) -> None:
    """Delete the temp files (``.<name>.tmp<pid>``) of writes that a kill interrupted."""
    for directory in (VIDEOS_DIR, GROUND_TRUTH_DIR):
        for path in (root / directory).glob(".*.tmp*"):
            path.unlink()


class CorpusJob(ResumableJob[CorpusResult]):
    """``arvrm-make-human-corpus`` as a :class:`~lerobot_arvrm.job.ResumableJob`: units are
    videos."""

    tool = "arvrm-make-human-corpus"
    what = "corpus"
    error = CorpusError
    config_class = CorpusConfig
    info_path = INFO_FILE
    legacy_marker = ".arvrm-corpus/config.json"  # before the job framework
    work_suffix = "corpus-work"
    format_version = FORMAT_VERSION

    @classmethod
    def setup_process(cls) -> None:
        super().setup_process()
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; workers inherit it

    @classmethod
    def extra_commands(cls) -> dict[str, Callable[[], None]]:
        return {"--list-tasks": _print_tasks}

    def prepare(self) -> Path:
        cfg = self.cfg
        try:
            self.tasks = resolve_tasks(cfg.tasks)
        except ValueError as e:
            raise CorpusError(str(e)) from None
        self.size = parse_resolution(cfg.resolution)
        for name, value, low in (
            ("--variants-per-task", cfg.variants_per_task, 1),
            ("--actions-per-video", cfg.actions_per_video, 1),
            ("--workers", cfg.workers, 1),
        ):
            if value < low:
                raise CorpusError(f"{name} must be >= {low}, got {value}")
        if not 0 < cfg.fps <= 120:
            raise CorpusError(f"--fps must be in (0, 120], got {cfg.fps}")
        self.specs = [
            draw_video_spec(task, variant, cfg.seed, num_actions=cfg.actions_per_video)
            for task in self.tasks
            for variant in range(cfg.variants_per_task)
        ]
        self.root = Path(cfg.root).expanduser().absolute()
        return self.root

    def settings(self) -> dict:
        return _settings(self.cfg, self.tasks, self.size)

    def packages(self) -> tuple[str, ...]:
        return ("mujoco", "av")

    def unit_key(self, entry: dict) -> str:
        int(entry["frames"])
        return str(entry["video_uid"])

    def execute(self, work: Path, journal: Journal) -> tuple[Path, dict, CorpusResult]:
        start = time.perf_counter()
        cfg, specs, (width, height) = self.cfg, self.specs, self.size
        fps = float(cfg.fps)
        build = work / "corpus"
        _remove_temp_files(build)
        todo = [s for s in specs if not _is_finished(build, s, journal.entries.get(s.video_uid))]
        rendered = []
        videos = _render_all(todo, width, height, fps, build, cfg.workers, self.bar)
        with contextlib.closing(videos):  # an interruption shuts the pool down at once
            for stats in videos:
                journal.append(asdict(stats))
                rendered.append(stats)
                self.event("video", asdict(stats))
        # Metadata last: a reader never sees a video listed before its file exists.
        atomic_write_json(build / NARRATION_FILE, {s.video_uid: _narrations(s, fps) for s in specs})
        atomic_write_json(
            build / METADATA_FILE,
            {"version": "v2", "videos": [_metadata(s, width, height, fps) for s in specs]},
        )
        result = CorpusResult(
            root=self.root,
            videos=len(specs),
            frames=sum(s.num_frames(fps) for s in specs),
            rendered=rendered,
            wall_s=time.perf_counter() - start,
        )
        info = {
            "videos": result.videos,
            "frames": result.frames,
            "last_run": {
                "rendered_videos": len(rendered),
                "rendered_frames": result.rendered_frames,
                "wall_s": round(result.wall_s, 2),
                "workers": cfg.workers,
            },
        }
        return build, info, result

    def result_from_info(self, info: dict) -> CorpusResult:
        return CorpusResult(self.root, info["videos"], info["frames"], rendered=[], wall_s=0.0)

    def print_summary(self, result: CorpusResult, elapsed: float) -> None:
        fps, rendered = self.cfg.fps, result.rendered_frames
        work_s = sum(v.render_s + v.encode_s for v in result.rendered)
        print(
            f"{result.root}: {result.videos} videos, {result.frames} frames "
            f"({result.frames / fps / 60:.1f} min at {fps:g} fps); this run rendered "
            f"{len(result.rendered)} videos in {elapsed:.1f} s"
            + (
                f" ({rendered / elapsed:.0f} frames/s with {self.cfg.workers} workers; "
                f"{rendered / max(work_s, 1e-9):.0f} frames/s per worker, rendering + encoding)"
                if rendered and elapsed
                else ""
            )
        )


def make_corpus(
    cfg: CorpusConfig, *, on_event: Callable[[str, dict], None] | None = None
) -> CorpusResult:
    """Write (or finish) the corpus of ``cfg`` at ``cfg.root``.

    ``on_event("video", stats)`` is called after each journaled video (tests raise from it to
    simulate a kill).
    """
    return CorpusJob(cfg, on_event=on_event).run()


def _render_all(todo, width, height, fps, root, workers, make_bar):
    """Render the videos of ``todo`` into ``root``; yields their :class:`VideoStats` as each
    finishes (the caller journals it)."""
    bar = make_bar(total=sum(s.num_frames(fps) for s in todo), desc="rendering", unit="fr")
    try:
        if workers == 1 or len(todo) <= 1:
            for spec in todo:
                stats = render_video(spec, width, height, fps, root)
                bar.update(stats.frames)
                yield stats
        else:
            # fork: workers start at once, without importing the package again, and safely,
            # because this process only plans (GL contexts are opened in the workers).
            context = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=context, initializer=die_with, initargs=(os.getpid(),)
            ) as pool:
                jobs = [pool.submit(render_video, s, width, height, fps, root) for s in todo]
                for job in concurrent.futures.as_completed(jobs):
                    stats = job.result()
                    bar.update(stats.frames)
                    yield stats
    finally:
        bar.close()


def _print_tasks() -> None:
    for group, names in TASK_GROUPS.items():
        print(f"{group}: " + ",".join(names))


# ---------------------------------------------------------------------------------------------
# CLI


def main(argv: list[str] | None = None) -> int:
    """``arvrm-make-human-corpus``; ``--help`` lists the flags (:class:`CorpusConfig`'s fields),
    ``--list-tasks`` the task names."""
    return CorpusJob.main(argv)


if __name__ == "__main__":
    sys.exit(main())
