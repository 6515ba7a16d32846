"""The resumable-job building blocks: journal, work-dir lock and fingerprint, existing outputs."""

import json

import numpy as np
import pytest

from lerobot_arvrm.resumable import (
    Journal,
    atomic_write_json,
    atomic_write_npz,
    existing_output_info,
    fingerprint_diff,
    locked_work_dir,
)


class JobError(RuntimeError):
    pass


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


def _lock(work, fingerprint, overwrite=False):
    return locked_work_dir(work, fingerprint, overwrite=overwrite, what="job", error=JobError)


def test_locked_work_dir(tmp_path):
    work = tmp_path / "work"
    with _lock(work, {"fps": 3}):
        atomic_write_npz(work / "units" / "a.npz", {"x": np.arange(3)})
        # a second run on the same work dir while the first holds it
        with pytest.raises(JobError, match="Another job is running"), _lock(work, {"fps": 3}):
            pass
    assert not list(work.rglob(".*.tmp*"))  # no temp file left by the atomic write

    other = r"interrupted job with other arguments \(fps: 3 \(there\) != 2 \(now\)\)"
    with pytest.raises(JobError, match=other), _lock(work, {"fps": 2}):
        pass
    # same arguments: the work is still there
    with _lock(work, {"fps": 3}), np.load(work / "units" / "a.npz") as data:
        np.testing.assert_array_equal(data["x"], np.arange(3))
    with _lock(work, {"fps": 2}, overwrite=True):
        assert sorted(p.name for p in work.iterdir()) == ["config.json", "lock"]
    assert json.loads((work / "config.json").read_text()) == {"fps": 2}


def test_existing_output_info(tmp_path):
    kwargs = {"overwrite": False, "tool": "arvrm-job", "error": JobError}
    root = tmp_path / "out"
    assert existing_output_info(root, "job.json", {"fps": 3}, **kwargs) is None
    atomic_write_json(root / "meta" / "job.json", {"fingerprint": {"fps": 3}, "episodes": 2})
    assert existing_output_info(root, "job.json", {"fps": 3}, **kwargs)["episodes"] == 2
    with pytest.raises(JobError, match=r"already exists.*fps: 3 \(there\) != 4 \(now\)"):
        existing_output_info(root, "job.json", {"fps": 4}, **kwargs)
    assert (
        existing_output_info(root, "job.json", {"fps": 4}, **{**kwargs, "overwrite": True}) is None
    )
    (tmp_path / "foreign").mkdir()
    with pytest.raises(JobError, match="not an arvrm-job dataset"):
        existing_output_info(tmp_path / "foreign", "job.json", {"fps": 3}, **kwargs)
