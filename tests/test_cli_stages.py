"""The two AR-VRM stages through LeRobot's CLIs: pretrain -> fine-tune with AR -> load -> act -> eval."""

import shutil

import pytest
import torch

from cli import run_cli, tiny_policy_args
from synthetic import make_human_dataset, make_robot_dataset

pytestmark = pytest.mark.slow


def train_args(repo_id, root, out) -> list[str]:
    return [
        f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", f"--output_dir={out}", "--steps=4",
        "--save_freq=4", "--batch_size=2", "--num_workers=0", "--log_freq=1", "--wandb.enable=false",
    ]


def test_pretrain_finetune_with_retrieval_load_act_and_eval(tmp_path, tiny_vit_dir):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_arvrm import ARVRMPolicy

    human, robot = tmp_path / "human", tmp_path / "robot"
    make_human_dataset(human, episodes=3, frames=8)
    dataset = make_robot_dataset(robot, episodes=2, frames=12)

    log = run_cli(
        "lerobot-train", *tiny_policy_args(tiny_vit_dir), "--policy.stage=pretrain",
        *train_args("local/human", human, tmp_path / "stage1"),
    )
    assert "l_kpt" in log
    stage1 = tmp_path / "stage1" / "checkpoints" / "last" / "pretrained_model"

    log = run_cli(
        "lerobot-train", *tiny_policy_args(tiny_vit_dir, human_branch="ar"), f"--policy.stage1_checkpoint={stage1}",
        f"--policy.human_root={human}", "--policy.human_repo_id=local/human",
        *train_args("local/synthetic", robot, tmp_path / "stage2"),
    )
    assert "l_ar" in log and "retrieval_score" in log
    stage2 = tmp_path / "stage2" / "checkpoints" / "last" / "pretrained_model"

    # Neither the human data nor the stage-1 checkpoint is needed to act.
    shutil.rmtree(human)
    shutil.rmtree(tmp_path / "stage1")
    policy = ARVRMPolicy.from_pretrained(stage2).eval()
    assert policy.config.human_branch == "ar" and policy.config.inference_head == "state"
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(stage2))
    sample = dataset[0]
    obs = {k: v for k, v in sample.items() if k.startswith("observation.") and torch.is_tensor(v)}
    action = postprocessor(policy.select_action(preprocessor({**obs, "task": sample["task"]})))
    assert action.shape == (1, 4) and torch.isfinite(action).all()

    out = tmp_path / "eval"
    run_cli(
        "lerobot-eval", f"--policy.path={stage2}", "--env.type=arvrm_metaworld", "--env.task=reach-v3",
        "--env.observation_height=32", "--env.observation_width=32", "--eval.n_episodes=1", "--eval.batch_size=1",
        "--policy.device=cpu", f"--output_dir={out}",
    )
    assert (out / "eval_info.json").is_file()


def test_video_pretraining_then_fine_tuning_through_lerobot_train(tmp_path, tiny_vit_dir):
    """GR-1-style stage 1 (``pretrain_target=frames``) on a human dataset, then stage 2 from it."""
    human, robot = tmp_path / "human", tmp_path / "robot"
    make_human_dataset(human, episodes=3, frames=8)
    make_robot_dataset(robot, episodes=2, frames=12)
    log = run_cli(
        "lerobot-train", *tiny_policy_args(tiny_vit_dir), "--policy.stage=pretrain", "--policy.pretrain_target=frames",
        *train_args("local/human", human, tmp_path / "stage1"),
    )
    assert "l_frame" in log and "l_kpt" not in log
    stage1 = tmp_path / "stage1" / "checkpoints" / "last" / "pretrained_model"
    log = run_cli(
        "lerobot-train", *tiny_policy_args(tiny_vit_dir, human_branch="none"), f"--policy.stage1_checkpoint={stage1}",
        *train_args("local/synthetic", robot, tmp_path / "stage2"),
    )
    assert "l_state" in log and (tmp_path / "stage2" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
