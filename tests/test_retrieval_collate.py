"""Retrieval of human windows for robot samples: the collate, and the same inside policy.forward."""

import numpy as np
import pytest
import torch
from conftest import IMAGE_SIZE, random_batch, small_config
from synthetic import HUMAN_COLOURS, HUMAN_TASKS, make_human_dataset, make_robot_dataset
from torch.utils.data import DataLoader

from lerobot_arvrm import ARVRMPolicy
from lerobot_arvrm.retrieval.collate import RetrievalCollate

HUMAN_FRAMES = 6


@pytest.fixture(scope="module")
def human_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "human"
    make_human_dataset(root, episodes=3, frames=HUMAN_FRAMES)
    return root


@pytest.fixture
def policy(tiny_vit_dir, human_root):
    torch.manual_seed(0)
    config = small_config(
        tiny_vit_dir, cameras=("observation.image",), human_branch="ar", human_root=str(human_root),
        human_repo_id="local/human", num_retrieved=2, allow_untrained_keypoint_modules=True,
        retrieval_vis_sum_normalize=False,  # the paper's score: these tests count its visual sum
    )
    return ARVRMPolicy(config).eval()


def coloured_window(policy, colour, task: str, batch_size: int = 1) -> dict:
    batch = random_batch(policy.config, batch_size=batch_size)
    frame = torch.tensor(colour, dtype=torch.float32).view(1, 1, 3, 1, 1) / 255
    batch["observation.image"] = frame.expand(batch_size, policy.config.history_length, 3, IMAGE_SIZE, IMAGE_SIZE).clone()
    batch["task"] = [task] * batch_size
    return batch


def test_retrieval_returns_the_clip_with_the_same_task_and_frames(policy):
    t = policy.config.history_length
    for episode in range(3):
        batch = coloured_window(policy, HUMAN_COLOURS[episode], HUMAN_TASKS[episode])
        windows = policy.retrieve_human_windows(batch)
        best = int(windows.frame_index[0, 0])
        # The first window of the clip with all T steps valid: language 1 + T visual cosines of 1.
        assert best == episode * HUMAN_FRAMES + t - 1
        assert windows.scores[0, 0].item() == pytest.approx(1 + t, abs=1e-3)
        assert windows.scores[0, 1] <= windows.scores[0, 0]
    # the index is stored next to the human dataset's features, for the next run
    assert (policy.human_source().store.directory / "index_auto" / "index.json").is_file()


def test_a_shortlist_holding_the_whole_corpus_is_flagged(policy, caplog):
    # 18 human windows against the default shortlist of 1000: language would hardly count.
    with caplog.at_level("WARNING", logger="lerobot_arvrm.retrieval.source"):
        policy.human_source()
    assert "covers all" in caplog.text and "--policy.retrieval_shortlist" in caplog.text
    caplog.clear()
    policy.config.retrieval_shortlist = 4
    policy._human_source = None
    with caplog.at_level("WARNING", logger="lerobot_arvrm.retrieval.source"):
        policy.human_source()
    assert "covers all" not in caplog.text


def test_padded_robot_steps_do_not_count(policy):
    t = policy.config.history_length
    batch = coloured_window(policy, HUMAN_COLOURS[1], HUMAN_TASKS[1])
    batch["observation.state_is_pad"][:, :2] = True  # the robot episode started 2 steps ago
    batch["observation.image"][:, :2] = 0.0  # and the padded frames look like nothing in the corpus
    windows = policy.retrieve_human_windows(batch)
    assert windows.scores[0, 0].item() == pytest.approx(1 + (t - 2), abs=1e-3)


def test_the_default_score_averages_the_visual_term(policy):
    policy.config.retrieval_vis_sum_normalize = True  # ARVRMConfig's default
    policy._human_source = None
    batch = coloured_window(policy, HUMAN_COLOURS[1], HUMAN_TASKS[1])
    batch["observation.state_is_pad"][:, :2] = True
    windows = policy.retrieve_human_windows(batch)
    assert windows.scores[0, 0].item() == pytest.approx(1 + 1, abs=1e-3)  # language 1 + mean cosine 1


