"""The main job (``make demo`` / ``arvrm-demo``): the whole AR-VRM method on embedded, offline data.

1. ``arvrm-make-human-corpus`` renders egocentric human-hand videos in MuJoCo, in Ego4D's layout.
2. ``arvrm-convert-human`` turns them into a human LeRobotDataset (MediaPipe hand keypoints, 3 fps).
3. ``arvrm-collect-metaworld`` records Meta-World scripted-expert demonstrations.
4. ``lerobot-train --policy.stage=pretrain``: stage 1, next-keypoint pretraining on the human data.
5. ``lerobot-train --policy.stage=finetune``: stage 2 from the stage-1 weights, retrieving the top-J
   human windows of every robot sample and training L_state + beta * L_AR.
6. ``lerobot-eval`` runs the stage-2 checkpoint in the same Meta-World tasks (no human data needed).
7. A report: ``<out>/report/REPORT.md`` with the success table, the loss curves, the learned
   analogical map and a robot sample's retrieved human clips (``arvrm-pictures``).

Every step is a console command, printed before it runs, so the demo doubles as a recipe; all of
it is offline (the encoders come from PyPI wheels). Rerunning after an interruption picks up where
it stopped: data commands resume from their journals, training from its last checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

from .pipeline import SMALL_CPU_CONFIG, bin_path, evaluate, parse_train_log, plot_losses, run, success_table, train

HUMAN_REPO_ID = "local/arvrm_demo_human"
ROBOT_REPO_ID = "local/arvrm_demo"
# The language shortlist of retrieval, as a share of the human windows. The paper's ~1k of Ego4D's
# 800k clips is 0.1%; the config default of 1000 windows would hold all of this small corpus and
# leave the choice to the visual sum alone. A tenth keeps the few best-matching instructions.
SHORTLIST_SHARE = 0.1


def human_corpus_root(out: Path) -> Path:
    """Where ``make_human_dataset`` generates the corpus (its ground truth serves oracle retrieval)."""
    return out / "human_corpus"


def make_human_dataset(out: Path, variants: int, workers: int, tasks: str = "metaworld") -> Path:
    """Steps 1-2: the generated corpus (of ``tasks``, ``arvrm-make-human-corpus --tasks``) and its
    converted LeRobotDataset; returns the dataset root."""
    corpus, human = human_corpus_root(out), out / "human"
    run([bin_path("arvrm-make-human-corpus"), "--root", str(corpus), "--variants-per-task", str(variants),
         "--workers", str(workers), "--tasks", tasks])  # fmt: skip
    run([bin_path("arvrm-convert-human"), "--ego4d-root", str(corpus), "--output", str(human), "--repo-id",
         HUMAN_REPO_ID, "--workers", str(workers)])  # fmt: skip
    return human


def collect_robot_dataset(out: Path, tasks: str, episodes: int, resolution: int) -> Path:
    robot = out / "robot"
    run([bin_path("arvrm-collect-metaworld"), "--tasks", tasks, "--episodes-per-task", str(episodes),
         "--resolution", str(resolution), "--root", str(robot), "--repo-id", ROBOT_REPO_ID])  # fmt: skip
    return robot


def collect_libero_dataset(out: Path, suites: list[str], task_ids: list[int], episodes: int, resolution: int) -> Path:
    """The scripted expert's LIBERO demonstrations of ``task_ids`` of every one of ``suites``, one dataset."""
    robot = out / "robot"
    run([bin_path("arvrm-collect-libero"), f"--suite={','.join(suites)}", f"--task_ids=[{','.join(map(str, task_ids))}]",
         f"--episodes_per_task={episodes}", f"--resolution={resolution}", f"--root={robot}", f"--repo_id={ROBOT_REPO_ID}"])  # fmt: skip
    return robot


def pretrain(
    out: Path, human: Path, steps: int, batch_size: int, config: Path, target: str = "keypoints", flags: Sequence[str] = (),
    **options,
) -> Path:
    """Step 4; returns the stage-1 checkpoint (``target``: ARVRMConfig.pretrain_target, "frames"
    for GR-1-style video pretraining, in ``stage1_frames``). ``flags``: more lerobot-train flags
    (``--policy.device=cuda``). ``options``: ``pipeline.train``'s."""
    return train(
        out / ("stage1" if target == "keypoints" else f"stage1_{target}"), steps,
        ["--policy.stage=pretrain", *([f"--policy.pretrain_target={target}"] if target != "keypoints" else []),
         f"--dataset.repo_id={HUMAN_REPO_ID}", f"--dataset.root={human}", f"--batch_size={batch_size}", *flags],
        config, **options,
    )  # fmt: skip


def retrieval_shortlist(human: Path) -> int:
    """Stage 2's ``retrieval_shortlist`` for the human dataset at ``human``: SHORTLIST_SHARE of its frames."""
    frames = json.loads((human / "meta" / "info.json").read_text())["total_frames"]
    return max(1, round(SHORTLIST_SHARE * frames))


