"""arvrm-fewshot-split: deterministic per-task episode fractions, usable by lerobot-train."""

import json

import numpy as np
import pytest

from lerobot_arvrm.envs.fewshot import (
    FewShotError,
    fewshot_split,
    main,
    materialize_split,
    select_episodes,
    split_path,
)

# Interleaved, unequal tasks: 10 x "open", 5 x "push", 1 x "reach" (episode 15).
EPISODE_TASKS = ["open the drawer", "push the puck"] * 5 + ["open the drawer"] * 5 + ["reach the goal"]
FRAMES = 3


def by_task() -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, t in enumerate(EPISODE_TASKS):
        out.setdefault(t, []).append(i)
    return out


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    """16 episodes of 3 frames; observation.state[0] is the episode index, to trace frames back."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("fewshot") / "ds"
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["episode", "frame"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
    }
    ds = LeRobotDataset.create(repo_id="local/fewshot", fps=10, features=features, root=root, use_videos=False)
    for ep, task in enumerate(EPISODE_TASKS):
        for t in range(FRAMES):
            state = np.array([ep, t], dtype=np.float32)
            ds.add_frame({"observation.state": state, "action": state * 0.5, "task": task})
        ds.save_episode()
    ds.finalize()
    return root


def test_size_per_task_and_at_least_one_each():
    split = select_episodes(by_task(), fraction=0.1, seed=0)
    sizes = {t: len(e) for t, e in split.per_task.items()}
    # round(0.1 * 10) = 1, round(0.1 * 5) = round(0.5) = 1 (halves up), and never 0
    assert sizes == {"open the drawer": 1, "push the puck": 1, "reach the goal": 1}
    assert split.totals == {"open the drawer": 10, "push the puck": 5, "reach the goal": 1}
    assert {t: len(e) for t, e in select_episodes(by_task(), 0.25, 0).per_task.items()} == {
        "open the drawer": 3,  # 2.5 rounds up: exact decimal arithmetic, not float
        "push the puck": 1,
        "reach the goal": 1,
    }
    assert select_episodes(by_task(), 1.0, 0).episodes == list(range(16))
    for s in range(20):
        split = select_episodes(by_task(), 0.3, s)
        for task, eps in split.per_task.items():
            assert set(eps) <= set(by_task()[task])  # each task's picks are its own episodes
        assert split.episodes == sorted(set(split.episodes))


def test_deterministic_seeded_and_nested():
    a, b = select_episodes(by_task(), 0.3, seed=1), select_episodes(by_task(), 0.3, seed=1)
    assert a == b and a.episodes == b.episodes
    # pinned: the rule is a sha256 ranking, identical on every platform and library version
    assert select_episodes(by_task(), 0.3, seed=0).per_task == {
        "open the drawer": [0, 10, 13],
        "push the puck": [3, 5],
        "reach the goal": [15],
    }
    choices = {tuple(select_episodes(by_task(), 0.3, seed=s).episodes) for s in range(10)}
    assert len(choices) > 1  # the seed matters
    for s in range(10):
        small, large = select_episodes(by_task(), 0.1, s), select_episodes(by_task(), 0.5, s)
        assert set(small.episodes) <= set(large.episodes)  # 10% split inside the 50% split


@pytest.mark.parametrize("fraction", [0, -0.1, 1.5, float("nan")])
def test_bad_fraction_is_refused(fraction):
    with pytest.raises(FewShotError, match=r"--fraction must be"):
        select_episodes(by_task(), fraction, 0)


def test_cli_prints_the_list_and_records_it(dataset_root, capsys):
    assert main(["--root", str(dataset_root), "--fraction", "0.3", "--seed", "0"]) == 0
    out, err = capsys.readouterr()
    expected = select_episodes(by_task(), 0.3, 0)
    assert out == "[0,3,5,10,13,15]\n" == expected.cli_value + "\n"
    assert "3/10    open the drawer" in err and "6 of 16 episodes" in err
    path = dataset_root / "meta" / "fewshot_0.3_seed0.json"
    assert path == split_path(dataset_root, 0.3, 0)
    record = json.loads(path.read_text())
    assert record["episodes"] == expected.episodes and record["fraction"] == 0.3 and record["seed"] == 0
    assert record["tasks"]["push the puck"] == {"total": 5, "episodes": [3, 5]}
    assert record["lerobot_train_arg"] == "--dataset.episodes=[0,3,5,10,13,15]"
    # same arguments, same answer; the dataset's tasks are grouped like the synthetic ones
    assert fewshot_split(dataset_root, 0.3, 0) == expected


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["--root", str(tmp_path), "--fraction", "0.1"]) == 2
    assert "is not a LeRobotDataset (no meta/info.json)" in capsys.readouterr().err
    assert not (tmp_path / "meta").exists()


def test_training_data_loads_with_the_split(dataset_root):
    """The printed list, parsed by lerobot-train's config, gives a dataset and sampler of those episodes."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_train_eval_datasets
    from lerobot.datasets.sampler import EpisodeAwareSampler

    split = fewshot_split(dataset_root, 0.3, 0)
    cfg = draccus.parse(
        TrainPipelineConfig,
        args=[
            "--dataset.repo_id=local/fewshot",
            f"--dataset.root={dataset_root}",
            f"--dataset.episodes={split.cli_value}",
            "--policy.type=act",
        ],
    )
    assert cfg.dataset.episodes == split.episodes
    dataset, eval_dataset = make_train_eval_datasets(cfg)
    assert eval_dataset is None
    assert dataset.num_episodes == len(split.episodes) and len(dataset) == FRAMES * len(split.episodes)
    sampler = EpisodeAwareSampler(  # built as lerobot_train.py builds it
        dataset.meta.episodes["dataset_from_index"],
        dataset.meta.episodes["dataset_to_index"],
        episode_indices_to_use=dataset.episodes,
        shuffle=True,
        absolute_to_relative_idx=dataset.absolute_to_relative_idx,
    )
    items = [dataset[i] for i in sampler]
    assert len(items) == len(dataset)
    assert {int(it["episode_index"]) for it in items} == set(split.episodes)
    for it in items:  # the frame data is the episode's own
        assert int(it["observation.state"][0]) == int(it["episode_index"])
        assert it["task"] == EPISODE_TASKS[int(it["episode_index"])]


