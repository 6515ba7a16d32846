"""arvrm-collect-libero: LeRobot's LIBERO layout, refused tasks, and frames that are what lerobot-eval gives.

The layout test runs everywhere; the others need LIBERO's own venv (``make test-libero``).
"""

import json

import numpy as np
import pytest

from lerobot_arvrm.envs.libero_collect import LiberoCollectConfig, LiberoCollectError, collect, dataset_features


def test_the_layout_is_the_one_lerobots_libero_env_and_processor_give_a_policy():
    """The camera keys LeRobot's LIBERO config maps its cameras to, the state LiberoProcessorStep
    builds, and the action LeRobot's env takes."""
    from lerobot.configs.types import FeatureType, PipelineFeatureType
    from lerobot.envs.configs import LiberoEnv
    from lerobot.processor import LiberoProcessorStep

    env = LiberoEnv(observation_height=256, observation_width=256)
    processed = LiberoProcessorStep().transform_features({PipelineFeatureType.OBSERVATION: {}, FeatureType.STATE: {}})
    features = dataset_features(256, video=True)
    cameras = {env.features_map[key] for key in env.features if env.features[key].type is FeatureType.VISUAL}
    assert {k for k in features if k.startswith("observation.images.")} == cameras == {"observation.images.image", "observation.images.image2"}
    assert all(features[k]["shape"] == env.features[key].shape for key in env.features for k in [env.features_map[key]] if k in cameras)
    assert features["observation.state"]["shape"] == processed[FeatureType.STATE]["observation.state"].shape
    assert features["action"]["shape"] == env.features["action"].shape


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


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """libero_object task 0, two episodes at 32 px, killed after its first attempt and resumed:
    (dataset root, its meta/arvrm_collect_libero.json, the resumed run's result). The kill comes
    after the second attempt, and the first attempt's episode file is then torn: the resumed run
    must run that attempt again and keep the second from its journal."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    root = tmp_path_factory.mktemp("libero") / "ds"
    cfg = LiberoCollectConfig(suite="libero_object", task_ids=[0], episodes_per_task=2, max_attempts=3, first_init_state=0, resolution=32,
                              video=False, root=root, repo_id="local/libero_test", progress=False)  # fmt: skip

    class Killed(Exception):
        pass

    attempts = []

    def kill_after_second(kind, info):
        attempts.append(info)
        if len(attempts) == 2:
            raise Killed

    with pytest.raises(Killed):
        collect(cfg, on_event=kill_after_second)
    assert [a["success"] for a in attempts] == [True, True], "the expert failed one of the two init states"
    (first_episode,) = root.parent.glob(f".ds.libero-collect-work/episodes/libero_object/task_000/init_{cfg.first_init_state:03d}.npz")
    first_episode.write_bytes(first_episode.read_bytes()[:100])
    result = collect(cfg)
    return root, json.loads((root / "meta" / "arvrm_collect_libero.json").read_text()), result


@pytest.mark.libero
@pytest.mark.slow
def test_a_killed_collection_resumes_and_its_frames_are_what_lerobots_env_processor_gives(collected):
    """Each kept episode's actions replayed from its init state in an env of its own: every frame's state
    and both cameras equal LeRobot's preprocess_observation + LiberoProcessorStep output for that
    sim state (the images upright: the raw camera turned by 180 degrees)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.utils import preprocess_observation

    from lerobot_arvrm.envs.libero_env import ArvrmLiberoEnvConfig

    root, info, result = collected
    assert (result.attempts_run, result.attempts_resumed, result.num_episodes) == (1, 1, 2)
    ds = LeRobotDataset("local/libero_test", root=root)
    assert ds.fps == 20 and ds.meta.robot_type == "panda" and ds.num_episodes == 2
    assert ds[0]["task"] == "pick up the alphabet soup and place it in the basket"
    env_cfg = ArvrmLiberoEnvConfig(task="libero_object", task_ids=[0], observation_height=32, observation_width=32)
    env_preprocessor = env_cfg.get_env_processors()[0]
    vec = env_cfg.create_envs(n_envs=1)["libero_object"][0]
    env = vec.envs[0].unwrapped
    try:
        for episode in range(2):
            start, end = int(ds.meta.episodes["dataset_from_index"][episode]), int(ds.meta.episodes["dataset_to_index"][episode])
            init_state = info["episodes"][episode]["init_state"]
            env.init_state_id = init_state
            raw, _ = vec.reset(seed=[init_state])
            for index in range(start, end):
                frame = ds[index]
                expected = env_preprocessor({**preprocess_observation(raw), "task": [env.task_description]})
                np.testing.assert_array_equal(frame["observation.state"].numpy(), expected["observation.state"][0].numpy())
                for key in ("image", "image2"):
                    stored = (frame[f"observation.images.{key}"].permute(1, 2, 0) * 255).round().byte().numpy()
                    np.testing.assert_array_equal(stored, raw["pixels"][key][0][::-1, ::-1])
                raw, _, terminated, _, info_step = vec.step(frame["action"].numpy()[None])
            assert terminated[0] and info_step["is_success"][0], f"episode {episode}: the replayed actions did not end in success"
    finally:
        vec.close()


