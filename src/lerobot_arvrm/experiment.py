"""``arvrm-experiment``: the ablation rows x training seeds x Meta-World tasks, resumable per cell.

One command runs a table: every row (a set of stage-2 flags, or LeRobot's ACT) is trained once per
training seed on the same demonstrations and step budget, and evaluated per task on the same eval
seeds, under each evaluation condition (``eval_conditions``: the training instructions and look,
held-out paraphrases, an unseen scene). A cell is (row, seed, task, condition); each finished cell
is one small JSON file under ``--results`` (``cells/<row>/seed<s>/[<condition>/]<task>.json``,
no condition directory for ``train``: the episodes' successes, the held-out action
MSE, the settings it was made with and the checkpoint it was evaluated from), written atomically,
so a killed run continues with the first unfinished cell, and a later session (or another
machine) continues from cells committed under ``benchmarks/results/``.

    arvrm-experiment --config_path=configs/experiment/ladder.json --results=benchmarks/results/ladder

Nothing is reused unless it is what this run would make:

* **Cells** are checked against every field of the config except the few that cannot change a
  cell (``NOT_CELL_SETTINGS``), so a field added later is covered by default; a cell made with
  other settings, or a file that is not a whole cell, stops the run before any work with its path
  and the fix.
* **Checkpoints** live under ``--out`` (not committed), one directory per training recipe
  (``pipeline.train`` with ``keyed=True``: the arguments, steps, data and stage-1 checkpoint
  identities, package versions and code), so other settings train beside and never reuse. An
  interrupted training is trained again from step 0, not resumed: a resumed LeRobot training is
  not the one an uninterrupted run makes, and a fresh one is, on one machine.
* **One training per row and seed.** Every cell records the sha1 of the weights it was evaluated
  from; a row-seed whose checkpoint had to be trained again (``--out`` lost, another machine) and
  came out different has its older cells evaluated again from the new one, so a table never mixes
  two trainings of one row-seed.
* **One runner per results directory**: ``--results`` and ``--out`` are locked for the run; a
  second runner is refused with the first one's pid and start time; the lock of a killed runner
  is released by the kernel and taken over by the next.

Data: ``arvrm-collect-metaworld`` collects ``demos + heldout`` expert episodes per task; the first
``demos`` episodes of each task (collection order) are the training split
(``--dataset.episodes``), the last ``heldout`` are never trained on and give the offline metric:
the action MSE of the trained policy on every frame of the held-out episodes, in units of the
actions' standard deviation (``action_mse_by_episode``). The human data and stage-1 checkpoint are the demo's (``lerobot_arvrm.demo``).

Outputs (beside the cells): ``table.md`` / ``table.json`` (per row: mean success with a 95%
bootstrap interval, per cell Wilson intervals, the paired difference to ``baseline`` with its
interval, the smallest detectable difference, the held-out MSE with its interval) and
``success.png`` (bar plot with the intervals). ``lerobot_arvrm.stats`` states the methods.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import draccus

from . import stats
from .resumable import atomic_write_bytes, atomic_write_json, file_digest, fingerprint_diff, installed_versions, output_lock

__all__ = [
    "EVAL_CONDITIONS", "ExperimentConfig", "ExperimentError", "NOT_CELL_SETTINGS", "Row", "Trained", "cell_path", "cell_settings", "evaluate_cell",
    "ladder_rows", "main", "read_cell", "run_cells", "run_experiment", "split_episodes", "summarize",
]  # fmt: skip


class ExperimentError(RuntimeError):
    """A refusal of arvrm-experiment: bad config, a cell file it cannot trust, another runner."""


@dataclass
class Row:
    name: str
    """Row label (also its directory name, ``row_dir``)."""
    flags: list[str] = field(default_factory=list)
    """Stage-2 flags for lerobot-train; ``{stage1}`` is replaced by the stage-1 checkpoint,
    ``{stage1_frames}`` by a GR-1-style one pretrained on the same clips' frames
    (``pretrain_target=frames``), ``{corpus}`` by the generated human corpus
    (``--policy.oracle_corpus_root={corpus}``: oracle retrieval)."""
    policy: str = "arvrm"
    """``arvrm`` (the small CPU config) or a LeRobot policy type (``act``, ``diffusion``): its defaults,
    without a pretrained backbone (none is reachable offline), and the row's ``flags``."""
    steps: int = 0
    """Training steps of this row (stage 2 for the AR-VRM rows); 0: the config's ``steps``. A peer
    compared at arvrm's wall-clock, or measured at several budgets, trains its own."""

    def training_steps(self, cfg: ExperimentConfig) -> int:
        return self.steps or cfg.steps


def ladder_rows() -> list[Row]:
    """The paper's ablation ladder and LeRobot's ACT on the same data and step budget."""
    init = "--policy.stage1_checkpoint={stage1}"
    return [
        Row("no pretraining", ["--policy.human_branch=none"]),
        Row("pretraining only", [init, "--policy.human_branch=none"]),
        Row("+ retrieval (replay)", [init, "--policy.human_branch=replay", "--policy.freeze_keypoint_modules=false"]),
        Row("full AR-VRM", [init, "--policy.human_branch=ar"]),
        Row("ACT", [], policy="act"),
    ]


