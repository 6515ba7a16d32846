"""Human video clips on disk -> :class:`HumanClip` lists, with every dropped candidate counted.

Two readers, both returning ``(clips, SkipReport)``:

* :func:`read_ego4d`: the Ego4D layout. ``narration.json`` holds, per ``video_uid``, the passes
  ``narration_pass_1`` / ``narration_pass_2``, each with ``narrations``: a list of
  ``{"timestamp_sec", "timestamp_frame", "narration_text", ...}``. A narration marks one instant,
  so a :class:`ClipWindowRule` turns it into a clip. Video durations (for clipping windows) come
  from Ego4D's metadata file ``ego4d.json`` (``{"videos": [{"video_uid", "duration_sec",
  "video_metadata": {"fps", ...}}, ...]}``); a video without metadata, or without its file, is a
  skip reason, not an error. Default paths under ``root`` follow the Ego4D CLI's download:
  ``v2/annotations/narration.json`` (or ``narration.json``), ``ego4d.json`` (or
  ``v2/ego4d.json``) and ``v2/full_scale/<video_uid>.mp4``; each can be given explicitly. A file
  that is not JSON, repeats a key, or does not have this structure is a ValueError naming the
  file and the place; a ``video_uid`` that is not file-name safe (``../x``, spaces) is skipped as
  ``unsafe_video_uid``, since it names the video and every clip file.
* :func:`read_manifest`: any other corpus, as CSV (header row) or JSONL (one object per line) with
  ``video_path``, ``start_sec``, ``end_sec``, ``text`` and optionally ``clip_id``. Relative video
  paths are relative to the manifest's directory, so a corpus directory can move.

Texts become task strings with :func:`~lerobot_arvrm.human.narration.clean_narration` (its drop
reasons are counted like the others).

Clip ids are file-name safe (``[A-Za-z0-9._-]``; per-clip files such as precomputed keypoints are
named after them), unique within a read and stable across reruns:

* Ego4D: ``<video_uid>_p<pass>_<index>``, the narration's index in its pass's list (zero-padded
  to 5), so dropping or re-timing other narrations never renames a clip. The id names the
  narration, not the window: changing the window rule keeps the ids.
* Manifest: the ``clip_id`` column, or ``<video file stem>-<12 hex digits>`` hashed from the video
  path as written, start, end and raw text, so reordering or adding rows keeps ids. Rows equal in
  all four are one clip: repeats are skipped as ``duplicate``, as are repeats of a ``clip_id``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .narration import clean_narration

__all__ = [
    "BOUNDARY_MODES",
    "ClipWindowRule",
    "HumanClip",
    "SkipReport",
    "ego4d_annotation_paths",
    "read_ego4d",
    "read_manifest",
]

# Skip reasons of the readers (text reasons are narration.DROP_*).
SKIP_NO_PASS = "no_narration_pass"
SKIP_BAD_NARRATION = "bad_narration"
SKIP_METADATA_MISSING = "metadata_missing"
SKIP_VIDEO_MISSING = "video_missing"
SKIP_OUTSIDE_VIDEO = "timestamp_outside_video"
SKIP_TOO_SHORT = "window_too_short"
SKIP_BAD_ROW = "bad_row"
SKIP_DUPLICATE = "duplicate"
SKIP_UNSAFE_UID = "unsafe_video_uid"

BOUNDARY_MODES = ("clip", "shift")

_SAFE_ID = re.compile(r"^[A-Za-z0-9._-]+$")
_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]+")
_PASS_NAME = re.compile(r"^narration_pass_(\d+)$")
_MANIFEST_COLUMNS = ("video_path", "start_sec", "end_sec", "text")


@dataclass(frozen=True)
class HumanClip:
    """One clip of human video with its task string.

    Attributes:
        clip_id: unique, stable, file-name safe (see the module docstring).
        video_path: the video file, absolute.
        start_sec, end_sec: the clip's time span in the video, ``0 <= start_sec < end_sec``.
        text: the cleaned task string ("pick up a knife").
        raw_text: the narration or manifest text as read ("#C C picks up a knife").
        source: where it came from: ``ego4d/narration_pass_1``, ``manifest``.
    """

    clip_id: str
    video_path: Path
    start_sec: float
    end_sec: float
    text: str
    raw_text: str
    source: str

    @property
    def duration_sec(self) -> float:
        return self.end_sec - self.start_sec


@dataclass
class SkipReport:
    """How many clip candidates were dropped, per reason, with a few examples of each."""

    max_examples: int = 5
    kept: int = 0
    counts: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def add(self, reason: str, example: str) -> None:
        self.counts[reason] += 1
        shown = self.examples.setdefault(reason, [])
        if len(shown) < self.max_examples:
            shown.append(example)

    @property
    def skipped(self) -> int:
        return sum(self.counts.values())

    def to_dict(self) -> dict:
        """JSON-ready: ``{"kept", "skipped", "reasons": {reason: {"count", "examples"}}}``."""
        reasons = {
            r: {"count": n, "examples": self.examples.get(r, [])}
            for r, n in sorted(self.counts.items())
        }
        return {"kept": self.kept, "skipped": self.skipped, "reasons": reasons}

    def __str__(self) -> str:
        lines = [f"kept {self.kept} clips, skipped {self.skipped}"]
        for reason, n in self.counts.most_common():
            lines.append(f"  {reason}: {n} (e.g. {'; '.join(self.examples.get(reason, []))})")
        return "\n".join(lines)


@dataclass(frozen=True)
class ClipWindowRule:
    """The clip ``[t - before_sec, t + after_sec]`` around a narration at time ``t``.

    Defaults (a centred 3.5 s window, ``boundary="clip"``, at least 1 s):

    * Centred: an Ego4D timestamp marks one instant of the narrated action with no start or end,
      so, like EgoClip (EgoVLP) and LaViLa, the window is centred on it.
    * 3.5 s: sampled at the paper's 3 fps it gives 11 frames, i.e. a window of T = 10 steps plus
      the next-step target, in line with the paper's 8M frames / 800k clips = 10
      frames per clip. Ego4D narrates every few seconds, so longer windows would mostly overlap
      the neighbouring actions.
    * ``boundary``: what happens near the video's start or end. ``"clip"`` cuts the window at
      ``[0, duration]`` (the clip stays centred on its action but is shorter); ``"shift"`` slides
      it inside the video, keeping its length (more frames, less centred). A window of the
      video's length or more becomes the whole video either way.
    * ``min_duration_sec=1``: a clip cut shorter than that (3 frames at 3 fps) is skipped as
      ``window_too_short``: too few steps to train on.

    A timestamp outside ``[0, duration]`` is skipped as ``timestamp_outside_video``.
    """

    before_sec: float = 1.75
    after_sec: float = 1.75
    boundary: str = "clip"
    min_duration_sec: float = 1.0

    def __post_init__(self) -> None:
        if self.before_sec < 0 or self.after_sec < 0 or self.before_sec + self.after_sec <= 0:
            raise ValueError(
                f"before_sec and after_sec must be >= 0 with a positive sum, got {self}"
            )
        if self.boundary not in BOUNDARY_MODES:
            raise ValueError(f"boundary must be one of {BOUNDARY_MODES}, got {self.boundary!r}")
        if self.min_duration_sec < 0:
            raise ValueError(f"min_duration_sec must be >= 0, got {self.min_duration_sec}")

    def window(
        self, timestamp_sec: float, duration_sec: float
    ) -> tuple[tuple[float, float] | None, str | None]:
        """``((start, end), None)``, or ``(None, skip_reason)``."""
        if not 0.0 <= timestamp_sec <= duration_sec:
            return None, SKIP_OUTSIDE_VIDEO
        start, end = timestamp_sec - self.before_sec, timestamp_sec + self.after_sec
        if self.boundary == "shift":
            # Slide right past the start, then left past the end; a window longer than the video
            # is then cut by the clamp below.
            start, end = start - min(start, 0.0), end - min(start, 0.0)
            overshoot = max(end - duration_sec, 0.0)
            start, end = start - overshoot, end - overshoot
        start, end = max(start, 0.0), min(end, duration_sec)
        if end - start < self.min_duration_sec or end <= start:
            return None, SKIP_TOO_SHORT
        return (start, end), None


_NARRATION_CANDIDATES = ("v2/annotations/narration.json", "narration.json")
_METADATA_CANDIDATES = ("ego4d.json", "v2/ego4d.json")


def _first_existing(root: Path, candidates: tuple[str, ...]) -> Path | None:
    return next((root / c for c in candidates if (root / c).is_file()), None)


def ego4d_annotation_paths(
    root: str | Path, narration_path: str | Path | None, metadata_path: str | Path | None
) -> list[Path]:
    """The narration and metadata files :func:`read_ego4d` reads (those found, defaults
    resolved as it resolves them)."""
    root = Path(root).absolute()
    found = [
        Path(given) if given is not None else _first_existing(root, candidates)
        for given, candidates in (
            (narration_path, _NARRATION_CANDIDATES),
            (metadata_path, _METADATA_CANDIDATES),
        )
    ]
    return [p for p in found if p is not None]


def _is_number(value) -> bool:
    """A finite JSON number; ``true``/``false`` are not (Python counts bools as ints)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        twice = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"duplicate key(s) {twice}: the later one would silently replace the first")
    return dict(pairs)


