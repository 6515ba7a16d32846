"""How many training steps a peer gets at arvrm's wall-clock: rows of an experiment config trained
through the runner's own training path (``experiment.train_row``, i.e. ``lerobot-train`` as a
table trains them), in turns, in one run.

The peer screen's cells record training minutes, but its rows were trained at different loads
(the reference beside two other runners at nice 19, the peers two at a time), so a ratio of those
minutes is mostly the load. Here every row trains at two budgets (``--budgets``), row after row,
``--repeats`` times round, so each row sees the same load. A training's minutes are those
``pipeline.train`` records (what a cell records), modelled as start-up plus a cost per step:

    T(n) = a + b n,  b = (T(n2) - T(n1)) / (n2 - n1),  a = T(n1) - b n1   (medians over the repeats)

The first row named is the reference. For every other row, the steps that take the reference's
T(``--steps``): (T_ref(steps) - a) / b, to the nearest 10 (docs/evaluation.md, "Peers at their
best", rule 4).

    .venv/bin/python benchmarks/bench_peer_wallclock.py \\
        --config_path src/lerobot_arvrm/configs/experiment/peer_screen.json \\
        --robot-root outputs/peer_screen/robot \\
        --rows "no pretraining" "ACT, chunk 20, 256 wide, lr 1e-4" "Diffusion, horizon 16, U-Net 64-128-256, lr 1e-4"

Trains in a scratch ``--out`` (deleted per training; the robot data is copied there once, or
collected when ``--robot-root`` is not given). Writes ``benchmarks/results/peer_wallclock.{md,json}``.
"""

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import draccus  # noqa: E402

from lerobot_arvrm.experiment import ExperimentConfig, train_row  # noqa: E402
from provenance import cpu_name  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def fit(minutes: dict[int, float]) -> tuple[float, float]:
    """(start-up minutes a, minutes per step b) through the two budgets' medians."""
    (n1, t1), (n2, t2) = sorted(minutes.items())
    per_step = (t2 - t1) / (n2 - n1)
    return t1 - per_step * n1, per_step


def steps_at(reference_minutes: float, startup: float, per_step: float) -> int:
    """Steps whose predicted training takes ``reference_minutes``, to the nearest 10."""
    return int(round((reference_minutes - startup) / per_step, -1))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config_path", type=Path, required=True, help="experiment config whose rows and data recipe are timed")
    parser.add_argument("--rows", nargs="+", required=True, help="row names; the first is the reference")
    parser.add_argument("--robot-root", type=Path, help="that config's collected robot data (copied); collected if absent")
    parser.add_argument("--budgets", type=int, nargs=2, default=[100, 300], help="the two step budgets the line is fitted through")
    parser.add_argument("--steps", type=int, help="the reference's steps whose wall-clock the peers get (default: the config's)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seed", type=int, default=300)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    cfg = draccus.parse(ExperimentConfig, args=[f"--config_path={args.config_path}"])
    by_name = {row.name: row for row in cfg.rows}
    if unknown := [name for name in args.rows if name not in by_name]:
        raise SystemExit(f"--rows {unknown}: not rows of {args.config_path} (its rows: {list(by_name)})")
    if len(set(args.budgets)) != 2:
        raise SystemExit(f"--budgets {args.budgets}: two different step counts")
    steps = args.steps or cfg.steps
    scratch = Path(tempfile.mkdtemp(prefix="peer_wallclock_"))
    cfg = dataclasses.replace(cfg, out=scratch)
    if args.robot_root:
        shutil.copytree(args.robot_root, scratch / "robot")

    minutes: dict[str, dict[int, list[float]]] = {name: {n: [] for n in args.budgets} for name in args.rows}
    loads = []
    try:
        for repeat in range(args.repeats):
            for budget in args.budgets:
                for name in args.rows:
                    row = dataclasses.replace(by_name[name], steps=budget)
                    trained = train_row(cfg, row, args.seed)
                    minutes[name][budget].append(trained.training_minutes)
                    loads.append(os.getloadavg()[0])
                    print(f"[{repeat + 1}/{args.repeats}] {name} at {budget} steps: {trained.training_minutes:.2f} min", flush=True)
                    shutil.rmtree(scratch / "train")  # the next repeat trains again, not reuses
    finally:
        shutil.rmtree(scratch)  # gigabytes of copied data and checkpoints, also after a failed training

    fits = {name: fit({n: statistics.median(ts) for n, ts in minutes[name].items()}) for name in args.rows}
    startup, per_step = fits[args.rows[0]]
    reference_minutes = startup + per_step * steps
    rows = []
    for name, (startup, per_step) in fits.items():
        rows.append({"row": name, "minutes": minutes[name], "startup_minutes": startup, "seconds_per_step": 60 * per_step,
                     "minutes_at_steps": startup + per_step * steps})  # fmt: skip
        if name != args.rows[0]:
            rows[-1]["steps_at_reference_wallclock"] = steps_at(reference_minutes, startup, per_step)
    reference = rows[0]
    meta = {"command": shlex.join(["python", "benchmarks/bench_peer_wallclock.py", *(argv if argv is not None else sys.argv[1:])]),
            "cpu": cpu_name(), "budgets": args.budgets, "repeats": args.repeats, "seed": args.seed, "steps": steps,
            "load_average_1min": {"min": min(loads), "max": max(loads)}}  # fmt: skip
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "peer_wallclock.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = [
        "# Training steps at arvrm's wall-clock",
        "",
        f"`{meta['command']}`",
        "",
        f"{meta['cpu']}; each row trained by the experiment runner's path at {args.budgets[0]} and {args.budgets[1]} steps, rows in "
        f"turn, {args.repeats} times round (seed {args.seed}); minutes as `pipeline.train` records them, medians over the repeats, "
        f"fitted as start-up + steps x per step. 1-minute load average after each training: {min(loads):.1f}-{max(loads):.1f} on "
        f"{os.cpu_count()} cores.",
        "",
        f"| row | minutes at {args.budgets[0]} / {args.budgets[1]} steps | start-up, min | s per step | {steps} steps, min | "
        f"steps in the reference's {steps}-step minutes |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        runs = " / ".join(", ".join(f"{t:.2f}" for t in r["minutes"][n]) for n in args.budgets)
        lines.append(f"| {r['row']}{' (reference)' if r is reference else ''} | {runs} | {r['startup_minutes']:.2f} | "
                     f"{r['seconds_per_step']:.3f} | {r['minutes_at_steps']:.1f} | {r.get('steps_at_reference_wallclock', steps)} |")  # fmt: skip
    (args.results / "peer_wallclock.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
