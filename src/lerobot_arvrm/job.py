"""One framework for the project's dataset-writing tools: :class:`ResumableJob`.

``arvrm-collect-metaworld``, ``arvrm-collect-libero``, ``arvrm-convert-human`` and
``arvrm-make-human-corpus`` are subclasses. A tool supplies its arguments (a :class:`JobConfig` dataclass, parsed by draccus, the
parser LeRobot uses), the checks and index reading done before any work (:meth:`prepare`), the
work itself (:meth:`execute`: journaled units, then a build directory) and its summary. The base
owns the rest, the same for every tool:

* **One lock per output root**, whatever the tool (:func:`~.resumable.output_lock`): two jobs,
  of one tool or of two, never write one root at once; the second is refused naming the first.
* **Checks before work**: the output is not a symbolic link, does not equal or contain one of the
  job's inputs (so ``--overwrite`` can never delete them), and its parent is writable.
* **An existing output** is left alone when it was made by this tool with the same arguments from
  unchanged inputs (nothing to do); otherwise the job is refused with the reason, except that
  ``--overwrite`` rebuilds this tool's own earlier output. Another tool's or a foreign directory
  is never replaced, even with ``--overwrite`` (an empty directory is used as it is).
* **The work directory** ``<parent>/.<root name>.<work_suffix>`` holds the argument fingerprint
  (``config.json``) and the :class:`~.resumable.Journal`. A rerun with the same arguments resumes;
  other arguments are refused, naming them; ``--overwrite`` discards the work directory, journal
  included. Each journaled unit records the size and mtime of the files it read
  (:func:`~.resumable.file_stamps`, as ``entry["inputs"]``), and is redone when they changed
  (:meth:`is_current`).
* **Publication**: the finished build is renamed to the root in one rename, replacing only the
  own earlier output that was checked at the start (:func:`~.resumable.publish_dir`). The output
  info file records the tool, the fingerprint (with a version stamp of the packages that shape
  the output) and the stamps of every input, so a later run notices changed inputs.
* **Signals**: SIGTERM (what Slurm and Kubernetes send) unwinds the job like an exception, so its
  worker pools are shut down; pool workers also run :func:`die_with` so that a SIGKILLed parent
  does not leave them behind.
"""

from __future__ import annotations

import abc
import contextlib
import json
import os
import re
import select
import shutil
import signal
import sys
import threading
import time
import typing
from collections.abc import Callable, Hashable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar, Generic, TypeVar

from .resumable import (
    Journal,
    atomic_write_json,
    changed_inputs,
    dir_identity,
    file_stamps,
    fingerprint_diff,
    installed_versions,
    output_lock,
    publish_dir,
    quiet_dataset_writing,
    quiet_video_encoders,
    video_frame_shortfalls,
)

__all__ = ["JobConfig", "JobError", "ResumableJob", "die_with", "in_own_process_group", "parse_config"]

Result = TypeVar("Result")

# at most this many changed inputs are listed in a message (a re-rendered corpus changes all)
_SHOWN = 5


class JobError(RuntimeError):
    """A user-facing error of a dataset-writing job: it names the file, the field and the fix."""


@dataclass
class JobConfig:
    """Arguments every dataset-writing tool has."""

    overwrite: bool = False
    """Rebuild this tool's own earlier output, and discard an interrupted run's work directory."""
    progress: bool = True
    """Show progress bars (``--no-progress`` hides them)."""