def _load_json(path: Path, what: str):
    """A JSON file; a ValueError naming the file for text that is not JSON or repeats a key."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f, object_pairs_hook=_unique_keys)
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a valid {what} ({e}); fix or re-download the file") from None


def _structure_error(path: Path, where: str, expected: str, got) -> ValueError:
    return ValueError(
        f"{path}: {where} must be {expected}, got {type(got).__name__}; the file does not "
        "follow Ego4D's layout (see lerobot_arvrm.human.clips)"
    )


def _load_ego4d_durations(path: Path) -> dict[str, float]:
    """``ego4d.json`` -> ``{video_uid: duration_sec}`` for videos whose duration is known."""
    metadata = _load_json(path, "Ego4D metadata file (JSON)")
    if not isinstance(metadata, dict) or not isinstance(metadata.get("videos", []), list):
        raise _structure_error(path, '"videos"', "a list in an object", metadata)
    durations = {}
    for index, video in enumerate(metadata.get("videos", [])):
        if not isinstance(video, dict):
            raise _structure_error(path, f"videos[{index}]", "an object", video)
        duration = video.get(
            "duration_sec", (video.get("video_metadata") or {}).get("video_duration_sec")
        )
        if "video_uid" in video and _is_number(duration) and duration > 0:
            durations[video["video_uid"]] = float(duration)
    return durations


def _narration_entries(path: Path, uid: str, video, pass_name: str) -> list[dict] | None:
    """A video's narrations of one pass (``None`` when the pass is absent), structure checked."""
    if not isinstance(video, dict):
        raise _structure_error(path, f"video {uid!r}", "an object of narration passes", video)
    narration_pass = video.get(pass_name)
    if narration_pass is None:
        return None
    where = f"{uid!r} {pass_name}"
    if not isinstance(narration_pass, dict):
        raise _structure_error(path, where, 'an object with a "narrations" list', narration_pass)
    entries = narration_pass.get("narrations")
    if entries is None:
        return None
    if not isinstance(entries, list):
        raise _structure_error(path, f"{where} narrations", "a list", entries)
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise _structure_error(path, f"{where} narrations[{index}]", "an object", entry)
    return entries


