"""Building blocks of long dataset-writing jobs that survive a kill and resume where they stopped.

:class:`lerobot_arvrm.job.ResumableJob` puts them together for the project's dataset commands;
:mod:`lerobot_arvrm.retrieval` uses some on their own.

* Atomic files: :func:`atomic_write_npz` / :func:`atomic_write_bytes` / :func:`atomic_write_json`
  (temp file, fsync, ``rename``, fsync of the directory).
* :class:`Journal`: finished units of work, one fsynced JSON line each; a torn last line (a kill
  mid-write) is dropped when it is reopened.
* Input stamps (:func:`file_stamps`, :func:`changed_inputs`): size and mtime of the files a unit
  read, so a resume can tell a unit made from inputs that have changed since;
  :func:`dataset_digest` stamps a whole LeRobotDataset (less the files a consumer does not read),
  :func:`file_digest` hashes a file's content, :func:`installed_versions` names the packages.
* The output root: its lock (:func:`output_lock`, one per root whatever the tool) and its
  publication in one rename (:func:`publish_dir`), which replaces only the directory its caller
  checked, so the output either does not exist or is complete, and nobody else's is deleted.
"""

from __future__ import annotations

import contextlib
import fcntl
import fnmatch
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Hashable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "SIDECAR_GLOB",
    "Journal",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_npz",
    "changed_inputs",
    "dataset_digest",
    "dir_identity",
    "file_digest",
    "file_stamps",
    "fingerprint_diff",
    "fsync_dir",
    "installed_versions",
    "output_lock",
    "output_lock_path",
    "publish_dir",
    "quiet_dataset_writing",
    "quiet_video_encoders",
    "video_frame_shortfalls",
]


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


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray], compressed: bool = True) -> None:
    """``numpy.savez_compressed`` (``numpy.savez`` if not ``compressed``) to ``path``, atomically
    (creates the parent directories)."""
    with _atomic_file(path) as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)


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


# ---------------------------------------------------------------------------------------------
# input stamps: has an input file changed since a unit of work read it?


def file_stamps(paths) -> dict[str, list[int] | None]:
    """``{absolute path: [size, mtime_ns]}`` of each file (``None`` for a missing one).

    Size and modification time, not a content hash: a resume stats every input of every unit
    (Ego4D: 800k clips), and rewriting a file (re-rendering, re-estimating) changes both.
    """
    stamps = {}
    for path in paths:
        path = Path(path).absolute()
        try:
            st = path.stat()
        except OSError:
            stamps[str(path)] = None
        else:
            stamps[str(path)] = [st.st_size, st.st_mtime_ns]
    return stamps


# The project's own files in a dataset's meta/ (how the data was made: sidecars.py). LeRobot's
# dataset tools do not carry them, arvrm-carry-sidecars rewrites them; no frame depends on them.
SIDECAR_GLOB = "arvrm_*.json"
# Where a LeRobotDataset v3 keeps its frames, videos and metadata (the project's caches, such as
# the feature store's arvrm_features/, live beside them and are no part of the data).
DATASET_DIRS = ("data", "videos", "images", "meta")


def dataset_digest(root: Path, ignore: tuple[str, ...] = ()) -> str:
    """A hash of the stamps (:func:`file_stamps`) of every file of the LeRobotDataset at ``root``.

    ``ignore``: glob patterns on the files' paths relative to ``root`` (``meta/stats.json``) that
    the caller's result does not depend on, so that editing them keeps the digest. Any other file
    added, removed or rewritten changes it.
    """
    root = Path(root)
    files = sorted(
        p for d in DATASET_DIRS for p in (root / d).rglob("*")
        if p.is_file() and not any(fnmatch.fnmatch(p.relative_to(root).as_posix(), pattern) for pattern in ignore)
    )  # fmt: skip
    stamps = {p.relative_to(root).as_posix(): s for p, s in zip(files, file_stamps(files).values(), strict=True)}
    return hashlib.sha1(json.dumps(stamps, sort_keys=True).encode()).hexdigest()