def finetune(
    out: Path, name: str, robot: Path, human: Path, steps: int, batch_size: int, config: Path, flags: list[str], **options
) -> Path:
    """Step 5 (and the ablations' variants of it); returns the checkpoint. ``options``: ``pipeline.train``'s."""
    return train(
        out / name, steps,
        ["--policy.stage=finetune", f"--dataset.repo_id={ROBOT_REPO_ID}", f"--dataset.root={robot}",
         f"--policy.human_root={human}", f"--policy.human_repo_id={HUMAN_REPO_ID}", f"--batch_size={batch_size}",
         f"--policy.retrieval_shortlist={retrieval_shortlist(human)}", *flags],
        config, **options,
    )  # fmt: skip


def write_report(out: Path, results: dict[str, dict], checkpoint: Path, robot: Path, timings: dict[str, float]) -> Path:
    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    curves = {"stage 1 (human keypoints)": parse_train_log(out / "stage1.log"), "stage 2 (AR)": parse_train_log(out / "stage2.log")}
    plot_losses(curves, report / "loss_curves.png", ("l_kpt", "l_state", "l_ar", "loss"))
    run([bin_path("arvrm-pictures"), "--checkpoint", str(checkpoint), "--output", str(report),
         "--robot-repo-id", ROBOT_REPO_ID, "--robot-root", str(robot)])  # fmt: skip
    alpha = next((r["alpha"] for r in reversed(curves["stage 2 (AR)"]) if "alpha" in r), None)
    lines = [
        "# AR-VRM demo report",
        "",
        "Success of the stage-2 checkpoint in `lerobot-eval` (`arvrm_metaworld`, eval seeds from 1000):",
        "",
        success_table(results),
        "",
        "![loss curves](loss_curves.png)",
        "",
        f"Learned analogical map (alpha at the end of training: {alpha}):" if alpha is not None else "Learned analogical map:",
        "",
        "![analogical map](analogical_map.png)",
        "",
        "Human windows retrieved for the first full window of each robot task:",
        "",
        *(f"![retrieval]({path.name})\n" for path in sorted(report.glob("retrieval_*.png"), key=_sample_of)),
        "Wall time per step (minutes): " + ", ".join(f"{k} {v / 60:.1f}" for k, v in timings.items()),
        "",
    ]
    path = report / "REPORT.md"
    path.write_text("\n".join(lines))
    (report / "eval_info.json").write_text(json.dumps(results, indent=2))
    return path


def _sample_of(picture: Path) -> int:
    """The robot sample of an ``arvrm-pictures`` retrieval figure, ``retrieval_<sample>.png``."""
    return int(picture.stem.removeprefix("retrieval_"))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="reach-v3,button-press-topdown-v3,drawer-open-v3", help="Meta-World tasks")
    parser.add_argument("--episodes", type=int, default=5, help="expert demonstrations per task (few-shot)")
    parser.add_argument("--resolution", type=int, default=128, help="camera resolution of data and eval")
    parser.add_argument("--variants", type=int, default=3, help="human-corpus videos per task")
    parser.add_argument("--pretrain-steps", type=int, default=300)
    parser.add_argument("--steps", type=int, default=400, help="stage-2 training steps")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=3, help="per task")
    parser.add_argument("--workers", type=int, default=2, help="processes for the human-data commands")
    parser.add_argument("--config", type=Path, default=SMALL_CPU_CONFIG, help="lerobot-train --config_path JSON")
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="where data, checkpoints and report go")
    args = parser.parse_args(argv)
    if not args.config.is_file():
        parser.error(f"--config {args.config} not found; pass a lerobot-train config file (`arvrm-config --list` shows the shipped ones)")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = args.out.resolve()
    timings: dict[str, float] = {}

    def timed(name, fn, *a, **kw):
        start = time.time()
        result = fn(*a, **kw)
        timings[name] = time.time() - start
        return result

    human = timed("human data", make_human_dataset, out, args.variants, args.workers)
    robot = timed("robot data", collect_robot_dataset, out, args.tasks, args.episodes, args.resolution)
    stage1 = timed("stage 1", pretrain, out, human, args.pretrain_steps, args.batch_size, args.config)
    stage2 = timed(
        "stage 2", finetune, out, "stage2", robot, human, args.steps, args.batch_size, args.config,
        [f"--policy.stage1_checkpoint={stage1}", "--policy.human_branch=ar"],
    )  # fmt: skip
    results = {"AR-VRM (stage 1 + retrieval + AR)": timed(
        "eval", evaluate, stage2, out / "eval", args.tasks, args.eval_episodes, seed=1000, reuse=True
    )}  # fmt: skip
    report = write_report(out, results, stage2, robot, timings)
    overall = results["AR-VRM (stage 1 + retrieval + AR)"]["overall"]
    print(
        f"\nAR-VRM demo finished in {sum(timings.values()) / 60:.1f} min\n"
        f"  checkpoint: {stage2}\n"
        f"  success:    {overall['pc_success']:.1f}% over {overall['n_episodes']} episodes\n"
        f"  report:     {report}"
    )


if __name__ == "__main__":
    main()
