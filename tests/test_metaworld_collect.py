"""arvrm-collect-metaworld: dataset format vs the arvrm_metaworld env, errors, resume after a kill."""

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

pytest.importorskip("metaworld")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from lerobot.envs.factory import make_env  # noqa: E402
from lerobot.envs.metaworld import TASK_DESCRIPTIONS  # noqa: E402
from lerobot.envs.utils import env_to_policy_features, preprocess_observation  # noqa: E402
from lerobot.utils.feature_utils import dataset_to_policy_features  # noqa: E402

from lerobot_arvrm.envs.metaworld_collect import (  # noqa: E402
    CollectConfig,
    CollectError,
    collect,
    env_flags,
    main,
    rendered_look,
)
from lerobot_arvrm.envs.metaworld_env import ArvrmMetaworldEnvConfig  # noqa: E402

TASK = "reach-v3"
RES = 64
REPO = "local/mw_test"


def _cfg(root, **kw) -> CollectConfig:
    base = dict(
        tasks=TASK, episodes_per_task=2, seed=0, resolution=RES, root=root, repo_id=REPO, video=False, progress=False
    )
    base.update(kw)
    return CollectConfig(**base)


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 1 task x 2 episodes collection at 64x64 (PNG images, lossless)."""
    root = tmp_path_factory.mktemp("ref") / "ds"
    result = collect(_cfg(root))
    return root, result


def _all_items(ds):
    return [ds[i] for i in range(len(ds))]


def test_dataset_matches_env_observations(reference):
    root, result = reference
    assert result.num_episodes == 2 and result.tasks[TASK].episodes == 2
    assert not (root.parent / f".{root.name}.collect-work").exists()
    ds = LeRobotDataset(REPO, root=root)
    assert ds.meta.fps == 80 and ds.meta.robot_type == "sawyer" and ds.num_episodes == 2
    assert ds.meta.info["codebase_version"] == "v3.0"

    # the features a policy gets from the dataset == the ones lerobot-eval builds from the env config
    env_cfg = ArvrmMetaworldEnvConfig(task=TASK, observation_height=RES, observation_width=RES)
    ds_feats = {
        k: (v.type, tuple(v.shape))
        for k, v in dataset_to_policy_features(ds.meta.features).items()
        if k.startswith("observation.") or k == "action"
    }
    env_feats = {k: (v.type, tuple(v.shape)) for k, v in env_to_policy_features(env_cfg).items()}
    assert ds_feats == env_feats

    # episode 0 starts exactly where the env starts with that episode's seed
    info = json.loads((root / "meta" / "arvrm_collect.json").read_text())
    ep0 = info["episodes"][0]
    assert (ep0["attempt"], ep0["seed"]) == (0, 0)
    envs = make_env(env_cfg, n_envs=1)
    vec = envs[TASK][0]
    try:
        obs, _ = vec.reset(seed=[ep0["seed"]])
        batch = preprocess_observation(obs)
        task_description = list(vec.call("task_description"))[0]
    finally:
        vec.close()
    item = ds[0]
    assert set(batch) == {"observation.image", "observation.state"}
    for key, value in batch.items():
        assert item[key].dtype == value.dtype == torch.float32, key
        assert tuple(item[key].shape) == tuple(value.shape[1:]), key
        assert torch.equal(item[key], value[0]), key  # PNG storage is lossless: same pixels, same state
    assert item["observation.image"].shape == (3, RES, RES)
    assert item["action"].dtype == torch.float32 and item["action"].shape == (4,)
    assert item["task"] == task_description == TASK_DESCRIPTIONS[TASK]

    items = _all_items(ds)
    actions = torch.stack([it["action"] for it in items])
    assert actions.abs().max() <= 1.0
    # episodes end post_success_steps (10) steps after the first success
    for ep in info["episodes"]:
        frames = [it for it in items if int(it["episode_index"]) == ep["episode_index"]]
        assert len(frames) == ep["length"] == ep["first_success_step"] + 11
        succ = [bool(f["next.success"]) for f in frames]
        assert succ[ep["first_success_step"]] and not any(succ[: ep["first_success_step"]])
        assert bool(frames[-1]["next.done"]) and not any(bool(f["next.done"]) for f in frames[:-1])
    assert info["tasks"][TASK]["success_rate"] == 1.0


def test_video_storage(tmp_path):
    root = tmp_path / "vid"
    collect(_cfg(root, episodes_per_task=1, video=True))
    ds = LeRobotDataset(REPO, root=root)
    assert ds.meta.features["observation.image"]["dtype"] == "video"
    assert ds.meta.video_keys == ["observation.image"]
    img = ds[0]["observation.image"]
    assert img.shape == (3, RES, RES) and img.dtype == torch.float32


def _first_frame(env_cfg: ArvrmMetaworldEnvConfig, seed: int) -> torch.Tensor:
    vec = make_env(env_cfg, n_envs=1)[TASK][0]
    try:
        obs, _ = vec.reset(seed=[seed])
    finally:
        vec.close()
    return preprocess_observation(obs)["observation.image"][0]


def test_the_recorded_look_renders_the_datasets_frames(tmp_path, capsys):
    """Data collected with anti-aliasing (not the env's default) is evaluated on its own look."""
    root = tmp_path / "msaa"
    main(["--tasks", TASK, "--episodes-per-task", "2", "--resolution", str(RES), "--multisamples", "4",
          "--root", str(root), "--repo-id", REPO, "--no-video", "--no-progress"])  # fmt: skip
    look = rendered_look(root)
    assert look == {"observation_height": RES, "observation_width": RES, "camera_name": "corner2",
                    "shadows": False, "multisamples": 4, "reflections": False}  # fmt: skip
    assert " ".join(env_flags(look)) in capsys.readouterr().out  # the summary tells lerobot-eval users

    frame = LeRobotDataset(REPO, root=root)[0]["observation.image"]
    assert torch.equal(_first_frame(ArvrmMetaworldEnvConfig(task=TASK, **look), seed=0), frame)
    # the env's defaults (what evaluation used regardless of the data) render other pixels
    defaults = ArvrmMetaworldEnvConfig(task=TASK, observation_height=RES, observation_width=RES)
    assert not torch.equal(_first_frame(defaults, seed=0), frame)
    assert rendered_look(tmp_path) is None  # not a collected dataset

    # a copy edited by LeRobot's own tool and given its sidecars back has the same look
    from lerobot.datasets import dataset_tools

    from lerobot_arvrm.sidecars import carry_sidecars

    dataset_tools.delete_episodes(LeRobotDataset(REPO, root=root), [1], output_dir=tmp_path / "edited", repo_id=REPO)
    carry_sidecars(root, tmp_path / "edited")
    assert rendered_look(tmp_path / "edited") == look


def test_unknown_task_fails_clearly(tmp_path, capsys):
    with pytest.raises(CollectError, match=r"Unknown Meta-World task name\(s\): 'pick-nose-v3'.*mt10.*reach-v3"):
        collect(_cfg(tmp_path / "x", tasks="reach-v3,pick-nose-v3"))
    assert not (tmp_path / "x").exists() and not any(tmp_path.iterdir())
    rc = main(["--tasks", "pick-nose-v3", "--root", str(tmp_path / "y"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "pick-nose-v3" in err and "Valid tasks" in err and "assembly-v3" in err


def test_existing_output_dir(reference, tmp_path):
    root, _ = reference
    # same arguments: reported as complete, nothing recomputed
    again = collect(_cfg(root))
    assert again.already_complete and again.num_episodes == 2
    # other arguments: refused, the dataset is untouched
    with pytest.raises(CollectError, match=r"already exists.*episodes_per_task: 2 \(there\) != 3 \(now\)"):
        collect(_cfg(root, episodes_per_task=3))
    assert LeRobotDataset(REPO, root=root).num_episodes == 2
    # a foreign directory
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hi")
    for overwrite in (False, True):  # --overwrite replaces only this tool's own output
        with pytest.raises(CollectError, match="not an arvrm-collect-metaworld output"):
            collect(_cfg(foreign, overwrite=overwrite))
    assert (foreign / "notes.txt").exists()
    # --overwrite rebuilds its own output made with other arguments
    own = tmp_path / "own"
    collect(_cfg(own, episodes_per_task=1))
    res = collect(_cfg(own, episodes_per_task=1, post_success_steps=2, overwrite=True))
    assert res.num_episodes == 1 and not res.already_complete
    assert json.loads((own / "meta" / "arvrm_collect.json").read_text())["fingerprint"]["post_success_steps"] == 2


def _assert_same_dataset(a: Path, b: Path):
    da, db = LeRobotDataset(REPO, root=a), LeRobotDataset(REPO, root=b)
    assert da.num_episodes == db.num_episodes and len(da) == len(db)
    for x, y in zip(_all_items(da), _all_items(db), strict=True):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert torch.equal(x[k], y[k]), k
            else:
                assert x[k] == y[k], k
    ia = json.loads((a / "meta" / "arvrm_collect.json").read_text())
    ib = json.loads((b / "meta" / "arvrm_collect.json").read_text())
    assert ia == ib
    assert json.loads((a / "meta" / "info.json").read_text()) == json.loads((b / "meta" / "info.json").read_text())


def test_resume_after_kill_gives_identical_dataset(reference, tmp_path):
    ref_root, _ = reference
    root = tmp_path / "ds"
    work = tmp_path / ".ds.collect-work"

    def kill_after_first_attempt(kind, info):
        if kind == "attempt":
            raise Kill

    with pytest.raises(Kill):
        collect(_cfg(root), on_event=kill_after_first_attempt)
    assert not root.exists()  # nothing half-written at the output path
    journal = work / "journal.jsonl"
    assert len(journal.read_text().splitlines()) == 1
    with open(journal, "ab") as f:  # a torn line, as a kill in the middle of a write leaves
        f.write(b'{"attempt": 1, "n_fr')

    # a resume with other arguments is refused instead of mixing episodes
    with pytest.raises(CollectError, match="interrupted collection with other arguments"):
        collect(_cfg(root, action_noise=0.1))

    def kill_during_build(kind, info):
        if kind == "build_episode":
            raise Kill

    with pytest.raises(Kill):
        collect(_cfg(root), on_event=kill_during_build)
    assert not root.exists() and (work / "dataset").exists()

    res = collect(_cfg(root))
    assert res.attempts_run == 0 and res.attempts_resumed == 2  # the second run journaled attempt 1
    assert not work.exists()
    _assert_same_dataset(ref_root, root)


@pytest.mark.slow
def test_resume_after_sigkill_of_the_cli(reference, tmp_path):
    """A real SIGKILL of the console script mid-collection, then a rerun: same dataset."""
    import signal
    import subprocess
    import sys
    import time

    ref_root, _ = reference
    root = tmp_path / "ds"
    journal = tmp_path / ".ds.collect-work" / "journal.jsonl"
    args = [
        sys.executable, "-m", "lerobot_arvrm.envs.metaworld_collect", "--tasks", TASK, "-n", "2",
        "--seed", "0", "--resolution", str(RES), "--root", str(root), "--repo-id", REPO,
        "--no-video", "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            if journal.exists() and journal.read_text().count("\n") >= 1:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "collection ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert not root.exists()
    assert subprocess.run(args, capture_output=True).returncode == 0
    _assert_same_dataset(ref_root, root)


def test_resume_on_a_contact_task_gives_identical_dataset(tmp_path):
    """push-v3 (contacts) killed after its first attempt: the resumed attempt 1 runs first in its
    process, yet equals the uninterrupted run's attempt 1 (found by benchmarks/fault_injection.py:
    a reused Meta-World env carries physics state from one attempt into the next)."""
    collect(_cfg(tmp_path / "ref", tasks="push-v3"))

    def kill_after_first_attempt(kind, info):
        raise Kill

    with pytest.raises(Kill):
        collect(_cfg(tmp_path / "ds", tasks="push-v3"), on_event=kill_after_first_attempt)
    assert collect(_cfg(tmp_path / "ds", tasks="push-v3")).attempts_resumed == 1
    _assert_same_dataset(tmp_path / "ref", tmp_path / "ds")