class ResumableJob(abc.ABC, Generic[Result]):
    """A dataset-writing job that survives a kill and resumes (see the module docstring)."""

    tool: ClassVar[str]  # the command's name, in messages
    what: ClassVar[str]  # "conversion", in messages
    error: ClassVar[type[JobError]]
    config_class: ClassVar[type[JobConfig]]
    info_path: ClassVar[str]  # the output's info file, relative to the root
    work_suffix: ClassVar[str]  # <parent>/.<root name>.<work_suffix>
    format_version: ClassVar[int]
    flag_aliases: ClassVar[dict[str, str]] = {}  # legacy flag name -> field name
    # a file that marks an output of an older version without info_path (replaceable, stale)
    legacy_marker: ClassVar[str | None] = None

    def __init__(
        self, cfg: JobConfig, *, on_event: Callable[[str, dict], None] | None = None
    ) -> None:
        self.cfg = cfg
        self.on_event = on_event
        self.inputs: dict[str, list[int] | None] = {}  # stamps of every input read

    # ----------------------------------------------------------------- what a tool supplies
    @abc.abstractmethod
    def prepare(self) -> Path:
        """Check the arguments and read the inputs' indexes; returns the output root.

        Runs before anything is written, so bad arguments and inputs fail here, named.
        """

    @abc.abstractmethod
    def settings(self) -> dict[str, Any]:
        """Every argument that affects the output (the fingerprint, without the version stamp)."""

    def packages(self) -> tuple[str, ...]:
        """The packages whose versions shape the output (stamped into the fingerprint)."""
        return ()

    def input_paths(self) -> list[Path]:
        """Files and directories the job reads: the output may not equal or contain them.

        The files among them are stamped into the output info (a rerun notices their change).
        """
        return []

    @abc.abstractmethod
    def unit_key(self, entry: dict) -> Hashable:
        """The journal key of an entry; raises ``KeyError``/``TypeError``/``ValueError`` on an
        entry lacking what the job reads (such lines are dropped as torn)."""

    @abc.abstractmethod
    def execute(self, work: Path, journal: Journal) -> tuple[Path, dict, Result]:
        """The job's work, in the locked work directory: ``(build dir, info fields, result)``."""

    @abc.abstractmethod
    def result_from_info(self, info: dict) -> Result:
        """The result of a finished output, from its info file."""

    @abc.abstractmethod
    def print_summary(self, result: Result, elapsed: float) -> None: ...

    @classmethod
    def setup_process(cls) -> None:
        """Process-wide set-up of the command line (before parsing)."""
        quiet_video_encoders()

    @classmethod
    def extra_commands(cls) -> dict[str, Callable[[], None]]:
        """Flags that print something and exit instead of running (``--list-tasks``)."""
        return {}

    # ----------------------------------------------------------------- services for a tool
    def is_current(self, entry: dict | None, files: list[Path]) -> bool:
        """A journaled ``entry`` made from these input files as they are now."""
        return entry is not None and entry.get("inputs") == file_stamps(files)

    def record(self, entry: dict) -> None:
        """Count ``entry``'s inputs among the output's inputs (checked by later runs)."""
        self.inputs.update(entry.get("inputs", {}))

    def event(self, kind: str, info: dict) -> None:
        """Tell the ``on_event`` hook (tests raise from it to simulate a kill)."""
        if self.on_event is not None:
            self.on_event(kind, dict(info))

    @contextlib.contextmanager
    def dataset_build(self, work: Path) -> Iterator[Path]:
        """``<work>/dataset``, empty, for a LeRobotDataset the base then publishes (a build a kill
        interrupted is started over; ``datasets``' per-episode bars are hidden meanwhile). On
        leaving, a video that lacks frames of its episodes is a named error, before publication."""
        build = work / "dataset"
        if build.exists():
            shutil.rmtree(build)
        with quiet_dataset_writing(build):
            yield build
        if short := video_frame_shortfalls(build):
            raise self.error(
                f"frames were lost while writing the dataset's videos ({'; '.join(short)}). "
                "Nothing was published. Rerun the same command, on a less loaded machine if the "
                "encoder could not keep up (LeRobot waits 120 s for it to finish an episode): the "
                "journal keeps the finished work and only the writing is redone. --video=false "
                "writes PNG frames instead, which no load can lose."
            )

    def create_dataset(self, build: Path, *, video: bool, longest_episode: int, **create_kwargs):
        """``LeRobotDataset.create`` at ``build`` for episodes of at most ``longest_episode`` frames.

        With ``video``, frames are encoded while they are added (LeRobot's streaming encoder: the
        same bitstream, about 1.7x faster than writing PNG files first). That encoder drops a
        frame, with only a warning, when its queue stays full for 0.1 s, as on a loaded machine;
        its default queue holds 30 frames. A queue that holds a whole episode cannot fill, so no
        frame is dropped, at the cost of buffering one episode's frames (a 600-frame episode of
        two 256 x 256 cameras: 240 MB). :meth:`dataset_build` still counts every video's frames.
        """
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        return LeRobotDataset.create(
            root=build,
            use_videos=video,
            streaming_encoding=video,
            encoder_queue_maxsize=max(longest_episode, 30),
            image_writer_threads=0 if video else 2,
            **create_kwargs,
        )

    def bar(self, **kwargs):
        """A progress bar on stderr, hidden with ``--no-progress``."""
        from tqdm.auto import tqdm

        return tqdm(disable=not self.cfg.progress, dynamic_ncols=True, file=sys.stderr, **kwargs)

    def fingerprint(self) -> dict[str, Any]:
        return {"format_version": self.format_version, **self.settings(), "versions": installed_versions(self.packages())}

    # ----------------------------------------------------------------- the recipe
    def run(self) -> Result:
        """Run, resume or skip the job; returns its result (also for a finished output)."""
        start = time.perf_counter()
        root = self.prepare()
        fingerprint = self.fingerprint()
        work = root.parent / f".{root.name}.{self.work_suffix}"
        self._check_output(root, work)
        with output_lock(root, self.tool, self.error), _sigterm_unwinds():
            info = self._finished_info(root, fingerprint)
            if info is not None:
                shutil.rmtree(work, ignore_errors=True)  # a kill right after the final rename
                print(f"{root} is already a complete {self.what} with these arguments; nothing to do.")
                result = self.result_from_info(info)
                self.print_summary(result, 0.0)
                return result
            replaces = dir_identity(root)  # own earlier output (checked above), or None
            self._open_work(work, fingerprint)
            self.inputs = file_stamps(p for p in self.input_paths() if Path(p).is_file())
            journal = Journal(work / "journal.jsonl", key=self.unit_key)
            try:
                build, info, result = self.execute(work, journal)
            finally:
                journal.close()
            info = {"tool": self.tool, "fingerprint": fingerprint, **info, "inputs": self.inputs}
            atomic_write_json(build / self.info_path, info)
            try:
                publish_dir(build, root, replaces=replaces)
            except FileExistsError as e:
                raise self.error(f"{e}. Move it away, then rerun to publish.") from None
            shutil.rmtree(work, ignore_errors=True)
        self.print_summary(result, time.perf_counter() - start)
        return result

    def _check_output(self, root: Path, work: Path) -> None:
        if root.is_symlink():
            raise self.error(
                f"output {root} is a symbolic link (to {os.readlink(root)}); the output is "
                "replaced by a rename, so pass the real directory instead"
            )
        real_root, real_work = root.resolve(), work.resolve()
        for path in self.input_paths():
            real = Path(path).expanduser().resolve()
            for out in (real_root, real_work):
                if real == out or out in real.parents:
                    raise self.error(
                        f"output {root} contains the input {path}: the output directory is "
                        "replaced as a whole, so choose an output outside the inputs"
                    )
        try:  # the lock file, the work directory and the output are created in the parent
            root.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise self.error(
                f"cannot create {root.parent} ({e.strerror}); choose another output"
            ) from None

    def _finished_info(self, root: Path, fingerprint: dict) -> dict | None:
        """The info of a finished output with nothing to do; ``None`` when the job must run."""
        if not root.exists() or (root.is_dir() and not any(root.iterdir())):
            return None
        info = None
        with contextlib.suppress(ValueError, OSError):
            info = json.loads((root / self.info_path).read_text())
        legacy = self.legacy_marker is not None and (root / self.legacy_marker).is_file()
        if not (isinstance(info, dict) and isinstance(info.get("fingerprint"), dict) or legacy):
            raise self.error(
                f"output {root} already exists and is not an {self.tool} output (no "
                f"{self.info_path}); {self.tool} replaces only its own output, even with "
                "--overwrite: delete it yourself or choose another output directory"
            )
        if isinstance(info, dict) and info.get("tool", self.tool) != self.tool:
            raise self.error(
                f"output {root} is an output of {info['tool']}, not of {self.tool} ({self.info_path} says so); "
                f"{self.tool} replaces only its own output, even with --overwrite: choose another output directory"
            )
        if self.cfg.overwrite:
            return None
        if not isinstance(info, dict):
            why = f"made by an older {self.tool} (it has no {self.info_path})"
        elif info["fingerprint"] != fingerprint:
            why = f"made with other arguments ({fingerprint_diff(info['fingerprint'], fingerprint)})"
        elif changed := changed_inputs(info.get("inputs", {})):
            shown = "; ".join(changed[:_SHOWN]) + (
                f"; and {len(changed) - _SHOWN} more" if len(changed) > _SHOWN else ""
            )
            why = f"made from inputs that changed since ({len(changed)}: {shown})"
        else:
            return info
        raise self.error(
            f"output {root} already exists and was {why}. Use another output directory, or pass "
            "--overwrite to rebuild it."
        )

    def _open_work(self, work: Path, fingerprint: dict) -> None:
        """The work directory with ``config.json`` = ``fingerprint``, emptied when it held an
        interrupted run the job may not resume."""
        try:
            work.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise self.error(f"cannot create the work directory {work} ({e.strerror})") from None
        config = work / "config.json"
        old = None
        with contextlib.suppress(ValueError, OSError):
            old = json.loads(config.read_text())
        if config.exists() and old != fingerprint and not self.cfg.overwrite:
            diff = fingerprint_diff(old, fingerprint) if isinstance(old, dict) else "unreadable config"
            raise self.error(
                f"{work} holds an interrupted {self.what} with other arguments ({diff}). Rerun "
                "with the same arguments to resume it, or pass --overwrite to discard it."
            )
        if self.cfg.overwrite or old != fingerprint:
            for child in work.iterdir():
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        atomic_write_json(config, fingerprint)

    # ----------------------------------------------------------------- the command line
    @classmethod
    def main(cls, argv: list[str] | None = None) -> int:
        """The console script: parse ``argv`` (draccus), run, report a :class:`JobError`."""
        import draccus

        argv = list(sys.argv[1:] if argv is None else argv)
        cls.setup_process()
        for flag, command in cls.extra_commands().items():
            if flag in argv:
                command()
                return 0
        try:
            cfg = parse_config(cls.config_class, argv, prog=cls.tool, aliases=cls.flag_aliases)
            cls(cfg).run()
        except (JobError, draccus.utils.DraccusException) as e:
            print(f"{cls.tool}: error: {e}", file=sys.stderr)
            return 2
        return 0


