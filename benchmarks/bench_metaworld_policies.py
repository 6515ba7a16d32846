"""ARVRM vs a LeRobot baseline on Meta-World: same data, same step budget, same eval seeds.

1. ``arvrm-collect-metaworld`` collects ``--demos`` expert episodes per task (resumable).
2. ``lerobot-train`` trains arvrm (``configs/policy/arvrm_small_cpu.json``) and the baseline
   (ACT or Diffusion, LeRobot's defaults; ImageNet backbone weights off, as they would need a hub
   download) for ``--steps`` steps at the same batch size.
3. ``lerobot-eval`` evaluates both on ``--eval-episodes`` episodes per task with the same seed.
4. Writes ``results.md``, ``results.json`` and ``success.png`` (per-task bar plot) to ``--out``.

    python benchmarks/bench_metaworld_policies.py --tasks reach-v3,button-press-topdown-v3 \
        --demos 10 --steps 600 --eval-episodes 3 --baseline act --out outputs/bench_policies

A rerun with the same arguments reuses finished steps (data, trained checkpoints, eval reports).
"""

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def run(cmd: list[str]) -> float:
    """Run a command (printed first); return its wall time in seconds."""
    print("\n$ " + shlex.join(cmd), flush=True)
    start = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - start


def policy_args(name: str) -> list[str]:
    if name == "arvrm":
        return [f"--config_path={ROOT / 'configs/policy/arvrm_small_cpu.json'}"]
    if name in ("act", "diffusion"):
        return [f"--policy.type={name}", "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false"]
    raise ValueError(name)


def train(name: str, data: Path, out: Path, args) -> float:
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    if (out / "checkpoints" / f"{args.steps:06d}").is_dir():
        print(f"{name}: reusing {checkpoint}")
        return json.loads((out / "wall_time.json").read_text())["train_s"]
    if out.exists():
        raise SystemExit(f"{out} holds an unfinished run; delete it to retrain {name}")
    seconds = run([
        str(BIN / "lerobot-train"), *policy_args(name), "--dataset.repo_id=local/bench_metaworld",
        f"--dataset.root={data}", f"--output_dir={out}", f"--steps={args.steps}", f"--batch_size={args.batch_size}",
        f"--save_freq={args.steps}", "--log_freq=50", "--num_workers=2", "--policy.device=cpu",
        "--wandb.enable=false", f"--seed={args.seed}",
    ])
    (out / "wall_time.json").write_text(json.dumps({"train_s": seconds}))
    return seconds


def evaluate(name: str, checkpoint: Path, out: Path, args) -> tuple[dict, float]:
    report = out / "eval_info.json"
    if not report.exists():
        seconds = run([
            str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=arvrm_metaworld",
            f"--env.task={args.tasks}", f"--env.observation_height={args.resolution}",
            f"--env.observation_width={args.resolution}", f"--eval.n_episodes={args.eval_episodes}",
            "--eval.batch_size=1", "--policy.device=cpu", f"--seed={args.eval_seed}", f"--output_dir={out}",
        ])
        (out / "wall_time.json").write_text(json.dumps({"eval_s": seconds}))
    return json.loads(report.read_text()), json.loads((out / "wall_time.json").read_text())["eval_s"]


def per_task_success(info: dict) -> dict[str, float]:
    return {
        entry["task_group"]: 100.0 * sum(entry["metrics"]["successes"]) / len(entry["metrics"]["successes"])
        for entry in info["per_task"]
    }


def write_report(rows: dict, args, out: Path) -> None:
    names = list(rows)
    tasks = list(rows[names[0]]["per_task"])
    lines = [
        f"Meta-World, {args.demos} expert demos per task, {args.steps} steps x batch {args.batch_size}, "
        f"{args.eval_episodes} eval episodes per task (seed {args.eval_seed}), {args.resolution}px, CPU.\n",
        "| task | " + " | ".join(f"{n} success %" for n in names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for task in tasks:
        lines.append(f"| {task} | " + " | ".join(f"{rows[n]['per_task'][task]:.0f}" for n in names) + " |")
    lines.append("| **mean** | " + " | ".join(f"**{rows[n]['mean']:.1f}**" for n in names) + " |")
    lines.append("| eval episodes | " + " | ".join(str(rows[n]["episodes"]) for n in names) + " |")
    lines.append("| train wall time (min) | " + " | ".join(f"{rows[n]['train_s'] / 60:.1f}" for n in names) + " |")
    lines.append("| eval wall time (min) | " + " | ".join(f"{rows[n]['eval_s'] / 60:.1f}" for n in names) + " |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps({"args": vars(args) | {"out": str(args.out)}, "policies": rows}, indent=2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(4, 1.6 * (len(tasks) + 1)), 3.2))
    width = 0.8 / len(names)
    labels = [*tasks, "mean"]
    for i, name in enumerate(names):
        values = [rows[name]["per_task"][t] for t in tasks] + [rows[name]["mean"]]
        ax.bar([x + i * width for x in range(len(labels))], values, width, label=name)
    ax.set_xticks([x + width * (len(names) - 1) / 2 for x in range(len(labels))], labels, rotation=20, ha="right")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title(f"{args.demos} demos/task, {args.steps} steps, {args.eval_episodes} episodes/task")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=120)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="reach-v3,button-press-topdown-v3")
    parser.add_argument("--demos", type=int, default=10, help="expert episodes per task")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=3, help="per task")
    parser.add_argument("--baseline", default="act", choices=["act", "diffusion"])
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0, help="training seed (and collection base seed)")
    parser.add_argument("--eval-seed", type=int, default=1000, help="lerobot-eval seed, the same for both")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_policies"))
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = args.out.resolve()
    data = out / "data"

    run([
        str(BIN / "arvrm-collect-metaworld"), "--tasks", args.tasks, "--episodes-per-task", str(args.demos),
        "--resolution", str(args.resolution), "--seed", str(args.seed), "--root", str(data),
        "--repo-id", "local/bench_metaworld",
    ])
    rows = {}
    for name in ("arvrm", args.baseline):
        train_s = train(name, data, out / f"train_{name}", args)
        checkpoint = out / f"train_{name}" / "checkpoints" / "last" / "pretrained_model"
        info, eval_s = evaluate(name, checkpoint, out / f"eval_{name}", args)
        per_task = per_task_success(info)
        rows[name] = {
            "per_task": per_task,
            "mean": sum(per_task.values()) / len(per_task),
            "episodes": info["overall"]["n_episodes"],
            "train_s": train_s,
            "eval_s": eval_s,
        }
    write_report(rows, args, out)
    print("\n" + (out / "results.md").read_text() + f"\nplot: {out / 'success.png'}")


if __name__ == "__main__":
    main()