def file_digest(path: Path) -> str:
    """sha1 of a file's content (for files whose stamps are not enough: checkpoints, configs)."""
    digest = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def installed_versions(packages) -> dict[str, str]:
    """``{package: installed version}`` ("?" for one that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for package in packages:
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = "?"
    return versions


def changed_inputs(recorded: dict[str, list[int] | None]) -> list[str]:
    """The files of ``recorded`` (:func:`file_stamps`) whose stamp differs now, described."""
    now = file_stamps(recorded)
    changed = []
    for path, old in recorded.items():
        new = now[str(Path(path).absolute())]
        if old != new:
            was = "missing" if old is None else f"{old[0]} bytes, mtime {old[1]}"
            is_ = "missing" if new is None else f"{new[0]} bytes, mtime {new[1]}"
            changed.append(f"{path} ({was} then, {is_} now)")
    return changed


# ---------------------------------------------------------------------------------------------
# the output root: its lock, its checks, its publication


def output_lock_path(root: Path) -> Path:
    """The one lock file of an output root, whichever tool writes it (``<parent>/.<name>.lock``)."""
    return root.parent / f".{root.name}.lock"


@contextlib.contextmanager
def output_lock(root: Path, tool: str, error: type[Exception]) -> Iterator[None]:
    """Hold the exclusive lock of the output root ``root`` for ``tool``.

    Every dataset-writing tool takes this same lock for its root, so two of them (the same tool
    or two different ones) never write or replace one root at once. The lock file names its
    holder (tool, pid, start time), so the refusal says who holds it. The kernel drops the lock when
    the holder dies, however it dies, so a killed holder's lock is taken over by the next job.
    """
    path = output_lock_path(root)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path, "a+")  # noqa: SIM115 - closed below
    except OSError as e:
        raise error(
            f"{root}: cannot create the lock file {path} ({e.strerror}); the directory "
            f"{path.parent} must be writable, or choose an output elsewhere"
        ) from None
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = ""
            for _ in range(20):  # the holder truncates, then writes its line: an empty read is that moment
                lock.seek(0)
                if holder := lock.read().strip():
                    break
                time.sleep(0.01)
            holder = holder or "another job"
            raise error(
                f"{root} is being written by {holder} (lock {path}); wait for it to finish, or "
                "choose another output directory"
            ) from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"{tool} (pid {os.getpid()}, started {time.strftime('%Y-%m-%d %H:%M:%S %Z')})\n")
        lock.flush()
        yield


def dir_identity(path: Path) -> tuple[int, int] | None:
    """``(st_dev, st_ino)`` of the directory at ``path`` (not following a link), or ``None``."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino)


def publish_dir(build: Path, root: Path, *, replaces: tuple[int, int] | None = None) -> None:
    """Move the finished ``build`` directory to ``root`` in one rename.

    ``root`` must not exist, be an empty directory, or be the very directory ``replaces``
    identifies (:func:`dir_identity`, taken when its owner was checked): anything else at
    ``root`` was put there by someone else since, and is never deleted (``FileExistsError``).
    A replaced ``root`` is first renamed aside and deleted only once ``build`` is in its place,
    so a kill never leaves a half-deleted output.
    """
    aside = root.with_name(f".{root.name}.replaced")
    if aside.exists():
        shutil.rmtree(aside)  # left by a kill between the two renames below
    now = dir_identity(root)
    if now is not None:
        if root.is_dir() and not root.is_symlink() and not any(root.iterdir()):
            root.rmdir()
        elif now != replaces:
            raise FileExistsError(
                f"{root} appeared or changed while this job ran; it was left as it is and the "
                f"finished result is in {build}"
            )
        else:
            os.rename(root, aside)
    os.rename(build, root)
    fsync_dir(root.parent)
    if aside.exists():
        shutil.rmtree(aside)


def video_frame_shortfalls(root: Path) -> list[str]:
    """The video files of the LeRobotDataset at ``root`` whose frame count is not its episodes'.

    LeRobot concatenates episodes into video files; each file must hold the sum of its episodes'
    ``length`` frames. Fewer means frames were lost while writing (LeRobot's streaming
    encoder drops frames with only a warning). Counts the stored packets, one per frame, without
    decoding. Returns one line per such file: ``"<file>: <n> frames, its episodes have <m>"``.
    """
    import av
    import pyarrow.parquet as pq

    info = json.loads((root / "meta" / "info.json").read_text())
    video_keys = [key for key, feature in info["features"].items() if feature["dtype"] == "video"]
    if not video_keys:
        return []
    episodes = pq.read_table(root / "meta" / "episodes").to_pylist()
    expected: dict[str, int] = {}
    for key in video_keys:
        for episode in episodes:
            name = info["video_path"].format(
                video_key=key,
                chunk_index=episode[f"videos/{key}/chunk_index"],
                file_index=episode[f"videos/{key}/file_index"],
            )
            expected[name] = expected.get(name, 0) + episode["length"]
    short = []
    for name, frames in sorted(expected.items()):
        with av.open(str(root / name)) as container:
            stored = sum(1 for packet in container.demux(video=0) if packet.size)
        if stored != frames:
            short.append(f"{root / name}: {stored} frames, its episodes have {frames}")
    return short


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