_BOOL_WORDS = {"true", "false", "yes", "no", "1", "0", "on", "off"}
_FLAG = re.compile(r"^--?[A-Za-z]")


def parse_config(config_class: type, argv: list[str], *, prog: str, aliases: dict[str, str]):
    """``config_class`` from ``argv`` with draccus, accepting the tools' historical spellings.

    Besides draccus's ``--field_name value`` / ``--field_name=value``: dashes in flag names
    (``--ego4d-root``), bare boolean flags (``--overwrite``, ``--video``) and their negations
    (``--no-video``), and the aliases (``{"n": "episodes_per_task"}`` for ``-n``).
    """
    import draccus

    hints = typing.get_type_hints(config_class)
    bools = {f.name for f in fields(config_class) if hints[f.name] is bool}
    out = []
    for i, arg in enumerate(argv):
        if not _FLAG.match(arg) or arg in ("-h", "--help"):  # a value, "-1" included
            out.append(arg)
            continue
        name, eq, value = arg.lstrip("-").partition("=")
        name = name.replace("-", "_")
        name = aliases.get(name, name)
        following = argv[i + 1].lower() if i + 1 < len(argv) else None
        if not eq and name.startswith("no_") and name[3:] in bools:
            out.append(f"--{name[3:]}=false")
        elif not eq and name in bools and following not in _BOOL_WORDS:
            out.append(f"--{name}=true")
        else:
            out.append(f"--{name}{eq}{value}")
    return draccus.parse(config_class, args=out, prog=prog)


