"""``arvrm-fewshot-split``: a deterministic per-task fraction of a LeRobotDataset's episodes.

The paper's data-efficient setting trains on a fraction (e.g. 10%) of the demonstrations of every
task. This module picks those episodes from a collected dataset (``arvrm-collect-metaworld`` or any
LeRobotDataset v3) without copying data: the result is an episode list for LeRobot's own
``--dataset.episodes`` option::

    EPISODES=$(arvrm-fewshot-split --root data/mt10 --fraction 0.1 --seed 0)
    lerobot-train --dataset.repo_id=local/mt10 --dataset.root=data/mt10 \\
        --dataset.episodes="$EPISODES" ...

stdout is exactly the list (``[0,13,27]``, no spaces); a per-task summary goes to stderr. The split
is also written to ``<root>/meta/fewshot_<fraction>_seed<seed>.json``, as a record of what a run
trained on.

Selection rule
--------------
* Episodes are grouped by their task string (the first entry of the episode's ``tasks`` in
  ``meta/episodes``, the grouping LeRobot's ``--dataset.eval_split`` uses). A task with ``n``
  episodes keeps ``k = max(1, round(fraction * n))`` of them (halves round up; computed exactly on
  the decimal value of ``fraction``), so every task keeps at least one episode.
* Within a task, the episode with ordinal ``o`` (its position among the task's episodes, in
  episode-index order) is ranked by ``sha256(f"{seed}/{task}/{o}")``; the ``k`` smallest are kept.
  A hash instead of a random generator makes the choice identical on every platform and NumPy or
  Python version, and makes splits nested: with the same seed, the 10% split is contained in the
  20% split. Collecting more episodes per task (same collection seed, so the same first episodes)
  keeps the ranking of the old ones.

Notes
-----
* With ``--dataset.episodes`` LeRobot still normalizes with ``meta/stats.json`` of the *whole*
  dataset. If the statistics must come from the few-shot episodes only, ``--output-root DIR``
  writes a new dataset holding just those episodes, with its own statistics
  (``lerobot.datasets.dataset_tools.delete_episodes``; videos are re-encoded where a file mixes
  kept and dropped episodes), to train on with ``--dataset.root=DIR``.
* Do not combine the episode list with ``--dataset.eval_split``: that would hold out part of the
  few shots (LeRobot refuses when no training episode is left).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

__all__ = [
    "FewShotError",
    "FewShotSplit",
    "episodes_by_task",
    "fewshot_split",
    "main",
    "materialize_split",
    "select_episodes",
    "split_path",
    "write_split",
]

RULE = (
    "per task: keep max(1, round_half_up(fraction * n)) of its n episodes, those whose "
    "sha256(f'{seed}/{task}/{ordinal}') is smallest (ordinal: position among the task's episodes)"
)


class FewShotError(ValueError):
    """A user-facing error (bad fraction, missing dataset, existing output)."""


@dataclass(frozen=True)
class FewShotSplit:
    """The episodes kept from a dataset, overall and per task."""

    fraction: float
    seed: int
    per_task: dict[str, list[int]]  # task -> kept episode indices (sorted)
    totals: dict[str, int]  # task -> number of episodes in the dataset

    @property
    def episodes(self) -> list[int]:
        """All kept episode indices, sorted: the value for ``--dataset.episodes``."""
        return sorted(e for eps in self.per_task.values() for e in eps)

    @property
    def cli_value(self) -> str:
        """``[0,13,27]``: the episode list as one shell word for ``--dataset.episodes=``."""
        return "[" + ",".join(map(str, self.episodes)) + "]"

    def to_json(self) -> dict:
        return {
            "fraction": self.fraction,
            "seed": self.seed,
            "rule": RULE,
            "num_episodes": len(self.episodes),
            "total_episodes": sum(self.totals.values()),
            "episodes": self.episodes,
            "tasks": {t: {"total": self.totals[t], "episodes": eps} for t, eps in self.per_task.items()},
            "lerobot_train_arg": f"--dataset.episodes={self.cli_value}",
        }


def _check_fraction(fraction: float) -> Fraction:
    # str() first: Fraction(0.1) is the binary float 3602879701896397/36028797018963968, and
    # 0.1 * 25 must be exactly 2.5 for the round-half-up rule to keep 3 episodes.
    try:
        exact = Fraction(str(fraction))
    except (TypeError, ValueError):
        raise FewShotError(f"--fraction must be a number in (0, 1], got {fraction!r}.") from None
    if not 0 < exact <= 1:
        raise FewShotError(f"--fraction must be in (0, 1] (e.g. 0.1 for 10%), got {fraction!r}.")
    return exact


def _rank(seed: int, task: str, ordinal: int) -> str:
    return hashlib.sha256(f"{seed}/{task}/{ordinal}".encode()).hexdigest()


def select_episodes(episodes: Mapping[str, Sequence[int]], fraction: float, seed: int) -> FewShotSplit:
    """Apply the selection rule (module docstring) to ``{task: [episode_index, ...]}``.

    Raises:
        FewShotError: for a fraction outside (0, 1] or when there is no episode at all.
    """
    exact = _check_fraction(fraction)
    if not any(episodes.values()):
        raise FewShotError("The dataset has no episodes to split.")
    per_task, totals = {}, {}
    for task, task_episodes in episodes.items():
        ordered = sorted(task_episodes)
        n = len(ordered)
        k = min(n, max(1, math.floor(exact * n + Fraction(1, 2))))
        ranked = sorted(range(n), key=lambda o: _rank(seed, task, o))
        per_task[task] = sorted(ordered[o] for o in ranked[:k])
        totals[task] = n
    return FewShotSplit(fraction=float(fraction), seed=int(seed), per_task=per_task, totals=totals)


def _check_dataset(root: Path) -> None:
    if not (root / "meta" / "info.json").is_file():
        raise FewShotError(
            f"{root} is not a LeRobotDataset (no meta/info.json); pass the dataset directory as --root."
        )


def episodes_by_task(root: str | Path) -> dict[str, list[int]]:
    """``{task: [episode_index, ...]}`` from the dataset's ``meta/episodes``, tasks in first-seen order."""
    from lerobot.datasets.io_utils import load_episodes

    root = Path(root)
    _check_dataset(root)
    meta = load_episodes(root)
    out: dict[str, list[int]] = {}
    for index, tasks in zip(meta["episode_index"], meta["tasks"], strict=True):
        out.setdefault(tasks[0] if tasks else "", []).append(int(index))
    return out