@dataclass
class ExperimentConfig:
    benchmark: str = "metaworld"
    """Where the rows train and are evaluated (``BENCHMARKS``): ``metaworld`` (``arvrm-collect-metaworld``,
    ``--env.type=arvrm_metaworld``) or ``libero`` (``arvrm-collect-libero``, ``--env.type=arvrm_libero``,
    which adds the chained-subgoal count to every cell)."""
    tasks: str = "button-press-topdown-v3,drawer-open-v3,drawer-close-v3,door-open-v3"
    """The training tasks (comma list); every row trains one policy on all of them. Meta-World:
    task names. LIBERO: ``suite/task id`` (``libero_object/0,libero_10/0``), the same ids in every
    suite, as LeRobot's ``--env.task`` and ``--env.task_ids`` take them."""
    human_tasks: str = "metaworld"
    """The tasks of the generated human corpus (``arvrm-make-human-corpus --tasks``): ``metaworld``,
    ``libero``, ``all`` or task names."""
    eval_tasks: str = ""
    """The tasks evaluated, a cell each (comma list, some of ``tasks``); empty: every one of ``tasks``."""
    eval_conditions: list[str] = field(default_factory=lambda: ["train"])
    """What each task is evaluated under, a cell each and a column of the table (``EVAL_CONDITIONS``):
    ``train`` (the training instructions and look; the table's main column, always first),
    ``unseen_language`` (held-out paraphrased instructions) and ``unseen_scene`` (a look training never saw)."""
    condition_seeds: list[int] = field(default_factory=list)
    """The training seeds whose checkpoints are evaluated under the conditions other than ``train``
    too (some of ``seeds``); empty: every seed."""
    condition_episodes: int = 0
    """Eval episodes per cell under the conditions other than ``train`` (their eval seeds are the
    first of ``eval_seed ..``); 0: ``eval_episodes``."""
    rows: list[Row] = field(default_factory=ladder_rows)
    """The rows compared (default: ``ladder_rows``, the paper's ablation ladder and ACT)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Training seeds (``lerobot-train --seed``)."""
    eval_episodes: int = 25
    """Eval episodes per task per seed; eval seeds ``eval_seed ..`` are the same for every row."""
    eval_seed: int = 1000
    """First eval seed (lerobot-eval's default)."""
    demos: int = 10
    """Training demonstrations per task."""
    heldout: int = 2
    """Demonstrations per task kept out of training, for the held-out action MSE."""
    steps: int = 600
    """Training steps of every row (stage 2 for the AR-VRM rows)."""
    batch_size: int = 8
    """Training batch size of every row."""
    pretrain_steps: int = 300
    """Stage-1 steps of the one keypoint-pretrained checkpoint the pretrained rows start from."""
    human_variants: int = 3
    """Human-corpus videos per task (the demo's generator)."""
    resolution: int = 128
    """Camera resolution of the collected demonstrations (evaluation renders as they were rendered)."""
    eval_batch_size: int = 25
    """Episodes evaluated side by side (``lerobot-eval --eval.batch_size``)."""
    device: str = "cpu"
    """Where lerobot-train and lerobot-eval run the policies (``--policy.device``): ``cpu``, or ``cuda``
    on a GPU machine (``configs/experiment/libero_full_gpu.json``). Cells made with ``cuda`` name the
    GPU in ``made_on``, so a seed stays on one kind of GPU as it stays on one CPU."""
    async_envs: bool = False
    """``lerobot-eval --eval.use_async_envs``: each of the ``eval_batch_size`` envs in a subprocess of
    its own. Off on a 2-core CPU, where starting them costs more than they save; on for a machine
    with a core per env."""
    baseline: str = "no pretraining"
    """The row every other row is compared with (paired difference)."""
    compare_to: list[str] = field(default_factory=list)
    """More rows every row is compared with, paired, beside ``baseline`` (a column each)."""
    out: Path = Path("outputs/experiment")
    """Data and checkpoints (not committed)."""
    results: Path = Path("benchmarks/results/experiment")
    """Cell files, table and plot (commit these)."""

    def task_list(self) -> list[str]:
        """The training tasks."""
        return [t.strip() for t in self.tasks.split(",") if t.strip()]

    def libero_suites_and_ids(self) -> tuple[list[str], list[int]]:
        """LIBERO's suites and task ids of ``tasks`` (``libero_object/0`` -> ``libero_object``, 0), each once, in order."""
        pairs = [t.split("/", 1) for t in self.task_list()]
        return list(dict.fromkeys(suite for suite, _ in pairs)), sorted({int(i) for _, i in pairs})

    def eval_task_list(self) -> list[str]:
        """The evaluated tasks: a cell per row, seed and one of these."""
        return [t.strip() for t in self.eval_tasks.split(",") if t.strip()] or self.task_list()

    def eval_units(self, seed: int) -> list[tuple[str, str]]:
        """(task, condition) of every cell of a row-seed: each evaluated task under ``train``, and
        under the other conditions where ``seed`` is one of ``condition_seeds``."""
        conditions = self.eval_conditions if self.condition_seeds == [] or seed in self.condition_seeds else ["train"]
        return [(task, condition) for condition in conditions for task in self.eval_task_list()]

    def episodes(self, condition: str) -> int:
        """Eval episodes of a cell under ``condition``."""
        return self.condition_episodes if condition != "train" and self.condition_episodes else self.eval_episodes

    def _check_row_policies(self) -> None:
        """A row's policy is a LeRobot policy type that can be built here: caught before data
        collection, not when its lerobot-train starts."""
        import importlib.util

        from lerobot.configs.policies import PreTrainedConfig

        known = set(PreTrainedConfig.get_known_choices())
        for row in self.rows:
            if row.policy not in known:
                raise ExperimentError(f"row {row.name!r}: policy={row.policy!r} is not a LeRobot policy type ({', '.join(sorted(known))})")
            if row.policy in PEER_EXTRAS and importlib.util.find_spec(PEER_EXTRAS[row.policy][0]) is None:
                package, extra = PEER_EXTRAS[row.policy]
                raise ExperimentError(f"row {row.name!r}: LeRobot's {row.policy} policy needs {package}, which is not installed: "
                                      f"pip install 'lerobot_policy_arvrm[{extra}]'")  # fmt: skip

    def validate(self) -> None:
        """Refuse a config whose rows cannot make a table: named errors, before any work."""
        names = [r.name for r in self.rows]
        if len(set(names)) != len(names):
            raise ExperimentError(f"rows {names}: row names must be distinct")
        by_dir: dict[str, list[str]] = {}
        for name in names:
            by_dir.setdefault(row_dir(name), []).append(name)
        if clashes := {d: n for d, n in by_dir.items() if len(n) > 1}:
            raise ExperimentError(
                "rows " + "; ".join(f"{' and '.join(map(repr, n))} would share the directory cells/{d}" for d, n in clashes.items())
                + ": rename one of them (spaces, '/', '+' and parentheses do not make names distinct)"
            )
        if bad := [n for n in names if row_dir(n).strip(".") == ""]:
            raise ExperimentError(f"rows {bad}: a row name must name a directory (not empty, '.' or '..')")
        for row in self.rows:
            if taken := [f for f in row.flags if _sets_runner_flag(f)]:
                raise ExperimentError(
                    f"row {row.name!r}: {taken} would override what the runner sets for every row (training data, "
                    "budget, seed, output, human data), and its cells would say otherwise: set them in the config "
                    "(--steps, --batch_size, --demos, ...) instead"
                )
        self._check_row_policies()
        if negative := [r.name for r in self.rows if r.steps < 0]:
            raise ExperimentError(f"rows {negative}: steps must be 0 (the config's steps={self.steps}) or more")
        if self.baseline not in names:
            raise ExperimentError(f"rows {names}: the baseline={self.baseline!r} is not one of them (--baseline)")
        if unknown := [r for r in self.compare_to if r not in names or r == self.baseline]:
            raise ExperimentError(f"compare_to {unknown}: each must be a row ({names}) other than the baseline")
        if extra := [s for s in self.condition_seeds if s not in self.seeds]:
            raise ExperimentError(f"condition_seeds {extra} are not among seeds {self.seeds}")
        if self.condition_episodes < 0 or self.condition_episodes > self.eval_episodes:
            raise ExperimentError(
                f"condition_episodes={self.condition_episodes}: 0 (eval_episodes) or 1..{self.eval_episodes} (their eval seeds "
                "are the first ones of the train column's, so a condition's cell pairs with the first episodes of its train cell)"
            )
        if self.benchmark not in BENCHMARKS:
            raise ExperimentError(f"benchmark: {self.benchmark!r} is not one of {list(BENCHMARKS)}")
        if self.device not in DEVICES:
            raise ExperimentError(f"device: {self.device!r} is not one of {list(DEVICES)}")
        if not self.task_list():
            raise ExperimentError("tasks is empty (--tasks=a-v3,b-v3)")
        if self.benchmark == "libero":
            self._validate_libero()
        if len(set(self.eval_task_list())) != len(self.eval_task_list()):
            raise ExperimentError(f"eval_tasks {self.eval_task_list()} names a task twice")
        if extra := [t for t in self.eval_task_list() if t not in self.task_list()]:
            raise ExperimentError(f"eval_tasks {extra} are not among tasks {self.task_list()}: a row is evaluated on tasks it was trained on")
        if unknown := [c for c in self.eval_conditions if c not in EVAL_CONDITIONS]:
            raise ExperimentError(f"eval_conditions {unknown}: each is one of {list(EVAL_CONDITIONS)}")
        if self.eval_conditions[:1] != ["train"] or len(set(self.eval_conditions)) != len(self.eval_conditions):
            raise ExperimentError(
                f"eval_conditions {self.eval_conditions}: 'train' comes first (the table's main column and the one the "
                "other conditions are read against) and no condition twice"
            )

    def _validate_libero(self) -> None:
        tasks = self.task_list()
        if bad := [t for t in tasks if len(t.split("/")) != 2 or not t.split("/")[1].isdigit()]:
            raise ExperimentError(f"tasks {bad}: a LIBERO task is suite/task id (libero_object/0)")
        suites, ids = self.libero_suites_and_ids()
        if sorted(tasks) != sorted(f"{suite}/{i}" for suite in suites for i in ids):
            raise ExperimentError(
                f"tasks {tasks}: the data is collected as LeRobot's --env.task={','.join(suites)} --env.task_ids={ids} "
                "name it, every id in every suite; name the same ids in each suite"
            )
        if self.eval_conditions != ["train"]:
            raise ExperimentError(f"eval_conditions {self.eval_conditions}: on LIBERO only train (the others are arvrm_metaworld's looks)")
        from .envs.libero_collect import LiberoCollectConfig

        first = LiberoCollectConfig.first_init_state  # where the runner's data starts
        if self.eval_episodes > first:
            raise ExperimentError(
                f"eval_episodes={self.eval_episodes}: lerobot-eval's episode e starts from LIBERO's init state e, and the "
                f"demonstrations start from init state {first}, so at most {first} episodes evaluate on start states "
                "training never saw"
            )


