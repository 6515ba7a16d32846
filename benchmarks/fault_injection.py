"""Kill each resumable dataset job at random moments, resume it, and compare with an uninterrupted run.

For each job (``arvrm-collect-metaworld``, ``arvrm-convert-human`` with ``--workers 2``,
``arvrm-make-human-corpus`` with ``--workers 2``) on a small input:

1. an uninterrupted run of the console script gives the reference output and the duration W of
   its work (from the moment its work directory appears: before that it only imports);
2. each of ``--trials`` trials starts the script on a fresh output, sends its main process a
   signal (SIGKILL or SIGTERM, alternately: the OOM killer's and Slurm's) at a uniform random
   moment in [0, 1.1 W] after its work directory appears, checks that every process it started
   (forkserver, resource tracker,
   workers) ends with it, records where the job was (starting, k units journaled, building,
   finished), and repeats with a new random moment up to ``--kills`` times; then one run without
   a kill finishes the job, and its output is compared with the reference: the dataset's frames,
   values, tasks and metadata, or the corpus's files.

    python benchmarks/fault_injection.py [--trials 10] [--kills 2] [--jobs collect,convert,corpus]
        [--seed 0] [--out benchmarks/results]

Writes ``fault_injection.json`` and ``fault_injection.md`` to ``--out``.
"""

import argparse
import contextlib
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(TESTS))  # the tests' corpus generator, dataset comparison, /proc helpers

from processes import alive, descendants  # noqa: E402

BIN = Path(sys.executable).parent
REPO_ID = "local/faults"


# ---------------------------------------------------------------------------------------------
# the jobs: command line, work directory, comparison with the reference


def collect_job(base: Path) -> dict:
    return {
        "command": lambda out: [str(BIN / "arvrm-collect-metaworld"), "--tasks", "reach-v3,push-v3", "-n", "2",
                                "--resolution", "48", "--root", str(out), "--repo-id", REPO_ID, "--no-video",
                                "--no-progress"],  # fmt: skip
        "work": lambda out: out.parent / f".{out.name}.collect-work",
        "same": lambda a, b: _same_dataset(a, b, "arvrm_collect.json"),
    }


def convert_job(base: Path) -> dict:
    from human_synthetic import make_manifest_corpus, sampled_frames, write_keypoints

    corpus = make_manifest_corpus(base / "corpus")
    rows = [json.loads(line) for line in corpus["manifest"].read_text().splitlines()]
    for i in range(24):  # more clips than the test corpus, so that kills land among them
        clip_id = f"extra{i:02d}"
        start = 0.1 * (i % 10)
        rows.append({"clip_id": clip_id, "video_path": f"videos/v{i % 2}.mp4", "start_sec": start,
                     "end_sec": start + 2.5, "text": "pick up the cup"})  # fmt: skip
        write_keypoints(corpus["keypoints_dir"], clip_id, sampled_frames(start, start + 2.5), seed=100 + i)
    manifest = base / "corpus" / "faults.jsonl"
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return {
        "command": lambda out: [str(BIN / "arvrm-convert-human"), "--manifest", str(manifest), "--estimator",
                                "precomputed", "--keypoints-dir", str(corpus["keypoints_dir"]), "--output", str(out),
                                "--repo-id", REPO_ID, "--resolution", "32", "--no-video", "--no-progress",
                                "--workers", "2"],  # fmt: skip
        "work": lambda out: out.parent / f".{out.name}.convert-work",
        "same": lambda a, b: _same_dataset(a, b, "arvrm_human.json"),
    }


def corpus_job(base: Path) -> dict:
    return {
        "command": lambda out: [str(BIN / "arvrm-make-human-corpus"), "--root", str(out), "--tasks",
                                "push,reach,drawer-open", "--variants-per-task", "1", "--actions-per-video", "2",
                                "--resolution", "64", "--fps", "10", "--workers", "2", "--no-progress"],  # fmt: skip
        "work": lambda out: out.parent / f".{out.name}.corpus-work",
        "same": _same_corpus,
    }


JOBS = {"collect": collect_job, "convert": convert_job, "corpus": corpus_job}


