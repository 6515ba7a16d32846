"""Episode caps of --env.type=arvrm_metaworld: the rule, the stored table, and the env honouring them."""

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from lerobot_arvrm.envs.episode_caps import cap_from_lengths, default_episode_cap

pytest.importorskip("metaworld")

from lerobot.envs.factory import make_env  # noqa: E402

from lerobot_arvrm.envs.metaworld_env import ArvrmMetaworldEnvConfig  # noqa: E402


def test_cap_rule_by_hand():
    # 19 episodes of 100 steps and one of 200: the linear 95th percentile sits at rank 0.95 * 19 =
    # 18.05, between the 19th (100) and the 20th (200) value: 100 + 0.05 * 100 = 105, cap 210.
    assert cap_from_lengths([100] * 19 + [200]) == 210
    assert cap_from_lengths([60, 61, 62]) == math.ceil(2 * (61 + 0.9 * 1))  # rank 1.9: 61.9 -> 124
    assert cap_from_lengths([]) == 500  # the expert never succeeded: Meta-World's limit
    assert cap_from_lengths([300, 400]) == 500  # never above Meta-World's limit


def test_stored_table_gives_caps_below_the_limit():
    cap = default_episode_cap("button-press-topdown-v3")
    assert 20 < cap < 500
    with pytest.raises(ValueError, match="episode_length"):
        default_episode_cap("no-such-task-v3")


def _vec(**kw):
    cfg = ArvrmMetaworldEnvConfig(task="reach-v3", observation_height=32, observation_width=32, **kw)
    return make_env(cfg, n_envs=2)["reach-v3"][0]


def test_episode_length_truncates_and_is_the_rollout_limit():
    vec = _vec(episode_length=5)
    try:
        assert vec.call("_max_episode_steps") == (5, 5)  # the step limit lerobot-eval's rollout reads
        vec.reset(seed=[1, 2])
        for step in range(1, 6):
            _, _, terminated, truncated, _ = vec.step(np.zeros((2, 4), dtype=np.float32))
            assert not terminated.any()
            assert truncated.all() == (step == 5)
    finally:
        vec.close()


def test_default_is_each_tasks_expert_cap():
    vec = _vec()
    try:
        assert vec.call("_max_episode_steps")[0] == default_episode_cap("reach-v3")
    finally:
        vec.close()
    assert _vec(episode_length=500).call("_max_episode_steps")[0] == 500  # LeRobot's Meta-World episodes


def test_finished_sub_envs_are_not_stepped():
    vec = _vec(episode_length=3)
    try:
        vec.reset(seed=[1, 2])
        for _ in range(6):  # lerobot-eval keeps stepping a batch until every episode has ended
            vec.step(np.zeros((2, 4), dtype=np.float32))
        assert [env.unwrapped._elapsed_steps for env in vec.envs] == [3, 3]
    finally:
        vec.close()


@pytest.mark.parametrize("length", [0, 501])
def test_episode_length_out_of_range_is_refused(length):
    with pytest.raises(ValueError, match="--env.episode_length"):
        ArvrmMetaworldEnvConfig(task="reach-v3", episode_length=length)


def test_render_is_the_observation_frame_without_rendering_again():
    from lerobot_arvrm.envs.metaworld_sim import make_gym_env

    env = make_gym_env("reach-v3", observation_height=32, observation_width=32)
    try:
        obs, _ = env.reset(seed=3)
        obs, *_ = env.step(np.full(4, 0.5, dtype=np.float32))
        fresh = np.flip(env._env.render(), (0, 1))  # what LeRobot's render() computes
        calls = []
        original = env._env.render
        env._env.render = lambda: calls.append(1) or original()
        frame = env.render()
        assert calls == [] and np.array_equal(frame, obs["pixels"]) and np.array_equal(frame, fresh)
    finally:
        env.close()
