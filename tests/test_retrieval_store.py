"""The per-frame feature store of a human dataset, and the windows gathered from it."""

import numpy as np
import pytest
import torch
from conftest import IMAGE_SIZE
from synthetic import HUMAN_TASKS, make_human_dataset

from lerobot_arvrm.model.encoders import FrozenImageEncoder, FrozenTextEncoder
from lerobot_arvrm.retrieval import store as store_module
from lerobot_arvrm.retrieval.store import HumanFeatureStore

FRAMES = 6


@pytest.fixture(scope="module")
def encoders(tiny_vit_dir):
    return FrozenTextEncoder("offline:minilm"), FrozenImageEncoder(tiny_vit_dir, IMAGE_SIZE)


@pytest.fixture
def human_root(tmp_path):
    make_human_dataset(tmp_path / "human", episodes=3, frames=FRAMES)
    return tmp_path / "human"


def build(root, encoders, tiny_vit_dir):
    text, image = encoders
    return HumanFeatureStore.build_or_load(
        "local/human", root, text, image, image_encoder_spec=tiny_vit_dir, text_encoder_spec="offline:minilm",
        batch_size=4, progress=False,
    )


def test_store_holds_every_frame_with_its_episode_and_task(human_root, encoders, tiny_vit_dir):
    store = build(human_root, encoders, tiny_vit_dir)
    assert len(store) == 3 * FRAMES
    np.testing.assert_array_equal(store.episode[:, 0], np.repeat([0, 1, 2], FRAMES))
    np.testing.assert_array_equal(store.episode[FRAMES, 1:], [FRAMES, 2 * FRAMES])
    assert [store.tasks[i] for i in store.text_id[::FRAMES]] == list(HUMAN_TASKS)
    torch.testing.assert_close(
        torch.from_numpy(store.text_embeddings), encoders[0](list(store.tasks)).float()
    )
    # Frame features are the image encoder's output for the stored frame (float16).
    frame = torch.tensor([230, 40, 40], dtype=torch.float32).view(1, 3, 1, 1).expand(1, 3, IMAGE_SIZE, IMAGE_SIZE) / 255
    cls, _ = encoders[1](frame)
    torch.testing.assert_close(torch.from_numpy(store.cls[0].astype(np.float32)), cls[0], atol=2e-3, rtol=2e-3)
    np.testing.assert_allclose(store.keypoints[FRAMES + 2, 1, 0, 0], 0.1 + 0.02, rtol=1e-6)
    np.testing.assert_array_equal(store.present[:2], [[True, True], [False, True]])


def test_windows_are_padded_at_the_clip_start_and_stop_at_its_end(human_root, encoders, tiny_vit_dir):
    store = build(human_root, encoders, tiny_vit_dir)
    window = 4
    # frame 1 of episode 1 (2 steps into the clip) and the last frame of episode 0
    w = store.windows(np.array([[FRAMES + 1, FRAMES - 1]]), window, np.array([[0.5, 0.25]]))
    assert w.keypoints.shape == (1, 2, window, 2, 21, 3) and w.patches.shape[:4] == (1, 2, window, 1)
    assert w.step_valid[0, 0].tolist() == [False, False, True, True]
    assert w.step_valid[0, 1].all()
    assert not w.present[0, 0, :2].any() and (w.keypoints[0, 0, :2] == 0).all() and (w.cls[0, 0, :2] == 0).all()
    torch.testing.assert_close(w.keypoints[0, 0, 3, 1, 0, 0], torch.tensor(0.11))
    # The next step of the clip's last frame is past its end: no replay target there.
    assert w.next_present[0, 1, -1].tolist() == [False, False]
    torch.testing.assert_close(w.next_keypoints[0, 1, -2], w.keypoints[0, 1, -1])
    assert w.text_embedding.shape == (1, 2, store.text_embeddings.shape[1])
    assert w.frame_index.tolist() == [[FRAMES + 1, FRAMES - 1]] and w.scores.tolist() == [[0.5, 0.25]]


def test_store_is_built_once_and_reused(human_root, encoders, tiny_vit_dir, monkeypatch):
    first = build(human_root, encoders, tiny_vit_dir)

    def no_encoding(*args, **kwargs):
        raise AssertionError("the store was rebuilt")

    monkeypatch.setattr(store_module, "_encode_chunk", no_encoding)
    again = build(human_root, encoders, tiny_vit_dir)
    assert again.directory == first.directory