def _same_dataset(a: Path, b: Path, info_name: str) -> str | None:
    """``None`` when the two datasets are the same, else what differs."""
    from human_synthetic import assert_same_dataset

    try:
        if info_name == "arvrm_human.json":
            assert_same_dataset(a, b, REPO_ID)
        else:
            _assert_same_frames(a, b)
            for name in ("info.json", "stats.json", info_name):
                assert json.loads((a / "meta" / name).read_text()) == json.loads((b / "meta" / name).read_text()), name
    except AssertionError as e:
        return f"differs: {e}"
    return None


def _assert_same_frames(a: Path, b: Path) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    da, db = LeRobotDataset(REPO_ID, root=a), LeRobotDataset(REPO_ID, root=b)
    assert len(da) == len(db) and da.num_episodes == db.num_episodes, "sizes"
    for i in range(len(da)):
        x, y = da[i], db[i]
        for key in x:
            same = torch.equal(x[key], y[key]) if isinstance(x[key], torch.Tensor) else x[key] == y[key]
            assert same, (i, key)


def _same_corpus(a: Path, b: Path) -> str | None:
    """The same files; ground truth compared array by array, the info file without its timings."""
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    if files_a != files_b:
        return f"files differ: {sorted(set(map(str, files_a)) ^ set(map(str, files_b)))}"
    for rel in files_a:
        pa, pb = a / rel, b / rel
        if rel.suffix == ".npz":
            with np.load(pa) as x, np.load(pb) as y:
                if x.files != y.files or any(not np.array_equal(x[k], y[k]) for k in x.files):
                    return f"{rel} differs"
        elif rel.name == "info.json":
            ia, ib = (json.loads(p.read_text()) for p in (pa, pb))
            if {k: v for k, v in ia.items() if k != "last_run"} != {k: v for k, v in ib.items() if k != "last_run"}:
                return f"{rel} differs"
        elif pa.read_bytes() != pb.read_bytes():
            return f"{rel} differs"
    return None


# ---------------------------------------------------------------------------------------------
# processes


def _phase(job: dict, out: Path) -> str:
    """Where a job was when it was killed, from what it left on disk."""
    work = job["work"](out)
    if out.exists() and not work.exists():
        return "finished"
    if (work / "dataset").exists():
        return "building"
    journal = work / "journal.jsonl"
    units = journal.read_text().count("\n") if journal.exists() else 0
    return f"{units} units journaled" if units else "starting"


def _started(job: dict, out: Path) -> bool:
    return (job["work"](out) / "config.json").exists()


def _run(command: list[str], log: Path, job: dict, out: Path) -> tuple[int, float]:
    """Run ``command`` to its end: its exit status and how long it worked (after start-up)."""
    with open(log, "ab") as f:
        proc = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT)
    started = None
    while proc.poll() is None:
        if started is None and _started(job, out):
            started = time.monotonic()
        time.sleep(0.05)
    return proc.returncode, time.monotonic() - (started or time.monotonic())


def _run_and_kill(command: list[str], delay: float, sig: int, job: dict, out: Path, log: Path) -> dict:
    """Start ``command``, signal its main process ``delay`` s into its work; what happened."""
    with open(log, "ab") as f:
        proc = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    helpers = set()
    while not _started(job, out) and proc.poll() is None:
        helpers |= descendants(proc.pid)
        time.sleep(0.02)
    deadline = time.monotonic() + delay
    while time.monotonic() < deadline and proc.poll() is None:
        helpers |= descendants(proc.pid)  # gathered while it runs: orphans are nobody's descendants
        time.sleep(0.05)
    if proc.poll() is not None:
        return {"killed": False, "rc": proc.returncode}
    helpers |= descendants(proc.pid)
    phase = _phase(job, out)
    os.kill(proc.pid, sig)
    rc = proc.wait()
    deadline = time.monotonic() + 60  # a bound: they end as soon as they notice
    while any(alive(p) for p in helpers) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = [p for p in helpers if alive(p)]
    for p in survivors:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    return {"killed": True, "signal": signal.Signals(sig).name, "at_s": round(delay, 2), "phase": phase,
            "rc": rc, "helpers": len(helpers), "orphans": len(survivors)}  # fmt: skip


# ---------------------------------------------------------------------------------------------


