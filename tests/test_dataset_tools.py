"""LeRobot's own dataset tools (what ``lerobot-edit-dataset`` runs) on a converted human dataset."""

import json
import shutil

import numpy as np
import pytest
from cli import run_cli
from human_synthetic import CONVERTED, TASKS, make_manifest_corpus
from human_synthetic import convert_config as corpus_convert_config
from lerobot.datasets import dataset_tools
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_arvrm.human.convert import ConvertError, convert
from lerobot_arvrm.sidecars import carry_sidecars, main

REPO = "local/human_tools"
KEYPOINTS = "observation.hand_keypoints"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_manifest_corpus(tmp_path_factory.mktemp("corpus"))


def convert_config(corpus, output):
    return corpus_convert_config(corpus, output, repo_id=REPO, resolution=32)


@pytest.fixture(scope="module")
def converted(corpus, tmp_path_factory):
    root = tmp_path_factory.mktemp("converted") / "ds"
    convert(convert_config(corpus, root))
    return root


@pytest.fixture
def dataset(converted, tmp_path):
    """A private copy of the converted dataset (modify_tasks edits in place)."""
    root = tmp_path / "source"
    shutil.copytree(converted, root)
    return LeRobotDataset(REPO, root=root)


def episode_keypoints(ds: LeRobotDataset, episode: int) -> np.ndarray:
    """The stored keypoint rows of one episode, as the data files hold them."""
    rows = ds.hf_dataset.filter(lambda e: e == episode, input_columns="episode_index")
    return np.stack([np.asarray(k, dtype=np.float32) for k in rows[KEYPOINTS]])


def expected_keypoints(corpus, clip: str) -> np.ndarray:
    """A clip's precomputed keypoints with absent hands zero-filled, flattened per frame."""
    keypoints, present = corpus["keypoints"][clip]
    return (keypoints * present[..., None, None]).reshape(len(keypoints), -1)


def test_delete_episodes_keeps_the_other_episodes(corpus, dataset, tmp_path):
    out = dataset_tools.delete_episodes(dataset, [1], output_dir=tmp_path / "deleted", repo_id=REPO)
    loaded = LeRobotDataset(REPO, root=tmp_path / "deleted")
    assert loaded.num_episodes == out.num_episodes == 2
    for episode, clip in enumerate(c for c in CONVERTED if c != CONVERTED[1]):
        np.testing.assert_array_equal(episode_keypoints(loaded, episode), expected_keypoints(corpus, clip))
    assert loaded[0]["task"] == TASKS[CONVERTED[0]]
    assert loaded[len(loaded) - 1]["task"] == TASKS[CONVERTED[2]]


def test_split_gives_loadable_parts(corpus, dataset, tmp_path):
    parts = dataset_tools.split_dataset(dataset, {"train": [0, 2], "val": [1]}, output_dir=tmp_path / "split")
    assert {name: ds.num_episodes for name, ds in parts.items()} == {"train": 2, "val": 1}
    val = LeRobotDataset(f"{REPO}_val", root=tmp_path / "split" / "val")
    np.testing.assert_array_equal(episode_keypoints(val, 0), expected_keypoints(corpus, CONVERTED[1]))


