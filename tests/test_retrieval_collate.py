"""Retrieval of human windows for robot samples: the collate, and the same inside policy.forward."""

import json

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
    # 18 human windows against the default shortlist of 1000, without a language margin:
    # language would hardly count.
    policy.config.retrieval_language_margin = None
    with caplog.at_level("WARNING", logger="lerobot_arvrm.retrieval.source"):
        policy.human_source()
    assert "covers all" in caplog.text and "--policy.retrieval_shortlist" in caplog.text
    for shortlist, margin in ((4, None), (1000, 0.02)):  # a smaller shortlist, or a margin, lets language count
        caplog.clear()
        policy.config.retrieval_shortlist, policy.config.retrieval_language_margin = shortlist, margin
        policy._human_source = None
        with caplog.at_level("WARNING", logger="lerobot_arvrm.retrieval.source"):
            policy.human_source()
        assert "covers all" not in caplog.text, (shortlist, margin)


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


def test_random_retrieval_ignores_the_query_and_draws_from_its_own_stream(tiny_vit_dir, human_root):
    """The random-retrieval control: J windows uniform over the retrievable ones, the same for one
    seed, whatever the instruction and frames, and the global random stream untouched."""

    def random_policy(seed: int) -> ARVRMPolicy:
        torch.manual_seed(seed)
        config = small_config(
            tiny_vit_dir, cameras=("observation.image",), human_branch="ar", human_root=str(human_root),
            human_repo_id="local/human", allow_untrained_keypoint_modules=True, retrieval_mode="random",
        )  # fmt: skip
        return ARVRMPolicy(config).eval()

    policy = random_policy(0)
    queries = [coloured_window(policy, HUMAN_COLOURS[e], HUMAN_TASKS[e], batch_size=4) for e in range(3)]
    stream = torch.get_rng_state()
    drawn = [policy.retrieve_human_windows(q).frame_index for q in queries]
    assert torch.equal(torch.get_rng_state(), stream)
    again = random_policy(0)
    assert all(torch.equal(again.retrieve_human_windows(q).frame_index, d) for q, d in zip(queries, drawn))
    frames = torch.cat([d.flatten() for d in drawn])
    # 24 draws over 3 clips: the query's own clip (the similarity search's every pick) is not preferred
    clips = frames // HUMAN_FRAMES
    assert len(set(clips.tolist())) == 3
    own = sum(int((d // HUMAN_FRAMES == e).sum()) for e, d in enumerate(drawn))
    assert own < len(frames) * 0.7
    assert not torch.equal(random_policy(1).retrieve_human_windows(queries[0]).frame_index, drawn[0])


def test_random_retrieval_needs_a_human_branch(make_policy):
    with pytest.raises(ValueError, match="retrieval_mode='random' chooses the human windows"):
        make_policy(retrieval_mode="random")


def write_oracle_truth(human_root, corpus_root):
    """Ground truth for make_human_dataset's 4 episodes: two drawer videos, each cut into a clip of
    its opening (from 0 s) and one of its closing (from 2 s); 6 frames at 3 fps per clip."""
    import json

    actions = [
        {"performs": "drawer-open", "name": "open", "start_sec": 0.0, "contact_sec": 0.5, "release_sec": 1.5, "end_sec": 1.9},
        {"performs": "drawer-close", "name": "close", "start_sec": 2.0, "contact_sec": 2.5, "release_sec": 3.5, "end_sec": 3.9},
    ]
    videos = ["0000-a", "0000-b"]
    corpus_root.mkdir(parents=True, exist_ok=True)
    (corpus_root / "ego4d.json").write_text(json.dumps(
        {"version": "v2", "videos": [{"video_uid": v, "arvrm_corpus": {"task": "drawer-open", "actions": actions}} for v in videos]}
    ))  # fmt: skip
    episodes = [
        {"episode_index": e, "video": f"/corpus/v2/full_scale/{videos[e // 2]}.mp4", "start_sec": 2.0 * (e % 2)}
        for e in range(4)
    ]
    (human_root / "meta" / "arvrm_human.json").write_text(json.dumps({"fps": 3, "episodes": episodes}))


def test_oracle_retrieval_returns_the_task_s_action_at_the_robot_s_progress(tiny_vit_dir, tmp_path):
    from types import SimpleNamespace

    from lerobot_arvrm.envs.paraphrases import training_instruction
    from lerobot_arvrm.retrieval.oracle import OracleError

    human_root, corpus_root = tmp_path / "human", tmp_path / "corpus"
    make_human_dataset(human_root, episodes=4, frames=HUMAN_FRAMES)
    write_oracle_truth(human_root, corpus_root)
    config = small_config(
        tiny_vit_dir, cameras=("observation.image",), human_branch="ar", human_root=str(human_root),
        human_repo_id="local/human", allow_untrained_keypoint_modules=True, retrieval_mode="oracle",
        oracle_corpus_root=str(corpus_root),
    )  # fmt: skip
    robot_meta = SimpleNamespace(episodes={"episode_index": [7, 8], "dataset_from_index": [0, 10], "length": [10, 6]})
    policy = ARVRMPolicy(config, dataset_meta=robot_meta).eval()

    def windows(task: str, episode: int, frame: int):
        batch = random_batch(policy.config, batch_size=1)
        first = robot_meta.episodes["dataset_from_index"][episode - 7]
        batch.update(task=[training_instruction(task)], episode_index=torch.tensor([episode]), index=torch.tensor([first + frame]))
        return policy.retrieve_human_windows(batch).frame_index[0]

    # progress 4/9 = 0.44: both opening clips (episodes 0 and 2, rows 0-5 and 12-17), at their
    # frame 2 (t = 0.67 s, 0.67 / 1.5 = 0.44 of the way to the release)
    assert sorted(windows("drawer-open-v3", 7, 4).tolist()) == [2, 14]
    # the closing clips (episodes 1 and 3) at progress 4/5 = 0.8: their frame 4 (t = 3.33 s, 0.89) is the nearest
    assert sorted(windows("drawer-close-v3", 8, 4).tolist()) == [6 + 4, 18 + 4]
    # A collected dataset's task ends at its first success, not its last frame: episode 8 succeeded at
    # step 2, so its frame 2 is progress 1 (the release; frame 4 of the clips, 0.89, is the nearest).
    robot_root = tmp_path / "robot"
    (robot_root / "meta").mkdir(parents=True)
    (robot_root / "meta" / "arvrm_collect.json").write_text(
        json.dumps({"episodes": [{"episode_index": 8, "first_success_step": 2, "length": 6}]})
    )
    robot_meta.root = robot_root
    policy = ARVRMPolicy(config, dataset_meta=robot_meta).eval()
    assert sorted(windows("drawer-close-v3", 8, 2).tolist()) == [6 + 4, 18 + 4]
    assert sorted(windows("drawer-close-v3", 8, 1).tolist()) == [6 + 2, 18 + 2]  # 0.5: frame 2 (0.44)
    with pytest.raises(OracleError, match="no human clip of the corpus shows 'button-press-topdown-v3'"):
        windows("button-press-topdown-v3", 7, 0)
    batch = random_batch(policy.config, batch_size=1)
    batch.update(task=["open the drawer please"], episode_index=torch.tensor([7]), index=torch.tensor([0]))
    with pytest.raises(OracleError, match="not the training instruction of a Meta-World task"):
        policy.retrieve_human_windows(batch)


def test_phase_weighted_retrieval_places_each_sample_in_its_episode(tiny_vit_dir, tmp_path):
    from types import SimpleNamespace

    human_root = tmp_path / "human"
    make_human_dataset(human_root, episodes=4, frames=HUMAN_FRAMES)
    # No language margin: every clip is shortlisted (18 windows), so the nearest phase is any clip's.
    fields = dict(cameras=("observation.image",), human_branch="ar", human_root=str(human_root), human_repo_id="local/human",
                  allow_untrained_keypoint_modules=True, retrieval_language_margin=None)  # fmt: skip
    robot_meta = SimpleNamespace(episodes={"episode_index": [7, 8], "dataset_from_index": [0, 10], "length": [10, 6]})
    # A weight far above language and vision (each at most 1): the phase alone decides.
    policy = ARVRMPolicy(small_config(tiny_vit_dir, retrieval_phase_weight=100.0, **fields), dataset_meta=robot_meta).eval()
    index = policy.human_source().index
    retrievable = index.units_by_text

    def best_window_progress(episode: int, frame: int) -> float:
        batch = random_batch(policy.config, batch_size=1)
        first = robot_meta.episodes["dataset_from_index"][episode - 7]
        batch.update(episode_index=torch.tensor([episode]), index=torch.tensor([first + frame]))
        return index.frame_progress[policy.retrieve_human_windows(batch).frame_index[0, 0]].item()

    for episode, frame, progress in ((7, 0, 0.0), (7, 6, 6 / 9), (8, 5, 1.0)):  # frame / its episode's last frame
        nearest = (index.frame_progress[retrievable] - progress).abs().min().item()
        assert abs(best_window_progress(episode, frame) - progress) == pytest.approx(nearest, abs=1e-6), (episode, frame)
    with pytest.raises(ValueError, match="needs the robot dataset's episodes"):
        ARVRMPolicy(small_config(tiny_vit_dir, retrieval_phase_weight=1.0, **fields)).eval().retrieve_human_windows(
            {**random_batch(policy.config, batch_size=1), "episode_index": torch.tensor([7]), "index": torch.tensor([0])})
    with pytest.raises(ValueError, match="inference_head='state'"):
        small_config(tiny_vit_dir, retrieval_phase_weight=1.0, inference_head="ar", **fields)


def test_oracle_retrieval_needs_its_corpus_and_acts_with_the_state_head(tiny_vit_dir, human_root, tmp_path):
    fields = dict(human_branch="ar", human_root=str(human_root), allow_untrained_keypoint_modules=True)
    with pytest.raises(ValueError, match="pass --policy.oracle_corpus_root"):
        small_config(tiny_vit_dir, retrieval_mode="oracle", **fields)
    with pytest.raises(ValueError, match="oracle retrieval is a training control"):
        small_config(tiny_vit_dir, retrieval_mode="oracle", oracle_corpus_root=str(tmp_path), inference_head="ar", **fields)
    with pytest.raises(FileNotFoundError, match="no ego4d.json there"):
        ARVRMPolicy(small_config(tiny_vit_dir, retrieval_mode="oracle", oracle_corpus_root=str(tmp_path), **fields))