def run_job(name: str, trials: int, kills: int, rng: random.Random, base: Path) -> dict:
    job = JOBS[name](base)
    log = base / f"{name}.log"
    reference = base / f"{name}_reference"
    rc, duration = _run(job["command"](reference), log, job, reference)
    if rc != 0:
        raise SystemExit(f"{name}: the uninterrupted run failed (rc {rc}); see {log}:\n{log.read_text()[-3000:]}")
    print(f"{name}: uninterrupted run, {duration:.1f} s of work", flush=True)
    results = []
    for trial in range(trials):
        out = base / f"{name}_{trial:02d}"
        events = []
        for k in range(kills):
            sig = signal.SIGKILL if (trial + k) % 2 == 0 else signal.SIGTERM
            events.append(_run_and_kill(job["command"](out), rng.uniform(0, 1.1 * duration), sig, job, out, log))
            if not events[-1]["killed"]:
                break
        rc, _ = _run(job["command"](out), log, job, out)
        difference = job["same"](reference, out) if rc == 0 else f"the final run exited {rc}"
        results.append({"trial": trial, "kills": events, "final_rc": rc, "identical": difference is None,
                        "difference": difference})  # fmt: skip
        print(f"  trial {trial}: {[e.get('phase', 'ran to the end') for e in events]} -> "
              f"{'identical' if difference is None else difference}", flush=True)  # fmt: skip
        shutil.rmtree(out, ignore_errors=True)
    delivered = [e for r in results for e in r["kills"] if e["killed"]]
    return {
        "job": name,
        "command": " ".join(job["command"](Path("OUT"))).replace(str(BIN) + "/", ""),
        "work_s": round(duration, 1),
        "trials": trials,
        "kills_delivered": len(delivered),
        "kills_by_signal": {s: sum(e["signal"] == s for e in delivered) for s in ("SIGKILL", "SIGTERM")},
        "phases": sorted({e["phase"] for e in delivered}),
        "orphans": sum(e["orphans"] for e in delivered),
        "identical": sum(r["identical"] for r in results),
        "results": results,
    }


def write_report(out: Path, summary: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "fault_injection.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [
        "# Fault injection: kill, resume, compare",
        "",
        f"`{summary['command']}` on {summary['machine']} ({summary['date']}).",
        "",
        "Each trial signals the job's main process at uniform random moments of its work (up to "
        f"{summary['kills_per_trial']} per trial, SIGKILL and SIGTERM alternately), checks that "
        "every process it started ends with it, then finishes the job with one more run and "
        "compares the output with an uninterrupted run's.",
        "",
        "| job | work of an uninterrupted run | trials | kills delivered (SIGKILL / SIGTERM) | orphaned processes | identical to the uninterrupted run |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["jobs"]:
        by = r["kills_by_signal"]
        lines.append(f"| {r['job']} | {r['work_s']} s | {r['trials']} | {r['kills_delivered']} "
                     f"({by['SIGKILL']} / {by['SIGTERM']}) | {r['orphans']} | {r['identical']} / {r['trials']} |")  # fmt: skip
    lines += ["", "Where the kills landed (state on disk at the signal):", ""]
    for r in summary["jobs"]:
        lines.append(f"* {r['job']}: {', '.join(r['phases'])}")
    lines += ["", "Commands (OUT: a fresh directory per trial):", ""]
    lines += [f"* `{r['command']}`" for r in summary["jobs"]]
    (out / "fault_injection.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--kills", type=int, default=2, help="kills per trial at most")
    parser.add_argument("--jobs", default="collect,convert,corpus")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="arvrm-faults-") as tmp:
        jobs = [run_job(name, args.trials, args.kills, rng, Path(tmp)) for name in args.jobs.split(",")]
    summary = {
        "command": "python benchmarks/fault_injection.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "date": time.strftime("%Y-%m-%d"),
        "kills_per_trial": args.kills,
        "jobs": jobs,
    }
    write_report(args.out, summary)
    for r in jobs:
        print(f"{r['job']}: {r['identical']}/{r['trials']} identical, {r['kills_delivered']} kills, {r['orphans']} orphans")


if __name__ == "__main__":
    main()