def test_materialized_dataset_has_only_the_split_and_its_own_stats(dataset_root, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "fewshot"
    assert main(["--root", str(dataset_root), "--fraction", "0.3", "--output-root", str(out)]) == 0
    capsys.readouterr()
    split = select_episodes(by_task(), 0.3, 0)
    ds = LeRobotDataset("local/fewshot", root=out)
    assert ds.num_episodes == len(split.episodes) and len(ds) == FRAMES * len(split.episodes)
    source_eps = [int(ds[i]["observation.state"][0]) for i in range(0, len(ds), FRAMES)]
    assert source_eps == split.episodes  # renumbered 0..K-1, original order
    assert [ds[i]["task"] for i in range(0, len(ds), FRAMES)] == [EPISODE_TASKS[e] for e in split.episodes]
    mean = np.asarray(ds.meta.stats["observation.state"]["mean"]).ravel()
    assert mean[0] == pytest.approx(np.mean(split.episodes))  # stats of the kept episodes only
    record = json.loads((out / "meta" / "fewshot_source.json").read_text())
    assert record["episodes"] == split.episodes and record["source_root"] == str(dataset_root.resolve())
    assert not list(tmp_path.glob(".*fewshot-tmp"))

    with pytest.raises(FewShotError, match="already exists"):
        materialize_split(dataset_root, split, out)
    with pytest.raises(FewShotError, match="keeps all episodes"):
        materialize_split(dataset_root, select_episodes(by_task(), 1.0, 0), tmp_path / "all")


@pytest.mark.slow
def test_lerobot_train_with_the_printed_episode_list(tmp_path, tiny_vit_dir):
    """The documented use: EPISODES=$(arvrm-fewshot-split ...); lerobot-train --dataset.episodes="$EPISODES"."""
    import subprocess

    from cli import BIN, run_cli, tiny_policy_args
    from synthetic import make_robot_dataset

    root = tmp_path / "dataset"
    make_robot_dataset(root, episodes=8, frames=10)  # two tasks, alternating
    episodes = subprocess.run(
        [str(BIN / "arvrm-fewshot-split"), "--root", str(root), "--fraction", "0.25", "--seed", "0"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    listed = json.loads(episodes)
    assert len(listed) == 2 and len({e % 2 for e in listed}) == 2  # one episode of each task
    log = run_cli(
        "lerobot-train", *tiny_policy_args(tiny_vit_dir), "--dataset.repo_id=local/synthetic",
        f"--dataset.root={root}", f"--dataset.episodes={episodes}", "--batch_size=4",
        "--num_workers=0", "--steps=2", "--wandb.enable=false", f"--output_dir={tmp_path / 'train'}",
    )  # fmt: skip
    assert "dataset.num_episodes=2" in log
