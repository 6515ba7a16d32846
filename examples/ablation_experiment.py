"""The paper's ablation in its data-efficient spirit, at a size a 2-core CPU allows.

Few Meta-World demonstrations per task, the same human corpus, one stage-1 checkpoint, and four
stage-2 runs with the same data, step budget, training seed and eval seeds:

=========================== =====================================================================
row                         stage-2 flags (on top of configs/policy/arvrm_small_cpu.json)
=========================== =====================================================================
no pretraining              --policy.human_branch=none
pretraining only            --policy.stage1_checkpoint=S1 --policy.human_branch=none
+ retrieval (replay, no AR) --policy.stage1_checkpoint=S1 --policy.human_branch=replay
                            --policy.freeze_keypoint_modules=false
full AR-VRM                 --policy.stage1_checkpoint=S1 --policy.human_branch=ar
=========================== =====================================================================

The paper's second table (keypoint / VLM parameters frozen or trainable) is the full row with
``--policy.freeze_keypoint_modules={true,false}`` x ``--policy.freeze_backbone={true,false}``.

    .venv/bin/python examples/ablation_experiment.py --out outputs/ablation

(one training seed, no intervals: ``arvrm-experiment`` runs the same rows over seeds and tasks with
confidence intervals, ``docs/evaluation.md``.)

writes ``<out>/results.md`` (success table, per task, with the number of eval episodes),
``results.json`` and ``loss_curves.png``. Data and the stage-1 checkpoint come from the demo's
steps (``lerobot_arvrm.demo``) with the demo's defaults, under ``<out>``; every step resumes if
interrupted. The full row trains exactly what the demo's stage 2 trains.
"""

import argparse
import json
import os
import time
from pathlib import Path

from lerobot_arvrm.demo import collect_robot_dataset, finetune, make_human_dataset, pretrain
from lerobot_arvrm.experiment import ladder_rows
from lerobot_arvrm.pipeline import SMALL_CPU_CONFIG, evaluate, parse_train_log, plot_losses, success_table


def variants(stage1: Path) -> dict[str, list[str]]:
    # The rows of arvrm-experiment's ladder (which adds seeds, intervals and LeRobot's ACT).
    return {
        row.name: [flag.replace("{stage1}", str(stage1)) for flag in row.flags]
        for row in ladder_rows()
        if row.policy == "arvrm"
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="reach-v3,button-press-topdown-v3,drawer-open-v3")
    parser.add_argument("--episodes", type=int, default=5, help="demonstrations per task (few-shot)")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--variants-per-task", type=int, default=3, help="human-corpus videos per task")
    parser.add_argument("--pretrain-steps", type=int, default=300)
    parser.add_argument("--steps", type=int, default=400, help="stage-2 steps of every row")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=3, help="per task, same seeds for every row")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--config", type=Path, default=SMALL_CPU_CONFIG)
    parser.add_argument("--out", type=Path, default=Path("outputs/ablation"))
    parser.add_argument("--only", nargs="*", help="run only these rows (names as in the table)")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = args.out.resolve()

    started = time.time()
    human = make_human_dataset(out, args.variants_per_task, args.workers)
    robot = collect_robot_dataset(out, args.tasks, args.episodes, args.resolution)
    stage1 = pretrain(out, human, args.pretrain_steps, args.batch_size, args.config)
    results, curves, minutes = {}, {}, {}
    for index, (name, flags) in enumerate(variants(stage1).items()):
        if args.only and name not in args.only:
            continue
        run_name = f"row{index}"
        row_start = time.time()
        checkpoint = finetune(out, run_name, robot, human, args.steps, args.batch_size, args.config, flags)
        results[name] = evaluate(
            checkpoint, out / f"eval_{run_name}", args.tasks, args.eval_episodes, reuse=True
        )
        curves[name] = parse_train_log(out / f"{run_name}.log")
        minutes[name] = (time.time() - row_start) / 60

    plot_losses(curves, out / "loss_curves.png", ("l_state", "l_ar", "l_kpt"))
    table = success_table(results)
    (out / "results.json").write_text(json.dumps({"results": results, "minutes": minutes, "args": vars(args)}, indent=2, default=str))
    lines = [
        "# AR-VRM ablation, few-shot Meta-World",
        "",
        f"{args.episodes} demonstrations per task ({args.tasks}), {args.steps} stage-2 steps of batch "
        f"{args.batch_size} per row, stage 1: {args.pretrain_steps} steps on the generated human corpus. "
        f"Eval: {args.eval_episodes} episodes per task, seeds 1000+.",
        "",
        table,
        "",
        "Train + eval minutes per row: " + ", ".join(f"{k} {v:.1f}" for k, v in minutes.items()),
        f"Total: {(time.time() - started) / 60:.1f} min",
        "",
        "![stage-2 losses](loss_curves.png)",
        "",
    ]
    (out / "results.md").write_text("\n".join(lines))
    print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
