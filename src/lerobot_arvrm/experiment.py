"""``arvrm-experiment``: the ablation rows x training seeds x Meta-World tasks, resumable per cell.

One command runs a table: every row (a set of stage-2 flags, or LeRobot's ACT) is trained once per
training seed on the same demonstrations and step budget, and evaluated per task on the same eval
seeds. A cell is (row, seed, task); each finished cell is one small JSON file under
``--results`` (``<row>/seed<s>/<task>.json``: the episodes' successes and the held-out action
MSE), written atomically, so a killed run continues with the first unfinished cell, and a later
session (or another machine) continues from cells committed under ``benchmarks/results/``.
Checkpoints live under ``--out`` (not committed): a missing one is trained again (same seed).

    arvrm-experiment --config_path=configs/experiment/ladder.json --results=benchmarks/results/ladder

Data: ``arvrm-collect-metaworld`` collects ``demos + heldout`` expert episodes per task; the first
``demos`` episodes of each task (collection order) are the training split
(``--dataset.episodes``), the last ``heldout`` are never trained on and give the offline metric:
the action MSE (normalised action space) of the trained policy on every frame of the held-out
episodes. The human data and stage-1 checkpoint are the demo's (``lerobot_arvrm.demo``).

Outputs (beside the cells): ``table.md`` / ``table.json`` (per row: mean success with a 95%
bootstrap interval, per cell Wilson intervals, the paired difference to ``baseline`` with its
interval, the smallest detectable difference, the held-out MSE with its interval) and
``success.png`` (bar plot with the intervals). ``lerobot_arvrm.stats`` states the methods.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus

from . import stats
from .resumable import atomic_write_json

__all__ = ["ExperimentConfig", "Row", "cell_path", "ladder_rows", "main", "run_cells", "split_episodes", "summarize"]


@dataclass
class Row:
    name: str
    """Row label (also its directory name, with spaces as underscores)."""
    flags: list[str] = field(default_factory=list)
    """Stage-2 flags for lerobot-train; ``{stage1}`` is replaced by the stage-1 checkpoint."""
    policy: str = "arvrm"
    """``arvrm`` (the small CPU config) or a LeRobot policy type trained with its defaults (``act``)."""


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
    tasks: str = "button-press-topdown-v3,drawer-open-v3,drawer-close-v3,door-open-v3"
    """Meta-World tasks (comma list); every row trains one policy on all of them."""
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
    baseline: str = "no pretraining"
    """The row every other row is compared with (paired difference)."""
    out: Path = Path("outputs/experiment")
    """Data and checkpoints (not committed)."""
    results: Path = Path("benchmarks/results/experiment")
    """Cell files, table and plot (commit these)."""


def _slug(text: str) -> str:
    return text.replace(" ", "_").replace("/", "_").replace("+", "plus").replace("(", "").replace(")", "")


def cell_path(results: Path, row: str, seed: int, task: str) -> Path:
    return Path(results) / "cells" / _slug(row) / f"seed{seed}" / f"{task}.json"


CellFn = Callable[[ExperimentConfig, Row, int, str], dict]

# The settings a cell's result depends on (besides its row, seed and task): a cell file made with
# other values is refused, so a continued run never mixes cells of two budgets.
_CELL_SETTINGS = ("eval_episodes", "eval_seed", "demos", "heldout", "steps", "batch_size", "pretrain_steps",
                  "human_variants", "resolution")  # fmt: skip


def _settings(cfg: ExperimentConfig, row: Row) -> dict:
    return {"row_flags": row.flags, "policy": row.policy, **{k: getattr(cfg, k) for k in _CELL_SETTINGS}}


def run_cells(cfg: ExperimentConfig, cell_fn: CellFn) -> list[Path]:
    """Every (row, seed, task) cell without a result file, in order; returns all cell files.

    Seed by seed, every row of a seed before the next seed: a run stopped part-way (a session
    ends) leaves whole seeds of the full table, which ``summarize`` compares row against row.
    ``cell_fn`` returns ``{"successes": [bool, ...], "heldout_mse": [float, ...]}``; the file is
    written atomically once it returns, so a cell is either complete on disk or run again.
    """
    tasks = [t.strip() for t in cfg.tasks.split(",") if t.strip()]
    paths = []
    for seed in cfg.seeds:
        for row in cfg.rows:
            for task in tasks:
                path = cell_path(cfg.results, row.name, seed, task)
                paths.append(path)
                if path.is_file():
                    made_with = json.loads(path.read_text()).get("settings")
                    if made_with != _settings(cfg, row):
                        raise SystemExit(
                            f"{path} was made with {made_with}, this run has {_settings(cfg, row)}; use another "
                            "--results directory or delete the cell files to rerun them."
                        )
                    continue
                result = cell_fn(cfg, row, seed, task)
                if len(result["successes"]) != cfg.eval_episodes:
                    raise RuntimeError(f"cell {row.name}/seed{seed}/{task}: {len(result['successes'])} episodes, expected {cfg.eval_episodes}")
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_json(path, {"row": row.name, "seed": seed, "task": task, "settings": _settings(cfg, row), **result})
                print(f"cell done: {path}", flush=True)
    return paths


def split_episodes(by_task: dict[str, list[int]], demos: int, heldout: int) -> tuple[list[int], list[int]]:
    """(training episodes, held-out episodes): per task, its first ``demos`` episodes and the
    ``heldout`` after them, in episode-index order. A task with fewer is an error."""
    train, held = [], []
    for task, episodes in by_task.items():
        episodes = sorted(episodes)
        if len(episodes) < demos + heldout:
            raise ValueError(f"task {task!r} has {len(episodes)} episodes; demos + heldout = {demos + heldout} are needed")
        train += episodes[:demos]
        held += episodes[demos : demos + heldout]
    return sorted(train), sorted(held)


# --------------------------------------------------------------------------------- the real cell
def _robot_data(cfg: ExperimentConfig) -> tuple[Path, dict[str, list[int]]]:
    """The demonstrations (collected once; the collector resumes or reports them) and their episodes by task."""
    from .demo import collect_robot_dataset
    from .envs.fewshot import episodes_by_task

    if cfg.out not in _ROBOT:
        robot = collect_robot_dataset(cfg.out.resolve(), cfg.tasks, cfg.demos + cfg.heldout, cfg.resolution)
        _ROBOT[cfg.out] = robot, episodes_by_task(robot)
    return _ROBOT[cfg.out]


_ROBOT: dict[Path, tuple[Path, dict[str, list[int]]]] = {}


def _needs_human_data(row: Row) -> bool:
    return any("{stage1}" in f or f.startswith("--policy.human_branch=") and not f.endswith("=none") for f in row.flags)


def _checkpoint(cfg: ExperimentConfig, row: Row, seed: int) -> Path:
    """The row's policy trained with ``seed`` on the training split (trained here unless already done)."""
    from .demo import ROBOT_REPO_ID, finetune, make_human_dataset, pretrain
    from .pipeline import SMALL_CPU_CONFIG, train

    out = cfg.out.resolve()
    robot, by_task = _robot_data(cfg)
    train_eps, _ = split_episodes(by_task, cfg.demos, cfg.heldout)
    common = [f"--seed={seed}", f"--dataset.episodes=[{','.join(map(str, train_eps))}]", f"--batch_size={cfg.batch_size}"]
    data = [f"--dataset.repo_id={ROBOT_REPO_ID}", f"--dataset.root={robot}"]
    name = f"{_slug(row.name)}_seed{seed}"
    if row.policy != "arvrm":
        return train(
            out / name, cfg.steps,
            [f"--policy.type={row.policy}", "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
             "--policy.device=cpu", "--wandb.enable=false", "--num_workers=2", *data, *common, *row.flags],
            config=None,
        )  # fmt: skip
    if not _needs_human_data(row):
        return train(out / name, cfg.steps, ["--policy.stage=finetune", *data, *common, *row.flags])
    human = make_human_dataset(out, cfg.human_variants, workers=2)
    stage1 = pretrain(out, human, cfg.pretrain_steps, cfg.batch_size, SMALL_CPU_CONFIG)
    flags = [f.replace("{stage1}", str(stage1)) for f in row.flags]
    return finetune(out, name, robot, human, cfg.steps, cfg.batch_size, SMALL_CPU_CONFIG, [*flags, *common])


