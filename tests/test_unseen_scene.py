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
    """Same seed and the expert's actions: bit-identical states, rewards and success in both looks,
    and the frames differ everywhere the look changed."""
    seed = 1000
    train = _expert_episode(task, seed)
    unseen = _expert_episode(task, seed, scene="unseen")
    assert train["successes"][-1], f"the expert failed {task} from seed {seed}: pick another seed"
    assert np.array_equal(train["states"], unseen["states"])
    assert train["rewards"] == unseen["rewards"] and train["successes"] == unseen["successes"]
    difference = np.abs(train["frames"].astype(int) - unseen["frames"].astype(int)).max(axis=-1)
    # Most of the image is table, floor and rim: their colour changes in every frame.
    assert (difference > 25).mean(axis=(1, 2)).min() > 0.4


def _aabb_xy(model, data, geom):
    """The (low, high) corners of a geom's world-frame bounding box, in x and y."""
    rotation = data.geom_xmat[geom].reshape(3, 3)
    centre = data.geom_xpos[geom] + rotation @ model.geom_aabb[geom][:3]
    half = np.abs(rotation) @ model.geom_aabb[geom][3:]
    return centre[:2] - half[:2], centre[:2] + half[:2]


def test_the_distractors_stand_clear_of_every_mt10_tasks_objects_fixtures_and_expert_path():
    """At reset (25 eval seeds), every geom of a task's objects and fixtures (not the robot, the
    table or its rim) stays 3 cm or more from each distractor's footprint; along the expert's episode the hand, the
    objects and the goal stay 5 cm or more from it. They are not simulated: nothing would stop them."""
    import metaworld.env_dict
    import mujoco

    distractors = UNSEEN_SCENE["distractors"]
    centres = np.array([d["xy"] for d in distractors])
    halves = np.array([d["size"][:2] for d in distractors])
    robot_or_table = ("right_", "head", "base", "torso", "pedestal", "tablelink", "RetainingWall")
    for task in [*metaworld.env_dict.MT10_V3, "plate-slide-v3"]:
        env = make_gym_env(task, observation_width=32, observation_height=32)
        try:
            for seed in range(1000, 1025):  # eval seeds: where the objects and fixtures start
                env.reset(seed=seed)
                model, data = env._env.model, env._env.data
                for geom in range(model.ngeom):
                    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[geom]) or ""
                    if model.geom_bodyid[geom] == 0 or any(name in body for name in robot_or_table):
                        continue
                    low, high = _aabb_xy(model, data, geom)
                    gaps = np.maximum(low - (centres + halves), (centres - halves) - high).max(axis=1)
                    assert (gaps >= 0.03).all(), (task, seed, body, gaps.min())
        finally:
            env.close()
        for seed in (1000, 1001):
            states = _expert_episode(task, seed)["states"]
            for points in (states[:, 0:2], states[:, 4:6], states[:, 11:13], states[:, 36:38]):  # hand, objects, goal
                moving = points[np.abs(points).sum(axis=1) > 0]  # a task without a second object reads zeros
                gaps = np.linalg.norm(moving[:, None] - centres[None], axis=-1) - halves.max(axis=1)
                assert (gaps >= 0.05).all(), (task, seed, gaps.min())


@pytest.mark.parametrize("task", ["reach-v3", "hand-insert-v3"])  # hand-insert's table top is 5 cm higher
def test_every_distractor_is_drawn_standing_on_the_table(task):
    """Each distractor's colour covers pixels of the unseen frame and none of the training one: it is
    drawn, and not sunk into a table top higher than the usual one."""
    frames = {}
    for scene in ("train", "unseen"):
        env = make_gym_env(task, observation_width=128, observation_height=128, scene=scene)
        try:
            frames[scene] = env.reset(seed=1000)[0]["pixels"].astype(float)
        finally:
            env.close()
    for d in UNSEEN_SCENE["distractors"]:
        colour = np.asarray(d["rgba"][:3]) / np.linalg.norm(d["rgba"][:3])
        like = {s: int(((f / (np.linalg.norm(f, axis=-1, keepdims=True) + 1e-6)) @ colour > 0.985).sum()) for s, f in frames.items()}
        assert like["unseen"] >= 15 and like["train"] == 0, (task, d["type"], like)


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
