"""The shipped JSON configs (lerobot_arvrm/configs/) parse as LeRobot configs and carry the documented values."""

import json

import draccus
import pytest

from lerobot_arvrm import ARVRMConfig
from lerobot_arvrm.config_files import config_path

CONFIGS = config_path("arvrm_paper").parents[1]


@pytest.mark.parametrize("path", sorted((CONFIGS / "policy").glob("*.json")), ids=lambda p: p.name)
def test_policy_configs_parse_as_lerobot_train_configs(path):
    from lerobot.configs.train import TrainPipelineConfig

    cfg = draccus.parse(TrainPipelineConfig, config_path=str(path), args=["--dataset.repo_id=local/any"])
    assert isinstance(cfg.policy, ARVRMConfig)
    for key, value in json.loads(path.read_text())["policy"].items():
        if key != "type":
            assert getattr(cfg.policy, key) == (tuple(value) if isinstance(value, list) else value), key


def test_paper_config_has_the_papers_architecture():
    policy = json.loads((CONFIGS / "policy" / "arvrm_paper.json").read_text())["policy"]
    defaults = ARVRMConfig()
    for key in ("dim_model", "n_layers", "n_heads", "history_length", "resampler_depth", "resampler_heads",
                "resampler_dim_head", "resampler_num_latents", "num_keypoint_nodes", "num_robot_nodes"):
        assert policy[key] == getattr(defaults, key), key
    assert (defaults.dim_model, defaults.n_layers, defaults.n_heads, defaults.history_length) == (384, 12, 12, 10)
    assert (defaults.resampler_depth, defaults.resampler_heads, defaults.resampler_dim_head) == (3, 4, 128)
    assert (defaults.resampler_num_latents, defaults.num_keypoint_nodes, defaults.num_robot_nodes) == (9, 21, 4)


def test_stage_one_loads_the_next_frame_and_has_no_action_target():
    pretrain = ARVRMConfig(stage="pretrain", history_length=4)
    assert pretrain.observation_delta_indices == [-3, -2, -1, 0, 1]
    assert pretrain.action_delta_indices is None
    finetune = ARVRMConfig(history_length=4)
    assert finetune.observation_delta_indices == finetune.action_delta_indices == [-3, -2, -1, 0]


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"stage": "finetuning"}, "`stage` must be one of"),
        ({"human_branch": "analogy"}, "`human_branch` must be one of"),
        ({"inference_head": "ar", "human_branch": "replay"}, "only human_branch='ar' trains"),
        ({"stage": "pretrain", "stage1_checkpoint": "x"}, "initialises stage 2"),
    ],
)
def test_inconsistent_stage_settings_are_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        ARVRMConfig(**fields)
