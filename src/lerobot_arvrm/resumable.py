"""Building blocks of long dataset-writing jobs that survive a kill and resume where they stopped.

The project's dataset commands (``arvrm-collect-metaworld``, ``arvrm-convert-human``, the human
corpus generator) share one recipe; this module holds its generic parts:

1. A work directory next to the output, locked by :func:`locked_work_dir`, which also keeps the
   job's *fingerprint* (every argument that affects the output) in ``config.json``: a rerun with
   the same fingerprint resumes, a different one is refused with the differing arguments named
   (:func:`fingerprint_diff`), or wiped with ``overwrite``.
2. Each finished unit of work (an episode, a clip) is written with :func:`atomic_write_npz` /
   :func:`atomic_write_bytes` (temp file, fsync, ``rename``, fsync of the directory), then
   committed by one fsynced line of a :class:`Journal`. A kill loses at most the units in flight;
   a torn last journal line is dropped when the journal is reopened.
3. The dataset is built from the journal into ``<work>/dataset`` and moved to the output with
   one ``rename`` (:func:`publish_dir`), so the output either does not exist or is complete.
   :func:`existing_output_info` tells whether an existing output was made with the same
   fingerprint (nothing to do), or must be refused.

:func:`run_resumable` puts the three together: a job supplies only the locked work itself, how
to read its result back from a finished output, and how to print it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import time
from collections.abc import Callable, Hashable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

__all__ = [
    "Journal",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_npz",
    "existing_output_info",
    "fingerprint_diff",
    "fsync_dir",
    "locked_work_dir",
    "publish_dir",
    "quiet_dataset_writing",
    "quiet_video_encoders",
    "run_resumable",
]

Result = TypeVar("Result")


def fsync_dir(path: Path) -> None:
    """Make a rename or a new file in ``path`` durable (best effort: some filesystems refuse)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def _atomic_file(path: Path) -> Iterator[Any]:
    """A binary file object whose content replaces ``path`` in one rename once it is durable."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only left over when writing failed
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with _atomic_file(path) as f:
        f.write(data)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``numpy.savez_compressed`` to ``path``, atomically (creates the parent directories)."""
    with _atomic_file(path) as f:
        np.savez_compressed(f, **arrays)


class Journal:
    """Append-only JSONL journal of finished work units, one fsynced line per unit.

    ``key(entry)`` names the unit an entry belongs to; a later entry for the same key replaces the
    earlier one. Lines that are not JSON, or for which ``key`` raises ``KeyError``, ``TypeError``
    or ``ValueError`` (so ``key`` can also check the fields it needs), are what a kill in the
    middle of a write leaves: they are dropped when the journal is opened.
    """

    def __init__(self, path: Path, key: Callable[[dict], Hashable]):
        self.path = path
        self.key = key
        self.entries: dict[Hashable, dict] = {}
        if path.exists():
            lines = []
            for raw in path.read_bytes().split(b"\n"):
                if not raw.strip():
                    continue
                try:
                    entry = json.loads(raw)
                    unit = key(entry)
                except (ValueError, KeyError, TypeError):
                    continue  # a torn line from a kill mid-write
                self.entries[unit] = entry
                lines.append(json.dumps(entry, sort_keys=True))
            # rewrite without torn lines so that appends start on a fresh line
            atomic_write_bytes(path, "".join(line + "\n" for line in lines).encode())
        self._file = open(path, "ab")  # noqa: SIM115 - closed by close()

    def drop(self, unit: Hashable) -> None:
        """Forget a unit (its result turned out to be lost) so that it is redone."""
        self.entries.pop(unit, None)

    def append(self, entry: dict) -> None:
        self._file.write((json.dumps(entry, sort_keys=True) + "\n").encode())
        self._file.flush()
        os.fsync(self._file.fileno())
        self.entries[self.key(entry)] = entry

    def close(self) -> None:
        self._file.close()


def fingerprint_diff(there: dict, now: dict) -> str:
    """``"key: old (there) != new (now); ..."`` for every key whose value differs.

    Nested dicts are compared key by key and named with dots (``source.fps``), so the message
    points at the one argument that changed.
    """
    return "; ".join(_diff_parts(there, now, "")) or "nothing"


def _diff_parts(there: dict, now: dict, prefix: str) -> list[str]:
    parts = []
    for key in sorted(set(there) | set(now)):
        old, new = there.get(key), now.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            parts += _diff_parts(old, new, f"{prefix}{key}.")
        elif old != new:
            parts.append(f"{prefix}{key}: {old!r} (there) != {new!r} (now)")
    return parts