@pytest.mark.libero
@pytest.mark.slow
def test_lerobot_train_on_collected_libero_data_and_lerobot_eval_on_lerobots_libero_env(collected, tiny_vit_dir, tmp_path):
    """lerobot-train --policy.type=arvrm on the collected dataset (two cameras, 8-D state with a 2-D
    gripper, 7-D action), then lerobot-eval --env.type=libero on the task it was collected from."""
    from cli import run_cli, tiny_policy_args

    root, _, _ = collected
    train = tmp_path / "train"
    run_cli("lerobot-train", *tiny_policy_args(tiny_vit_dir), "--policy.gripper_state_dims=2", "--dataset.repo_id=local/libero_test",
            f"--dataset.root={root}", "--steps=4", "--batch_size=2", "--num_workers=0", "--save_freq=4", "--log_freq=2",
            f"--output_dir={train}", "--wandb.enable=false", timeout=900)  # fmt: skip
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert {k: v["shape"] for k, v in config["input_features"].items()} == {
        "observation.images.image": [3, 32, 32], "observation.images.image2": [3, 32, 32], "observation.state": [8]}
    assert config["output_features"]["action"]["shape"] == [7]
    out = tmp_path / "eval"
    run_cli("lerobot-eval", f"--policy.path={checkpoint}", "--env.type=libero", "--env.task=libero_object", "--env.task_ids=[0]",
            "--env.observation_height=32", "--env.observation_width=32", "--env.episode_length=8", "--eval.n_episodes=1",
            "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}", timeout=900)  # fmt: skip
    (task,) = json.loads((out / "eval_info.json").read_text())["per_task"]
    assert task["task_group"] == "libero_object" and len(task["metrics"]["successes"]) == 1


@pytest.mark.libero
@pytest.mark.slow
def test_two_suites_go_into_one_dataset_as_lerobots_env_task_names_them(tmp_path, capsys):
    """--suite=libero_object,libero_10 --task_ids=[0]: task 0 of each suite, in that order, in one
    dataset (LeRobot's --env.task semantics), each episode recorded with its suite; the summary's
    lerobot-eval flags name both suites."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    cfg = LiberoCollectConfig(suite="libero_object,libero_10", task_ids=[0], episodes_per_task=1, max_attempts=2, first_init_state=0,
                              resolution=32, video=False, root=root, repo_id="local/libero_two", progress=False)  # fmt: skip
    result = collect(cfg)
    assert list(result.tasks) == ["libero_object/0", "libero_10/0"]
    ds = LeRobotDataset("local/libero_two", root=root)
    starts = [int(i) for i in ds.meta.episodes["dataset_from_index"]]
    assert [ds[i]["task"] for i in starts] == ["pick up the alphabet soup and place it in the basket",
                                               "put both the alphabet soup and the tomato sauce in the basket"]
    info = json.loads((root / "meta" / "arvrm_collect_libero.json").read_text())
    assert [(e["suite"], e["task_id"]) for e in info["episodes"]] == [("libero_object", 0), ("libero_10", 0)]
    assert "--env.task=libero_object,libero_10" in capsys.readouterr().out