def read_ego4d(
    root: str | Path,
    *,
    narration_path: str | Path | None = None,
    metadata_path: str | Path | None = None,
    videos_dir: str | Path | None = None,
    window: ClipWindowRule = ClipWindowRule(),
    passes: tuple[str, ...] = ("narration_pass_1",),
    video_ext: str = ".mp4",
) -> tuple[list[HumanClip], SkipReport]:
    """Clips around the narrations of an Ego4D-layout directory.

    Args:
        root: the Ego4D download directory; the other paths default to its layout (see the
            module docstring).
        narration_path, metadata_path, videos_dir: override those defaults.
        window: how a narration's timestamp becomes a clip.
        passes: which narration passes to read. Ego4D's two passes are two annotators narrating
            the same video, so reading both gives most actions twice, with different words; the
            default keeps pass 1 only.
        video_ext: the video files' extension (``<videos_dir>/<video_uid><video_ext>``).
    Returns:
        The clips, ordered by video uid, pass and narration index, and the skip report. Its
        counts are per narration, except ``no_narration_pass``: one per video and missing pass.
    """
    root = Path(root).absolute()
    for name in passes:
        if not _PASS_NAME.match(name):
            raise ValueError(f"pass names look like 'narration_pass_1', got {name!r}")
    if narration_path is None:
        narration_path = _first_existing(root, _NARRATION_CANDIDATES)
        if narration_path is None:
            raise FileNotFoundError(
                f"no v2/annotations/narration.json or narration.json under {root}; "
                "pass narration_path="
            )
    if metadata_path is None:
        metadata_path = _first_existing(root, _METADATA_CANDIDATES)
        if metadata_path is None:
            raise FileNotFoundError(
                f"no ego4d.json or v2/ego4d.json under {root}; pass metadata_path="
            )
    videos_dir = (
        Path(videos_dir).absolute() if videos_dir is not None else root / "v2" / "full_scale"
    )

    narration_path = Path(narration_path)
    narrations_by_video = _load_json(narration_path, "Ego4D narration file (JSON)")
    if not isinstance(narrations_by_video, dict):
        raise _structure_error(
            narration_path, "the top level", "an object {video_uid: passes}", narrations_by_video
        )
    durations = _load_ego4d_durations(Path(metadata_path))

    clips: list[HumanClip] = []
    report = SkipReport()
    for uid in sorted(narrations_by_video):
        video_path = videos_dir / f"{uid}{video_ext}"
        # Video-level problems are found once per video but counted per narration, so the counts
        # always add up to the number of candidate clips.
        video_problem = None
        if not _SAFE_ID.match(uid):
            # the uid names the video file and the clip files: "../x" would leave their folders
            video_problem = (SKIP_UNSAFE_UID, f"{uid!r} is not made of [A-Za-z0-9._-]")
        elif uid not in durations:
            video_problem = (SKIP_METADATA_MISSING, f"{uid} not in {metadata_path}")
        elif not video_path.is_file():
            video_problem = (SKIP_VIDEO_MISSING, str(video_path))
        for pass_name in passes:
            entries = _narration_entries(narration_path, uid, narrations_by_video[uid], pass_name)
            if entries is None:
                report.add(SKIP_NO_PASS, f"{uid}: no {pass_name}")
                continue
            source = f"ego4d/{pass_name}"
            pass_tag = "p" + _PASS_NAME.match(pass_name).group(1)
            for index, entry in enumerate(entries):
                clip_id = f"{uid}_{pass_tag}_{index:05d}"
                raw = entry.get("narration_text") or ""
                if not isinstance(raw, str):
                    report.add(SKIP_BAD_NARRATION, f"{clip_id}: narration_text={raw!r}")
                    continue
                cleaned = clean_narration(raw)
                if cleaned.text is None:
                    report.add(cleaned.reason, f"{clip_id}: {raw!r}")
                    continue
                if video_problem is not None:
                    report.add(video_problem[0], f"{clip_id}: {video_problem[1]}")
                    continue
                t = entry.get("timestamp_sec")
                if not _is_number(t):
                    report.add(SKIP_BAD_NARRATION, f"{clip_id}: timestamp_sec={t!r}")
                    continue
                span, reason = window.window(float(t), durations[uid])
                if span is None:
                    report.add(reason, f"{clip_id}: t={t:.2f}s in a {durations[uid]:.2f}s video")
                    continue
                clips.append(
                    HumanClip(clip_id, video_path, span[0], span[1], cleaned.text, raw, source)
                )
    report.kept = len(clips)
    return clips, report