def test_collate_attaches_j_windows_with_their_masks(policy, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    make_robot_dataset(tmp_path / "robot", episodes=2, frames=6)
    t = policy.config.history_length
    deltas = [i / 10 for i in policy.config.observation_delta_indices]
    robot = LeRobotDataset(
        "local/synthetic", root=tmp_path / "robot",
        delta_timestamps={"observation.image": deltas, "observation.state": deltas, "action": deltas},
    )
    loader = DataLoader(robot, batch_size=3, shuffle=False, collate_fn=RetrievalCollate(policy))
    batch = next(iter(loader))
    b, j = 3, policy.config.num_retrieved
    dim, patches = policy.image_encoder.out_dim, policy.image_encoder.num_patches
    expected = {
        "keypoints": (b, j, t, 2, 21, 3), "present": (b, j, t, 2), "step_valid": (b, j, t),
        "cls": (b, j, t, 1, dim), "patches": (b, j, t, 1, patches, dim), "next_keypoints": (b, j, t, 2, 21, 3),
        "frame_index": (b, j), "scores": (b, j),
    }
    for name, shape in expected.items():
        assert tuple(batch[f"observation.human.{name}"].shape) == shape, name
    valid = batch["observation.human.step_valid"]
    # a window's padded steps carry no hand and no features
    assert not batch["observation.human.present"][~valid].any()
    assert (batch["observation.human.cls"][~valid] == 0).all()
    # every retrieved window ends at a frame with a hand (the last step is always a real frame)
    assert valid[..., -1].all() and batch["observation.human.present"][..., -1, :].any(-1).all()

    # policy.forward uses the attached windows, and retrieves the same ones itself without them
    robot_keys = {k: v for k, v in batch.items() if not k.startswith("observation.human.")}
    with_collate, metrics = policy.forward(batch)
    by_itself, _ = policy.forward(robot_keys)
    torch.testing.assert_close(with_collate, by_itself)
    assert "l_ar" in metrics


def test_collate_refuses_a_policy_without_human_branch(make_policy):
    with pytest.raises(ValueError, match="human_branch"):
        RetrievalCollate(make_policy())


def test_ar_and_mean_inference_heads_read_the_retrieved_windows(policy):
    batch = coloured_window(policy, HUMAN_COLOURS[0], HUMAN_TASKS[0], batch_size=2)
    steps = [{k: (v[:, t] if torch.is_tensor(v) else v) for k, v in batch.items()} for t in range(3)]
    actions = {}
    for head in ("state", "ar", "mean"):
        policy.config.inference_head = head
        policy.reset()
        actions[head] = [policy.select_action(step) for step in steps]
    for t in range(3):
        assert actions["ar"][t].shape == (2, 4) and torch.isfinite(actions["ar"][t]).all()
        assert not torch.allclose(actions["ar"][t], actions["state"][t])
        torch.testing.assert_close(actions["mean"][t], (actions["ar"][t] + actions["state"][t]) / 2)


def test_pictures_of_the_map_and_the_retrieved_clips(policy, tmp_path):
    from PIL import Image

    from lerobot_arvrm.pictures import write_pictures

    make_robot_dataset(tmp_path / "robot", episodes=3, frames=6)  # tasks 0, 1, 0
    policy.save_pretrained(tmp_path / "checkpoint")
    written = write_pictures(tmp_path / "checkpoint", tmp_path / "pictures", "local/synthetic", tmp_path / "robot")
    # one retrieval per task, at its first episode's first full window (T = 4: frame 3, 6 + 3)
    assert [p.name for p in written] == ["analogical_map.png", "retrieval_3.png", "retrieval_9.png"]
    for path in written:
        image = np.asarray(Image.open(path).convert("L"))
        assert image.shape[0] > 200 and image.std() > 10  # drawn, not blank


def test_pictures_need_an_ar_checkpoint(make_policy, tmp_path):
    from lerobot_arvrm.pictures import write_pictures

    make_policy().save_pretrained(tmp_path / "checkpoint")
    with pytest.raises(SystemExit, match="human_branch='ar'"):
        write_pictures(tmp_path / "checkpoint", tmp_path / "pictures")
