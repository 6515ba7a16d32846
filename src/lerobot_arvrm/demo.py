"""The embedded offline demo (``make demo`` / ``arvrm-demo``): collect, train, evaluate.

1. ``arvrm-collect-metaworld`` writes a small LeRobotDataset from Meta-World's scripted experts.
2. ``lerobot-train --policy.type=arvrm`` trains the CPU-sized configuration on it.
3. ``lerobot-eval`` runs the checkpoint in the same Meta-World task (rendered at the training
   resolution, shadows off) and writes eval_info.json and videos.

Each step is one of the package's or LeRobot's own commands, printed before it runs, so the demo
doubles as a recipe. Everything is offline: the encoders' weights come from PyPI wheels.
Rerunning after an interruption picks up where it stopped: collection resumes from its journal,
training resumes from its last checkpoint, evaluation reruns.
"""

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO_ROOT / "configs" / "policy" / "arvrm_small_cpu.json"


def _run(cmd: list[str]) -> None:
    print("\n$ " + shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _bin(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _trained_steps(train_dir: Path) -> int:
    step_file = train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(step_file.read_text())["step"] if step_file.exists() else 0


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach-v3", help="Meta-World task(s), as arvrm-collect-metaworld takes them")
    parser.add_argument("--episodes", type=int, default=20, help="expert demonstrations per task")
    parser.add_argument("--resolution", type=int, default=128, help="camera resolution of data and eval")
    parser.add_argument("--steps", type=int, default=600, help="training steps")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="lerobot-train --config_path JSON")
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="where data, checkpoints and eval go")
    args = parser.parse_args(argv)
    if not args.config.is_file():
        parser.error(f"--config {args.config} not found; pass the path of configs/policy/arvrm_small_cpu.json")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = args.out.resolve()
    data, train, evaluation = out / "data", out / "train", out / "eval"
    started = time.time()

    _run([
        _bin("arvrm-collect-metaworld"), "--tasks", args.task, "--episodes-per-task", str(args.episodes),
        "--resolution", str(args.resolution), "--root", str(data), "--repo-id", "local/arvrm_demo",
    ])

    done = _trained_steps(train)
    if done == 0:
        shutil.rmtree(train, ignore_errors=True)  # a run killed before its first checkpoint
        _run([
            _bin("lerobot-train"), f"--config_path={args.config}", "--dataset.repo_id=local/arvrm_demo",
            f"--dataset.root={data}", f"--output_dir={train}", f"--steps={args.steps}",
            f"--batch_size={args.batch_size}", f"--save_freq={max(1, args.steps // 4)}", "--policy.device=cpu", "--policy.human_branch=none",
        ])
    elif done < args.steps:
        last = train / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        _run([_bin("lerobot-train"), f"--config_path={last}", "--resume=true", f"--steps={args.steps}"])
    else:
        print(f"\ntraining already finished ({done} steps) in {train}")
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"

    shutil.rmtree(evaluation, ignore_errors=True)
    _run([
        _bin("lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=arvrm_metaworld", f"--env.task={args.task}",
        f"--env.observation_height={args.resolution}", f"--env.observation_width={args.resolution}",
        f"--eval.n_episodes={args.eval_episodes}", "--eval.batch_size=1", "--policy.device=cpu",
        f"--output_dir={evaluation}",
    ])
    overall = json.loads((evaluation / "eval_info.json").read_text())["overall"]
    print(
        f"\nAR-VRM demo finished in {(time.time() - started) / 60:.1f} min\n"
        f"  dataset:     {data}\n"
        f"  checkpoint:  {checkpoint.resolve()}\n"
        f"  eval report: {evaluation / 'eval_info.json'}  (success {overall['pc_success']:.1f}% over "
        f"{overall['n_episodes']} episodes; videos in {evaluation / 'videos'})"
    )


if __name__ == "__main__":
    main()