def test_features_of_another_encoder_precision_get_their_own_store(human_root, tiny_vit_dir):
    text = FrozenTextEncoder("offline:minilm")
    stores = {}
    for precision in ("fp32", "bf16"):
        image = FrozenImageEncoder(tiny_vit_dir, IMAGE_SIZE, precision=precision)
        stores[precision] = build(human_root, (text, image), tiny_vit_dir)
    assert stores["fp32"].directory != stores["bf16"].directory
    assert stores["bf16"].spec["encoder_dtype"] == "torch.bfloat16"


def test_a_killed_build_resumes_from_its_finished_chunks(human_root, encoders, tiny_vit_dir, monkeypatch, tmp_path):
    monkeypatch.setattr(store_module, "CHUNK_FRAMES", 5)
    real_encode = store_module._encode_chunk
    calls = []

    def dies_on_third_chunk(*args, **kwargs):
        calls.append(args[2])
        if len(calls) == 3:
            raise KeyboardInterrupt  # as if killed mid-build
        return real_encode(*args, **kwargs)

    monkeypatch.setattr(store_module, "_encode_chunk", dies_on_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        build(human_root, encoders, tiny_vit_dir)
    assert not list((human_root / "arvrm_features").glob("[!.]*"))  # no half-built store is visible
    calls.clear()
    resumed = build(human_root, encoders, tiny_vit_dir)
    assert [r.start for r in calls] == [10, 15]  # chunks 0 and 1 were kept

    make_human_dataset(tmp_path / "fresh", episodes=3, frames=FRAMES)
    monkeypatch.setattr(store_module, "_encode_chunk", real_encode)
    fresh = build(tmp_path / "fresh", encoders, tiny_vit_dir)
    for name in store_module.ARRAYS:
        np.testing.assert_array_equal(getattr(resumed, name), getattr(fresh, name), err_msg=name)


def test_a_robot_dataset_is_refused_with_the_fix(tmp_path, encoders, tiny_vit_dir):
    from synthetic import make_robot_dataset

    make_robot_dataset(tmp_path / "robot", episodes=1, frames=3)
    text, image = encoders
    with pytest.raises(ValueError, match="arvrm-convert-human"):
        HumanFeatureStore.build_or_load(
            "local/synthetic", tmp_path / "robot", text, image, image_encoder_spec=tiny_vit_dir,
            text_encoder_spec="offline:minilm", progress=False,
        )


def test_store_follows_task_strings_edited_in_place(human_root, encoders, tiny_vit_dir):
    """Task strings rewritten in place, as LeRobot's modify_tasks does (which cannot rewrite this
    dataset's multi-dimensional keypoint column, so meta/tasks.parquet is edited directly)."""
    import pandas as pd

    text, image = encoders
    first = build(human_root, encoders, tiny_vit_dir)
    other_encoders = HumanFeatureStore.build_or_load(
        "local/human", human_root, text, image, image_encoder_spec=tiny_vit_dir, text_encoder_spec="another text encoder",
        batch_size=4, progress=False,
    )
    tasks_file = human_root / "meta" / "tasks.parquet"
    tasks = pd.read_parquet(tasks_file)
    tasks.index = [("wipe the whole table" if t == HUMAN_TASKS[0] else t) for t in tasks.index]
    tasks.to_parquet(tasks_file)

    again = build(human_root, encoders, tiny_vit_dir)
    assert again.directory != first.directory
    assert "wipe the whole table" in again.tasks and HUMAN_TASKS[0] not in again.tasks
    torch.testing.assert_close(torch.from_numpy(again.text_embeddings), text(list(again.tasks)).float())
    # the superseded store is deleted; the store of other encoders is not superseded by it
    assert not first.directory.exists() and other_encoders.directory.is_dir()


def test_new_encoder_weights_under_the_same_spec_get_their_own_store(human_root, encoders, tiny_vit_dir, tmp_path):
    """A spec names a directory (or a package) whose weights can change: the store follows the weights."""
    from transformers import ViTMAEModel

    text, _ = encoders
    vit = tmp_path / "vit"
    model = ViTMAEModel.from_pretrained(tiny_vit_dir)

    def store():
        model.save_pretrained(vit)
        return HumanFeatureStore.build_or_load(
            "local/human", human_root, text, FrozenImageEncoder(str(vit), IMAGE_SIZE), image_encoder_spec=str(vit),
            text_encoder_spec="offline:minilm", progress=False,
        )  # fmt: skip

    first = store()
    with torch.no_grad():
        model.embeddings.patch_embeddings.projection.weight.mul_(2.0)  # trained on, saved to the same directory
    second = store()
    assert second.directory != first.directory and not first.directory.exists()  # the old weights' store is superseded
    assert not np.allclose(np.asarray(second.patches), np.asarray(first.patches))