def existing_output_info(
    root: Path,
    info_name: str,
    fingerprint: dict,
    *,
    overwrite: bool,
    tool: str,
    error: type[Exception],
) -> dict | None:
    """What to do with an existing output directory ``root`` of the job with ``fingerprint``.

    Returns ``root/meta/<info_name>`` (parsed) when ``root`` is a complete output of the same
    fingerprint, i.e. there is nothing to do; ``None`` when ``root`` does not exist or
    ``overwrite`` is set. Otherwise raises ``error`` naming the differing arguments.
    """
    if not root.exists():
        return None
    info = None
    with contextlib.suppress(ValueError, OSError):
        info = json.loads((root / "meta" / info_name).read_text())
    if overwrite:
        return None
    if isinstance(info, dict) and info.get("fingerprint") == fingerprint:
        return info
    why = (
        f"it was made with other arguments ({fingerprint_diff(info['fingerprint'], fingerprint)})"
        if isinstance(info, dict) and isinstance(info.get("fingerprint"), dict)
        else f"it is not an {tool} dataset"
    )
    raise error(
        f"Output directory {root} already exists and {why}. "
        "Use another output directory, delete it, or pass --overwrite to replace it."
    )


@contextlib.contextmanager
def locked_work_dir(
    work: Path,
    fingerprint: dict,
    *,
    overwrite: bool,
    what: str,
    error: type[Exception],
) -> Iterator[Path]:
    """Hold the exclusive lock of the work directory ``work`` of a job with ``fingerprint``.

    A work directory left by an interrupted job with another fingerprint is refused (``error``
    naming the differing arguments), or emptied when ``overwrite`` is set; ``what`` names the job
    in messages ("collection", "conversion"). The fingerprint is then (re)written to
    ``config.json``. Yields ``work``.
    """
    work.mkdir(parents=True, exist_ok=True)
    with open(work / "lock", "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise error(f"Another {what} is running in {work}.") from None
        config_path = work / "config.json"
        if config_path.exists():
            try:
                old = json.loads(config_path.read_text())
            except ValueError:
                old = None
            if old != fingerprint:
                if not overwrite:
                    diff = (
                        fingerprint_diff(old, fingerprint)
                        if isinstance(old, dict)
                        else "unreadable config"
                    )
                    raise error(
                        f"{work} holds an interrupted {what} with other arguments ({diff}). "
                        "Rerun with the same arguments to resume it, or pass --overwrite to "
                        "discard it."
                    )
                for child in work.iterdir():
                    if child.name != "lock":
                        shutil.rmtree(child) if child.is_dir() else child.unlink()
        atomic_write_json(config_path, fingerprint)
        yield work  # the lock is released when the file closes


def run_resumable(
    root: Path,
    work: Path,
    fingerprint: dict,
    *,
    info_name: str,
    overwrite: bool,
    tool: str,
    what: str,
    error: type[Exception],
    run: Callable[[Path], Result],
    result_from_info: Callable[[dict], Result],
    print_summary: Callable[[Result, float], None],
) -> Result:
    """Run (or resume, or skip) the job of ``fingerprint`` that writes ``root`` via ``work``.

    A complete output of the same fingerprint is left as it is (its result is read back with
    ``result_from_info(root/meta/<info_name>)``, and a work directory left by a kill right after
    the final rename is removed). Otherwise ``run(work)`` does the job while holding the work
    directory's lock (:func:`locked_work_dir`), and the work directory is removed once it returns.
    Either way ``print_summary(result, seconds)`` reports it; ``tool`` and ``what`` name the
    command and the job in messages, ``error`` is the exception raised on a refused output.
    """
    t_start = time.perf_counter()
    info = existing_output_info(
        root, info_name, fingerprint, overwrite=overwrite, tool=tool, error=error
    )
    if info is not None:
        if work.exists():
            shutil.rmtree(work)
        print(f"{root} is already a complete {what} with these arguments; nothing to do.")
        result = result_from_info(info)
        print_summary(result, 0.0)
        return result
    with locked_work_dir(work, fingerprint, overwrite=overwrite, what=what, error=error):
        result = run(work)
        shutil.rmtree(work, ignore_errors=True)
    print_summary(result, time.perf_counter() - t_start)
    return result


def publish_dir(build: Path, root: Path) -> None:
    """Move the finished ``build`` directory to ``root``, replacing an older ``root`` only now."""
    if root.exists():
        shutil.rmtree(root)
    os.rename(build, root)
    fsync_dir(root.parent)


@contextlib.contextmanager
def quiet_dataset_writing(build: Path) -> Iterator[None]:
    """Around the writing of a LeRobotDataset at ``build``: no per-episode ``datasets`` bars.

    ``LeRobotDataset.save_episode`` shows a "Map" bar per episode; afterwards the empty
    ``images/`` directory of LeRobot's temporary frame files is removed.
    """
    import datasets

    bars_were_on = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if bars_were_on:
            datasets.enable_progress_bars()
    images = build / "images"
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)


def quiet_video_encoders() -> None:
    """Silence the encoder chatter LeRobot's video writing prints for every episode."""
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its config per episode otherwise
    with contextlib.suppress(Exception):
        import av

        # "[mp4 @ ...] Starting second pass ..." per episode. LeRobot's video helpers call
        # av.logging.restore_default_callback(), which hands logging back to libav's own callback,
        # so libav's level has to be lowered too (PyAV's set_level alone is undone by that).
        av.logging.set_level(av.logging.ERROR)
        av.logging.set_libav_level(av.logging.ERROR)
