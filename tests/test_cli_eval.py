"""lerobot-eval end to end on Meta-World with an ARVRM checkpoint (built from a tiny dataset's stats)."""

import json

import pytest

from cli import run_cli
from conftest import small_config
from synthetic import make_robot_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_vit_dir):
    """A policy for 32x32 `observation.image` + 4-d state, saved in LeRobot's hub format."""
    from lerobot_arvrm import ARVRMPolicy, make_arvrm_pre_post_processors

    root = tmp_path_factory.mktemp("data") / "robot"
    dataset = make_robot_dataset(root, episodes=2, frames=6)
    config = small_config(tiny_vit_dir, cameras=("observation.image",))
    path = tmp_path_factory.mktemp("checkpoint")
    ARVRMPolicy(config).save_pretrained(path)
    for pipeline in make_arvrm_pre_post_processors(config, dataset_stats=dataset.meta.stats):
        pipeline.save_pretrained(path)
    return path


def eval_info(out) -> dict:
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert 0.0 <= info["overall"]["pc_success"] <= 100.0
    return info


def test_lerobot_eval_on_the_fast_metaworld_env(checkpoint, tmp_path):
    out = tmp_path / "eval"
    run_cli(
        "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=arvrm_metaworld", "--env.task=reach-v3",
        "--env.observation_height=32", "--env.observation_width=32", "--eval.n_episodes=1", "--eval.batch_size=1",
        "--policy.device=cpu", f"--output_dir={out}",
    )
    info = eval_info(out)
    assert info["per_task"][0]["task_group"] == "reach-v3"
    assert list((out / "videos").rglob("*.mp4"))


# lerobot-eval as its console script runs it, with LeRobot's own Meta-World episodes cut from
# their hard-coded 500 steps to 20: a 500-step episode at 480x480 with shadows took 543 s of the
# suite on a loaded 2-core CPU, and what is tested (the env's frames reach the policy) holds at
# the first step.
SHORT_STOCK_EVAL = """
import sys
import lerobot.envs.metaworld as metaworld
from lerobot.scripts.lerobot_eval import main

original_init = metaworld.MetaworldEnv.__init__

def short_episodes(self, *args, **kwargs):
    original_init(self, *args, **kwargs)
    self._max_episode_steps = 20

metaworld.MetaworldEnv.__init__ = short_episodes
sys.argv = ["lerobot-eval", *sys.argv[1:]]
sys.exit(main())
"""


def test_lerobot_eval_on_lerobots_own_metaworld_env(checkpoint, tmp_path):
    """LeRobot's env renders 480x480: the 32x32 policy needs the explicit resize flag."""
    stock_env = ["--env.type=metaworld", "--env.task=reach-v3", "--eval.n_episodes=1", "--eval.batch_size=1"]
    with pytest.raises(AssertionError, match="resize_mismatched_images"):
        run_cli(
            "lerobot-eval", f"--policy.path={checkpoint}", *stock_env, "--policy.device=cpu",
            f"--output_dir={tmp_path / 'refused'}",
        )  # fmt: skip
    out = tmp_path / "eval_stock"
    run_cli(
        "python", "-c", SHORT_STOCK_EVAL, f"--policy.path={checkpoint}", "--policy.resize_mismatched_images=true",
        *stock_env, "--policy.device=cpu", f"--output_dir={out}",
    )  # fmt: skip
    info = eval_info(out)
    assert info["per_task"][0]["task_group"] == "reach-v3"


def test_lerobot_eval_records_the_episodes_as_a_dataset(checkpoint, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "recorded"
    run_cli(
        "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=arvrm_metaworld", "--env.task=reach-v3",
        "--env.observation_height=32", "--env.observation_width=32", "--eval.n_episodes=1", "--eval.batch_size=1",
        "--eval.recording=true", "--policy.device=cpu", f"--output_dir={out}",
    )  # fmt: skip
    eval_info(out)
    recording = LeRobotDataset("eval_recording", root=out / "recordings" / "reach-v3_0")
    assert recording.num_episodes == 1
    item = recording[0]
    assert item["pixels"].shape == (3, 32, 32) and item["agent_pos"].shape == (4,)
    assert item["task"] == "Reach a goal position"
