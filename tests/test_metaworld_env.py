"""--env.type=arvrm_metaworld: LeRobot's Meta-World env at a configurable resolution, shadows off."""

import os
import subprocess
import sys
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

pytest.importorskip("metaworld")

import draccus  # noqa: E402
from lerobot.configs import FeatureType  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.envs.factory import make_env  # noqa: E402
from lerobot.envs.utils import env_to_policy_features, preprocess_observation  # noqa: E402

from lerobot_arvrm.envs.episode_caps import default_episode_cap  # noqa: E402
from lerobot_arvrm.envs.metaworld_env import ArvrmMetaworldEnvConfig, expand_metaworld_tasks  # noqa: E402


def _close_all(envs):
    for group in envs.values():
        for vec in group.values():
            vec.close()


def test_config_module_does_not_import_metaworld():
    code = (
        "import sys, lerobot_arvrm.envs.metaworld_env, lerobot_arvrm.envs.metaworld_sim, "
        "lerobot_arvrm.envs.metaworld_collect; "
        "bad = [m for m in ('metaworld', 'mujoco', 'lerobot.envs.metaworld') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_registered_and_parsed_from_cli():
    assert EnvConfig.get_choice_class("arvrm_metaworld") is ArvrmMetaworldEnvConfig

    @dataclass
    class Wrapper:
        env: EnvConfig

    cfg = draccus.parse(
        Wrapper,
        args=["--env.type=arvrm_metaworld", "--env.task=push-v3", "--env.observation_height=96"],
    ).env
    assert isinstance(cfg, ArvrmMetaworldEnvConfig) and cfg.type == "arvrm_metaworld"
    assert cfg.task == "push-v3" and cfg.fps == 80 and cfg.shadows is False
    assert cfg.features["pixels"].shape == (96, 128, 3)
    feats = env_to_policy_features(cfg)
    assert feats["observation.image"].shape == (3, 96, 128)
    assert feats["observation.image"].type is FeatureType.VISUAL
    assert feats["observation.state"].shape == (4,)
    assert feats["action"].shape == (4,)
    pixels_only = ArvrmMetaworldEnvConfig(obs_type="pixels")
    assert set(pixels_only.features) == {"action", "pixels"}
    with pytest.raises(ValueError):
        ArvrmMetaworldEnvConfig(obs_type="state")


def test_task_strings():
    assert expand_metaworld_tasks("reach-v3") == {"reach-v3": ["reach-v3"]}
    assert expand_metaworld_tasks("metaworld-reach-v3") == {"reach-v3": ["reach-v3"]}
    groups = expand_metaworld_tasks("reach-v3, hard,mt10")
    assert list(groups) == ["reach-v3", "hard", "mt10"]
    assert len(groups["hard"]) == 6 and len(groups["mt10"]) == 10
    assert len(expand_metaworld_tasks("mt50")["mt50"]) == 50
    with pytest.raises(ValueError, match=r"'nope-v3'.*Valid groups: easy.*reach-v3"):
        expand_metaworld_tasks("reach-v3,nope-v3")
    with pytest.raises(ValueError, match="nope-v3"):
        ArvrmMetaworldEnvConfig(task="nope-v3").create_envs(n_envs=1)


def test_multitask_layout_like_lerobot():
    envs = make_env(ArvrmMetaworldEnvConfig(task="reach-v3,hard"), n_envs=2)
    try:
        assert list(envs) == ["reach-v3", "hard"]
        assert list(envs["reach-v3"]) == [0]
        assert len(envs["hard"]) == 6
        assert envs["hard"][0].num_envs == 2
        from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

        assert [list(envs["hard"][i].call("task"))[0] for i in range(6)] == DIFFICULTY_TO_TASKS["hard"]
    finally:
        _close_all(envs)


def test_observations_match_lerobot_format():
    cfg = ArvrmMetaworldEnvConfig(task="reach-v3")
    envs = make_env(cfg, n_envs=1)
    vec = envs["reach-v3"][0]
    try:
        obs, info = vec.reset(seed=[7])
        assert obs["pixels"].shape == (1, 128, 128, 3) and obs["pixels"].dtype == np.uint8
        assert obs["agent_pos"].shape == (1, 4)
        assert list(vec.call("task_description")) == ["Reach a goal position"]
        assert vec.call("_max_episode_steps")[0] == default_episode_cap("reach-v3")
        assert vec.single_action_space.shape == (4,) and vec.single_action_space.dtype == np.float32
        assert float(vec.single_action_space.low.min()) == -1 and float(vec.single_action_space.high.max()) == 1
        batch = preprocess_observation(obs)
        assert set(batch) == {"observation.image", "observation.state"}
        assert batch["observation.image"].shape == (1, 3, 128, 128)
        assert batch["observation.state"].shape == (1, 4)
        obs, reward, terminated, truncated, info = vec.step(np.zeros((1, 4), dtype=np.float32))
        assert "is_success" in info
    finally:
        vec.close()


def test_eval_recording_frames_fill_every_recorded_feature(tmp_path):
    """What `lerobot-eval --eval.recording=true` does with the env (its own helpers, step by step)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.lerobot_eval import _build_raw_frame, _env_features_to_dataset_features

    cfg = ArvrmMetaworldEnvConfig(task="reach-v3", observation_height=32, observation_width=32)
    dataset = LeRobotDataset.create(
        repo_id="local/recording", fps=cfg.fps, features=_env_features_to_dataset_features(cfg.features),
        root=tmp_path / "recording", use_videos=True,  # as lerobot-eval
    )  # fmt: skip
    vec = make_env(cfg, n_envs=1)["reach-v3"][0]
    try:
        obs, _ = vec.reset(seed=[3])
        task = list(vec.call("task_description"))[0]
        for _ in range(3):
            action = np.zeros((1, 4), dtype=np.float32)
            frame = _build_raw_frame(obs, 0, action[0], 0.0, False, False, task, dataset.features)
            dataset.add_frame(frame)  # raises when a feature has no value in the frame
            obs, *_ = vec.step(action)
    finally:
        vec.close()
    dataset.save_episode()
    dataset.finalize()
    item = LeRobotDataset("local/recording", root=tmp_path / "recording")[0]
    assert item["pixels"].shape == (3, 32, 32) and item["agent_pos"].shape == (4,) and item["task"] == task


def test_same_images_as_lerobot_at_480_with_shadows():
    """At LeRobot's settings the frames are bit-identical to LeRobot's own env."""
    from lerobot.envs.metaworld import MetaworldEnv

    from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv

    ours = ArvrmMetaworldGymEnv(
        "push-v3", observation_width=480, observation_height=480, shadows=True, multisamples=4, reflections=True
    )
    ref = MetaworldEnv("push-v3", obs_type="pixels_agent_pos")
    try:
        a, _ = ours.reset(seed=11)
        b, _ = ref.reset(seed=11)
        assert np.array_equal(a["pixels"], b["pixels"]) and np.array_equal(a["agent_pos"], b["agent_pos"])
        act = np.array([0.5, -0.3, 0.2, 1.0], dtype=np.float32)
        for _ in range(2):
            sa, sb = ours.step(act), ref.step(act)
            assert np.array_equal(sa[0]["pixels"], sb[0]["pixels"])
            assert np.array_equal(sa[0]["agent_pos"], sb[0]["agent_pos"])
            assert sa[1:4] == sb[1:4] and sa[4]["is_success"] == sb[4]["is_success"]
        assert ours.observation_space == ref.observation_space
        assert ours.task_description == ref.task_description
    finally:
        ours.close()
        ref.close()


def test_envs_of_one_task_build_its_benchmark_once_and_share_no_state(monkeypatch):
    """The sub-envs of an evaluation batch reuse one MT1 benchmark (0.6 s each otherwise)."""
    import metaworld

    from lerobot_arvrm.envs import metaworld_sim

    builds = []
    real_mt1 = metaworld.MT1
    monkeypatch.setattr(metaworld, "MT1", lambda *a, **kw: builds.append(a) or real_mt1(*a, **kw))
    metaworld_sim._mt1_benchmark.cache_clear()
    a, b = (metaworld_sim.make_gym_env("drawer-close-v3") for _ in range(2))
    push = np.array([1.0, 1.0, -1.0, 1.0], dtype=np.float32)
    try:
        a.reset(seed=5)
        b.reset(seed=6)
        for _ in range(3):
            b.step(push)  # stepping b mid-episode of a ...
        stepped = a.step(push)[0]
        a.reset(seed=5)
        alone = a.step(push)[0]  # ... leaves a's episode as it is without b
        assert builds == [("drawer-close-v3",)]
        assert np.array_equal(stepped["pixels"], alone["pixels"]) and np.array_equal(stepped["agent_pos"], alone["agent_pos"])
    finally:
        a.close()
        b.close()
        metaworld_sim._mt1_benchmark.cache_clear()  # the next test builds from the real MT1 again


def test_low_res_is_a_rendering_of_the_same_scene():
    """Same seed -> same state; the 64x64 frame looks like a downscaled 480x480 frame without shadows."""
    from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv

    big = ArvrmMetaworldGymEnv("reach-v3", observation_width=256, observation_height=256)
    small = ArvrmMetaworldGymEnv("reach-v3", observation_width=64, observation_height=64)
    try:
        a, _ = big.reset(seed=3)
        b, _ = small.reset(seed=3)
        assert np.array_equal(a["agent_pos"], b["agent_pos"])
        down = a["pixels"].reshape(64, 4, 64, 4, 3).mean(axis=(1, 3))
        assert np.abs(down - b["pixels"].astype(float)).mean() < 12  # orientation/flip/camera agree
        flipped = down[::-1, ::-1]
        assert np.abs(flipped - b["pixels"].astype(float)).mean() > np.abs(down - b["pixels"]).mean()
    finally:
        big.close()
        small.close()



def test_render_settings_reach_mujoco_and_reflections_change_no_corner2_pixel():
    """The fast defaults (no anti-aliasing, no reflections, a viewport-sized framebuffer) are what
    MuJoCo renders with; reflections off gives the same pixels from corner2, anti-aliasing off
    changes only object edges."""
    import mujoco

    from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv

    frames = {}
    for samples, reflections in ((0, False), (0, True), (4, True)):
        env = ArvrmMetaworldGymEnv("drawer-open-v3", observation_width=96, observation_height=96,
                                   multisamples=samples, reflections=reflections)  # fmt: skip
        try:
            obs, _ = env.reset(seed=5)
            shots = [obs["pixels"]]
            for _ in range(3):
                shots.append(env.step(np.array([0.3, 0.5, -0.2, 1.0], dtype=np.float32))[0]["pixels"])
            model = env._env.model
            assert model.vis.quality.offsamples == samples
            viewer = env._env.mujoco_renderer._get_viewer("rgb_array")
            assert viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == reflections
            assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (96, 96)
            frames[samples, reflections] = np.stack(shots).astype(int)
        finally:
            env.close()
    assert np.array_equal(frames[0, False], frames[0, True])
    edges = np.abs(frames[4, True] - frames[0, True])
    assert 0 < edges.mean() < 4 and (edges.sum(-1) > 0).mean() < 0.25


def test_negative_multisamples_is_refused_with_the_flag_name():
    from lerobot_arvrm.envs.metaworld_sim import ArvrmMetaworldGymEnv

    with pytest.raises(ValueError, match="--env.multisamples"):
        ArvrmMetaworldGymEnv("reach-v3", multisamples=-1)
