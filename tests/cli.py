"""Run LeRobot's console scripts from the test venv, offline, and fail with their output."""

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def run_cli(name: str, *args: str, timeout: int = 600) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(
        [str(BIN / name), *args], capture_output=True, text=True, timeout=timeout, env=env
    )
    output = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise AssertionError(f"{name} {' '.join(args)} exited {proc.returncode}:\n{output[-6000:]}")
    return output


def tiny_policy_args(image_encoder: str, image_size: int = 32, human_branch: str = "none") -> list[str]:
    """--policy.* flags for a CPU-sized ARVRM (tiny random ViT-MAE, MiniLM from its wheel).

    ``human_branch="none"`` (GR-1-style robot training) unless a test gives human data.
    """
    return [
        "--policy.type=arvrm",
        "--policy.text_encoder=offline:minilm",
        f"--policy.image_encoder={image_encoder}",
        f"--policy.image_encoder_size={image_size}",
        "--policy.dim_model=32",
        "--policy.n_layers=2",
        "--policy.n_heads=2",
        "--policy.history_length=4",
        "--policy.resampler_depth=1",
        "--policy.resampler_num_latents=3",
        f"--policy.human_branch={human_branch}",
        "--policy.keypoint_encoder_channels=[8,16,16]",
        "--policy.keypoint_encoder_blocks=1",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
    ]