#: LeRobot policy types a row may train that need a package beyond this project's own
#: dependencies: {type: (the package, the extra of this project that installs it)}.
PEER_EXTRAS = {"diffusion": ("diffusers", "peers")}

#: The benchmarks of ``ExperimentConfig.benchmark``, as the table's title names them.
BENCHMARKS = {"metaworld": "Meta-World", "libero": "LIBERO"}
DEVICES = ("cpu", "cuda")

#: The evaluation conditions of ``ExperimentConfig.eval_conditions``: the ``arvrm_metaworld`` env
#: fields each sets on top of the training data's look (``pipeline.training_data_look``).
EVAL_CONDITIONS = {
    "train": {},
    "unseen_language": {"instruction_set": "paraphrase"},  # envs/paraphrases.py: none is a training text
    "unseen_scene": {"scene": "unseen"},  # envs/metaworld_sim.py UNSEEN_SCENE: other look, same physics
}


def row_dir(name: str) -> str:
    """The directory of a row's cells and checkpoints (``ExperimentConfig.validate`` refuses two rows with one)."""
    return name.replace(" ", "_").replace("/", "_").replace("+", "plus").replace("(", "").replace(")", "")


def cell_path(results: Path, row: str, seed: int, task: str, condition: str = "train") -> Path:
    """``cells/<row>/seed<s>/<task>.json`` (``task_file``), under ``<condition>/`` for a condition other than ``train``."""
    seed_dir = Path(results) / "cells" / row_dir(row) / f"seed{seed}"
    return (seed_dir if condition == "train" else seed_dir / condition) / f"{task_file(task)}.json"


def task_file(task: str) -> str:
    """A task in a file name: a LIBERO task's ``/`` (``libero_object/0``) as ``-``."""
    return task.replace("/", "-")


# lerobot-train flags the runner sets for every row (``train_row``); a row's flags come last, so
# one of these in a row would silently give that row other data, budget or seed than its cells say.
# A name ending in "." stands for every flag under it (--dataset.root, --dataset.episodes, ...).
RUNNER_FLAGS = ("--steps", "--seed", "--batch_size", "--save_freq", "--output_dir", "--resume", "--config_path",
                "--dataset.", "--policy.type", "--policy.path", "--policy.stage", "--policy.human_root",
                "--policy.human_repo_id")  # fmt: skip


def _sets_runner_flag(flag: str) -> bool:
    name = flag.split("=", 1)[0]
    return any(name == f or f.endswith(".") and name.startswith(f) for f in RUNNER_FLAGS)
# Packages whose code makes a cell besides lerobot-train's (pipeline.TRAINING_PACKAGES): the simulator.
EVAL_PACKAGES = ("metaworld", "mujoco", "gymnasium")

# Fields of ExperimentConfig that cannot change what a cell holds: where things are written, which
# rows, seeds and evaluated tasks are run (a cell is of one row, seed and task, all in its path)
# and which row the table compares with. Every other field, including any added later, is a cell setting.
NOT_CELL_SETTINGS = ("out", "results", "rows", "seeds", "baseline", "compare_to", "eval_tasks", "eval_conditions",
                     "condition_seeds", "condition_episodes")  # fmt: skip
CELL_FIELDS = ("row", "seed", "task", "settings", "made_by", "made_on", "checkpoint", "successes", "heldout_episodes",
               "heldout_mse")  # fmt: skip


# Cell settings that came after cells were committed, with their value then: a cell records them only
# where they differ from it, so the older cells stay cells of a config that leaves them so.
LATER_SETTINGS = {"benchmark": "metaworld", "human_tasks": "metaworld", "device": "cpu", "async_envs": False}


def cell_settings(cfg: ExperimentConfig, row: Row) -> dict:
    """What a cell of ``row`` was made with: the row's flags and policy, every cell setting of ``cfg``
    (``tasks`` as its list: "a-v3, b-v3" is "a-v3,b-v3"; ``LATER_SETTINGS`` only where set otherwise),
    and the row's own ``steps`` where it has them (as ``row_steps``: cells made before rows had
    steps stay valid)."""
    values = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in NOT_CELL_SETTINGS
              and not (f.name in LATER_SETTINGS and getattr(cfg, f.name) == LATER_SETTINGS[f.name])}  # fmt: skip
    values["tasks"] = cfg.task_list()
    own = {"row_steps": row.steps} if row.steps else {}
    return json.loads(json.dumps({"row_flags": row.flags, "policy": row.policy, **own, **values}, default=str))


def made_by() -> dict:
    """What makes a cell besides its settings: this package's code (``pipeline.code_digest``) and
    the versions of the packages that train and simulate. Every cell of a table must share it."""
    from .pipeline import TRAINING_PACKAGES, code_digest

    return {"code": code_digest(), "versions": installed_versions((*TRAINING_PACKAGES, *EVAL_PACKAGES))}