def fewshot_split(root: str | Path, fraction: float, seed: int = 0) -> FewShotSplit:
    """The few-shot split of the dataset at ``root`` (nothing is written)."""
    return select_episodes(episodes_by_task(root), fraction, seed)


def split_path(root: str | Path, fraction: float, seed: int) -> Path:
    """``<root>/meta/fewshot_<fraction>_seed<seed>.json`` (fraction as Python prints it: 0.1)."""
    return Path(root) / "meta" / f"fewshot_{float(fraction)}_seed{int(seed)}.json"


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)  # readers never see a half-written file


def write_split(root: str | Path, split: FewShotSplit) -> Path:
    """Write ``split`` to :func:`split_path` inside the dataset and return that path."""
    path = split_path(root, split.fraction, split.seed)
    _write_json(path, split.to_json())
    return path


def materialize_split(
    root: str | Path, split: FewShotSplit, output_root: str | Path, repo_id: str | None = None
) -> Path:
    """Write a new dataset at ``output_root`` with only the split's episodes (and their own stats).

    Episodes are renumbered 0..K-1 in their original order: new episode ``i`` is source episode
    ``split.episodes[i]``, recorded with the split and ``source_root`` in the new dataset's
    ``meta/fewshot_source.json``. The dataset is built in a
    hidden sibling directory and renamed into place, so ``output_root`` is complete or absent.

    Raises:
        FewShotError: if ``output_root`` exists, or the split keeps every episode (train on the
            original dataset then).
    """
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, output_root = Path(root), Path(output_root)
    _check_dataset(root)
    if output_root.exists():
        raise FewShotError(f"--output-root {output_root} already exists; delete it or choose another path.")
    repo_id = repo_id or f"local/{output_root.name}"
    source = LeRobotDataset(repo_id, root=root)
    keep = set(split.episodes)
    drop = [e for e in range(source.meta.total_episodes) if e not in keep]
    if not drop:
        raise FewShotError(
            f"fraction {split.fraction} keeps all episodes of {root}; "
            "train on it directly instead of copying it."
        )
    tmp = output_root.with_name(f".{output_root.name}.fewshot-tmp")
    if tmp.exists():
        shutil.rmtree(tmp)  # left behind by an interrupted run
    delete_episodes(source, drop, output_dir=tmp, repo_id=repo_id)
    _write_json(tmp / "meta" / "fewshot_source.json", {**split.to_json(), "source_root": str(root.resolve())})
    os.rename(tmp, output_root)
    return output_root


# ---------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="arvrm-fewshot-split",
        description="Print a deterministic per-task fraction of a LeRobotDataset's episodes as the "
        "value for lerobot-train --dataset.episodes=..., and record it in <root>/meta/.",
    )
    p.add_argument("--root", required=True, help="dataset directory (the one holding meta/info.json)")
    p.add_argument("--fraction", type=float, required=True, help="fraction of each task's episodes, in (0, 1]")
    p.add_argument("--seed", type=int, default=0, help="selection seed (default %(default)s)")
    p.add_argument(
        "--output-root",
        default=None,
        help="also write a new dataset with only these episodes (and their own stats) to this directory",
    )
    p.add_argument(
        "--repo-id", default=None, help="repo_id of the --output-root dataset (default local/<dir name>)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        split = fewshot_split(args.root, args.fraction, args.seed)
        path = write_split(args.root, split)
        written = None
        if args.output_root is not None:
            written = materialize_split(args.root, split, args.output_root, args.repo_id)
    except FewShotError as e:
        print(f"arvrm-fewshot-split: error: {e}", file=sys.stderr)
        return 2
    for task, eps in split.per_task.items():
        print(f"{len(eps):5d}/{split.totals[task]:<5d} {task}", file=sys.stderr)
    print(
        f"{len(split.episodes)} of {sum(split.totals.values())} episodes "
        f"(fraction {split.fraction}, seed {split.seed}) -> {path}",
        file=sys.stderr,
    )
    if written is not None:
        print(f"few-shot dataset written to {written}", file=sys.stderr)
    print(split.cli_value)
    return 0


if __name__ == "__main__":
    sys.exit(main())
