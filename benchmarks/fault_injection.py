"""Kill each resumable job at random moments, resume it, and compare with an uninterrupted run.

For each job (``arvrm-collect-metaworld``, ``arvrm-convert-human`` with ``--workers 2``,
``arvrm-make-human-corpus`` with ``--workers 2``, ``arvrm-experiment``) on a small input:

1. two uninterrupted runs of the console script: the second gives the reference output and the
   duration W of its work (from the moment its work directory, or the runner's lock, appears:
   before that it only imports), the first how much that duration varies;
2. each of ``--trials`` trials starts the script on a fresh output, sends its main process a
   signal (SIGKILL or SIGTERM, alternately: the OOM killer's and Slurm's) at a uniform random
   moment in [0, 1.1 W] after its work directory appears (for the experiment, [0, 1.1 W x the
   share of its cells not yet written]), checks that every process it started
   (forkserver, resource tracker, workers, lerobot-train, lerobot-eval) ends with it, records where
   the job was (starting, k units journaled, building, training, evaluating, finished), and
   repeats with a new random moment up to ``--kills`` times; then one run without a kill finishes
   the job, and its output is compared with the reference: the dataset's frames, values, tasks and
   metadata, the corpus's files, or the experiment's cells and table.

``arvrm-experiment`` (a 1-task, 2-row, 1-seed table: ARVRM and ACT) also dies in the cell write:
in odd trials the second kill is the runner killing itself (SIGKILL) after a cell's temporary
file is written and before its rename, at a random cell. Its comparison also counts how often each
cell was written (once, or the run evaluated a finished cell again) and how often its evaluation
started (a kill during an evaluation starts it again).

    python benchmarks/fault_injection.py [--trials 10] [--kills 2] [--jobs collect,convert,corpus]
        [--seed 0] [--out benchmarks/results] [--name fault_injection]

Writes ``<name>.json`` and ``<name>.md`` to ``--out``.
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
        "same": lambda a, b, log: _same_dataset(a, b, "arvrm_collect.json"),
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
        "same": lambda a, b, log: _same_dataset(a, b, "arvrm_human.json"),
    }


def corpus_job(base: Path) -> dict:
    return {
        "command": lambda out: [str(BIN / "arvrm-make-human-corpus"), "--root", str(out), "--tasks",
                                "push,reach,drawer-open", "--variants-per-task", "1", "--actions-per-video", "2",
                                "--resolution", "64", "--fps", "10", "--workers", "2", "--no-progress"],  # fmt: skip
        "work": lambda out: out.parent / f".{out.name}.corpus-work",
        "same": lambda a, b, log: _same_corpus(a, b),
    }


EXPERIMENT = {
    "tasks": "button-press-topdown-v3",
    "rows": [{"name": "no pretraining", "flags": ["--policy.human_branch=none"]},
             {"name": "ACT", "policy": "act", "flags": ["--policy.dim_model=64", "--policy.n_encoder_layers=1",
                                                        "--policy.chunk_size=10", "--policy.n_action_steps=10"]}],
    "seeds": [0], "eval_episodes": 2, "eval_batch_size": 2, "demos": 2, "heldout": 1, "steps": 10, "batch_size": 4,
    "resolution": 64,
}  # fmt: skip
CELL_WRITE_KILL = "ARVRM_FAULT_KILL_AT_CELL_WRITE"  # the runner kills itself at this cell write (1-based)


def experiment_job(base: Path) -> dict:
    """The runner on a tiny table; its robot data is collected once and copied into every run's
    ``out`` (the collector's own kills are the collect job's)."""
    config = base / "experiment.json"
    config.write_text(json.dumps(EXPERIMENT))
    robot = base / "experiment_robot"
    subprocess.run([str(BIN / "arvrm-collect-metaworld"), "--tasks", EXPERIMENT["tasks"], "-n",
                    str(EXPERIMENT["demos"] + EXPERIMENT["heldout"]), "--resolution", str(EXPERIMENT["resolution"]),
                    "--root", str(robot), "--repo-id", "local/arvrm_demo", "--no-progress"],
                   check=True, capture_output=True)  # fmt: skip

    def command(out: Path) -> list[str]:
        if not (out / "out" / "robot").exists():
            shutil.copytree(robot, out / "out" / "robot")
        # "started" is the runner's lock file appearing: the one a killed runner left is no holder's
        (out / ".results.lock").unlink(missing_ok=True)
        return [sys.executable, __file__, "run-experiment", f"--config_path={config}", f"--out={out / 'out'}",
                f"--results={out / 'results'}"]  # fmt: skip

    return {
        "command": command,
        "started": lambda out: (out / ".results.lock").exists(),
        "phase": _experiment_phase,
        "same": _same_experiment,
        "cells": len(EXPERIMENT["rows"]) * len(EXPERIMENT["seeds"]) * len(EXPERIMENT["tasks"].split(",")),
    }


def _with_work_dir(job: dict) -> dict:
    """A dataset job: started once its work directory has its config; its phase from the work directory."""
    work = job["work"]
    return {**job, "started": lambda out: (work(out) / "config.json").exists(), "phase": lambda out: _dataset_phase(work(out), out)}


JOBS = {"collect": lambda b: _with_work_dir(collect_job(b)), "convert": lambda b: _with_work_dir(convert_job(b)),
        "corpus": lambda b: _with_work_dir(corpus_job(b)), "experiment": experiment_job}  # fmt: skip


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


def _same_experiment(a: Path, b: Path, log: Path) -> str | None:
    """The same cells (successes, held-out MSE, the weights they come from, their settings) and the
    same table rows; every cell written once in the trial (no finished cell evaluated again)."""
    import re

    cells_a = sorted(p.relative_to(a) for p in (a / "results" / "cells").rglob("*.json"))
    cells_b = sorted(p.relative_to(b) for p in (b / "results" / "cells").rglob("*.json"))
    if cells_a != cells_b:
        return f"cell files differ: {sorted(set(map(str, cells_a)) ^ set(map(str, cells_b)))}"
    kept = ("successes", "heldout_episodes", "heldout_mse", "checkpoint", "settings")
    for rel in cells_a:
        ca, cb = (json.loads((root / rel).read_text()) for root in (a, b))
        if {k: ca[k] for k in kept} != {k: cb[k] for k in kept}:
            return f"{rel} differs: " + ", ".join(k for k in kept if ca[k] != cb[k])
    rows_a, rows_b = (json.loads((root / "results" / "table.json").read_text())["rows"] for root in (a, b))
    for rows in (rows_a, rows_b):
        for row in rows.values():
            row.pop("made_on")
    if rows_a != rows_b:
        return "table.json rows differ"
    written = re.findall(r"^cell done: (.*)$", log.read_text(errors="replace"), flags=re.M)
    if len(written) != len(set(written)):  # (fewer: a kill between a cell's rename and its "cell done" line)
        return f"{len(written) - len(set(written))} cells written twice: a finished cell was evaluated again"
    return None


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


def _dataset_phase(work: Path, out: Path) -> str:
    """Where a dataset job was when it was killed, from what it left on disk."""
    if out.exists() and not work.exists():
        return "finished"
    if (work / "dataset").exists():
        return "building"
    journal = work / "journal.jsonl"
    units = journal.read_text().count("\n") if journal.exists() else 0
    return f"{units} units journaled" if units else "starting"


def _experiment_phase(out: Path) -> str:
    """Where the runner was: training (a recipe without its final checkpoint), evaluating (an eval
    directory without its eval_info.json), or in between (held-out MSE, start-up, the table)."""
    cells = len(list((out / "results" / "cells").rglob("*.json")))
    if (out / "results" / "table.md").exists():
        return "finished"
    train, evals = out / "out" / "train", out / "out" / "eval"
    recipes = list(train.glob("*.recipe.json")) if train.is_dir() else []
    if any(not (r.with_name(r.name.removesuffix(".recipe.json")) / "checkpoints" / "last").exists() for r in recipes):
        return f"training ({cells} cells written)"
    if evals.is_dir() and any(not (d / "eval_info.json").exists() for d in evals.iterdir()):
        return f"evaluating ({cells} cells written)"
    return f"held-out MSE or start-up ({cells} cells written)"


def _run(command: list[str], log: Path, job: dict, out: Path, env: dict | None = None) -> tuple[int, float]:
    """Run ``command`` to its end: its exit status and how long it worked (after start-up)."""
    with open(log, "ab") as f:
        proc = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, env=env)
    started = None
    while proc.poll() is None:
        if started is None and job["started"](out):
            started = time.monotonic()
        time.sleep(0.05)
    return proc.returncode, time.monotonic() - (started or time.monotonic())


def _run_and_kill(command: list[str], delay: float, sig: int, job: dict, out: Path, log: Path) -> dict:
    """Start ``command``, signal its main process ``delay`` s into its work; what happened."""
    with open(log, "ab") as f:
        proc = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    helpers = set()
    while not job["started"](out) and proc.poll() is None:
        helpers |= descendants(proc.pid)
        time.sleep(0.02)
    started = time.monotonic()
    deadline = started + delay
    while time.monotonic() < deadline and proc.poll() is None:
        helpers |= descendants(proc.pid)  # gathered while it runs: orphans are nobody's descendants
        time.sleep(0.05)
    if proc.poll() is not None:  # its work took less than the drawn moment
        return {"killed": False, "rc": proc.returncode, "drawn_s": round(delay, 1), "work_s": round(time.monotonic() - started, 1)}
    helpers |= descendants(proc.pid)
    phase = job["phase"](out)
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


def _self_kill_at_cell_write(command: list[str], job: dict, out: Path, log: Path, cell: int) -> dict:
    """Run the experiment runner until it kills itself in its ``cell``-th cell write (``run-experiment``)."""
    phase = f"cell write ({len(list((out / 'results' / 'cells').rglob('*.json')))} cells written before)"
    rc, _ = _run(command, log, job, out, env={**os.environ, CELL_WRITE_KILL: str(cell)})
    killed = rc == -signal.SIGKILL
    return {"killed": killed, "rc": rc, **({"signal": "SIGKILL", "at_s": None, "phase": phase, "helpers": 0, "orphans": 0}
                                          if killed else {})}  # fmt: skip


def run_job(name: str, trials: int, kills: int, rng: random.Random, base: Path) -> dict:
    job = JOBS[name](base)
    # Two uninterrupted runs, the second the reference (and W), the first to see how much a run's
    # work varies: the experiment's took 109.5 and 117.1 s on 2026-12-21. Measured on one run, W
    # was once 131 s and 4 of 8 first kills, drawn within [0, 1.1 W], came after the trial's job
    # had finished; a missed kill now records the work it ran.
    durations = []
    for run_name in ("warm-up", "reference"):
        reference = base / f"{name}_{run_name}"
        log = base / f"{name}_{run_name}.log"
        rc, duration = _run(job["command"](reference), log, job, reference)
        if rc != 0:
            raise SystemExit(f"{name}: the uninterrupted {run_name} run failed (rc {rc}); see {log}:\n{log.read_text()[-3000:]}")
        durations.append(duration)
    print(f"{name}: uninterrupted runs, {durations[0]:.1f} s (warm-up) and {duration:.1f} s of work", flush=True)
    results = []
    for trial in range(trials):
        out = base / f"{name}_{trial:02d}"
        log = base / f"{name}_{trial:02d}.log"  # the trial's runs, for the experiment's write counts
        events = []
        for k in range(kills):
            left = job.get("cells", 0) - len(list((out / "results" / "cells").rglob("*.json")))
            if "cells" in job and k == 1 and trial % 2 == 1 and left > 0:  # a cell write still to come
                events.append(_self_kill_at_cell_write(job["command"](out), job, out, log, rng.randint(1, left)))
            else:
                sig = signal.SIGKILL if (trial + k) % 2 == 0 else signal.SIGTERM
                # a resumed experiment has only its unwritten cells' work left: draw the moment within that
                share = left / job["cells"] if "cells" in job else 1.0
                events.append(_run_and_kill(job["command"](out), rng.uniform(0, 1.1 * duration * share), sig, job, out, log))
            if not events[-1]["killed"]:
                break
        rc, _ = _run(job["command"](out), log, job, out)
        difference = job["same"](reference, out, log) if rc == 0 else f"the final run exited {rc}"
        results.append({"trial": trial, "kills": events, "final_rc": rc, "identical": difference is None,
                        "difference": difference})  # fmt: skip
        if "cells" in job:  # how often the trial's runs wrote a cell and started an evaluation
            text = log.read_text(errors="replace")
            results[-1] |= {"cells_written": text.count("\ncell done: "), "evaluations_started": text.count("/lerobot-eval ")}
        print(f"  trial {trial}: {[e.get('phase', 'ran to the end') for e in events]} -> "
              f"{'identical' if difference is None else difference}", flush=True)  # fmt: skip
        shutil.rmtree(out, ignore_errors=True)
    delivered = [e for r in results for e in r["kills"] if e["killed"]]
    return {
        "job": name,
        "command": " ".join(job["command"](Path("OUT"))).replace(str(BIN) + "/", "").replace(sys.executable, "python"),
        "work_s": round(duration, 1),
        "trials": trials,
        "kills_delivered": len(delivered),
        "kills_by_signal": {s: sum(e["signal"] == s for e in delivered) for s in ("SIGKILL", "SIGTERM")},
        "phases": sorted({e["phase"] for e in delivered}),
        "orphans": sum(e["orphans"] for e in delivered),
        "identical": sum(r["identical"] for r in results),
        **({"cells": job["cells"]} if "cells" in job else {}),
        "results": results,
    }


def write_report(out: Path, name: str, summary: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")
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
        "| job | work of an uninterrupted run (W) | work of the runs a kill missed (how many) | trials | kills delivered (SIGKILL / SIGTERM) "
        "| orphaned processes | identical to the uninterrupted run |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in summary["jobs"]:
        by = r["kills_by_signal"]
        finals = [e["work_s"] for t in r["results"] for e in t["kills"] if "work_s" in e]
        final = f"{min(finals):.1f}-{max(finals):.1f} s ({len(finals)})" if finals else "-"
        lines.append(f"| {r['job']} | {r['work_s']} s | {final} | {r['trials']} | {r['kills_delivered']} "
                     f"({by['SIGKILL']} / {by['SIGTERM']}) | {r['orphans']} | {r['identical']} / {r['trials']} |")  # fmt: skip
    lines += ["", "Where the kills landed (state on disk at the signal):", ""]
    for r in summary["jobs"]:
        lines.append(f"* {r['job']}: {', '.join(r['phases'])}")
    for r in summary["jobs"]:
        if "cells_written" in r["results"][0]:
            cells = sum(1 for _ in r["results"]) * r["cells"]
            lines += ["", f"{r['job']}: {sum(t['cells_written'] for t in r['results'])} cell writes for {cells} cells "
                      f"({r['trials']} trials x {r['cells']}); {sum(t['evaluations_started'] for t in r['results'])} "
                      f"evaluations started for them (one more for each kill during an evaluation or a cell write)."]
    lines += ["", "Commands (OUT: a fresh directory per trial):", ""]
    lines += [f"* `{r['command']}`" for r in summary["jobs"]]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")


def run_experiment_driver(argv: list[str]) -> int:
    """``fault_injection.py run-experiment <arvrm-experiment arguments>``: the runner itself, which,
    with ``ARVRM_FAULT_KILL_AT_CELL_WRITE=k``, SIGKILLs itself in its k-th cell write: after the
    temporary file is written, before the rename that makes it the cell file."""
    from lerobot_arvrm import experiment, resumable

    kill_at = int(os.environ.get(CELL_WRITE_KILL, "0"))
    writes = 0

    def dying_write(path: Path, obj) -> None:
        nonlocal writes
        writes += 1
        if writes == kill_at:
            tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
            tmp.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(obj)[:100])  # what a kill mid-write leaves
            os.kill(os.getpid(), signal.SIGKILL)
        resumable.atomic_write_json(path, obj)

    experiment.atomic_write_json = dying_write
    return experiment.main(argv)


def main() -> None:
    if sys.argv[1:2] == ["run-experiment"]:
        sys.exit(run_experiment_driver(sys.argv[2:]))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--kills", type=int, default=2, help="kills per trial at most")
    parser.add_argument("--jobs", default="collect,convert,corpus")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="fault_injection", help="the report's file names (<name>.json, <name>.md)")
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
    write_report(args.out, args.name, summary)
    for r in jobs:
        print(f"{r['job']}: {r['identical']}/{r['trials']} identical, {r['kills_delivered']} kills, {r['orphans']} orphans")


if __name__ == "__main__":
    main()