def _manifest_rows(path: Path):
    """Yield ``(row_number, dict | None)``: None for a JSONL line that is not a JSON object."""
    suffix = path.suffix.lower()
    if suffix == ".csv":
        with open(path, newline="", encoding="utf-8-sig") as f:  # -sig: spreadsheets write a BOM
            reader = csv.DictReader(f)
            missing = [c for c in _MANIFEST_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(
                    f"{path}: missing columns {missing}; "
                    f"the header must name {list(_MANIFEST_COLUMNS)}"
                )
            yield from enumerate(reader, start=2)  # line 1 is the header
    elif suffix in (".jsonl", ".ndjson"):
        with open(path, encoding="utf-8") as f:
            for number, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    row = None
                yield number, row if isinstance(row, dict) else None
    else:
        raise ValueError(f"{path}: manifest must be .csv or .jsonl, got {suffix!r}")


def _seconds(value) -> float:
    """A manifest time: a number or numeric text; ``true`` is not a time (``float(True)`` is 1)."""
    if isinstance(value, bool):
        raise TypeError(f"{value!r} is not a number of seconds")
    return float(value)


def read_manifest(path: str | Path) -> tuple[list[HumanClip], SkipReport]:
    """Clips listed in a CSV or JSONL manifest (format in the module docstring), in file order."""
    path = Path(path)
    try:
        return _read_manifest(path)
    except UnicodeDecodeError as e:
        raise ValueError(
            f"{path}: not UTF-8 text ({e}); save the manifest as UTF-8 (e.g. iconv -f latin1 -t utf-8)"
        ) from None


def _read_manifest(path: Path) -> tuple[list[HumanClip], SkipReport]:
    clips: list[HumanClip] = []
    report = SkipReport()
    seen: set[str] = set()
    for number, row in _manifest_rows(path):
        where = f"{path.name}:{number}"
        if row is None:
            report.add(SKIP_BAD_ROW, f"{where}: not a JSON object")
            continue
        # An empty text is not a bad row: clean_narration counts it as "empty" below.
        missing = [c for c in ("video_path", "start_sec", "end_sec") if row.get(c) in (None, "")]
        if missing:
            report.add(SKIP_BAD_ROW, f"{where}: no {', '.join(missing)}")
            continue
        try:
            start, end = _seconds(row["start_sec"]), _seconds(row["end_sec"])
        except (TypeError, ValueError):
            report.add(
                SKIP_BAD_ROW, f"{where}: start_sec={row['start_sec']!r} end_sec={row['end_sec']!r}"
            )
            continue
        if not (math.isfinite(start) and math.isfinite(end) and 0.0 <= start < end):
            report.add(SKIP_BAD_ROW, f"{where}: needs 0 <= start_sec < end_sec, got {start}, {end}")
            continue
        raw = str(row.get("text") or "")
        written = Path(str(row["video_path"])).as_posix()
        clip_id = str(row.get("clip_id") or "")
        if not clip_id:
            key = f"{written}\0{start!r}\0{end!r}\0{raw}"
            stem = _UNSAFE_CHARS.sub("_", Path(written).stem) or "clip"
            clip_id = f"{stem}-{hashlib.sha1(key.encode()).hexdigest()[:12]}"
        elif not _SAFE_ID.match(clip_id):
            report.add(SKIP_BAD_ROW, f"{where}: clip_id {clip_id!r} is not made of [A-Za-z0-9._-]")
            continue
        if clip_id in seen:
            report.add(SKIP_DUPLICATE, f"{where}: {clip_id}")
            continue
        seen.add(clip_id)
        cleaned = clean_narration(raw)
        if cleaned.text is None:
            report.add(cleaned.reason, f"{where}: {raw!r}")
            continue
        video_path = Path(written).expanduser()
        if not video_path.is_absolute():
            video_path = path.absolute().parent / video_path
        if not video_path.is_file():
            report.add(SKIP_VIDEO_MISSING, f"{where}: {video_path}")
            continue
        clips.append(HumanClip(clip_id, video_path, start, end, cleaned.text, raw, "manifest"))
    report.kept = len(clips)
    return clips, report