def test_recompute_stats_gives_per_value_statistics(corpus, dataset):
    dataset_tools.recompute_stats(dataset)
    stats = json.loads((dataset.root / "meta" / "stats.json").read_text())
    everything = np.concatenate([expected_keypoints(corpus, clip) for clip in CONVERTED])
    np.testing.assert_allclose(stats[KEYPOINTS]["mean"], everything.mean(axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats[KEYPOINTS]["max"], everything.max(axis=0), rtol=1e-6)


def test_modify_tasks_in_place(dataset):
    dataset_tools.modify_tasks(dataset, episode_tasks={0: "lift the cup"})
    loaded = LeRobotDataset(REPO, root=dataset.root)
    assert loaded[0]["task"] == "lift the cup"
    assert loaded[len(loaded) - 1]["task"] == TASKS[CONVERTED[2]]


def test_lerobot_dataset_viz_saves_an_episode(converted, tmp_path):
    """The viz extra (rerun-sdk) is what lerobot-dataset-viz needs; --save writes the .rrd headless."""
    run_cli(
        "lerobot-dataset-viz", "--repo-id", REPO, "--root", str(converted), "--episode-index", "1",
        "--num-workers", "0", "--save", "1", "--output-dir", str(tmp_path),
    )  # fmt: skip
    assert (tmp_path / "local_human_tools_episode_1.rrd").stat().st_size > 0


def sidecar(root) -> dict:
    return json.loads((root / "meta" / "arvrm_human.json").read_text())


def test_sidecar_follows_its_episodes_through_delete_and_split(corpus, dataset, tmp_path):
    source = sidecar(dataset.root)
    dataset_tools.delete_episodes(dataset, [0], output_dir=tmp_path / "deleted", repo_id=REPO)
    dataset_tools.split_dataset(dataset, {"a": [2], "b": [0, 1]}, output_dir=tmp_path / "split")
    assert not (tmp_path / "deleted" / "meta" / "arvrm_human.json").exists()  # LeRobot drops it
    edited = [tmp_path / "deleted", tmp_path / "split" / "a", tmp_path / "split" / "b"]
    assert main(["--source", str(dataset.root), *map(str, edited)]) == 0

    expected = {"deleted": [1, 2], "a": [2], "b": [0, 1]}
    for root in edited:
        info = sidecar(root)
        assert [e["source_episode_index"] for e in info["episodes"]] == expected[root.name]
        assert [e["clip_id"] for e in info["episodes"]] == [CONVERTED[i] for i in expected[root.name]]
        assert [e["episode_index"] for e in info["episodes"]] == list(range(len(expected[root.name])))
        assert info["edited_from"] == [{"root": str(dataset.root.resolve()), "fingerprint": source["fingerprint"]}]
        assert "fingerprint" not in info and info["skipped"] == source["skipped"]


def test_an_edited_dataset_is_not_taken_for_a_complete_conversion(corpus, dataset, tmp_path):
    out = tmp_path / "deleted"
    dataset_tools.delete_episodes(dataset, [1], output_dir=out, repo_id=REPO)
    carry_sidecars(dataset.root, out)
    with pytest.raises(ConvertError, match="already exists"):
        convert(convert_config(corpus, out))


def test_sidecar_tasks_follow_modify_tasks(dataset):
    dataset_tools.modify_tasks(dataset, episode_tasks={1: "open the top drawer"})
    carry_sidecars(dataset.root, dataset.root)
    assert [e["task"] for e in sidecar(dataset.root)["episodes"]] == [
        TASKS[CONVERTED[0]], "open the top drawer", TASKS[CONVERTED[2]]
    ]


def test_carrying_from_the_wrong_source_is_refused(dataset, tmp_path, capsys):
    dataset_tools.delete_episodes(dataset, [2], output_dir=tmp_path / "two", repo_id=REPO)
    dataset_tools.delete_episodes(dataset, [1, 2], output_dir=tmp_path / "one", repo_id=REPO)
    assert main(["--source", str(tmp_path / "two"), str(tmp_path / "one")]) == 2
    assert "has no arvrm_*.json" in capsys.readouterr().err
    carry_sidecars(dataset.root, tmp_path / "one")
    assert main(["--source", str(tmp_path / "one"), str(tmp_path / "two")]) == 2
    assert "episode 1 of" in (err := capsys.readouterr().err) and "matches no episode of" in err
    assert not (tmp_path / "two" / "meta" / "arvrm_human.json").exists()


def test_the_feature_store_survives_metadata_edits_and_follows_frames_and_tasks(dataset, tiny_vit_dir, monkeypatch):
    """arvrm-carry-sidecars and LeRobot's recompute_stats rewrite meta/ files no stored feature is
    computed from: the store stays valid. New frames or task strings still give a new store."""
    import pandas as pd

    from lerobot_arvrm.model.encoders import FrozenImageEncoder, FrozenTextEncoder
    from lerobot_arvrm.retrieval import store as store_module
    from lerobot_arvrm.retrieval.store import HumanFeatureStore

    text, image = FrozenTextEncoder("offline:minilm"), FrozenImageEncoder(tiny_vit_dir, 32)

    def store():
        return HumanFeatureStore.build_or_load(
            REPO, dataset.root, text, image, image_encoder_spec=tiny_vit_dir, text_encoder_spec="offline:minilm",
            batch_size=4, progress=False,
        )  # fmt: skip

    built = store().directory
    sidecar_before = (dataset.root / "meta" / "arvrm_human.json").stat().st_mtime_ns
    assert main(["--source", str(dataset.root), str(dataset.root)]) == 0  # arvrm-carry-sidecars, in place
    assert (dataset.root / "meta" / "arvrm_human.json").stat().st_mtime_ns != sidecar_before
    stats_before = (dataset.root / "meta" / "stats.json").stat().st_mtime_ns
    dataset_tools.recompute_stats(LeRobotDataset(REPO, root=dataset.root))
    assert (dataset.root / "meta" / "stats.json").stat().st_mtime_ns != stats_before
    real_build = store_module._build
    monkeypatch.setattr(store_module, "_build", lambda *a, **k: pytest.fail("the store was built again"))
    assert store().directory == built

    monkeypatch.setattr(store_module, "_build", real_build)
    [data_file] = sorted((dataset.root / "data").rglob("*.parquet"))[:1]
    frames = pd.read_parquet(data_file)
    # one frame's keypoints changed, as a re-estimation would change them
    frames[KEYPOINTS] = [k + 0.01 * (i == 0) for i, k in enumerate(frames[KEYPOINTS])]
    frames.to_parquet(data_file)
    after_frames = store().directory
    assert after_frames != built and not built.exists()

    tasks_file = dataset.root / "meta" / "tasks.parquet"
    tasks = pd.read_parquet(tasks_file)
    tasks.index = [f"{t}, slowly" for t in tasks.index]
    tasks.to_parquet(tasks_file)
    after_tasks = store()
    assert after_tasks.directory not in (built, after_frames) and all(t.endswith(", slowly") for t in after_tasks.tasks)
