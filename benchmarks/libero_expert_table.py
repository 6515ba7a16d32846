"""How often the scripted LIBERO expert succeeds: per task, over LIBERO's first N init states.

Every requested task of a suite is read first. A task whose goal has a predicate the expert has no
primitive for is listed as uncovered, with the predicate. Each covered task runs the expert from
LIBERO's init states ``0 .. N-1`` in LeRobot's LIBERO env (``arvrm_libero``), exactly as
``arvrm-collect-libero`` rolls it out (``libero_collect.rollout``). Each episode becomes one JSON
cell under ``--out``/cells, written as soon as it ends: a rerun, in this session or a later one
from the committed cells, runs only the missing episodes. Cells of another ``EXPERT_VERSION``
(``libero_expert``, raised whenever the expert's actions change) are refused: the table compares
one expert.

    .venv-libero/bin/python benchmarks/libero_expert_table.py --suite libero_object --init-states 20 \
        --out benchmarks/results/libero_expert

Writes ``<suite>_table.md`` and ``<suite>_table.json`` (successes with Wilson 95% CIs, mean episode length, and the
uncovered tasks with their reasons) beside the cells. Cameras render at ``--resolution`` (32 px by
default): the expert reads the simulator's state, and rendering does not touch the physics.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

from provenance import cpu_name

from lerobot_arvrm.resumable import atomic_write_json
from lerobot_arvrm.stats import wilson

def suite_tasks(suite_name: str, task_ids: list[int] | None) -> tuple[object, dict[int, str], dict[int, str]]:
    """(the LIBERO suite, {covered task id: instruction}, {uncovered task id: instruction and reason})."""
    from libero.libero import benchmark

    from lerobot_arvrm.envs.libero_expert import UnsupportedGoal, goal_steps_of_bddl

    suite = benchmark.get_benchmark_dict()[suite_name]()
    covered, uncovered = {}, {}
    for i in range(suite.n_tasks) if task_ids is None else task_ids:
        language = suite.get_task(i).language
        try:
            goal_steps_of_bddl(suite.get_task_bddl_file_path(i))
            covered[i] = language
        except UnsupportedGoal as e:
            uncovered[i] = f"{language}: {e}"
    return suite, covered, uncovered


def run_cells(args, covered: dict[int, str], version: int) -> None:
    from lerobot_arvrm.envs.libero_collect import rollout
    from lerobot_arvrm.envs.libero_env import ArvrmLiberoEnvConfig

    for task_id in covered:
        missing = [s for s in range(args.init_states) if not cell_path(args.out, args.suite, task_id, s).is_file()]
        if not missing:
            continue
        env_cfg = ArvrmLiberoEnvConfig(task=args.suite, task_ids=[task_id], observation_height=args.resolution,
                                       observation_width=args.resolution)  # fmt: skip
        vec = env_cfg.create_envs(n_envs=1)[args.suite][task_id]
        try:
            for init_state in missing:
                start = time.monotonic()
                success, episode = rollout(vec, env_cfg.get_env_processors()[0], init_state)
                cell = {"suite": args.suite, "task_id": task_id, "init_state": init_state, "success": success,
                        "steps": len(episode["action"]), "expert_version": version, "machine": cpu_name(),
                        "seconds": round(time.monotonic() - start, 1), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}  # fmt: skip
                atomic_write_json(cell_path(args.out, args.suite, task_id, init_state), cell)
                print(f"{args.suite} task {task_id} init state {init_state}: {'success' if success else 'failure'} in "
                      f"{cell['steps']} steps ({cell['seconds']} s)", flush=True)  # fmt: skip
        finally:
            vec.close()


def cell_path(out: Path, suite: str, task_id: int, init_state: int) -> Path:
    return out / "cells" / suite / f"task_{task_id:02d}" / f"init_{init_state:02d}.json"


def read_cells(out: Path, suite: str, covered: dict[int, str], init_states: int, version: int) -> dict[int, list[dict]]:
    cells = {t: [json.loads(p.read_text()) for s in range(init_states) if (p := cell_path(out, suite, t, s)).is_file()]
             for t in covered}  # fmt: skip
    others = sorted({c["expert_version"] for cs in cells.values() for c in cs} - {version})
    if others:
        raise SystemExit(f"cells under {out / 'cells' / suite} were made by expert versions {others}, this code's is {version}: "
                         "delete them to run them again with this expert")  # fmt: skip
    return cells


def summarize(args, covered, uncovered, cells) -> dict:
    rows = []
    for task_id, language in covered.items():
        done = cells[task_id]
        successes = sum(c["success"] for c in done)
        low, high = wilson(successes, len(done)) if done else (float("nan"), float("nan"))
        lengths = [c["steps"] for c in done if c["success"]]
        rows.append({"task_id": task_id, "instruction": language, "episodes": len(done), "successes": successes,
                     "ci95": [low, high], "failed_init_states": [c["init_state"] for c in done if not c["success"]],
                     "mean_length": sum(lengths) / len(lengths) if lengths else None,
                     "seconds_per_episode": sum(c["seconds"] for c in done) / len(done) if done else None})  # fmt: skip
    from lerobot_arvrm.envs.libero_expert import EXPERT_VERSION

    return {"suite": args.suite, "init_states": args.init_states, "expert_version": EXPERT_VERSION, "rows": rows, "uncovered": {str(k): v for k, v in uncovered.items()},
            "machines": sorted({c["machine"] for cs in cells.values() for c in cs})}  # fmt: skip


def markdown(table: dict, command: str) -> str:
    lines = [f"# The scripted expert (version {table['expert_version']}) on {table['suite']}: LIBERO's init states 0-{table['init_states'] - 1}", "",
             f"Command: `{command}`. Machines: {', '.join(table['machines']) or '-'}.", "",
             "| task | instruction | successes | 95% CI (Wilson) | failed init states | mean length of a success | s per episode |",
             "|---:|---|---:|---:|---|---:|---:|"]  # fmt: skip
    for r in table["rows"]:
        ci = "-" if not r["episodes"] else f"[{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]%"
        length = "-" if r["mean_length"] is None else f"{r['mean_length']:.0f}"
        seconds = "-" if r["seconds_per_episode"] is None else f"{r['seconds_per_episode']:.0f}"
        failed = ", ".join(map(str, r["failed_init_states"])) or "none"
        lines.append(f"| {r['task_id']} | {r['instruction']} | {r['successes']}/{r['episodes']} | {ci} | {failed} | {length} | {seconds} |")
    if table["uncovered"]:
        lines += ["", "Uncovered (the expert refuses them, naming the predicate):", ""]
        lines += [f"- task {k}: {v}" for k, v in table["uncovered"].items()]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task-ids", type=lambda s: [int(x) for x in s.split(",")], default=None, help="comma list; default all")
    parser.add_argument("--init-states", type=int, default=20, help="LIBERO's init states 0..N-1 per task")
    parser.add_argument("--resolution", type=int, default=32)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/libero_expert"))
    parser.add_argument("--summarize-only", action="store_true", help="write the table from the cells there, run nothing")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lerobot_arvrm.envs.libero_expert import EXPERT_VERSION

    _, covered, uncovered = suite_tasks(args.suite, args.task_ids)
    read_cells(args.out, args.suite, covered, args.init_states, EXPERT_VERSION)  # other experts' cells: refused before any rollout
    if not args.summarize_only:
        run_cells(args, covered, EXPERT_VERSION)
    table = summarize(args, covered, uncovered, read_cells(args.out, args.suite, covered, args.init_states, EXPERT_VERSION))
    name = f"{args.suite}_table"
    atomic_write_json(args.out / f"{name}.json", table)
    command = "python benchmarks/libero_expert_table.py " + " ".join(sys.argv[1:])
    (args.out / f"{name}.md").write_text(markdown(table, command))
    print(markdown(table, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
