"""Stage 2 under torchrun: 2 CPU processes (gloo) train one policy from one retrieval feature store."""

import pytest
import torch

from cli import BIN, run_cli, tiny_policy_args
from synthetic import make_human_dataset, make_robot_dataset
from test_cli_stages import train_args

pytestmark = pytest.mark.slow


def test_two_process_stage_two_builds_the_feature_store_once_and_its_checkpoint_acts(tmp_path, tiny_vit_dir):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_arvrm import ARVRMPolicy

    human, robot = tmp_path / "human", tmp_path / "robot"
    make_human_dataset(human, episodes=3, frames=8)
    dataset = make_robot_dataset(robot, episodes=2, frames=12)
    run_cli("lerobot-train", *tiny_policy_args(tiny_vit_dir), "--policy.stage=pretrain",
            *train_args("local/human", human, tmp_path / "stage1"))  # fmt: skip
    stage1 = tmp_path / "stage1" / "checkpoints" / "last" / "pretrained_model"

    log = run_cli(
        "torchrun", "--standalone", "--nproc_per_node=2", str(BIN / "lerobot-train"),
        *tiny_policy_args(tiny_vit_dir, human_branch="ar"), f"--policy.stage1_checkpoint={stage1}",
        f"--policy.human_root={human}", "--policy.human_repo_id=local/human",
        *train_args("local/synthetic", robot, tmp_path / "stage2"),
    )  # fmt: skip
    assert "Effective batch size: 2 x 2" in log  # two processes, not one
    stores = [p for p in (human / "arvrm_features").iterdir() if not p.name.startswith(".")]
    assert len(stores) == 1 and (stores[0] / "spec.json").is_file(), stores

    stage2 = tmp_path / "stage2" / "checkpoints" / "last" / "pretrained_model"
    policy = ARVRMPolicy.from_pretrained(stage2).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(stage2))
    sample = dataset[0]
    obs = {k: v for k, v in sample.items() if k.startswith("observation.") and torch.is_tensor(v)}
    action = postprocessor(policy.select_action(preprocessor({**obs, "task": sample["task"]})))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
