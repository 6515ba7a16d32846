"""The resumable-job building blocks and the job framework every dataset tool shares.

``ToyJob`` is a complete :class:`ResumableJob`: it copies the lines of its input files into one
output file, one journaled unit per input, so each rule of the framework can be probed in
milliseconds. The tools' own tests probe the same rules through their command lines.
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from kill import Kill, kill_after

from lerobot_arvrm.job import JobConfig, JobError, ResumableJob, parse_config
from lerobot_arvrm.resumable import (
    Journal,
    atomic_write_json,
    atomic_write_npz,
    dir_identity,
    file_stamps,
    fingerprint_diff,
    output_lock,
    publish_dir,
)


def _key(entry):
    int(entry["frames"])  # entries without it are unusable
    return entry["unit"]


def test_journal_survives_torn_lines_and_keeps_the_last_entry(tmp_path):
    path = tmp_path / "journal.jsonl"
    journal = Journal(path, key=_key)
    journal.append({"unit": "a", "frames": 3})
    journal.append({"unit": "b", "frames": 4})
    journal.append({"unit": "a", "frames": 5})  # redone: replaces the first entry
    journal.close()
    with open(path, "ab") as f:
        f.write(b'{"unit": "c", "frames": 1}\n{"unit": "d"}\n{"unit": "e", "fr')  # torn last line

    reopened = Journal(path, key=_key)
    assert reopened.entries == {"a": {"unit": "a", "frames": 5}, "b": {"unit": "b", "frames": 4},
                                "c": {"unit": "c", "frames": 1}}  # fmt: skip
    reopened.append({"unit": "f", "frames": 2})  # starts on a fresh line after the dropped ones
    reopened.close()
    assert set(Journal(path, key=_key).entries) == {"a", "b", "c", "f"}


def test_fingerprint_diff_names_nested_arguments():
    there = {"fps": 3, "source": {"reader": "ego4d", "window_before": 1.75}, "gone": 1}
    now = {"fps": 3, "source": {"reader": "ego4d", "window_before": 2.0}}
    assert fingerprint_diff(there, now) == (
        "gone: 1 (there) != None (now); source.window_before: 1.75 (there) != 2.0 (now)"
    )
    assert fingerprint_diff(now, now) == "nothing"


def test_publish_replaces_only_the_directory_it_was_told_about(tmp_path):
    root = tmp_path / "out"
    atomic_write_npz(tmp_path / "b1" / "x.npz", {"x": np.arange(2)})
    publish_dir(tmp_path / "b1", root)  # nothing there yet
    assert not list(tmp_path.rglob(".*.tmp*"))  # no temp file left by the atomic write
    mine = dir_identity(root)
    atomic_write_npz(tmp_path / "b2" / "y.npz", {"y": np.arange(2)})
    publish_dir(tmp_path / "b2", root, replaces=mine)  # its own earlier output: replaced
    assert not (root / "x.npz").exists()
    (tmp_path / "b3").mkdir()
    with pytest.raises(FileExistsError, match="appeared or changed"):  # b2's, not the one checked
        publish_dir(tmp_path / "b3", root, replaces=mine)
    assert root.is_dir() and (tmp_path / "b3").is_dir()


# ---------------------------------------------------------------------------------------------
# the framework, through a toy job


class ToyError(JobError):
    pass


@dataclasses.dataclass
class ToyConfig(JobConfig):
    inputs: str = ""
    """Comma list of input files."""
    output: str = "out"
    upper: bool = False


class ToyJob(ResumableJob[int]):
    tool = "arvrm-toy"
    what = "toy job"
    error = ToyError
    config_class = ToyConfig
    info_path = "meta/toy.json"
    work_suffix = "toy-work"
    format_version = 1

    def prepare(self):
        self.files = [Path(p) for p in self.cfg.inputs.split(",") if p]
        return Path(self.cfg.output).absolute()

    def settings(self):
        return {"inputs": [str(p) for p in self.files], "upper": self.cfg.upper}

    def input_paths(self):
        return self.files

    def unit_key(self, entry):
        int(entry["lines"])
        return entry["unit"]

    def execute(self, work, journal):
        done = []
        for path in self.files:
            entry = journal.entries.get(str(path))
            if not self.is_current(entry, [path]):
                entry = {"unit": str(path), "inputs": file_stamps([path])}
                text = path.read_text()
                atomic_write_json(work / "units" / f"{path.name}.json", text.upper() if self.cfg.upper else text)
                journal.append({**entry, "lines": text.count("\n")})
                self.event("unit", entry)
                entry = journal.entries[str(path)]
            self.record(entry)
            done.append(path.name)
        build = work / "build"
        build.mkdir(exist_ok=True)
        texts = [json.loads((work / "units" / f"{name}.json").read_text()) for name in done]
        (build / "all.txt").write_text("".join(texts))
        return build, {"units": len(done)}, len(done)

    def result_from_info(self, info):
        return info["units"]

    def print_summary(self, result, elapsed):
        print(f"toy: {result} units")


def _inputs(tmp_path, n=3):
    files = []
    for i in range(n):
        files.append(tmp_path / "in" / f"f{i}.txt")
        files[-1].parent.mkdir(exist_ok=True)
        files[-1].write_text(f"line {i}\n")
    return files


def _toy(files, output, on_event=None, **kw):
    cfg = ToyConfig(inputs=",".join(map(str, files)), output=str(output), progress=False, **kw)
    return ToyJob(cfg, on_event=on_event)


def test_resume_redoes_units_whose_input_changed(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(Kill):
        _toy(files, out, on_event=kill_after(2)).run()
    files[0].write_text("line 0, re-rendered at another resolution\n")  # same name, new content
    redone = []
    _toy(files, out, on_event=lambda kind, info: redone.append(Path(info["unit"]).name)).run()
    assert redone == ["f0.txt", "f2.txt"]  # f1 was journaled and is unchanged
    assert (out / "all.txt").read_text() == "line 0, re-rendered at another resolution\nline 1\nline 2\n"


def test_a_finished_output_with_changed_inputs_is_not_nothing_to_do(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"
    assert _toy(files, out).run() == 3
    assert _toy(files, out).run() == 3  # unchanged: nothing to do
    files[1].write_text("edited\n")
    with pytest.raises(ToyError, match=r"inputs that changed since \(1: .*f1\.txt.*--overwrite"):
        _toy(files, out).run()
    _toy(files, out, overwrite=True).run()
    assert "edited" in (out / "all.txt").read_text()


def test_overwrite_discards_the_journal(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(Kill):
        _toy(files, out, on_event=kill_after(2)).run()
    redone = []
    _toy(files, out, overwrite=True, on_event=lambda k, i: redone.append(i)).run()
    assert len(redone) == 3  # nothing reused from the interrupted run


def test_other_arguments_are_refused_then_overwrite_starts_afresh(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(Kill):
        _toy(files, out, on_event=kill_after(1)).run()
    with pytest.raises(ToyError, match=r"interrupted toy job with other arguments \(upper: False"):
        _toy(files, out, upper=True).run()
    _toy(files, out, upper=True, overwrite=True).run()
    assert (out / "all.txt").read_text() == "LINE 0\nLINE 1\nLINE 2\n"


def test_one_lock_per_output_root_whatever_the_tool(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"
    with output_lock(out, "arvrm-other-tool", ToyError):  # another tool writes this root
        with pytest.raises(ToyError, match=r"being written by arvrm-other-tool \(pid \d+, started 20\d\d-\d\d-\d\d \d\d:\d\d:\d\d"):
            _toy(files, out).run()
    assert not out.exists()
    _toy(files, out).run()


def test_another_tools_or_a_foreign_output_is_never_replaced(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(ToyError, match="not an arvrm-toy output.*even with --overwrite"):
            _toy(files, out, overwrite=overwrite).run()
    assert (out / "notes.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _toy(files, empty).run() == 3  # an empty directory is used as it is


def test_publish_refuses_a_root_that_appeared_during_the_run(tmp_path):
    files = _inputs(tmp_path)
    out = tmp_path / "out"

    def someone_else_writes_the_root(kind, info):
        if not out.exists():
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")

    with pytest.raises(ToyError, match="appeared or changed while this job ran"):
        _toy(files, out, on_event=someone_else_writes_the_root).run()
    assert (out / "theirs.txt").read_text() == "theirs"


def test_output_equal_to_or_containing_an_input_is_refused(tmp_path):
    files = _inputs(tmp_path)
    for out in (tmp_path / "in", tmp_path):
        for overwrite in (False, True):
            with pytest.raises(ToyError, match=r"contains the input .*f0\.txt"):
                _toy(files, out, overwrite=overwrite).run()
    assert all(f.is_file() for f in files)


def test_symlinked_output_is_refused_before_any_work(tmp_path):
    files = _inputs(tmp_path)
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    ran = []
    with pytest.raises(ToyError, match="symbolic link .*pass the real directory"):
        _toy(files, tmp_path / "link", on_event=lambda k, i: ran.append(i)).run()
    assert ran == []


def test_command_lines_keep_their_historical_spellings():
    @dataclasses.dataclass
    class Cfg(JobConfig):
        ego4d_root: str | None = None
        video: bool = True
        episodes_per_task: int = 1

    cfg = parse_config(
        Cfg, ["--ego4d-root", "/x", "--no-video", "--overwrite", "-n", "4", "--no-progress"],
        prog="t", aliases={"n": "episodes_per_task"},
    )  # fmt: skip
    assert (cfg.ego4d_root, cfg.video, cfg.overwrite, cfg.episodes_per_task, cfg.progress) == (
        "/x", False, True, 4, False,
    )  # fmt: skip
    assert parse_config(Cfg, ["--video", "false", "--overwrite=true"], prog="t", aliases={}).video is False
    assert parse_config(Cfg, ["--video", "--ego4d_root=/y"], prog="t", aliases={}).video is True
    assert parse_config(Cfg, ["--episodes-per-task", "-3"], prog="t", aliases={}).episodes_per_task == -3