def heldout_action_mse(checkpoint: Path, root: Path, repo_id: str, episodes: list[int]) -> dict[int, float]:
    """{episode: mean action MSE over its frames}, normalised actions, for the held-out ``episodes``."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy = get_policy_class(policy_cfg.type).from_pretrained(checkpoint).eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return action_mse_by_episode(policy, pre, LeRobotDataset(repo_id, root=root, episodes=episodes))


def action_mse_by_episode(policy, preprocessor, dataset, batch_size: int = 32) -> dict[int, float]:
    """Mean squared error of the policy's action for each frame of ``dataset`` (one frame per
    item, in episode order), per episode.

    ARVRM replays each episode through ``select_action`` from ``reset()``: each frame is decoded
    and encoded once, and its action comes from the history window a rollout would have. With
    ``inference_head="state"`` (the runner's rows) that equals ``predict_window``'s last step on
    the training window ending at the frame (loading that window per frame would decode every
    frame ``history_length`` times); with "ar"/"mean" it is the action those heads act with. Other LeRobot
    policies act from the frame alone: their chunk's first action (``predict_action_chunk``).
    """
    import torch

    replay = hasattr(policy, "predict_window")
    sums: dict[int, list[float]] = {}
    loader = torch.utils.data.DataLoader(dataset, batch_size=1 if replay else batch_size, shuffle=False)
    episode = None
    with torch.no_grad():
        for raw in loader:
            batch = preprocessor(raw)
            if replay:
                if int(raw["episode_index"][0]) != episode:
                    episode = int(raw["episode_index"][0])
                    policy.reset()
                pred = policy.select_action(batch)
            else:
                pred = policy.predict_action_chunk(batch)[:, 0]
            errors = ((pred - batch["action"]) ** 2).mean(-1)
            for ep, err in zip(raw["episode_index"].tolist(), errors.tolist(), strict=True):
                sums.setdefault(int(ep), []).append(err)
    return {ep: sum(v) / len(v) for ep, v in sums.items()}


def real_cell(cfg: ExperimentConfig, row: Row, seed: int, task: str) -> dict:
    """Train (or reuse) the row's policy for ``seed``, evaluate it on ``task``, held-out MSE on ``task``."""
    from .demo import ROBOT_REPO_ID
    from .envs.paraphrases import training_instruction
    from .pipeline import evaluate

    checkpoint = _checkpoint(cfg, row, seed)
    robot, by_task = _robot_data(cfg)
    _, held = split_episodes(by_task, cfg.demos, cfg.heldout)
    task_held = [e for e in held if e in set(by_task[training_instruction(task)])]
    mse = heldout_action_mse(checkpoint, robot, ROBOT_REPO_ID, task_held)
    eval_dir = cfg.out.resolve() / "eval" / f"{_slug(row.name)}_seed{seed}_{task}"
    info = evaluate(checkpoint, eval_dir, task, cfg.eval_episodes, seed=cfg.eval_seed, batch_size=cfg.eval_batch_size)
    return {
        "successes": [bool(x) for entry in info["per_task"] for x in entry["metrics"]["successes"]],
        "heldout_episodes": task_held,
        "heldout_mse": [mse[e] for e in task_held],
    }


# --------------------------------------------------------------------------------- the table
def finished_seeds(cfg: ExperimentConfig, tasks: list[str]) -> list[int]:
    """The seeds whose cells are finished for every row and task (the table compares rows on these)."""
    return [s for s in cfg.seeds if all(cell_path(cfg.results, r.name, s, t).is_file() for r in cfg.rows for t in tasks)]


def _load_cells(cfg: ExperimentConfig, tasks: list[str], seeds: list[int], key: str) -> dict[str, list[list[list[float]]]]:
    """row -> [seed][task] -> per-episode values over ``seeds``."""
    return {
        row.name: [[[float(v) for v in json.loads(cell_path(cfg.results, row.name, s, t).read_text())[key]] for t in tasks] for s in seeds]
        for row in cfg.rows
    }  # fmt: skip


def summarize(cfg: ExperimentConfig) -> dict:
    """table.md, table.json and success.png under ``cfg.results`` from the seeds finished for
    every row (``finished_seeds``; a run stopped part-way is summarised on those)."""
    tasks = [t.strip() for t in cfg.tasks.split(",") if t.strip()]
    seeds = finished_seeds(cfg, tasks)
    success = _load_cells(cfg, tasks, seeds, "successes") if seeds else {}
    mse = _load_cells(cfg, tasks, seeds, "heldout_mse") if seeds else {}
    n_row = len(seeds) * len(tasks) * cfg.eval_episodes
    base = success.get(cfg.baseline)
    rows = {}
    for name, cells in success.items():
        mean, low, high = stats.bootstrap_mean(cells)
        entry = {
            "success": [mean, low, high],
            "cells": {f"seed{s}/{t}": [sum(c), len(c), *stats.wilson(int(sum(c)), len(c))]
                      for s, per_seed in zip(seeds, cells) for t, c in zip(tasks, per_seed)},  # fmt: skip
            "heldout_mse": list(stats.bootstrap_mean(mse[name])) if name in mse and all(c for s in mse[name] for c in s) else None,
        }
        if base is not None and name != cfg.baseline:
            entry["difference_to_baseline"] = list(stats.bootstrap_paired_difference(cells, base))
        rows[name] = entry
    detectable = stats.detectable_difference(rows[cfg.baseline]["success"][0], n_row) if cfg.baseline in rows else None
    result = {"config": json.loads(json.dumps(asdict(cfg), default=str)), "finished_seeds": seeds, "episodes_per_row": n_row,
              "detectable_difference": detectable, "rows": rows}  # fmt: skip
    cfg.results.mkdir(parents=True, exist_ok=True)
    (cfg.results / "table.json").write_text(json.dumps(result, indent=1) + "\n")
    (cfg.results / "table.md").write_text(_markdown(cfg, tasks, result))
    if rows:
        _plot(rows, cfg.results / "success.png", f"{n_row} eval episodes per row, training seeds {seeds} of {cfg.seeds}")
    return result


def _pc(values) -> str:
    mean, low, high = values
    return f"{100 * mean:.1f}% [{100 * low:.1f}, {100 * high:.1f}]"


def _markdown(cfg: ExperimentConfig, tasks: list[str], result: dict) -> str:
    lines = [
        "# Ablation ladder, few-shot Meta-World",
        "",
        f"Tasks {', '.join(tasks)}; {cfg.demos} training demos per task ({cfg.heldout} more held out), "
        f"{cfg.steps} training steps x batch {cfg.batch_size}, training seeds {result['finished_seeds']} (finished for "
        f"every row, of {cfg.seeds}), {cfg.eval_episodes} eval "
        f"episodes per task per seed (eval seeds {cfg.eval_seed}+, the same for every row): "
        f"{result['episodes_per_row']} episodes per row.",
        "",
        "| row | success, 95% CI | difference to " + cfg.baseline + ", 95% CI | held-out action MSE, 95% CI |",
        "|---|---:|---:|---:|",
    ]
    for name, r in result["rows"].items():
        diff = r.get("difference_to_baseline")
        diff_text = (f"{100 * diff[0]:+.1f} [{100 * diff[1]:+.1f}, {100 * diff[2]:+.1f}] pts" if diff else "-")
        mse = r["heldout_mse"]
        mse_text = f"{mse[0]:.4f} [{mse[1]:.4f}, {mse[2]:.4f}]" if mse else "-"
        lines.append(f"| {name} | {_pc(r['success'])} | {diff_text} | {mse_text} |")
    detectable = result["detectable_difference"]
    lines += [
        "",
        "Success CI: bootstrap over training seeds and, within each (seed, task) cell, its episodes (2000 draws); "
        "the difference resamples both rows together (paired by seed and eval seed). Held-out MSE: the same "
        "bootstrap over seeds and held-out episodes.",
        (f"Smallest detectable difference: {100 * detectable:.1f} points (two-sided two-proportion z-test, alpha 0.05, "
         f"80% power, {result['episodes_per_row']} episodes per row, around the baseline's rate; it treats episodes "
         "as independent, so with seed-to-seed variation the true figure is larger)." if detectable is not None
         else "Smallest detectable difference: the baseline row is not finished."),
        "",
        "Per cell (successes / episodes, Wilson 95% CI):",
        "",
        "| row | " + " | ".join(f"seed{s}/{t}" for s in result["finished_seeds"] for t in tasks) + " |",
        "|---|" + "---:|" * (len(result["finished_seeds"]) * len(tasks)),
    ]
    for name, r in result["rows"].items():
        cells = [r["cells"][f"seed{s}/{t}"] for s in result["finished_seeds"] for t in tasks]
        lines.append(f"| {name} | " + " | ".join(f"{int(k)}/{n} [{100 * lo:.0f}, {100 * hi:.0f}]" for k, n, lo, hi in cells) + " |")
    lines += ["", "![success](success.png)", ""]
    return "\n".join(lines)


def _plot(rows: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)
    means = [100 * rows[n]["success"][0] for n in names]
    errors = [[m - 100 * rows[n]["success"][1] for n, m in zip(names, means)], [100 * rows[n]["success"][2] - m for n, m in zip(names, means)]]
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 3.4))
    ax.bar(range(len(names)), means, yerr=errors, capsize=5, color="tab:blue", alpha=0.8)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
    ax.set_ylabel("success % (95% CI)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """``arvrm-experiment [--config_path=FILE] [--field=value ...]``: run the unfinished cells, write the table."""
    cfg = draccus.parse(ExperimentConfig, args=argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    names = [r.name for r in cfg.rows]
    if len(set(names)) != len(names) or cfg.baseline not in names:
        raise SystemExit(f"rows {names}: names must be distinct and include baseline={cfg.baseline!r} (--baseline)")
    run_cells(cfg, real_cell)
    print((cfg.results / "table.md").read_text() if summarize(cfg)["rows"] else "no finished row yet")


if __name__ == "__main__":
    main()
