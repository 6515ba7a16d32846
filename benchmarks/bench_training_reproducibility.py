"""Is a lerobot-train run reproducible: fresh against fresh, and killed-and-resumed against uninterrupted?

The experiment runner (``arvrm-experiment``) trains an interrupted row-seed again from step 0
instead of resuming it. This measures why. For each policy (ARVRM's small CPU config without
human data, and a small LeRobot ACT), on a few Meta-World demonstrations collected here:

1. an uninterrupted run, ``--steps S --save_freq S/4``;
2. the same command again (a fresh run of the same recipe);
3. the same command, SIGKILLed once its checkpoint at step S/2 is the last one, then resumed with
   LeRobot's own ``--resume=true`` to step S.

Each run's final ``model.safetensors`` is compared with the first run's: sha1 and the largest
absolute difference over all weights.

    python benchmarks/bench_training_reproducibility.py [--steps 20] [--out benchmarks/results]

Writes ``training_reproducibility.json`` and ``.md`` to ``--out``.
"""

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from provenance import cpu_name

BIN = Path(sys.executable).parent
REPO_ID = "local/reproducibility"


def _train_command(data: Path, out: Path, policy: str, steps: int) -> list[str]:
    common = [f"--output_dir={out}", f"--steps={steps}", f"--save_freq={steps // 4}", f"--dataset.repo_id={REPO_ID}",
              f"--dataset.root={data}", "--seed=0", "--batch_size=4"]  # fmt: skip
    if policy == "arvrm":
        from lerobot_arvrm.config_files import config_path

        return [str(BIN / "lerobot-train"), f"--config_path={config_path('arvrm_small_cpu')}", *common,
                "--policy.stage=finetune", "--policy.human_branch=none"]  # fmt: skip
    return [str(BIN / "lerobot-train"), "--policy.type=act", "--policy.pretrained_backbone_weights=null",
            "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", "--num_workers=2",
            "--policy.dim_model=64", "--policy.n_encoder_layers=1", "--policy.chunk_size=10",
            "--policy.n_action_steps=10", *common]  # fmt: skip


def _weights(out: Path) -> Path:
    return out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"


def _killed_and_resumed(command: list[str], out: Path, steps: int, log) -> None:
    """Run ``command``, SIGKILL it once checkpoints/last is the step steps/2 checkpoint, resume to ``steps``."""
    proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    half = out / "checkpoints" / f"{steps // 2:06d}"
    last = out / "checkpoints" / "last"
    while proc.poll() is None and not (last.is_symlink() and last.resolve() == half.resolve()):
        time.sleep(0.05)
    if proc.poll() is not None:
        raise SystemExit(f"{out}: the run ended before its step-{steps // 2} checkpoint became the last")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    resume = [str(BIN / "lerobot-train"), f"--config_path={last / 'pretrained_model' / 'train_config.json'}",
              "--resume=true", f"--steps={steps}"]  # fmt: skip
    subprocess.run(resume, stdout=log, stderr=subprocess.STDOUT, check=True)


def _compare(reference: Path, other: Path) -> dict:
    import safetensors.torch

    a, b = safetensors.torch.load_file(reference), safetensors.torch.load_file(other)
    max_diff = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    return {"sha1": hashlib.sha1(other.read_bytes()).hexdigest(), "bit_identical": other.read_bytes() == reference.read_bytes(),
            "max_abs_weight_difference": max_diff}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--policies", default="arvrm,act")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    load_before = os.getloadavg()[0]
    results = {}
    with tempfile.TemporaryDirectory(prefix="arvrm-repro-") as tmp:
        tmp = Path(tmp)
        data = tmp / "data"
        subprocess.run([str(BIN / "arvrm-collect-metaworld"), "--tasks", "button-press-topdown-v3", "-n", "2",
                        "--resolution", "64", "--root", str(data), "--repo-id", REPO_ID, "--no-progress"],
                       check=True, capture_output=True)  # fmt: skip
        with open(tmp / "train.log", "ab") as log:
            for policy in args.policies.split(","):
                runs = {name: tmp / f"{policy}_{name}" for name in ("uninterrupted", "fresh again", "killed and resumed")}
                for name in ("uninterrupted", "fresh again"):
                    subprocess.run(_train_command(data, runs[name], policy, args.steps), stdout=log, stderr=subprocess.STDOUT, check=True)
                _killed_and_resumed(_train_command(data, runs["killed and resumed"], policy, args.steps), runs["killed and resumed"],
                                    args.steps, log)  # fmt: skip
                reference = _weights(runs["uninterrupted"])
                results[policy] = {name: _compare(reference, _weights(path)) for name, path in runs.items()}
                print(policy, json.dumps(results[policy]), flush=True)
    summary = {"command": "python benchmarks/bench_training_reproducibility.py " + " ".join(sys.argv[1:]),
               "cpu": cpu_name(), "cores": os.cpu_count(), "load_before": round(load_before, 2),
               "date": time.strftime("%Y-%m-%d"), "steps": args.steps, "results": results}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "training_reproducibility.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [
        "# Training reproducibility: fresh against fresh, killed-and-resumed against uninterrupted",
        "",
        f"`{summary['command']}` on {summary['cpu']} ({summary['cores']} cores, load {summary['load_before']} before), "
        f"{summary['date']}. One task (button-press-topdown-v3), 2 demonstrations at 64 px, seed 0, batch 4, "
        f"{args.steps} steps, checkpoints every {args.steps // 4}; the resumed run was SIGKILLed once its step-"
        f"{args.steps // 2} checkpoint was the last and resumed with `--resume=true`.",
        "",
        "| policy | run | bit-identical to the uninterrupted run | largest weight difference | sha1 |",
        "|---|---|---|---:|---|",
    ]
    for policy, runs in results.items():
        for name, r in runs.items():
            lines.append(f"| {policy} | {name} | {'yes' if r['bit_identical'] else 'no'} | {r['max_abs_weight_difference']:.3g} | {r['sha1'][:12]} |")
    (args.out / "training_reproducibility.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
