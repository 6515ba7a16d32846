"""Per-task episode caps of ``--env.type=arvrm_metaworld``, from the scripted experts' episode lengths.

Meta-World runs every episode to its 500-step limit unless the task succeeds, so a failed
evaluation episode costs 500 policy steps although the expert solves most tasks in 60-200. The
env therefore ends (truncates) an episode at a per-task cap:

    cap(task) = min(500, ceil(CAP_FACTOR * p95(successful expert lengths of the task)))

with ``p95`` NumPy's linear-interpolated 95th percentile, and the length of a successful episode
the number of steps up to and including its first successful step. A task whose expert never
succeeded keeps Meta-World's 500. The lengths come from ``EXPERT_SEEDS`` seeded resets per task
(the collector's seeds ``0..EXPERT_SEEDS-1``, so the collected demonstrations' positions), the
expert acting on the full 39-d state without noise and without rendering (rendering does not
change the physics). They are stored in ``expert_episode_lengths.json`` next to this module;
``python -m lerobot_arvrm.envs.episode_caps`` measures them again.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

import numpy as np

__all__ = ["CAP_FACTOR", "EXPERT_SEEDS", "cap_from_lengths", "default_episode_cap", "expert_episode_lengths"]

CAP_FACTOR = 2.0
EXPERT_SEEDS = 20
MAX_EPISODE_STEPS = 500  # Meta-World's max_path_length
LENGTHS_FILE = Path(__file__).with_name("expert_episode_lengths.json")


def cap_from_lengths(lengths: list[int]) -> int:
    """The cap rule (module docstring) for one task's successful expert episode lengths."""
    if not lengths:
        return MAX_EPISODE_STEPS
    # Rounded first: interpolation leaves float noise (105.00000000000001) that ceil would turn into a step.
    return min(MAX_EPISODE_STEPS, math.ceil(round(CAP_FACTOR * float(np.percentile(lengths, 95)), 6)))


def _table() -> dict[str, dict]:
    return json.loads(LENGTHS_FILE.read_text())["tasks"]


def default_episode_cap(task: str) -> int:
    """The default cap of ``task`` (``reach-v3``) from the stored expert lengths.

    Raises:
        ValueError: when the table has no entry for the task (measure it with
            ``python -m lerobot_arvrm.envs.episode_caps --tasks TASK``).
    """
    table = _table()
    if task not in table:
        raise ValueError(
            f"{LENGTHS_FILE.name} has no expert lengths for {task!r}; pass --env.episode_length=N or measure "
            f"them with `python -m lerobot_arvrm.envs.episode_caps --tasks {task}`."
        )
    return cap_from_lengths(table[task]["successful_lengths"])


def expert_episode_lengths(task: str, seeds: range) -> list[int | None]:
    """Length of the expert's episode for each seed (None: no success within 500 steps)."""
    from lerobot.envs.metaworld import TASK_POLICY_MAPPING

    from .metaworld_sim import make_gym_env

    env = make_gym_env(task)
    expert = TASK_POLICY_MAPPING[task]()
    out: list[int | None] = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
        for seed in seeds:
            env.reset(seed=seed)  # LeRobot's seeded reset (object and goal positions)
            raw_obs, length = env.last_raw_obs, None
            for t in range(MAX_EPISODE_STEPS):
                # The Meta-World env itself: the gym wrapper would render a frame every step.
                raw_obs, _, _, _, info = env._env.step(np.clip(expert.get_action(raw_obs), -1.0, 1.0))
                if info["success"]:
                    length = t + 1
                    break
            out.append(length)
    env.close()
    return out


def main(argv: list[str] | None = None) -> None:
    from .metaworld_env import expand_metaworld_tasks

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="mt50", help="tasks to measure (merged into the stored table)")
    parser.add_argument("--seeds", type=int, default=EXPERT_SEEDS, help="seeded resets 0..N-1 per task")
    args = parser.parse_args(argv)
    tasks = [t for group in expand_metaworld_tasks(args.tasks).values() for t in group]
    data = json.loads(LENGTHS_FILE.read_text()) if LENGTHS_FILE.is_file() else {"tasks": {}}
    data["rule"] = f"min({MAX_EPISODE_STEPS}, ceil({CAP_FACTOR} * p95(successful_lengths)))"
    for task in tasks:
        lengths = expert_episode_lengths(task, range(args.seeds))
        ok = [n for n in lengths if n is not None]
        data["tasks"][task] = {"seeds": args.seeds, "successful_lengths": ok, "failures": len(lengths) - len(ok)}
        data["tasks"] = dict(sorted(data["tasks"].items()))
        LENGTHS_FILE.write_text(json.dumps(data, indent=1) + "\n")  # after every task: a kill keeps the rest
        p95 = float(np.percentile(ok, 95)) if ok else None
        print(f"{task}: {len(ok)}/{len(lengths)} successes, p95 {p95}, cap {cap_from_lengths(ok)}", flush=True)


if __name__ == "__main__":
    main()