@contextlib.contextmanager
def _sigterm_unwinds() -> Iterator[None]:
    """SIGTERM raises ``SystemExit(143)`` in the main thread, so ``finally`` blocks run (pools
    shut down, the journal closes) instead of the process vanishing under its workers."""

    def unwind(signum, frame):
        raise SystemExit(128 + signum)

    try:
        previous = signal.signal(signal.SIGTERM, unwind)
    except ValueError:  # not the main thread: the caller's signals are its own business
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def in_own_process_group(command: list[str]) -> list[str]:
    """``command`` run under ``process_group.py``: in a process group of its own that is SIGKILLed
    when the command exits or this process dies.

    A command is exec'ed, so it cannot watch its parent as ``die_with`` does, and what it starts
    (lerobot-train's DataLoader workers) outlives it when it is killed. Without this, a SIGKILLed
    experiment runner would leave its lerobot-train writing into the directory the next runner
    trains in again, and the workers of a killed lerobot-train running for good.
    """
    return [sys.executable, str(Path(__file__).with_name("process_group.py")), str(os.getpid()), *command]


def die_with(pid: int) -> None:
    """In a worker process: exit as soon as process ``pid`` (the job's main process) ends.

    A SIGKILLed parent runs no clean-up, and a forkserver's workers are not even its children, so
    each worker watches the parent itself: a pidfd becomes readable when the process exits.
    """
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None

    def watch() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:  # no pidfd (not Linux): look once a second
            with contextlib.suppress(ProcessLookupError):
                while True:
                    os.kill(pid, 0)
                    time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
