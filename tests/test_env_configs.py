"""The shipped env configs (lerobot_arvrm/configs/env/*.json) parse as lerobot-eval and lerobot-train configs and select the documented tasks."""

import json
import sys

import draccus
import pytest

from lerobot_arvrm.config_files import config_path
from lerobot_arvrm.envs.metaworld_env import ArvrmMetaworldEnvConfig

ENV_CONFIGS = config_path("metaworld_mt10").parent
PATHS = sorted(ENV_CONFIGS.glob("*.json"))
HELDOUT = ["door-close-v3", "button-press-v3", "reach-wall-v3", "push-wall-v3", "pick-place-wall-v3"]


def test_the_documented_configs_exist():
    names = {p.name for p in PATHS}
    assert names == {
        "metaworld_reach.json",
        "metaworld_mt10.json",
        "metaworld_mt10_paraphrase.json",
        "metaworld_mt10_unseen_scene.json",
        "metaworld_heldout.json",
    }
    readme = (ENV_CONFIGS / "README.md").read_text()
    assert all(name in readme for name in names)


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.name)
def test_parses_as_lerobot_eval_config(path, monkeypatch):
    from lerobot.configs.eval import EvalPipelineConfig

    # EvalPipelineConfig.__post_init__ reads --policy.path from sys.argv (pytest's argv has none)
    monkeypatch.setattr(sys, "argv", ["lerobot-eval"])
    cfg = draccus.parse(EvalPipelineConfig, config_path=str(path), args=[])
    raw = json.loads(path.read_text())
    assert isinstance(cfg.env, ArvrmMetaworldEnvConfig)
    for key, value in raw["env"].items():
        if key != "type":
            assert getattr(cfg.env, key) == value, key
    assert cfg.eval.n_episodes == raw["eval"]["n_episodes"]
    assert cfg.env.features["pixels"].shape == (128, 128, 3)  # the collector's default resolution
    # command-line flags still override the file
    overrides = ["--eval.n_episodes=1", "--env.task=push-v3"]
    cfg = draccus.parse(EvalPipelineConfig, config_path=str(path), args=overrides)
    assert cfg.eval.n_episodes == 1 and cfg.env.task == "push-v3"


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.name)
def test_parses_as_lerobot_train_config_for_in_training_eval(path):
    from lerobot.configs.train import TrainPipelineConfig

    cfg = draccus.parse(
        TrainPipelineConfig,
        config_path=str(path),
        args=["--dataset.repo_id=local/any", "--policy.type=arvrm", "--env_eval_freq=500"],
    )
    assert isinstance(cfg.env, ArvrmMetaworldEnvConfig) and cfg.env_eval_freq == 500
    assert cfg.eval.n_episodes == json.loads(path.read_text())["eval"]["n_episodes"]


def test_tasks_and_instructions_are_the_documented_ones():
    pytest.importorskip("metaworld")
    from lerobot_arvrm.envs.metaworld_env import expand_metaworld_tasks, metaworld_task_groups

    def env(name):
        return json.loads((ENV_CONFIGS / name).read_text())["env"]

    mt10 = metaworld_task_groups()["mt10"]
    assert expand_metaworld_tasks(env("metaworld_reach.json")["task"]) == {"reach-v3": ["reach-v3"]}
    assert expand_metaworld_tasks(env("metaworld_mt10.json")["task"]) == {"mt10": mt10}
    heldout = [t for ts in expand_metaworld_tasks(env("metaworld_heldout.json")["task"]).values() for t in ts]
    assert heldout == HELDOUT and not set(heldout) & set(mt10)
    assert set(heldout) <= set(metaworld_task_groups()["mt50"])
    # seen vs unseen instruction: identical except for the instruction set
    plain, para = env("metaworld_mt10.json"), env("metaworld_mt10_paraphrase.json")
    assert para.pop("instruction_set") == "paraphrase" and plain.pop("instruction_set") == "train"
    assert plain == para
    scene = env("metaworld_mt10_unseen_scene.json")
    assert scene.pop("scene") == "unseen" and scene.pop("instruction_set") == "train" and plain == scene
    for name in ("metaworld_reach.json", "metaworld_mt10.json", "metaworld_heldout.json"):
        assert env(name)["instruction_set"] == "train"
