"""--env.scene=unseen: a look training never saw, on the same simulation."""

import os
import warnings
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

pytest.importorskip("metaworld")

import draccus  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.envs.factory import make_env  # noqa: E402
from lerobot.envs.metaworld import TASK_POLICY_MAPPING  # noqa: E402

from lerobot_arvrm.envs.metaworld_env import ArvrmMetaworldEnvConfig  # noqa: E402
from lerobot_arvrm.envs.metaworld_sim import UNSEEN_SCENE, make_gym_env  # noqa: E402

LADDER_TASKS = ("button-press-topdown-v3", "door-open-v3", "plate-slide-v3", "drawer-close-v3")


def _expert_episode(task: str, seed: int, **env_kwargs) -> dict:
    """The scripted expert's episode from ``seed``: every frame, raw state, reward and success flag."""
    env = make_gym_env(task, observation_width=64, observation_height=64, reset_on_success=False, **env_kwargs)
    expert = TASK_POLICY_MAPPING[task]()
    frames, states, rewards, successes = [], [], [], []
    try:
        obs, _ = env.reset(seed=seed)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            for _ in range(env._max_episode_steps):
                frames.append(obs["pixels"])
                states.append(env.last_raw_obs.copy())
                action = np.clip(expert.get_action(env.last_raw_obs), -1, 1).astype(np.float32)
                obs, reward, _, truncated, info = env.step(action)
                rewards.append(reward)
                successes.append(bool(info["is_success"]))
                if successes[-1] or truncated:
                    break
        states.append(env.last_raw_obs.copy())
    finally:
        env.close()
    return {"frames": np.stack(frames), "states": np.stack(states), "rewards": rewards, "successes": successes}


@pytest.mark.parametrize("task", [*LADDER_TASKS, "hand-insert-v3"])  # hand-insert's table has no rim
def test_the_unseen_scene_looks_different_and_simulates_the_same(task):
    """Same seed and the expert's actions: bit-identical states, rewards and success in both looks;
    the frames differ everywhere the look changed; the training look is the env's default look."""
    seed = 1000
    train = _expert_episode(task, seed)
    unseen = _expert_episode(task, seed, scene="unseen")
    default = _expert_episode(task, seed, scene="train")
    assert train["successes"][-1], f"the expert failed {task} from seed {seed}: pick another seed"
    assert np.array_equal(train["states"], unseen["states"])
    assert train["rewards"] == unseen["rewards"] and train["successes"] == unseen["successes"]
    assert np.array_equal(train["frames"], default["frames"])
    difference = np.abs(train["frames"].astype(int) - unseen["frames"].astype(int)).max(axis=-1)
    # Most of the image is table, floor and rim: their colour changes in every frame.
    assert (difference > 25).mean(axis=(1, 2)).min() > 0.4


def test_the_distractors_are_drawn_where_the_ladders_tasks_never_reach():
    """The expert's hand and the task's objects stay clear of every distractor, in every ladder task,
    over episodes from several seeds (the distractors are not simulated: nothing would stop them)."""
    centres = np.array([d["pos"][:2] for d in UNSEEN_SCENE["distractors"]])
    reach = np.array([max(d["size"][:2]) for d in UNSEEN_SCENE["distractors"]]) + 0.05
    for task in LADDER_TASKS:
        for seed in (1000, 1001, 1002):
            states = _expert_episode(task, seed)["states"]
            for points in (states[:, 0:3], states[:, 4:7], states[:, 11:14]):  # hand, object 1, object 2
                moving = points[np.abs(points).sum(axis=1) > 0]  # a task without a second object reads zeros
                gaps = np.linalg.norm(moving[:, None, :2] - centres[None], axis=-1)
                assert (gaps > reach).all(), (task, seed, gaps.min())


def test_the_scene_option_parses_reaches_the_vector_env_and_is_validated():
    @dataclass
    class Wrapper:
        env: EnvConfig

    cfg = draccus.parse(Wrapper, args=["--env.type=arvrm_metaworld", "--env.task=door-open-v3", "--env.scene=unseen",
                                       "--env.observation_height=32", "--env.observation_width=32"]).env  # fmt: skip
    assert cfg.scene == "unseen" and cfg.gym_kwargs["scene"] == "unseen"
    assert ArvrmMetaworldEnvConfig().scene == "train"
    frames = {}
    for scene in ("train", "unseen"):
        cfg.scene = scene
        vec = make_env(cfg, n_envs=2)["door-open-v3"][0]
        try:
            frames[scene] = vec.reset(seed=[1000, 1001])[0]["pixels"]
        finally:
            vec.close()
    assert np.abs(frames["train"].astype(int) - frames["unseen"].astype(int)).mean() > 10
    with pytest.raises(ValueError, match=r"--env.scene='abc' is not valid; use one of train, unseen"):
        ArvrmMetaworldEnvConfig(scene="abc")
    with pytest.raises(ValueError, match=r"scene='abc' is not one of \('train', 'unseen'\) \(--env.scene"):
        make_gym_env("reach-v3", scene="abc")