def made_on(device: str = "cpu") -> dict:
    """Where a cell was made. The ``machine`` (CPU and its bf16 matmuls; with ``device`` cuda the GPU
    first) must be one per seed: the same seed trained on two CPUs or GPUs gives other weights, and
    the rows of a seed are compared paired."""
    from .precision import cpu_has_bf16, cpu_name

    machine = f"{cpu_name()} ({'with' if cpu_has_bf16() else 'without'} bf16 matmuls)"
    if device == "cuda":
        import torch

        machine = f"{torch.cuda.get_device_name()} (CUDA), {machine}"
    return {"machine": machine, "host": platform.node(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


@dataclass(frozen=True)
class Trained:
    """A row-seed's checkpoint and its identity (which training a cell comes from): a hash of its
    weights and normaliser statistics (``*.safetensors``; config.json names paths under ``--out``),
    and the minutes its training took (``pipeline.training_minutes``; None if not recorded)."""

    path: Path
    digest: str
    training_minutes: float | None = None

    @classmethod
    def of(cls, checkpoint: Path) -> Trained:
        from .pipeline import training_minutes

        files = sorted(Path(checkpoint).glob("*.safetensors"))
        digest = hashlib.sha1("".join(f"{p.name}:{file_digest(p)};" for p in files).encode()).hexdigest()
        return cls(Path(checkpoint), digest, training_minutes(checkpoint))


TrainFn = Callable[[ExperimentConfig, Row, int], Trained]
EvalFn = Callable[[ExperimentConfig, Row, int, str, Trained, str], dict]


def read_cell(path: Path) -> dict:
    """A cell file, or an ``ExperimentError`` that names it and says how to get a whole one back."""
    try:
        cell = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        what = "empty" if path.stat().st_size == 0 else f"truncated or not JSON ({err})"
        raise ExperimentError(
            f"cell file {path} is {what}: restore it from git (git checkout -- {path}) if it was committed, or "
            "delete it and rerun to evaluate that cell again."
        ) from None
    missing = [k for k in CELL_FIELDS if not isinstance(cell, dict) or k not in cell]
    if missing:
        raise ExperimentError(
            f"cell file {path} lacks {missing}: it was made by an older arvrm-experiment (or edited), which did not "
            f"record what made it. Start a new --results directory, or delete {path.parents[2]} to run its cells again."
        )
    return cell


def _check_cell(cfg: ExperimentConfig, row: Row, seed: int, task: str, condition: str, path: Path) -> dict:
    """A cell of this config (``read_cell``, then its place, settings and episode count checked).
    A cell without a ``condition`` is of ``train`` (cells were of it alone before conditions)."""
    cell = read_cell(path)
    held = (cell["row"], cell["seed"], cell["task"], cell.get("condition", "train"))
    if held != (row.name, seed, task, condition):
        raise ExperimentError(
            f"cell file {path} holds the cell {held[0]!r}/seed{held[1]}/{held[2]} under {held[3]}, not "
            f"{row.name!r}/seed{seed}/{task} under {condition}: it was moved or copied there; put it back or delete it."
        )
    if cell["settings"] != (settings := cell_settings(cfg, row)):
        raise ExperimentError(
            f"cell file {path} was made with other settings than this run's "
            f"({fingerprint_diff(cell['settings'], settings)}); use another --results directory, "
            "or delete the cell files to rerun them."
        )
    if len(cell["successes"]) != cfg.episodes(condition):
        raise ExperimentError(f"cell file {path} holds {len(cell['successes'])} episodes, expected {cfg.episodes(condition)}: delete it to run it again.")
    return cell


def _existing_cells(cfg: ExperimentConfig) -> dict[tuple[str, int, str, str], dict]:
    """Every cell file of the table that exists, checked (``_check_cell``), by (row, seed, task, condition);
    one ``ExperimentError`` for all the files that fail, and one if the cells were made by more
    than one ``made_by`` or a seed's cells on more than one machine."""
    cells, errors = {}, []
    for seed in cfg.seeds:
        for row in cfg.rows:
            for task, condition in cfg.eval_units(seed):
                path = cell_path(cfg.results, row.name, seed, task, condition)
                if path.is_file():
                    try:
                        cells[row.name, seed, task, condition] = _check_cell(cfg, row, seed, task, condition, path)
                    except ExperimentError as err:
                        errors.append(str(err))
    if errors:
        more = f"\n(and {len(errors) - 3} more cell files like these)" if len(errors) > 3 else ""
        raise ExperimentError("\n".join(errors[:3]) + more)
    _refuse_mixed(cells, lambda key, cell: json.dumps(cell["made_by"], sort_keys=True), "code or package versions",
                  "a table compares rows made by one code: finish it with the code it was made with, or start a new --results directory")  # fmt: skip
    for seed in cfg.seeds:
        _refuse_mixed({k: c for k, c in cells.items() if k[1] == seed}, lambda key, cell: cell["made_on"]["machine"],
                      f"machines in seed {seed}", "one seed trained on two CPUs gives other weights, so its rows would "
                      "not pair: finish the seed on the machine it was started on, or delete its cells to run them here")  # fmt: skip
    return cells


def _refuse_mixed(cells: dict, key, what: str, why: str) -> None:
    """An ``ExperimentError`` when ``key(cell)`` takes more than one value over ``cells``, naming a cell of each."""
    groups: dict[str, list] = {}
    for k, cell in cells.items():
        groups.setdefault(key(k, cell), []).append(k)
    if len(groups) > 1:
        shown = "; ".join(f"{len(ks)} cells like {ks[0][0]!r}/seed{ks[0][1]}/{ks[0][2]} with {value[:160]}" for value, ks in groups.items())
        raise ExperimentError(f"the cells were made with {len(groups)} different {what} ({shown}): {why}.")


def _row_seed_is_done(cells: list[dict | None]) -> bool:
    """Every cell of a row-seed exists and they come from one checkpoint: nothing to train or evaluate."""
    return None not in cells and len({c["checkpoint"] for c in cells}) == 1


def _refuse_other_origin(cfg: ExperimentConfig, cells: dict) -> None:
    """Before the runner adds to ``cells``: they must have been made by this code and packages, and
    each seed it still has work in on this machine, with a GPU here for ``device`` cuda (a finished
    table is left as it is, and summarised anywhere)."""
    todo = [s for s in cfg.seeds if not all(_row_seed_is_done([cells.get((r.name, s, *u)) for u in cfg.eval_units(s)]) for r in cfg.rows)]
    if todo and cfg.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ExperimentError(f"device: cuda, but torch finds no CUDA GPU here (torch.cuda.is_available() is False) and seeds "
                                  f"{todo} have cells to make: run this config on a GPU machine, or pass --device=cpu")  # fmt: skip
    if not todo or not cells:
        return
    now_by, now_on = made_by(), made_on(cfg.device)["machine"]
    if (there := next(iter(cells.values()))["made_by"]) != now_by:
        raise ExperimentError(
            f"the cells under {cfg.results} were made by other code or packages than this run's "
            f"({fingerprint_diff(there, now_by)}): a table compares rows made by one code. Finish it with the code "
            "and packages it was made with (a cell's made_on.time helps find the commit), or start a new --results directory."
        )
    for seed in todo:
        seed_cells = [c for k, c in cells.items() if k[1] == seed]
        if seed_cells and seed_cells[0]["made_on"]["machine"] != now_on:
            raise ExperimentError(
                f"seed {seed}'s cells were made on {seed_cells[0]['made_on']['machine']}, this machine is {now_on}: one "
                "seed trained on two CPUs gives other weights, so its rows would not pair. Finish seed "
                f"{seed} there, or delete its cells ({cfg.results}/cells/*/seed{seed}) to run them all here."
            )


def run_cells(cfg: ExperimentConfig, train_fn: TrainFn, eval_fn: EvalFn) -> list[Path]:
    """Every (row, seed, task, condition) cell without a result file, in order; returns all cell files.

    The caller holds the results directory (``run_experiment`` does). Every existing cell is
    checked first, so a cell made otherwise stops the run before any training. Then seed by seed,
    every row of a seed before the next seed: a run stopped part-way (a session ends) leaves whole
    seeds of the full table, which ``summarize`` compares row against row. A row-seed whose cells
    all exist and come from one checkpoint is skipped without training; otherwise
    ``train_fn`` gives its checkpoint, and every cell that is missing or was evaluated from other
    weights is evaluated by ``eval_fn(cfg, row, seed, task, trained, condition)``, which returns ``{"successes": [bool, ...],
    "heldout_episodes": [...], "heldout_mse": [float, ...]}``; the cell adds the minutes its
    evaluation took and those its checkpoint's training took (``Trained.training_minutes``). The
    file is written atomically once it returns, so a cell is either complete on disk or run again.
    """
    cfg.validate()
    existing = _existing_cells(cfg)
    _refuse_other_origin(cfg, existing)
    paths = []
    for seed in cfg.seeds:
        units = cfg.eval_units(seed)
        for row in cfg.rows:
            cells = {u: existing.get((row.name, seed, *u)) for u in units}
            paths += [cell_path(cfg.results, row.name, seed, *u) for u in units]
            if _row_seed_is_done(list(cells.values())):
                continue
            trained = train_fn(cfg, row, seed)
            for (task, condition), cell in cells.items():
                path = cell_path(cfg.results, row.name, seed, task, condition)
                if cell is not None and cell["checkpoint"] == trained.digest:
                    continue
                if cell is not None:
                    print(f"{path}: evaluated from weights {cell['checkpoint'][:12]}, but this row-seed's checkpoint is now "
                          f"{trained.digest[:12]} (trained again since); evaluating it again", flush=True)  # fmt: skip
                started = time.monotonic()
                result = eval_fn(cfg, row, seed, task, trained, condition)
                if len(result["successes"]) != cfg.episodes(condition):
                    raise ExperimentError(f"cell {row.name}/seed{seed}/{task} under {condition}: {len(result['successes'])} "
                                          f"episodes, expected {cfg.episodes(condition)}")  # fmt: skip
                if not all(math.isfinite(m) for m in result.get("heldout_mse", [])):
                    raise ExperimentError(f"cell {row.name}/seed{seed}/{task}: held-out action MSE {result['heldout_mse']} is not "
                                          f"finite; nothing was written. The checkpoint {trained.path} or the robot data's "
                                          "meta/stats.json gives it: check them, then run again")  # fmt: skip
                minutes = {"training": trained.training_minutes, "evaluation": (time.monotonic() - started) / 60}
                cell = {"row": row.name, "seed": seed, "task": task, "condition": condition, "settings": cell_settings(cfg, row),
                        "made_by": made_by(), "made_on": made_on(cfg.device), "checkpoint": trained.digest, "heldout_episodes": [],
                        "minutes": minutes, **result}  # fmt: skip
                atomic_write_json(path, cell)
                print(f"cell done: {path}", flush=True)
    return paths


@contextmanager
def runner_lock(cfg: ExperimentConfig) -> Iterator[None]:
    """Hold ``cfg.results`` and ``cfg.out`` for this runner (``resumable.output_lock``); refuse if another holds either."""
    with ExitStack() as stack:
        for root in dict.fromkeys(Path(p).resolve() for p in (cfg.results, cfg.out)):
            stack.enter_context(output_lock(root, "arvrm-experiment", ExperimentError))
        yield


def _remove_torn_writes(results: Path) -> None:
    """The temporary files of cell and table writes a kill interrupted (``resumable`` names them ``.<name>.tmp<pid>``)."""
    for tmp in results.rglob(".*.tmp*") if results.is_dir() else ():
        tmp.unlink(missing_ok=True)


def run_experiment(cfg: ExperimentConfig, train_fn: TrainFn, eval_fn: EvalFn) -> dict:
    """Under the runner lock: the unfinished cells (``run_cells``), then the table (``summarize``)."""
    cfg.validate()
    with runner_lock(cfg):
        _remove_torn_writes(cfg.results)
        run_cells(cfg, train_fn, eval_fn)
        return summarize(cfg)


def split_episodes(by_task: dict[str, list[int]], demos: int, heldout: int) -> tuple[list[int], list[int]]:
    """(training episodes, held-out episodes): per task, its first ``demos`` episodes and the
    ``heldout`` after them, in episode-index order. A task with fewer is an error."""
    train, held = [], []
    for task, episodes in by_task.items():
        episodes = sorted(episodes)
        if len(episodes) < demos + heldout:
            raise ExperimentError(
                f"task {task!r} has {len(episodes)} demonstrations; demos + heldout = {demos + heldout} are needed. The "
                "scripted expert succeeded that often in its attempts (the collector's summary says so): lower --demos, or "
                "choose tasks it solves (benchmarks/libero_expert_table.py measures them on LIBERO)"
            )
        train += episodes[:demos]
        held += episodes[demos : demos + heldout]
    return sorted(train), sorted(held)


# --------------------------------------------------------------------------------- the real cell
def _robot_data(cfg: ExperimentConfig) -> tuple[Path, dict[str, list[int]]]:
    """The demonstrations (collected once; the collector resumes or reports them) and their episodes
    by task, keyed as ``cfg.tasks`` names them."""
    from .demo import collect_libero_dataset, collect_robot_dataset
    from .envs.fewshot import episodes_by_task
    from .envs.paraphrases import training_instruction

    if cfg.out not in _ROBOT:
        episodes = cfg.demos + cfg.heldout
        if cfg.benchmark == "libero":
            robot = collect_libero_dataset(cfg.out.resolve(), *cfg.libero_suites_and_ids(), episodes, cfg.resolution)
            by_task: dict[str, list[int]] = {task: [] for task in cfg.task_list()}  # a task the expert never solved too
            for e in json.loads((robot / "meta" / "arvrm_collect_libero.json").read_text())["episodes"]:
                by_task.setdefault(f"{e['suite']}/{e['task_id']}", []).append(int(e["episode_index"]))
        else:
            robot = collect_robot_dataset(cfg.out.resolve(), cfg.tasks, episodes, cfg.resolution)
            by_instruction = episodes_by_task(robot)
            by_task = {task: by_instruction[training_instruction(task)] for task in cfg.task_list()}
        _ROBOT[cfg.out] = robot, by_task
    return _ROBOT[cfg.out]


_ROBOT: dict[Path, tuple[Path, dict[str, list[int]]]] = {}


# What every row's lerobot-train gets on a benchmark: LIBERO's state ends in the gripper's two finger
# positions (docs/design.md, "Robot components and the action").
BENCHMARK_TRAIN_FLAGS = {"metaworld": (), "libero": ("--policy.gripper_state_dims=2",)}

# A row's placeholders for a stage-1 checkpoint (``Row.flags``), by what it was pretrained on.
STAGE1_PLACEHOLDERS = {"{stage1}": "keypoints", "{stage1_frames}": "frames"}


def _needs_human_data(row: Row) -> bool:
    return any(
        any(name in f for name in (*STAGE1_PLACEHOLDERS, "{corpus}"))
        or f.startswith("--policy.human_branch=") and not f.endswith("=none")
        for f in row.flags
    )


def train_row(cfg: ExperimentConfig, row: Row, seed: int) -> Trained:
    """The row's policy trained with ``seed`` on the training split, in the directory of its recipe
    (``pipeline.train``: reused only when every input and setting is the same; an interrupted
    training is trained again from step 0, so the weights are those an uninterrupted run makes)."""
    from .demo import ROBOT_REPO_ID, finetune, human_corpus_root, make_human_dataset, pretrain
    from .pipeline import SMALL_CPU_CONFIG, train

    out = cfg.out.resolve()
    exact = {"keyed": True, "resume_interrupted": False}
    robot, by_task = _robot_data(cfg)
    train_eps, _ = split_episodes(by_task, cfg.demos, cfg.heldout)
    # arvrm's config file says cpu; the flag only where it is overridden, so CPU recipes stay as they were
    device = [f"--policy.device={cfg.device}"] if cfg.device != "cpu" else []
    common = [f"--seed={seed}", f"--dataset.episodes=[{','.join(map(str, train_eps))}]", f"--batch_size={cfg.batch_size}",
              *BENCHMARK_TRAIN_FLAGS[cfg.benchmark]]  # fmt: skip
    data = [f"--dataset.repo_id={ROBOT_REPO_ID}", f"--dataset.root={robot}"]
    train_dir = out / "train" / f"{row_dir(row.name)}_seed{seed}"
    if row.policy != "arvrm":
        checkpoint = train(
            train_dir, row.training_steps(cfg),
            [f"--policy.type={row.policy}", "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
             f"--policy.device={cfg.device}", "--wandb.enable=false", "--num_workers=2", *data, *common, *row.flags],
            config=None, **exact,
        )  # fmt: skip
    elif not _needs_human_data(row):
        checkpoint = train(train_dir, row.training_steps(cfg), ["--policy.stage=finetune", *data, *common, *device, *row.flags], **exact)
    else:
        human = make_human_dataset(out, cfg.human_variants, workers=2, tasks=cfg.human_tasks)
        # Each stage-1 checkpoint a row names is trained once per seed's --out (and reused by its rows).
        placeholders = {"{corpus}": human_corpus_root(out)}
        for name, target in STAGE1_PLACEHOLDERS.items():
            if any(name in f for f in row.flags):
                placeholders[name] = pretrain(out, human, cfg.pretrain_steps, cfg.batch_size, SMALL_CPU_CONFIG, target,
                                              flags=device, **exact)  # fmt: skip
        flags = []
        for f in row.flags:
            for name, value in placeholders.items():
                f = f.replace(name, str(value))
            flags.append(f)
        checkpoint = finetune(out / "train", train_dir.name, robot, human, row.training_steps(cfg), cfg.batch_size, SMALL_CPU_CONFIG,
                              [*flags, *common, *device], **exact)  # fmt: skip
    return Trained.of(checkpoint)


def heldout_action_mse(checkpoint: Path, root: Path, repo_id: str, episodes: list[int]) -> dict[int, float]:
    """{episode: mean action MSE over its frames}, in units of the actions' std (``action_mse_by_episode``),
    for the held-out ``episodes``."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy = get_policy_class(policy_cfg.type).from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return action_mse_by_episode(policy, pre, post, heldout_dataset(policy, repo_id, root, episodes))


def heldout_dataset(policy, repo_id: str, root: Path, episodes: list[int]):
    """The held-out ``episodes``, one item per frame, each with the observation history the policy
    reads in training (LeRobot's ``resolve_delta_timestamps`` of its config: Diffusion Policy's
    ``n_obs_steps`` frames, padded before an episode's start) and the frame's own action (not the
    chunk training reads). ARVRM replays episodes through ``select_action`` instead
    (``action_mse_by_episode``), so it loads single frames."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    if hasattr(policy, "predict_window"):
        return LeRobotDataset(repo_id, root=root, episodes=episodes)
    deltas = resolve_delta_timestamps(policy.config, LeRobotDatasetMetadata(repo_id, root=root)) or {}
    history = {key: value for key, value in deltas.items() if key.startswith("observation.")}
    return LeRobotDataset(repo_id, root=root, episodes=episodes, delta_timestamps=history or None)


def action_mse_by_episode(policy, preprocessor, postprocessor, dataset, batch_size: int = 32) -> dict[int, float]:
    """Mean squared error of the policy's action for each frame of ``dataset`` (one frame per
    item, in episode order), per episode, in units of the dataset's action standard deviation
    (``meta.stats``): the policy's action is unnormalised by its ``postprocessor`` and compared with
    the recorded one. That is the space of MEAN_STD normalisation (ARVRM's and ACT's), and it puts
    a policy that normalises otherwise (Diffusion Policy's MIN_MAX) on the same scale. An action
    dimension the dataset never varies (std 0: a Meta-World task whose gripper command is constant)
    has no such unit and is left out of the mean; MEAN_STD unnormalises it to its constant anyway.

    ARVRM replays each episode through ``select_action`` from ``reset()``: each frame is decoded
    and encoded once, and its action comes from the history window a rollout would have. With
    ``inference_head="state"`` (the runner's rows) that equals ``predict_window``'s last step on
    the training window ending at the frame (loading that window per frame would decode every
    frame ``history_length`` times); with "ar"/"mean" it is the action those heads act with. Other LeRobot
    policies act from the dataset's item (the frame, with the observation history they read:
    ``heldout_dataset``): their chunk's first action (``predict_action_chunk``), the frame's own.
    A sampling policy (Diffusion's noise) draws from a generator seeded here, so a cell's MSE is
    the same in every run and does not depend on what the process ran before.
    """
    import torch

    replay = hasattr(policy, "predict_window")
    std = torch.as_tensor(dataset.meta.stats["action"]["std"], dtype=torch.float32)
    varying = std > 0
    if not varying.any():
        raise ExperimentError(f"{dataset.root}: every action dimension is constant (meta/stats.json std 0): no action error to score")
    sums: dict[int, list[float]] = {}
    loader = torch.utils.data.DataLoader(dataset, batch_size=1 if replay else batch_size, shuffle=False)
    episode = None
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(0)
        for raw in loader:
            batch = preprocessor(raw)
            if replay:
                if int(raw["episode_index"][0]) != episode:
                    episode = int(raw["episode_index"][0])
                    policy.reset()
                pred = policy.select_action(batch)
            else:
                pred = policy.predict_action_chunk(batch)[:, 0]
            errors = (((postprocessor(pred) - raw["action"])[:, varying] / std[varying]) ** 2).mean(-1)
            for ep, err in zip(raw["episode_index"].tolist(), errors.tolist(), strict=True):
                sums.setdefault(int(ep), []).append(err)
    return {ep: sum(v) / len(v) for ep, v in sums.items()}


def evaluate_cell(cfg: ExperimentConfig, row: Row, seed: int, task: str, trained: Trained, condition: str) -> dict:
    """The row-seed's checkpoint evaluated on ``task`` under ``condition`` (lerobot-eval; Meta-World:
    the env fields of ``EVAL_CONDITIONS`` on the training data's look; LIBERO: ``arvrm_libero`` as
    the data was rendered, each episode's chained subgoals as ``subgoals``) and, under ``train``,
    its held-out MSE on ``task`` (the held-out demonstrations are of the training look and instructions)."""
    from .demo import ROBOT_REPO_ID
    from .pipeline import evaluate, evaluate_libero, training_data_look

    heldout = {}
    if condition == "train":
        robot, by_task = _robot_data(cfg)
        _, held = split_episodes(by_task, cfg.demos, cfg.heldout)
        task_held = [e for e in held if e in set(by_task[task])]
        mse = heldout_action_mse(trained.path, robot, ROBOT_REPO_ID, task_held)
        heldout = {"heldout_episodes": task_held, "heldout_mse": [mse[e] for e in task_held]}
    name = f"{row_dir(row.name)}_seed{seed}_{task_file(task)}" + ("" if condition == "train" else f"_{condition}")
    eval_dir = cfg.out.resolve() / "eval" / name
    if cfg.benchmark == "libero":
        suite, task_id = task.split("/")
        info = evaluate_libero(trained.path, eval_dir, suite, int(task_id), cfg.episodes(condition), seed=cfg.eval_seed,
                               batch_size=cfg.eval_batch_size, device=cfg.device, async_envs=cfg.async_envs)  # fmt: skip
        (metrics,) = [entry["metrics"] for entry in info["per_task"]]
        return {"successes": [bool(x) for x in metrics["successes"]], "subgoals": [float(x) for x in metrics["max_rewards"]],
                "heldout_episodes": [], "heldout_mse": [], **heldout}  # fmt: skip
    look = {**training_data_look(trained.path), **EVAL_CONDITIONS[condition]}
    info = evaluate(trained.path, eval_dir, task, cfg.episodes(condition), seed=cfg.eval_seed, batch_size=cfg.eval_batch_size,
                    look=look, device=cfg.device, async_envs=cfg.async_envs)  # fmt: skip
    return {"successes": [bool(x) for entry in info["per_task"] for x in entry["metrics"]["successes"]],
            "heldout_episodes": [], "heldout_mse": [], **heldout}  # fmt: skip


# --------------------------------------------------------------------------------- the table
def finished_seeds(cfg: ExperimentConfig, condition: str = "train") -> list[int]:
    """The seeds whose cells under ``condition`` are finished for every row and task (the table
    compares rows on these: a condition added later, part-way, leaves the others' seeds as they were)."""
    tasks = cfg.eval_task_list()
    return [s for s in cfg.seeds if (tasks[0], condition) in cfg.eval_units(s)
            and all(cell_path(cfg.results, r.name, s, t, condition).is_file() for r in cfg.rows for t in tasks)]  # fmt: skip


def _load_cells(cfg: ExperimentConfig, seeds: dict[str, list[int]]) -> dict[str, list[dict[tuple[str, str], dict]]]:
    """row -> [seed] -> {(task, condition): its cell} over the training condition's seeds
    (``seeds["train"]``) and, at each, the conditions finished there (``seeds[condition]``); every
    existing cell of the config is checked (``_check_cell``), and the cells of a row-seed must come
    from one checkpoint."""
    existing = _existing_cells(cfg)
    table = {}
    for row in cfg.rows if seeds["train"] else ():
        table[row.name] = []
        for seed in seeds["train"]:
            cells = {(t, c): existing[row.name, seed, t, c] for t, c in cfg.eval_units(seed) if seed in seeds[c]}
            if len(trainings := {c["checkpoint"] for c in cells.values()}) > 1:
                raise ExperimentError(
                    f"the cells of {row.name!r}/seed{seed} come from {len(trainings)} different "
                    f"trainings ({', '.join(sorted(t[:12] for t in trainings))}): rerun arvrm-experiment, "
                    "which evaluates the older ones again from the row-seed's checkpoint."
                )
            table[row.name].append(cells)
    return table


def _compare(cfg: ExperimentConfig, success: dict[str, list[list[list[float]]]], name: str) -> dict:
    """A row's success and its paired differences to the baseline and the ``compare_to`` rows, over ``success``'s cells."""
    entry = {"success": list(stats.bootstrap_mean(success[name]))}
    if name != cfg.baseline:
        entry["difference_to_baseline"] = list(stats.bootstrap_paired_difference(success[name], success[cfg.baseline]))
    if others := [r for r in cfg.compare_to if r != name]:
        entry["differences"] = {r: list(stats.bootstrap_paired_difference(success[name], success[r])) for r in others}
    return entry


def summarize(cfg: ExperimentConfig) -> dict:
    """table.md, table.json and success.png under ``cfg.results`` from the seeds finished for
    every row (``finished_seeds``; a run stopped part-way is summarised on those). Every cell is
    checked as ``run_cells`` checks it: a table is never made from a cell of other settings.
    The training condition is summarised over the finished seeds, each other condition over those
    of them it was evaluated at (``condition_seeds``)."""
    cfg.validate()
    tasks = cfg.eval_task_list()
    seeds = finished_seeds(cfg)
    at = {c: [s for s in finished_seeds(cfg, c) if s in seeds] for c in cfg.eval_conditions}
    cells = _load_cells(cfg, at)

    def values(key: str, condition: str) -> dict[str, list[list[list[float]]]]:
        """row -> [seed][task] -> the cell's ``key`` under ``condition``, over the seeds that have it."""
        return {name: [[[float(v) for v in per_seed[t, condition][key]] for t in tasks] for per_seed in rows if (tasks[0], condition) in per_seed]
                for name, rows in cells.items()}  # fmt: skip

    success, mse = values("successes", "train"), values("heldout_mse", "train")
    subgoals = values("subgoals", "train") if cfg.benchmark == "libero" else {}
    n_row = len(seeds) * len(tasks) * cfg.eval_episodes
    under = {c: values("successes", c) for c in cfg.eval_conditions[1:]}
    rows = {}
    for name in success:
        entry = _compare(cfg, success, name)
        if subgoals:  # LIBERO's chained subgoals: per row, and their paired difference to the baseline
            entry["subgoals"] = list(stats.bootstrap_mean(subgoals[name]))
            if name != cfg.baseline:
                entry["subgoals_difference_to_baseline"] = list(stats.bootstrap_paired_difference(subgoals[name], subgoals[cfg.baseline]))
        entry.update({
            "cells": {_unit_key(s, *u): _cell_summary(cell["successes"]) for s, per_seed in zip(seeds, cells[name])
                      for u, cell in per_seed.items()},
            "heldout_mse": list(stats.bootstrap_mean(mse[name])) if name in mse and all(c for s in mse[name] for c in s) else None,
            "made_on": sorted({c["made_on"]["machine"] for per_seed in cells[name] for c in per_seed.values()}),
            "minutes_per_row_seed": _row_seed_minutes(cells[name]),
        })  # fmt: skip
        if under:
            entry["conditions"] = {c: _compare(cfg, values_c, name) for c, values_c in under.items() if values_c[name]}
        rows[name] = entry
    detectable = stats.detectable_difference(rows[cfg.baseline]["success"][0], n_row) if cfg.baseline in rows else None
    result = {"config": json.loads(json.dumps(asdict(cfg), default=str)), "finished_seeds": seeds, "episodes_per_row": n_row,
              "detectable_difference": detectable, "rows": rows}  # fmt: skip
    if under:
        result["conditions"] = {}
        for condition in under:
            n = len(at[condition]) * len(tasks) * cfg.episodes(condition)
            base = rows.get(cfg.baseline, {}).get("conditions", {}).get(condition)
            result["conditions"][condition] = {"seeds": at[condition], "episodes_per_row": n,
                                               "detectable_difference": stats.detectable_difference(base["success"][0], n) if base else None}  # fmt: skip
    cfg.results.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(cfg.results / "table.json", (json.dumps(result, indent=1) + "\n").encode())
    atomic_write_bytes(cfg.results / "table.md", _markdown(cfg, tasks, result).encode())
    if rows:
        _plot(rows, cfg.results / "success.png", f"{n_row} eval episodes per row, training seeds {seeds} of {cfg.seeds}")
    return result


def _cell_summary(successes: list[bool]) -> list[float]:
    """[successes, episodes, Wilson 95% low, high] of one cell."""
    k = float(sum(successes))
    return [k, len(successes), *stats.wilson(int(k), len(successes))]


def _row_seed_minutes(per_seed: list[dict[tuple[str, str], dict]]) -> dict[str, float | None]:
    """Median over a row's seeds of its training minutes and of its evaluation minutes (summed over
    the tasks); None where no seed recorded them (cells made before cells recorded minutes)."""
    per_seed = [list(cells.values()) for cells in per_seed]
    training = [cells[0]["minutes"]["training"] for cells in per_seed if "minutes" in cells[0]]
    evaluation = [sum(c["minutes"]["evaluation"] for c in cells) for cells in per_seed if all("minutes" in c for c in cells)]
    training = [m for m in training if m is not None]
    return {"training": statistics.median(training) if training else None,
            "evaluation": statistics.median(evaluation) if evaluation else None}  # fmt: skip


def _pc(values) -> str:
    mean, low, high = values
    return f"{100 * mean:.1f}% [{100 * low:.1f}, {100 * high:.1f}]"


def _difference_text(diff: list[float] | None) -> str:
    return f"{100 * diff[0]:+.1f} [{100 * diff[1]:+.1f}, {100 * diff[2]:+.1f}] pts" if diff else "-"


def _unit_key(seed: int, task: str, condition: str) -> str:
    """A cell's key in a row's ``cells`` of table.json (and its per-cell column)."""
    return f"seed{seed}/{task}" + ("" if condition == "train" else f"/{condition}")


def _differences_text(cfg: ExperimentConfig, entry: dict) -> str:
    """The cells ``| difference to baseline | difference to each compare_to row |`` of one row."""
    return "".join(f" {_difference_text(d)} |" for d in [entry.get("difference_to_baseline"), *(entry.get("differences", {}).get(r) for r in cfg.compare_to)])


def _detectable_text(detectable: float | None, episodes: int) -> str:
    if detectable is None:
        return "Smallest detectable difference: the baseline row is not finished."
    return (f"Smallest detectable difference: {100 * detectable:.1f} points (two-sided two-proportion z-test, alpha 0.05, "
            f"80% power, {episodes} episodes per row, around the baseline's rate; it treats episodes "
            "as independent, so with seed-to-seed variation the true figure is larger).")  # fmt: skip


def _subgoal_lines(cfg: ExperimentConfig, result: dict) -> list[str]:
    """LIBERO's chained subgoals per row (``envs.libero_env``: the goal's predicates reached in order
    by an episode's end, CALVIN's average length in spirit), before the table's notes."""
    rows = {name: r for name, r in result["rows"].items() if "subgoals" in r}
    if not rows:
        return []
    lines = ["", f"| row | chained subgoals per episode, 95% CI | difference to {cfg.baseline}, 95% CI |", "|---|---:|---:|"]
    for name, r in rows.items():
        mean, low, high = r["subgoals"]
        diff = r.get("subgoals_difference_to_baseline")
        lines.append(f"| {name} | {mean:.2f} [{low:.2f}, {high:.2f}] | " + (f"{diff[0]:+.2f} [{diff[1]:+.2f}, {diff[2]:+.2f}]" if diff else "-") + " |")
    return [*lines, ""]


def _own_steps_text(cfg: ExperimentConfig) -> str:
    own = [f"{r.name}: {r.steps}" for r in cfg.rows if r.steps]
    return f" (rows with steps of their own: {'; '.join(own)})" if own else ""


def _markdown(cfg: ExperimentConfig, tasks: list[str], result: dict) -> str:
    compared = "".join(f" difference to {r}, 95% CI |" for r in [cfg.baseline, *cfg.compare_to])
    lines = [
        f"# {cfg.results.name}: few-shot {BENCHMARKS[cfg.benchmark]}",
        "",
        (f"Tasks {', '.join(tasks)}" if tasks == cfg.task_list() else
         f"Trained on {', '.join(cfg.task_list())}, evaluated on {', '.join(tasks)}")
        + f"; {cfg.demos} training demos per task ({cfg.heldout} more held out), "
        f"{cfg.steps} training steps x batch {cfg.batch_size}{_own_steps_text(cfg)}, training seeds {result['finished_seeds']} (finished for "
        f"every row, of {cfg.seeds}), {cfg.eval_episodes} eval "
        f"episodes per task per seed (eval seeds {cfg.eval_seed}+, the same for every row): "
        f"{result['episodes_per_row']} episodes per row.",
        "",
        f"| row | success, 95% CI |{compared} held-out action MSE, 95% CI | training, min per row-seed | evaluation, min per row-seed |",
        "|---|---:|" + "---:|" * (1 + len(cfg.compare_to)) + "---:|---:|---:|",
    ]
    minutes = lambda value: "-" if value is None else f"{value:.1f}"  # noqa: E731
    for name, r in result["rows"].items():
        mse = r["heldout_mse"]
        mse_text = f"{mse[0]:.4f} [{mse[1]:.4f}, {mse[2]:.4f}]" if mse else "-"
        cost = r["minutes_per_row_seed"]
        lines.append(f"| {name} | {_pc(r['success'])} |{_differences_text(cfg, r)} {mse_text} | {minutes(cost['training'])} | "
                     f"{minutes(cost['evaluation'])} |")  # fmt: skip
    lines += [
        "",
        *_subgoal_lines(cfg, result),
        "Success CI: bootstrap over training seeds and, within each (seed, task) cell, its episodes (2000 draws); "
        "the difference resamples both rows together (paired by seed and eval seed). Held-out MSE: the same "
        "bootstrap over seeds and held-out episodes. Minutes: wall clock, median over the seeds, the training of the "
        "row's own checkpoint (not the data and stage 1 its seed shares) and the evaluation of all its tasks; '-' where "
        "the cells did not record them.",
        _detectable_text(result["detectable_difference"], result["episodes_per_row"]),
    ]
    for condition, about in result.get("conditions", {}).items():
        flags = ", ".join(f"--env.{k}={v}" for k, v in EVAL_CONDITIONS[condition].items())
        if not about["seeds"]:
            lines += ["", f"## {condition.replace('_', ' ')} (`{flags}`)", "", "Not finished for every row at any finished training seed yet."]
            continue
        lines += [
            "", f"## {condition.replace('_', ' ')} (`{flags}`)", "",
            f"The same checkpoints and tasks evaluated with `{flags}` at training seeds {about['seeds']}, "
            f"{cfg.episodes(condition)} episodes per task per seed (eval seeds {cfg.eval_seed}+): "
            f"{about['episodes_per_row']} episodes per row; the differences are paired within this condition.", "",
            f"| row | success, 95% CI |{compared}", "|---|---:|" + "---:|" * (1 + len(cfg.compare_to)),
        ]  # fmt: skip
        for name, r in result["rows"].items():
            if entry := r.get("conditions", {}).get(condition):
                lines.append(f"| {name} | {_pc(entry['success'])} |{_differences_text(cfg, entry)}")
        lines += ["", _detectable_text(about["detectable_difference"], about["episodes_per_row"])]
    summarised = next(iter(result["rows"].values()))["cells"] if result["rows"] else {}
    columns = [(s, *u) for s in result["finished_seeds"] for u in cfg.eval_units(s) if _unit_key(s, *u) in summarised]
    lines += [
        "",
        "Per cell (successes / episodes, Wilson 95% CI):",
        "",
        "| row | " + " | ".join(_unit_key(*c) for c in columns) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for name, r in result["rows"].items():
        cells = [r["cells"][_unit_key(*c)] for c in columns]
        lines.append(f"| {name} | " + " | ".join(f"{int(k)}/{n} [{100 * lo:.0f}, {100 * hi:.0f}]" for k, n, lo, hi in cells) + " |")
    machines = {name: r["made_on"] for name, r in result["rows"].items()}
    if machines:
        lines += ["", "Made on (the CPUs of each row's cells; one seed trained on two CPUs gives other weights): "
                  + "; ".join(f"{name}: {', '.join(cpus)}" for name, cpus in machines.items()) + "."]
    lines += ["", "![success](success.png)", ""]
    return "\n".join(lines)


def _plot(rows: dict, path: Path, title: str) -> None:
    """Each row's success with its interval: one bar per evaluation condition (``train`` first)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)
    conditions = ["train", *rows[names[0]].get("conditions", {})]
    width = 0.8 / len(conditions)
    fig, ax = plt.subplots(figsize=(1.3 * len(names) * (1 + 0.5 * (len(conditions) - 1)) + 2, 3.4))
    for k, (condition, colour) in enumerate(zip(conditions, ("tab:blue", "tab:orange", "tab:green"), strict=False)):
        ci = [rows[n]["success"] if condition == "train" else rows[n]["conditions"][condition]["success"] for n in names]
        means = [100 * c[0] for c in ci]
        errors = [[m - 100 * c[1] for c, m in zip(ci, means)], [100 * c[2] - m for c, m in zip(ci, means)]]
        ax.bar([i + (k - (len(conditions) - 1) / 2) * width for i in range(len(names))], means, width=width,
               yerr=errors, capsize=5, color=colour, alpha=0.8, label=condition.replace("_", " "))  # fmt: skip
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
    ax.set_ylabel("success % (95% CI)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    if len(conditions) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """``arvrm-experiment [--config_path=FILE] [--field=value ...]``: run the unfinished cells, write the table."""
    from .pipeline import TrainingMismatchError

    cfg = draccus.parse(ExperimentConfig, args=argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        table = run_experiment(cfg, train_row, evaluate_cell)
    except (ExperimentError, TrainingMismatchError) as err:
        print(f"arvrm-experiment: {err}", file=sys.stderr)
        return 2
    except subprocess.CalledProcessError as err:
        print(f"arvrm-experiment: {err.cmd[0]} exited {err.returncode} (its output is above); the finished cells are "
              "kept, rerun to continue", file=sys.stderr)  # fmt: skip
        return 1
    print((cfg.results / "table.md").read_text() if table["rows"] else "no finished row yet")
    return 0


if __name__ == "__main__":
    sys.exit(main())
