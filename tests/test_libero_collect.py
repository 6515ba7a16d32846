"""arvrm-collect-libero: LeRobot's LIBERO layout, refused tasks, and frames that are what lerobot-eval gives.

The layout test runs everywhere; the others need LIBERO's own venv (``make test-libero``).
"""

import json

import numpy as np
import pytest

from lerobot_arvrm.envs.libero_collect import LiberoCollectConfig, LiberoCollectError, collect, dataset_features


def test_the_layout_is_lerobots_libero_layout():
    features = dataset_features(256, video=True)
    assert set(features) == {"observation.images.image", "observation.images.image2", "observation.state", "action"}
    assert features["observation.images.image"]["shape"] == (256, 256, 3) == features["observation.images.image2"]["shape"]
    assert features["observation.state"]["shape"] == (8,) and features["action"]["shape"] == (7,)


@pytest.mark.libero
def test_a_task_the_expert_cannot_do_is_refused_by_name_before_any_rollout(tmp_path):
    """libero_10's tasks 0-9 include ones that turn on a stove or open a drawer: the collection of the
    whole suite stops at once, naming them and the ids it could collect."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    cfg = LiberoCollectConfig(suite="libero_10", root=tmp_path / "ds", progress=False)
    with pytest.raises(LiberoCollectError, match=r"cannot do these tasks of libero_10: .*Pass --task_ids=\[") as err:
        collect(cfg)
    assert "turnon" in str(err.value).lower() or "open" in str(err.value).lower()
    assert not (tmp_path / "ds").exists() and not list(tmp_path.iterdir())


@pytest.mark.libero
@pytest.mark.slow
def test_a_killed_collection_resumes_and_its_frames_are_what_lerobots_env_processor_gives(tmp_path):
    """libero_object task 0, two episodes at 32 px: killed after its first attempt and resumed; then
    each kept episode's actions are replayed from its init state in a fresh env, and every frame's
    state and both cameras equal LeRobot's preprocess_observation + LiberoProcessorStep output for that
    sim state (the images upright: the raw camera turned by 180 degrees)."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.utils import preprocess_observation

    from lerobot_arvrm.envs.libero_env import ArvrmLiberoEnvConfig

    cfg = LiberoCollectConfig(suite="libero_object", task_ids=[0], episodes_per_task=2, max_attempts=3, resolution=32,
                              video=False, root=tmp_path / "ds", repo_id="local/libero_test", progress=False)  # fmt: skip

    class Killed(Exception):
        pass

    def kill_after_first(kind, info):
        raise Killed

    with pytest.raises(Killed):
        collect(cfg, on_event=kill_after_first)
    result = collect(cfg)
    assert result.attempts_resumed == 1 and result.num_episodes == 2

    ds = LeRobotDataset("local/libero_test", root=tmp_path / "ds")
    kept = json.loads((tmp_path / "ds" / "meta" / "arvrm_collect.json").read_text())["episodes"]
    assert ds.fps == 20 and ds.meta.robot_type == "panda" and ds.num_episodes == 2
    assert ds[0]["task"] == "pick up the alphabet soup and place it in the basket"
    env_cfg = ArvrmLiberoEnvConfig(task="libero_object", task_ids=[0], observation_height=32, observation_width=32)
    env_preprocessor = env_cfg.get_env_processors()[0]
    vec = env_cfg.create_envs(n_envs=1)["libero_object"][0]
    env = vec.envs[0].unwrapped
    try:
        for episode in range(2):
            start, end = int(ds.meta.episodes["dataset_from_index"][episode]), int(ds.meta.episodes["dataset_to_index"][episode])
            init_state = kept[episode]["init_state"]
            env.init_state_id = init_state
            raw, _ = vec.reset(seed=[init_state])
            for index in range(start, end):
                frame = ds[index]
                expected = env_preprocessor({**preprocess_observation(raw), "task": [env.task_description]})
                np.testing.assert_array_equal(frame["observation.state"].numpy(), expected["observation.state"][0].numpy())
                for key, camera in (("image", "image"), ("image2", "image2")):
                    stored = (frame[f"observation.images.{key}"].permute(1, 2, 0) * 255).round().byte().numpy()
                    np.testing.assert_array_equal(stored, raw["pixels"][camera][0][::-1, ::-1])
                raw, _, terminated, _, info = vec.step(frame["action"].numpy()[None])
            assert terminated[0] and info["is_success"][0], f"episode {episode}: the replayed actions did not end in success"
    finally:
        vec.close()
