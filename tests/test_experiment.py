"""arvrm-experiment: the intervals against hand-computed values, resuming after a kill, the held-out split,
cells and checkpoints reused only when they are what the run would make, one runner per results directory."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import shutil
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from lerobot_arvrm import stats
from lerobot_arvrm.experiment import (
    EVAL_CONDITIONS,
    NOT_CELL_SETTINGS,
    ExperimentConfig,
    ExperimentError,
    Row,
    Trained,
    cell_path,
    evaluate_cell,
    read_cell,
    run_cells,
    split_episodes,
    summarize,
)


def test_wilson_by_hand():
    # 3 of 10: p = 0.3, z = 1.96; centre (0.3 + z^2/20) / (1 + z^2/10), half-width
    # z sqrt(0.3 * 0.7 / 10 + z^2 / 400) / (1 + z^2/10)
    z = 1.959963984540054
    centre = (0.3 + z * z / 20) / (1 + z * z / 10)
    half = z * math.sqrt(0.021 + z * z / 400) / (1 + z * z / 10)
    assert stats.wilson(3, 10) == pytest.approx((centre - half, centre + half))
    assert stats.wilson(3, 10) == pytest.approx((0.1078, 0.6032), abs=1e-4)  # the textbook value
    assert stats.wilson(0, 25)[0] == pytest.approx(0.0, abs=1e-12) and stats.wilson(25, 25)[1] == pytest.approx(1.0)


def test_bootstrap_by_hand():
    same = [[[1, 0, 1, 0]], [[1, 0, 1, 0]]]  # two seeds, one task
    mean, low, high = stats.bootstrap_mean([[[1.0] * 5]] * 3)
    assert (mean, low, high) == (1.0, 1.0, 1.0)  # nothing varies: a zero-width interval
    assert stats.bootstrap_paired_difference(same, same) == (0.0, 0.0, 0.0)  # paired: identical rows cancel
    # A row one success ahead on every cell: the paired difference is the same in every draw.
    base = [[[1, 0, 0, 0]], [[0, 1, 0, 0]]]
    ahead = [[[1, 1, 0, 0]], [[1, 1, 0, 0]]]
    point, low, high = stats.bootstrap_paired_difference(ahead, base)
    assert point == pytest.approx(0.25) and low <= 0.25 <= high
    # Two seeds at 0.25 and 0.75 success: the row mean is 0.5, the interval inside [0, 1].
    point, low, high = stats.bootstrap_mean([[[1, 0, 0, 0]], [[1, 1, 1, 0]]])
    assert point == 0.5 and 0 <= low < 0.5 < high <= 1


def test_detectable_difference_by_hand():
    # 0.5 vs 0.6 at alpha 0.05 and 80% power needs n = (1.96 sqrt(2 * 0.55 * 0.45) + 0.8416 sqrt(0.25 + 0.24))^2
    # / 0.1^2 = 387.3 episodes per group (the textbook sample size); with 388 the detectable gap is 0.1.
    assert stats.detectable_difference(0.5, 388) == pytest.approx(0.1, abs=1e-3)
    assert math.isnan(stats.detectable_difference(0.5, 3))  # too few episodes for any difference


def _cfg(tmp_path, **kw):
    rows = [Row("no pretraining"), Row("full AR-VRM")]
    return ExperimentConfig(tasks="a-v3,b-v3", rows=rows, seeds=[0, 1], eval_episodes=4, results=tmp_path / "res", **kw)


def fake_train(cfg, row, seed):
    return Trained(Path(f"/nowhere/{row.name}/{seed}"), f"weights of {row.name}, seed {seed}")


def fake_eval(cfg, row, seed, task, trained, condition):
    # Deterministic: "full AR-VRM" succeeds on one more episode than the baseline in every cell.
    k = 1 + (row.name == "full AR-VRM") + (task == "b-v3")
    return {"successes": [i < k for i in range(cfg.eval_episodes)], "heldout_mse": [0.1 * (1 + seed), 0.2]}


def test_summary_matches_hand_values(tmp_path):
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    result = summarize(cfg)
    base, full = result["rows"]["no pretraining"], result["rows"]["full AR-VRM"]
    # Baseline: cells 1/4 (a) and 2/4 (b) for both seeds -> mean 3/8; full AR-VRM: 2/4 and 3/4 -> 5/8.
    assert base["success"][0] == pytest.approx(3 / 8) and full["success"][0] == pytest.approx(5 / 8)
    assert base["cells"]["seed0/a-v3"] == pytest.approx([1, 4, *stats.wilson(1, 4)])
    # Paired by eval seed: full AR-VRM succeeds wherever the baseline does, so no draw is negative.
    point, low, high = full["difference_to_baseline"]
    assert point == pytest.approx(0.25) and 0 <= low < 0.25 < high <= 0.5
    assert base["heldout_mse"][0] == pytest.approx(np.mean([0.1, 0.2, 0.1, 0.2, 0.2, 0.2, 0.2, 0.2]))
    assert result["detectable_difference"] == pytest.approx(stats.detectable_difference(3 / 8, 16))
    assert (cfg.results / "success.png").stat().st_size > 0 and "full AR-VRM" in (cfg.results / "table.md").read_text()


def test_cells_and_the_table_carry_the_minutes_of_training_and_evaluation(tmp_path, monkeypatch):
    from lerobot_arvrm import experiment

    cfg = _cfg(tmp_path)
    ticks = iter(range(0, 10**6, 90))  # every evaluation takes 90 s of the runner's clock
    monkeypatch.setattr(experiment.time, "monotonic", lambda: float(next(ticks)))
    trained_for = {"no pretraining": 12.0, "full AR-VRM": None}  # None: the training recorded no time

    def train(cfg, row, seed):
        return dataclasses.replace(fake_train(cfg, row, seed), training_minutes=trained_for[row.name])

    run_cells(cfg, train, fake_eval)
    cell = read_cell(cell_path(cfg.results, "no pretraining", 0, "a-v3"))
    assert cell["minutes"] == {"training": 12.0, "evaluation": pytest.approx(1.5)}
    rows = summarize(cfg)["rows"]
    assert rows["no pretraining"]["minutes_per_row_seed"] == {"training": 12.0, "evaluation": pytest.approx(3.0)}
    assert rows["full AR-VRM"]["minutes_per_row_seed"] == {"training": None, "evaluation": pytest.approx(3.0)}
    table = (cfg.results / "table.md").read_text()
    assert "| 12.0 | 3.0 |" in table and "| - | 3.0 |" in table


def test_resumes_after_kill_without_running_a_finished_cell_again(tmp_path):
    log = tmp_path / "calls.log"
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from lerobot_arvrm.experiment import ExperimentConfig, Row, Trained, run_experiment

        def cell(cfg, row, seed, task, trained, condition):
            with open({str(log)!r}, "a") as f:
                f.write(f"start {{row.name}}/{{seed}}/{{task}}\\n")
            time.sleep(float(sys.argv[1]))
            with open({str(log)!r}, "a") as f:
                f.write(f"end {{row.name}}/{{seed}}/{{task}}\\n")
            return {{"successes": [True, False, True, False], "heldout_mse": [0.5]}}

        cfg = ExperimentConfig(tasks="a-v3,b-v3", rows=[Row("no pretraining"), Row("full AR-VRM")], seeds=[0, 1],
                               eval_episodes=4, results=Path({str(tmp_path / "res")!r}), out=Path({str(tmp_path / "out")!r}))
        run_experiment(cfg, lambda cfg, row, seed: Trained(Path("/nowhere"), f"{{row.name}}/{{seed}}"), cell)
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(script), "0.4"], env=env)
    deadline = time.time() + 60
    while len(list((tmp_path / "res" / "cells").rglob("*.json"))) < 3 and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list((tmp_path / "res" / "cells").rglob("*.json")))
    assert 3 <= done_before < 8
    subprocess.run([sys.executable, str(script), "0"], env=env, check=True)
    lines = log.read_text().splitlines()
    ends = [line.split(" ", 1)[1] for line in lines if line.startswith("end")]
    starts = [line.split(" ", 1)[1] for line in lines if line.startswith("start")]
    assert sorted(ends) == sorted(set(ends)) and len(ends) == 8  # every cell finished exactly once
    assert len(starts) - len(set(starts)) <= 1  # only the cell in flight at the kill started again
    assert len(list((tmp_path / "res" / "cells").rglob("*.json"))) == 8


def test_split_keeps_heldout_episodes_out_of_training():
    by_task = {"task a": [0, 1, 2, 3, 4], "task b": [5, 6, 7, 8, 9]}
    train, held = split_episodes(by_task, demos=3, heldout=2)
    assert train == [0, 1, 2, 5, 6, 7] and held == [3, 4, 8, 9]
    with pytest.raises(ExperimentError, match="'task a' has 5 demonstrations; demos \\+ heldout = 6 are needed"):
        split_episodes(by_task, demos=4, heldout=2)
    with pytest.raises(ExperimentError, match="'task b' has 0 demonstrations"):  # a task the expert never solved
        split_episodes({"task a": [0, 1, 2], "task b": []}, demos=2, heldout=1)


def test_heldout_mse_reads_only_heldout_episodes(tmp_path):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_arvrm.experiment import action_mse_by_episode

    features = {"observation.state": {"dtype": "float32", "shape": (4,), "names": None},
                "action": {"dtype": "float32", "shape": (4,), "names": None}}  # fmt: skip
    ds = LeRobotDataset.create(repo_id="local/heldout", fps=10, features=features, root=tmp_path / "ds", use_videos=False)
    for ep in range(6):
        for _ in range(3):
            ds.add_frame({"observation.state": np.full(4, ep, np.float32), "action": np.full(4, ep, np.float32),
                          "task": "task a" if ep < 3 else "task b"})  # fmt: skip
        ds.save_episode()
    ds.finalize()
    train, held = split_episodes({"task a": [0, 1, 2], "task b": [3, 4, 5]}, demos=2, heldout=1)
    seen = []

    class Policy:  # acts 0: the MSE of an episode is its action value squared
        def predict_action_chunk(self, batch):
            seen.extend(batch["observation.state"][:, 0].tolist())
            return torch.zeros(len(batch["action"]), 1, 4)

    heldout = LeRobotDataset("local/heldout", root=tmp_path / "ds", episodes=held)
    mse = action_mse_by_episode(Policy(), lambda b: b, lambda action: action, heldout)
    assert set(seen) == {2.0, 5.0} and not set(seen) & set(map(float, train))
    std = np.std(np.arange(6))  # every episode's action is its index: in units of the actions' std
    assert heldout.meta.stats["action"]["std"] == pytest.approx(np.full(4, std))
    assert mse == pytest.approx({2: 4.0 / std**2, 5: 25.0 / std**2})


def test_cli_reads_the_shipped_configs_and_refuses_a_missing_baseline(capsys):
    import draccus

    from lerobot_arvrm.config_files import config_path
    from lerobot_arvrm.experiment import main

    ladder = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path('ladder')}"])
    assert [r.name for r in ladder.rows] == ["no pretraining", "pretraining only", "+ retrieval (replay)", "full AR-VRM", "ACT"]
    assert len(ladder.seeds) >= 3 and ladder.eval_episodes >= 25
    assert main([f"--config_path={config_path('smoke')}", "--baseline=no pretraining", "--rows=[]"]) == 2
    assert "the baseline='no pretraining' is not one of them" in capsys.readouterr().err


def test_rows_whose_directories_collide_are_refused_when_the_config_is_read(tmp_path, capsys):
    from lerobot_arvrm.experiment import main

    rows = '[{"name": "full AR-VRM"}, {"name": "full_AR-VRM"}, {"name": "no pretraining"}]'
    argv = [f"--rows={rows}", f"--results={tmp_path / 'res'}", f"--out={tmp_path / 'out'}"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "'full AR-VRM' and 'full_AR-VRM' would share the directory cells/full_AR-VRM" in err and "other settings" not in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "res").exists()  # refused before any work


def test_cells_of_another_budget_are_refused(tmp_path):
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    cfg.steps += 1
    with pytest.raises(ExperimentError, match=r"other settings than this run's \(steps: 600 \(there\) != 601 \(now\)\).*--results"):
        run_cells(cfg, fake_train, fake_eval)


def _changed(value):
    """Another value of a config field's type."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int | float):
        return value + 1
    if isinstance(value, str):
        return value + ",c-v3"
    raise TypeError(f"no other value of {value!r}: teach _changed this type")


# (benchmark: another one names other tasks, so other cells; device: cuda needs a GPU to pass validation;
# both in test_a_later_setting_is_recorded_where_set)
@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(ExperimentConfig)
                                  if f.name not in (*NOT_CELL_SETTINGS, "benchmark", "device")])  # fmt: skip
def test_every_config_field_but_the_excluded_is_a_cell_setting(tmp_path, name):
    """A field added to the config later is covered by default: changing it refuses the cells."""
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    setattr(cfg, name, _changed(getattr(cfg, name)))
    with pytest.raises(ExperimentError, match=rf"other settings than this run's \({name}: "):
        run_cells(cfg, fake_train, lambda *a: pytest.fail("a cell was evaluated"))
    with pytest.raises(ExperimentError, match=rf"{name}: "):
        summarize(cfg)


def test_extending_the_tasks_refuses_the_cells_trained_on_fewer(tmp_path):
    """Cells of tasks a,b (trained on a,b) beside cells trained on a,b,c would mix two trainings."""
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    cfg.tasks = "a-v3,b-v3,c-v3"
    with pytest.raises(ExperimentError, match=r"a-v3\.json was made with other settings .*tasks: \['a-v3', 'b-v3'\] \(there\) != \['a-v3', 'b-v3', 'c-v3'\] \(now\).*\n.*\(and 5 more cell files like these\)"):
        run_cells(cfg, lambda *a: pytest.fail("trained before refusing"), fake_eval)


@pytest.mark.parametrize("content", [b"", b'{"row": "no pretraining", "seed": 0, "succ'])
def test_a_truncated_or_empty_cell_file_is_named_by_the_runner_and_the_summary(tmp_path, content):
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    path = cell_path(cfg.results, "full AR-VRM", 1, "b-v3")
    path.write_bytes(content)
    what = "empty" if not content else "truncated or not JSON"
    for call in (lambda: run_cells(cfg, fake_train, fake_eval), lambda: summarize(cfg)):
        with pytest.raises(ExperimentError, match=rf"cell file {path} is {what}.*git checkout -- {path}.*or delete it"):
            call()


def test_a_row_seed_trained_again_into_other_weights_has_its_older_cells_evaluated_again(tmp_path, capsys):
    """--out lost (or another machine): the checkpoint trained again differs; the table must not mix two trainings."""
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    cell_path(cfg.results, "full AR-VRM", 0, "b-v3").unlink()
    evaluated = []

    def retrained(cfg, row, seed):
        return Trained(Path("/elsewhere"), "other weights")

    def evaluate(*args):
        evaluated.append(args[1:4])
        return fake_eval(*args)

    run_cells(cfg, retrained, evaluate)
    assert [(r.name, s, t) for r, s, t in evaluated] == [("full AR-VRM", 0, "a-v3"), ("full AR-VRM", 0, "b-v3")]
    assert (f"{cell_path(cfg.results, 'full AR-VRM', 0, 'a-v3')}: evaluated from weights weights of f, but this "
            "row-seed's checkpoint is now other weight") in capsys.readouterr().out
    assert summarize(cfg)["finished_seeds"] == [0, 1]
    evaluated.clear()
    run_cells(cfg, lambda *a: pytest.fail("trained with every cell finished"), evaluate)
    assert evaluated == []


def test_a_summary_refuses_a_row_seed_of_two_trainings(tmp_path):
    import json

    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    path = cell_path(cfg.results, "no pretraining", 1, "a-v3")
    path.write_text(json.dumps({**json.loads(path.read_text()), "checkpoint": "copied from another run"}))
    with pytest.raises(ExperimentError, match=r"'no pretraining'/seed1 come from 2 different trainings"):
        summarize(cfg)


def test_cells_run_seed_by_seed_and_a_stopped_run_is_summarised_on_its_finished_seeds(tmp_path):
    from lerobot_arvrm.experiment import ExperimentConfig, Row, run_cells, summarize

    order = []

    def cell(cfg, row, seed, task, trained, condition):
        order.append((seed, row.name, task))
        if len(order) > 6:
            raise KeyboardInterrupt  # the session ends in seed 1
        return {"successes": [row.name == "full AR-VRM", True], "heldout_mse": [0.1]}

    cfg = ExperimentConfig(tasks="a-v3,b-v3", rows=[Row("no pretraining"), Row("full AR-VRM")], seeds=[0, 1],
                           eval_episodes=2, results=tmp_path / "res")  # fmt: skip
    with pytest.raises(KeyboardInterrupt):
        run_cells(cfg, fake_train, cell)
    assert [seed for seed, _, _ in order] == [0, 0, 0, 0, 1, 1, 1]  # every row of seed 0 first
    table = summarize(cfg)
    assert table["finished_seeds"] == [0] and table["episodes_per_row"] == 4
    assert table["rows"]["full AR-VRM"]["success"][0] == 1.0 and table["rows"]["no pretraining"]["success"][0] == 0.5
    assert "seed1" not in " ".join(table["rows"]["no pretraining"]["cells"])


def test_heldout_mse_replay_equals_the_training_windows_last_step(tmp_path, make_policy):
    # The held-out MSE replays each episode through select_action (each frame encoded once);
    # it must give what predict_window gives on the training window ending at each frame.
    import torch
    from conftest import IMAGE_SIZE
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_arvrm.experiment import action_mse_by_episode

    policy = make_policy().eval()
    features = {"observation.state": {"dtype": "float32", "shape": (4,), "names": None},
                "observation.images.front": {"dtype": "image", "shape": (IMAGE_SIZE, IMAGE_SIZE, 3), "names": ["height", "width", "channels"]},
                "action": {"dtype": "float32", "shape": (4,), "names": None}}  # fmt: skip
    ds = LeRobotDataset.create(repo_id="local/replay", fps=10, features=features, root=tmp_path / "ds", use_videos=False)
    rng = np.random.default_rng(0)
    for length in (6, 3):  # one episode longer than the window, one shorter
        for _ in range(length):
            ds.add_frame({"observation.state": rng.normal(size=4).astype(np.float32),
                          "observation.images.front": rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
                          "action": rng.normal(size=4).astype(np.float32), "task": "open the drawer"})  # fmt: skip
        ds.save_episode()
    ds.finalize()
    replayed = action_mse_by_episode(policy, lambda b: b, lambda action: action, LeRobotDataset("local/replay", root=tmp_path / "ds"))

    meta = LeRobotDatasetMetadata("local/replay", root=tmp_path / "ds")
    windows = LeRobotDataset("local/replay", root=tmp_path / "ds", delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    errors = {}
    std = torch.as_tensor(meta.stats["action"]["std"], dtype=torch.float32)
    with torch.no_grad():
        for batch in torch.utils.data.DataLoader(windows, batch_size=4):
            pred = policy.predict_window(batch)[:, -1]
            for ep, err in zip(batch["episode_index"].tolist(), (((pred - batch["action"][:, -1]) / std) ** 2).mean(-1).tolist()):
                errors.setdefault(ep, []).append(err)
    assert replayed.keys() == {0, 1}
    assert replayed == pytest.approx({ep: sum(v) / len(v) for ep, v in errors.items()}, rel=1e-4)


RUNNER = """
import os, sys, time
from pathlib import Path
from lerobot_arvrm.experiment import ExperimentConfig, ExperimentError, Row, Trained, run_experiment

tmp = Path(sys.argv[1])

def train(cfg, row, seed):
    (tmp / f"training.{{os.getpid()}}").touch()
    while not (tmp / "release").exists():  # the test lets the training finish
        time.sleep(0.02)
    return Trained(Path("/nowhere"), f"{{row.name}}/{{seed}}")

def evaluate(cfg, row, seed, task, trained, condition):
    with open(tmp / "evaluated.log", "a") as f:
        f.write(f"{{row.name}}/{{seed}}/{{task}}\\n")
    return {{"successes": [True, False], "heldout_mse": [0.5]}}

cfg = ExperimentConfig(tasks="a-v3", rows=[Row("no pretraining")], seeds=[0, 1], eval_episodes=2,
                       results=tmp / "res", out=tmp / "out")
try:
    run_experiment(cfg, train, evaluate)
except ExperimentError as err:
    print(err, file=sys.stderr)
    sys.exit(2)
"""


def _runner(tmp_path) -> subprocess.Popen:
    script = tmp_path / "runner.py"
    script.write_text(RUNNER.replace("{{", "{").replace("}}", "}"))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    return subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env, stderr=subprocess.PIPE, text=True)


def test_two_runners_started_together_run_the_table_once(tmp_path):
    runners = [_runner(tmp_path), _runner(tmp_path)]
    deadline = time.time() + 120
    while all(r.poll() is None for r in runners) and time.time() < deadline:  # the winner trains until released
        time.sleep(0.05)
    (tmp_path / "release").touch()
    outcomes = {r.pid: (r.wait(timeout=120), r.stderr.read()) for r in runners}
    assert sorted(code for code, _ in outcomes.values()) == [0, 2]
    [(winner, _)] = [(pid, err) for pid, (code, err) in outcomes.items() if code == 0]
    [refusal] = [err for code, err in outcomes.values() if code == 2]
    assert f"is being written by arvrm-experiment (pid {winner}, started 20" in refusal
    assert sorted((tmp_path / "evaluated.log").read_text().splitlines()) == ["no pretraining/0/a-v3", "no pretraining/1/a-v3"]


def test_a_runner_started_while_another_trains_is_refused_and_a_killed_runners_lock_is_taken_over(tmp_path):
    first = _runner(tmp_path)
    deadline = time.time() + 60
    while not list(tmp_path.glob("training.*")) and time.time() < deadline:
        time.sleep(0.05)
    second = _runner(tmp_path)
    assert second.wait(timeout=60) == 2
    assert f"(pid {first.pid}, started " in second.stderr.read()
    first.send_signal(signal.SIGKILL)  # a stale lock: its holder is gone
    first.wait()
    (tmp_path / "release").touch()
    third = _runner(tmp_path)
    assert third.wait(timeout=60) == 0, third.stderr.read()
    assert sorted((tmp_path / "evaluated.log").read_text().splitlines()) == ["no pretraining/0/a-v3", "no pretraining/1/a-v3"]
    assert (tmp_path / "res" / "table.md").is_file()


def test_row_flags_that_override_the_runners_and_nameless_rows_are_refused(tmp_path):
    for flags in (["--steps=10"], ["--dataset.episodes=[0,1]"], ["--seed=3"], ["--policy.human_root=/elsewhere"],
                  ["--policy.stage=pretrain"], ["--policy.type=act"], ["--policy.path=/a/checkpoint"]):  # fmt: skip
        cfg = ExperimentConfig(rows=[Row("no pretraining", flags)], results=tmp_path / "res")
        with pytest.raises(ExperimentError, match=r"would override what the runner sets for every row"):
            cfg.validate()
    # ... and flags that only share a prefix with them are a row's own (the ladder's pretrained rows)
    ExperimentConfig(rows=[Row("no pretraining", ["--policy.stage1_checkpoint={stage1}", "--steps_extra=1"])]).validate()
    ExperimentConfig().validate()  # the default rows: the ladder
    with pytest.raises(ExperimentError, match=r"must name a directory"):
        ExperimentConfig(rows=[Row("no pretraining"), Row("..")], results=tmp_path / "res").validate()


def _edit_cells(cfg, edit, where=lambda row, seed, task: True) -> None:
    import json

    for row in cfg.rows:
        for seed in cfg.seeds:
            for task in cfg.task_list():
                path = cell_path(cfg.results, row.name, seed, task)
                if path.is_file() and where(row.name, seed, task):
                    cell = json.loads(path.read_text())
                    edit(cell)
                    path.write_text(json.dumps(cell))


def test_a_table_of_other_code_is_summarised_but_not_continued(tmp_path):
    """Cells made by other code (or packages) than this run's: the runner adds none to them, summarize still reads them."""
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    _edit_cells(cfg, lambda cell: cell["made_by"].update(code="an older code"))
    assert summarize(cfg)["finished_seeds"] == [0, 1]
    run_cells(cfg, lambda *a: pytest.fail("trained"), fake_eval)  # finished: nothing to add, nothing refused
    cfg.seeds = [0, 1, 2]
    with pytest.raises(ExperimentError, match=r"made by other code or packages than this run's \(code: 'an older code' \(there\)"):
        run_cells(cfg, lambda *a: pytest.fail("trained before refusing"), fake_eval)
    _edit_cells(cfg, lambda cell: cell["made_by"].update(code="yet another code"), where=lambda row, seed, task: seed == 1)
    with pytest.raises(ExperimentError, match=r"made with 2 different code or package versions"):
        summarize(cfg)


def test_a_seed_is_made_on_one_machine(tmp_path):
    """The same seed on two CPUs gives other weights: a seed's rows would not pair."""
    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, fake_eval)
    other = lambda cell: cell["made_on"].update(machine="Another CPU (with bf16 matmuls)")  # noqa: E731
    _edit_cells(cfg, other, where=lambda row, seed, task: seed == 1)  # a whole seed elsewhere: fine
    assert summarize(cfg)["rows"]["full AR-VRM"]["made_on"] == sorted({"Another CPU (with bf16 matmuls)", _this_machine()})
    cell_path(cfg.results, "full AR-VRM", 1, "b-v3").unlink()
    with pytest.raises(ExperimentError, match=r"seed 1's cells were made on Another CPU .*this machine is .*Finish seed 1 there"):
        run_cells(cfg, lambda *a: pytest.fail("trained before refusing"), fake_eval)
    _edit_cells(cfg, other, where=lambda row, seed, task: seed == 0 and row == "no pretraining")
    with pytest.raises(ExperimentError, match=r"2 different machines in seed 0"):
        summarize(cfg)


def _this_machine() -> str:
    from lerobot_arvrm.experiment import made_on

    return made_on()["machine"]


def test_a_row_s_placeholders_name_the_stage1_checkpoint_and_the_corpus(tmp_path, monkeypatch):
    """``{stage1}``, ``{stage1_frames}`` and ``{corpus}`` in a row's flags become the run's stage-1
    checkpoints (keypoints, frames) and the generated corpus (oracle retrieval reads its ground truth)."""
    from lerobot_arvrm import demo, experiment

    seen = {}
    monkeypatch.setattr(experiment, "_robot_data", lambda cfg: (tmp_path / "robot", {"Open a drawer": [0, 1, 2]}))
    monkeypatch.setattr(demo, "make_human_dataset", lambda out, variants, workers, tasks: out / "human")
    monkeypatch.setattr(demo, "pretrain", lambda out, human, steps, batch, config, target, **kwargs: out / f"stage1 {target}")

    def finetune(root, name, robot, human, steps, batch_size, config, flags, **kwargs):
        seen["flags"] = flags
        (root / name).mkdir(parents=True)
        return root / name

    monkeypatch.setattr(demo, "finetune", finetune)
    row = Row("oracle", ["--policy.stage1_checkpoint={stage1}", "--policy.oracle_corpus_root={corpus}", "--policy.human_branch=ar"])
    cfg = ExperimentConfig(rows=[row], baseline="oracle", demos=2, heldout=1, out=tmp_path / "out")
    experiment.train_row(cfg, row, 0)
    out = (tmp_path / "out").resolve()
    assert seen["flags"][:3] == [
        f"--policy.stage1_checkpoint={out / 'stage1 keypoints'}", f"--policy.oracle_corpus_root={demo.human_corpus_root(out)}",
        "--policy.human_branch=ar",
    ]  # fmt: skip
    video = Row("video pretraining (GR-1-style)", ["--policy.stage1_checkpoint={stage1_frames}", "--policy.human_branch=none"])
    experiment.train_row(dataclasses.replace(cfg, rows=[video], baseline=video.name), video, 0)
    assert seen["flags"][:2] == [f"--policy.stage1_checkpoint={out / 'stage1 frames'}", "--policy.human_branch=none"]


def test_eval_tasks_evaluate_some_of_the_training_tasks(tmp_path):
    trained_on, evaluated = [], []

    def train_fn(cfg, row, seed):
        trained_on.append(cfg.task_list())
        return Trained(tmp_path / "ckpt", "weights")

    def eval_fn(cfg, row, seed, task, trained, condition):
        evaluated.append(task)
        return {"successes": [True] * cfg.eval_episodes, "heldout_episodes": [], "heldout_mse": []}

    rows = [Row("a", ["--x=1"])]
    cfg = ExperimentConfig(tasks="t1-v3,t2-v3,t3-v3", eval_tasks="t2-v3", rows=rows, baseline="a", seeds=[0],
                           eval_episodes=2, results=tmp_path / "results", out=tmp_path / "out")  # fmt: skip
    run_cells(cfg, train_fn, eval_fn)
    assert trained_on == [["t1-v3", "t2-v3", "t3-v3"]] and evaluated == ["t2-v3"]
    assert summarize(cfg)["rows"]["a"]["cells"].keys() == {"seed0/t2-v3"}
    assert "Trained on t1-v3, t2-v3, t3-v3, evaluated on t2-v3" in (tmp_path / "results" / "table.md").read_text()
    # Evaluating one more task later reuses the cell: which tasks are evaluated is not a cell setting.
    run_cells(dataclasses.replace(cfg, eval_tasks="t2-v3,t3-v3"), train_fn, eval_fn)
    assert evaluated == ["t2-v3", "t3-v3"]
    with pytest.raises(ExperimentError, match=r"eval_tasks \['t9-v3'\] are not among tasks"):
        dataclasses.replace(cfg, eval_tasks="t9-v3").validate()
    with pytest.raises(ExperimentError, match=r"names a task twice"):
        dataclasses.replace(cfg, eval_tasks="t2-v3,t2-v3").validate()


def test_eval_conditions_are_cells_and_columns_of_their_own_and_are_added_to_a_finished_table(tmp_path):
    """A table evaluated under train alone gains the unseen-language and unseen-scene columns later:
    its train cells are kept, the new cells are evaluated from the same checkpoints, each column's
    difference is paired within its condition, and the train-only table has no trace of them."""
    evaluated = []

    def eval_fn(cfg, row, seed, task, trained, condition):
        evaluated.append((row.name, seed, task, condition))
        # full AR-VRM: one more success than the baseline under train, one fewer in the unseen scene
        k = 2 + {"train": 1, "unseen_language": 0, "unseen_scene": -1}[condition] * (row.name == "full AR-VRM")
        return {"successes": [i < k for i in range(cfg.eval_episodes)], "heldout_mse": [0.1] if condition == "train" else []}

    cfg = _cfg(tmp_path)
    run_cells(cfg, fake_train, eval_fn)
    summarize(cfg)
    train_only = (cfg.results / "table.md").read_text()
    assert "unseen" not in train_only and len(evaluated) == 8
    wider = dataclasses.replace(cfg, eval_conditions=["train", "unseen_language", "unseen_scene"])
    run_cells(wider, fake_train, eval_fn)
    assert len(evaluated) == 24 and {e[3] for e in evaluated[8:]} == {"unseen_language", "unseen_scene"}
    path = cell_path(cfg.results, "full AR-VRM", 1, "b-v3", "unseen_scene")
    assert path == cfg.results / "cells" / "full_AR-VRM" / "seed1" / "unseen_scene" / "b-v3.json"
    assert read_cell(path)["condition"] == "unseen_scene"
    table = summarize(wider)
    full = table["rows"]["full AR-VRM"]
    assert full["difference_to_baseline"][0] == pytest.approx(0.25)
    assert full["conditions"]["unseen_language"]["difference_to_baseline"][0] == pytest.approx(0)
    assert full["conditions"]["unseen_scene"]["difference_to_baseline"][0] == pytest.approx(-0.25)
    assert full["conditions"]["unseen_scene"]["success"][0] == pytest.approx(1 / 4)
    assert full["cells"]["seed0/a-v3/unseen_scene"][:2] == [1, 4] and full["cells"]["seed0/a-v3"][:2] == [3, 4]
    text = (cfg.results / "table.md").read_text()
    assert "## unseen scene (`--env.scene=unseen`)" in text and "## unseen language (`--env.instruction_set=paraphrase`)" in text
    assert "| full AR-VRM | 25.0% [" in text.split("## unseen scene")[1] and "seed1/b-v3/unseen_language" in text
    # The train-only table is what it was: the conditions' cells are not read by a config without them.
    summarize(cfg)
    assert (cfg.results / "table.md").read_text() == train_only
    for bad, match in ((["unseen_scene"], "'train' comes first"), (["train", "train"], "no condition twice"),
                       (["train", "night"], r"eval_conditions \['night'\]: each is one of")):  # fmt: skip
        with pytest.raises(ExperimentError, match=match):
            dataclasses.replace(cfg, eval_conditions=bad).validate()


def test_conditions_at_fewer_seeds_and_episodes_and_a_second_comparison_row(tmp_path):
    """The unseen columns at 2 of 3 seeds and 2 of 4 episodes (the first eval seeds), every row also
    compared with "video pretraining": differences paired within each condition over its own seeds."""
    calls = []

    def eval_fn(cfg, row, seed, task, trained, condition):
        calls.append((seed, condition, cfg.episodes(condition)))
        k = {"no pretraining": 1, "video pretraining": 2, "full AR-VRM": 3}[row.name]
        return {"successes": [i < k for i in range(cfg.episodes(condition))], "heldout_mse": [0.1] if condition == "train" else []}

    rows = [Row("no pretraining"), Row("video pretraining"), Row("full AR-VRM")]
    cfg = ExperimentConfig(tasks="a-v3", rows=rows, seeds=[0, 1, 2], eval_episodes=4, results=tmp_path / "res",
                           eval_conditions=["train", "unseen_scene"], condition_seeds=[0, 2], condition_episodes=2,
                           compare_to=["video pretraining"])  # fmt: skip
    run_cells(cfg, fake_train, eval_fn)
    assert sorted(set(calls)) == [(0, "train", 4), (0, "unseen_scene", 2), (1, "train", 4), (2, "train", 4), (2, "unseen_scene", 2)]
    table = summarize(cfg)
    scene = table["conditions"]["unseen_scene"]
    assert table["finished_seeds"] == [0, 1, 2] and (scene["seeds"], scene["episodes_per_row"]) == ([0, 2], 4)
    assert math.isnan(scene["detectable_difference"])  # 4 episodes per row detect nothing, and the table says so
    full = table["rows"]["full AR-VRM"]
    assert full["differences"]["video pretraining"][0] == pytest.approx(0.25)  # 3/4 against 2/4
    assert full["conditions"]["unseen_scene"]["success"][0] == pytest.approx(1.0)  # 2 of 2 at both seeds
    assert full["conditions"]["unseen_scene"]["differences"]["video pretraining"][0] == pytest.approx(0.0)
    assert "differences" not in table["rows"]["video pretraining"]
    text = (cfg.results / "table.md").read_text()
    assert "| difference to no pretraining, 95% CI | difference to video pretraining, 95% CI |" in text
    assert "at training seeds [0, 2], 2 episodes per task per seed" in text
    for bad, match in ((dict(condition_seeds=[7]), r"condition_seeds \[7\] are not among seeds"),
                       (dict(condition_episodes=5), r"condition_episodes=5: 0 \(eval_episodes\) or 1..4"),
                       (dict(compare_to=["no pretraining"]), r"compare_to \['no pretraining'\]: each must be a row")):  # fmt: skip
        with pytest.raises(ExperimentError, match=match):
            dataclasses.replace(cfg, **bad).validate()
    # Fewer episodes under a condition than a cell there holds is a named error, not a silent mix.
    with pytest.raises(ExperimentError, match=r"unseen_scene/a-v3.json holds 2 episodes, expected 1"):
        summarize(dataclasses.replace(cfg, condition_episodes=1))


def test_a_condition_added_part_way_leaves_the_training_columns_seeds_as_they_were(tmp_path):
    """A finished train-only table, then a run with an unseen condition stopped after its first
    seed: the train column stays over all three seeds, the new section stands on the one seed it has."""
    cfg = dataclasses.replace(_cfg(tmp_path), seeds=[0, 1, 2])
    run_cells(cfg, fake_train, fake_eval)
    before = summarize(cfg)
    wider = dataclasses.replace(cfg, eval_conditions=["train", "unseen_scene"])
    run_cells(dataclasses.replace(wider, seeds=[0]), fake_train, fake_eval)  # stopped after seed 0
    table = summarize(wider)
    assert table["finished_seeds"] == [0, 1, 2] and table["episodes_per_row"] == before["episodes_per_row"] == 24
    assert table["rows"]["full AR-VRM"]["success"] == before["rows"]["full AR-VRM"]["success"]
    assert table["conditions"]["unseen_scene"]["seeds"] == [0]
    text = (cfg.results / "table.md").read_text()
    assert "seed0/a-v3/unseen_scene" in text and "seed1/a-v3/unseen_scene" not in text
    # No seed of the condition finished yet: the section says so, with no empty table.
    shutil.rmtree(cfg.results / "cells" / "full_AR-VRM" / "seed0" / "unseen_scene")
    assert summarize(wider)["conditions"]["unseen_scene"]["seeds"] == []
    assert "Not finished for every row at any finished training seed yet." in (cfg.results / "table.md").read_text()


def test_a_cell_copied_under_another_condition_is_refused(tmp_path):
    cfg = dataclasses.replace(_cfg(tmp_path), eval_conditions=["train", "unseen_scene"])
    run_cells(cfg, fake_train, fake_eval)
    shutil.copy(cell_path(cfg.results, "no pretraining", 0, "a-v3"), cell_path(cfg.results, "no pretraining", 0, "a-v3", "unseen_scene"))
    with pytest.raises(ExperimentError, match=r"holds the cell 'no pretraining'/seed0/a-v3 under train, not .* under unseen_scene"):
        summarize(cfg)


def test_evaluate_cell_sets_each_conditions_env_fields_on_the_training_look(tmp_path, monkeypatch):
    from lerobot_arvrm import experiment, pipeline

    calls = []
    look = {"observation_height": 128, "observation_width": 128, "camera_name": "corner2", "shadows": False}
    monkeypatch.setattr(pipeline, "training_data_look", lambda checkpoint: dict(look))
    monkeypatch.setattr(pipeline, "evaluate", lambda ckpt, eval_dir, task, n, **kw: calls.append((eval_dir.name, kw["look"]))
                        or {"per_task": [{"metrics": {"successes": [True] * n}}]})  # fmt: skip
    monkeypatch.setattr(experiment, "_robot_data", lambda cfg: (tmp_path, {"a-v3": [0, 1, 2]}))
    monkeypatch.setattr(experiment, "heldout_action_mse", lambda *args: {2: 0.5})
    monkeypatch.setattr("lerobot_arvrm.envs.paraphrases.training_instruction", lambda task: task)
    cfg = ExperimentConfig(tasks="a-v3", rows=[Row("r")], baseline="r", demos=2, heldout=1, eval_episodes=3, out=tmp_path)
    trained = Trained(tmp_path / "ckpt", "weights")
    results = {c: evaluate_cell(cfg, cfg.rows[0], 0, "a-v3", trained, c) for c in EVAL_CONDITIONS}
    assert calls == [("r_seed0_a-v3", look), ("r_seed0_a-v3_unseen_language", {**look, "instruction_set": "paraphrase"}),
                     ("r_seed0_a-v3_unseen_scene", {**look, "scene": "unseen"})]  # fmt: skip
    assert results["train"]["heldout_mse"] == [0.5] and results["unseen_scene"]["heldout_mse"] == []


@pytest.mark.parametrize("name", ["screen_human_branch", "changes_human_branch"])
def test_the_human_branch_screen_configs_parse_and_their_rows_are_valid_policy_flags(tmp_path, name):
    """A typo in a row's flags would surface hours into the run: each row's flags parse as ARVRMConfig."""
    import draccus

    from lerobot_arvrm.config_files import config_path
    from lerobot_arvrm.configuration_arvrm import ARVRMConfig

    screen = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path(name)}"])
    screen.validate()
    assert len(screen.seeds) >= 3 and screen.eval_episodes >= 25 and screen.baseline == "pretraining only"
    assert set(screen.eval_task_list()) < set(screen.task_list())
    for row in screen.rows:
        flags = [f.replace("{stage1}", str(tmp_path)).replace("{corpus}", str(tmp_path)).removeprefix("--policy.") for f in row.flags]
        config = draccus.parse(ARVRMConfig, args=[f"--{f}" for f in flags] + [f"--human_root={tmp_path}"])
        assert config.human_branch in ("none", "ar"), row.name


def test_the_peer_screen_config_parses_and_its_rows_are_valid_configs_of_their_policies(monkeypatch):
    """The peer screen (issue 21, deliverable 2): every row's flags parse as its policy's LeRobot
    config (a typo, or a Diffusion horizon its U-Net cannot halve, would surface hours in), on
    seeds and eval seeds that no table uses."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_arvrm.config_files import config_path

    screen = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path('peer_screen')}"])
    screen.validate()
    tables = [draccus.parse(ExperimentConfig, args=[f"--config_path={config_path(n)}"]) for n in ("ladder", "confirm_human_branch")]
    assert not set(screen.seeds) & {s for t in tables for s in t.seeds}
    assert screen.eval_seed >= max(t.eval_seed + t.eval_episodes for t in tables)
    assert screen.steps == tables[1].steps and screen.batch_size == tables[1].batch_size and screen.tasks == tables[1].tasks
    policies = set()
    for row in screen.rows:
        policies.add(row.policy)
        if row.policy == "arvrm":
            continue
        config = draccus.parse(PreTrainedConfig.get_choice_class(row.policy), args=[f"--{f.removeprefix('--policy.')}" for f in row.flags])
        executable = config.chunk_size if row.policy == "act" else config.horizon - config.n_obs_steps + 1
        assert config.n_action_steps <= executable, row.name
        if row.policy == "diffusion":  # trained from scratch: GroupNorm and a random crop, as Diffusion Policy's recipe
            assert config.use_group_norm and config.crop_is_random and max(config.crop_shape) < 128, row.name
            assert config.drop_n_last_frames == config.horizon - config.n_action_steps - config.n_obs_steps + 1, row.name
    assert policies == {"arvrm", "act", "diffusion"}
    # peer_choice's n_action_steps comparison: two rows that differ only in what they execute
    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "benchmarks"))
    from peer_choice import EXECUTING_PART

    one, other = ({f.split("=")[0]: f for f in r.flags} for r in screen.rows if r.name in EXECUTING_PART)
    assert {k for k in one if one[k] != other[k]} == {"--policy.n_action_steps"}


def test_the_confirmation_runs_the_chosen_row_on_seeds_and_eval_seeds_no_screen_used(tmp_path):
    """The confirmation (issue 20, deliverable 6): the row CHOSEN.md names, with the changes round's
    flags, against pretraining only and no pretraining, on training and eval seeds that neither the
    screen nor the changes round used, at 8 seeds x the four tasks."""
    import draccus

    from lerobot_arvrm.config_files import config_path

    parse = lambda name: draccus.parse(ExperimentConfig, args=[f"--config_path={config_path(name)}"])  # noqa: E731
    confirm, changes, screen = parse("confirm_human_branch"), parse("changes_human_branch"), parse("screen_human_branch")
    confirm.validate()
    chosen = (Path(__file__).parents[1] / "benchmarks/results/confirm_human_branch/CHOSEN.md").read_text()
    (row,) = [r for r in confirm.rows if r.name not in ("pretraining only", "no pretraining")]
    assert f'**Chosen: "{row.name}"**' in chosen
    assert row.flags == next(r.flags for r in changes.rows if r.name == row.name)
    assert {r.name for r in confirm.rows} == {row.name, "pretraining only", "no pretraining"}
    assert len(confirm.seeds) >= 8 and not set(confirm.seeds) & (set(changes.seeds) | set(screen.seeds))
    assert confirm.eval_seed >= max(changes.eval_seed, screen.eval_seed) + 1000
    assert confirm.eval_task_list() == confirm.task_list() == changes.task_list() and confirm.eval_episodes >= 25


def test_the_thesis_table_runs_the_issues_rows_and_columns_on_seeds_no_other_table_used():
    """The table of issue 21 (deliverable 5): the four arvrm rows (the AR row with the
    confirmation's flags), each peer the screen chose (CHOSEN.md) at 800 steps and at the steps
    bench_peer_wallclock measured, under all three conditions, at 5 seeds (3 for the unseen
    columns), on training and eval seeds that no other experiment config uses."""
    import draccus

    from lerobot_arvrm.config_files import config_path

    results = Path(__file__).parents[1] / "benchmarks/results"
    parse = lambda path: draccus.parse(ExperimentConfig, args=[f"--config_path={path}"])  # noqa: E731
    table = parse(config_path("thesis_table"))
    table.validate()
    others = [parse(p) for p in sorted(config_path("thesis_table").parent.glob("*.json")) if p.stem != "thesis_table"]
    confirm, screen = (next(c for c in others if c.results.name == name) for name in ("confirm_human_branch", "peer_screen"))
    by_name = {row.name: row for row in table.rows}
    assert by_name["beta 0.1, map warm-up"].flags == next(r.flags for r in confirm.rows if r.name == "beta 0.1, map warm-up")
    assert by_name["pretraining only"].flags == ["--policy.stage1_checkpoint={stage1}", "--policy.human_branch=none"]
    assert by_name["video pretraining (GR-1-style)"].flags == ["--policy.stage1_checkpoint={stage1_frames}", "--policy.human_branch=none"]
    chosen = (results / "peer_screen" / "CHOSEN.md").read_text()
    wallclock = {r["row"]: r for r in json.loads((results / "peer_wallclock.json").read_text())["rows"]}
    peers = [r for r in screen.rows if f"**Chosen: {r.name}**" in chosen]
    assert {r.policy for r in peers} == {"act", "diffusion"}
    for peer in peers:
        steps = wallclock[peer.name]["steps_at_reference_wallclock"]
        at_steps, at_clock = by_name[peer.name], by_name[f"{peer.name}, {steps} steps (same wall-clock)"]
        assert at_steps.policy == at_clock.policy == peer.policy and at_steps.flags == at_clock.flags == peer.flags
        assert not at_steps.steps and at_clock.steps == steps
    assert len(table.rows) == 4 + 2 * len(peers)
    assert table.eval_conditions == ["train", "unseen_language", "unseen_scene"] and table.condition_episodes == 0
    assert len(table.seeds) >= 5 and len(table.condition_seeds) >= 3 and table.eval_episodes >= 25
    assert (table.baseline, table.compare_to) == ("no pretraining", ["video pretraining (GR-1-style)"])
    assert not set(table.seeds) & {s for c in others for s in c.seeds}
    assert table.eval_seed >= max(c.eval_seed + c.eval_episodes for c in others)
    assert (table.tasks, table.steps, table.batch_size, table.demos) == (screen.tasks, screen.steps, screen.batch_size, screen.demos)


def test_a_later_setting_is_recorded_where_set_so_older_cells_stay_valid(tmp_path):
    """benchmark, human_tasks, device and async_envs came after cells were committed: at their
    first values a cell does not record them (a committed table stays this config's), set
    otherwise it does."""
    from lerobot_arvrm.experiment import LATER_SETTINGS, cell_settings

    cfg = _cfg(tmp_path)
    assert not set(LATER_SETTINGS) & set(cell_settings(cfg, cfg.rows[0]))
    libero = dataclasses.replace(cfg, benchmark="libero", tasks="libero_object/0,libero_10/0", human_tasks="all", device="cuda",
                                 async_envs=True)  # fmt: skip
    settings = cell_settings(libero, libero.rows[0])
    assert [settings[name] for name in LATER_SETTINGS] == ["libero", "all", "cuda", True]


@pytest.mark.parametrize("tasks, conditions, message", [
    ("libero_object/0,libero_10/1", ["train"], r"every id in every suite"),
    ("libero_object", ["train"], r"suite/task id"),
    ("libero_object/0", ["train", "unseen_scene"], r"only train"),
])  # fmt: skip
def test_a_libero_table_is_refused_where_lerobots_libero_flags_cannot_name_its_tasks(tmp_path, tasks, conditions, message):
    cfg = dataclasses.replace(_cfg(tmp_path), benchmark="libero", tasks=tasks, eval_conditions=conditions)
    with pytest.raises(ExperimentError, match=message):
        cfg.validate()


def test_libero_cells_carry_chained_subgoals_into_the_table(tmp_path):
    """On LIBERO every cell holds each episode's subgoal count beside its success; the table gives
    each row's mean count with its interval and its paired difference to the baseline."""
    cfg = dataclasses.replace(_cfg(tmp_path), benchmark="libero", tasks="libero_object/0,libero_10/0", eval_tasks="")

    def eval_with_subgoals(cfg, row, seed, task, trained, condition):
        count = [2.0, 1.0, 1.0, 0.0] if row.name == "full AR-VRM" else [1.0, 1.0, 0.0, 0.0]
        return {**fake_eval(cfg, row, seed, "a-v3", trained, condition), "subgoals": count}

    run_cells(cfg, fake_train, eval_with_subgoals)
    assert cell_path(cfg.results, "full AR-VRM", 0, "libero_10/0").name == "libero_10-0.json"
    rows = summarize(cfg)["rows"]
    assert rows["full AR-VRM"]["subgoals"][0] == pytest.approx(1.0) and rows["no pretraining"]["subgoals"][0] == pytest.approx(0.5)
    point, low, high = rows["full AR-VRM"]["subgoals_difference_to_baseline"]
    assert point == pytest.approx(0.5) and low <= point <= high
    table = (cfg.results / "table.md").read_text()
    assert "few-shot LIBERO" in table and "| full AR-VRM | 1.00 [" in table and "chained subgoals" in table


def test_the_first_libero_table_config_parses_and_runs_the_human_branchs_chosen_row(tmp_path):
    """issue 22's first LIBERO table: one libero_object and one libero_10 two-step task, 3 seeds x 20
    episodes, and the AR row is the one the human-branch confirmation runs."""
    import draccus

    from lerobot_arvrm.config_files import config_path

    table = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path('libero_first_table')}"])
    table.validate()
    confirm = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path('confirm_human_branch')}"])
    assert table.benchmark == "libero" and table.task_list() == ["libero_object/0", "libero_10/0"]
    assert len(table.seeds) >= 3 and table.eval_episodes >= 20
    assert [(r.name, r.flags) for r in table.rows] == [(r.name, r.flags) for r in confirm.rows]


def test_a_cuda_table_runs_every_training_and_evaluation_on_the_gpu_and_is_refused_without_one(tmp_path, monkeypatch):
    """``device=cuda`` (the GPU-sized config): every lerobot-train (stage 1, stage 2, a peer) and
    lerobot-eval gets ``--policy.device=cuda``, and the cells name the GPU. On a CPU table the
    arvrm recipes stay as they were (no device flag: the config file says cpu). Without a GPU the
    config is refused before any work."""
    import torch

    from lerobot_arvrm import demo, experiment, pipeline

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cpu = _cfg(tmp_path)
    run_cells(cpu, fake_train, fake_eval)
    gpu = dataclasses.replace(cpu, device="cuda", results=tmp_path / "gpu results")
    with pytest.raises(ExperimentError, match=r"no CUDA GPU.*--device=cpu"):
        run_cells(gpu, lambda *a: pytest.fail("trained"), fake_eval)
    for path in (cpu.results / "cells").rglob("*.json"):  # cells made on a GPU ...
        target = gpu.results / path.relative_to(cpu.results)
        target.parent.mkdir(parents=True, exist_ok=True)
        cell = json.loads(path.read_text())
        cell["settings"]["device"] = "cuda"
        target.write_text(json.dumps(cell))
    run_cells(gpu, lambda *a: pytest.fail("trained"), fake_eval)  # ... finished: nothing to run, no GPU needed
    summarize(gpu)  # and summarised on a machine without one
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda *a: "Fake GPU")
    monkeypatch.setattr(experiment, "_robot_data", lambda cfg: (tmp_path / "robot", {"Open a drawer": [0, 1, 2]}))
    monkeypatch.setattr(demo, "make_human_dataset", lambda out, variants, workers, tasks: out / "human")
    monkeypatch.setattr(demo, "retrieval_shortlist", lambda human: 10)
    monkeypatch.setattr(experiment.Trained, "of", staticmethod(lambda checkpoint: checkpoint))
    flags = {}

    def lerobot_train(train_dir, steps, args, config=None, **kwargs):
        flags.setdefault(train_dir.name.rsplit("_seed", 1)[0], []).extend(args)
        return train_dir

    monkeypatch.setattr(pipeline, "train", lerobot_train)
    monkeypatch.setattr(demo, "train", lerobot_train)
    rows = [Row("no pretraining", ["--policy.human_branch=none"]),
            Row("AR", ["--policy.stage1_checkpoint={stage1}", "--policy.human_branch=ar"]), Row("ACT", [], policy="act")]  # fmt: skip
    for device in ("cpu", "cuda"):
        flags.clear()
        cfg = ExperimentConfig(rows=rows, baseline="no pretraining", demos=2, heldout=1, device=device, out=tmp_path / device)
        cfg.validate()
        for row in rows:
            experiment.train_row(cfg, row, 0)
        if device == "cuda":
            assert all("--policy.device=cuda" in args and "--policy.device=cpu" not in args for args in flags.values()), flags
            assert set(flags) == {"no_pretraining", "stage1", "AR", "ACT"}
        else:
            assert [name for name, args in flags.items() if any(a.startswith("--policy.device") for a in args)] == ["ACT"]
            assert "--policy.device=cpu" in flags["ACT"]
    commands = []
    monkeypatch.setattr(pipeline, "run", lambda cmd, log=None: commands.append(cmd) or (tmp_path / "eval").mkdir()
                        or (tmp_path / "eval" / "eval_info.json").write_text("{}"))  # fmt: skip
    pipeline.lerobot_eval(tmp_path / "ckpt", tmp_path / "eval", ["--env.type=arvrm_metaworld"], 50, seed=3000, batch_size=50,
                          device="cuda", async_envs=True)  # fmt: skip
    assert {"--policy.device=cuda", "--eval.use_async_envs=true", "--eval.batch_size=50"} <= set(commands[0])
    assert experiment.made_on("cuda")["machine"].startswith("Fake GPU (CUDA), ")


def test_the_gpu_sized_libero_config_runs_the_first_tables_rows_on_every_covered_task(tmp_path, monkeypatch):
    """The full-size LIBERO table for a GPU machine: the first table's rows, the tasks the scripted
    expert covers in both suites, 8 seeds, every episode on an init state the data never used."""
    import draccus
    import torch

    from lerobot_arvrm.config_files import config_path

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    full = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path('libero_full_gpu')}"])
    full.validate()
    first = draccus.parse(ExperimentConfig, args=[f"--config_path={config_path('libero_first_table')}"])
    assert (full.device, full.async_envs, len(full.seeds)) == ("cuda", True, 8)
    assert [(r.name, r.flags) for r in full.rows] == [(r.name, r.flags) for r in first.rows]
    assert set(first.task_list()) < set(full.task_list())
    with pytest.raises(ExperimentError, match=r"eval_episodes=26: .* at most 25 episodes"):
        dataclasses.replace(full, eval_episodes=26).validate()


def test_a_libero_task_the_expert_never_solved_stops_the_run_before_training(tmp_path, monkeypatch):
    """The collected data lists episodes by task; a task with none was left out of the split, so
    its policy was trained without it and evaluated on it as if it had been."""
    from lerobot_arvrm import demo, experiment

    robot = tmp_path / "robot"
    (robot / "meta").mkdir(parents=True)
    episodes = [{"suite": "libero_object", "task_id": 0, "episode_index": i} for i in range(3)]
    (robot / "meta" / "arvrm_collect_libero.json").write_text(json.dumps({"episodes": episodes}))
    monkeypatch.setattr(demo, "collect_libero_dataset", lambda *args: robot)
    cfg = ExperimentConfig(benchmark="libero", tasks="libero_object/0,libero_10/0", eval_episodes=20, demos=2, heldout=1,
                           rows=[Row("no pretraining")], out=tmp_path / "out")  # fmt: skip
    monkeypatch.setattr(experiment, "_ROBOT", {})
    with pytest.raises(ExperimentError, match=r"'libero_10/0' has 0 demonstrations"):
        experiment.train_row(cfg, cfg.rows[0], 0)


def test_heldout_mse_of_a_diffusion_policy_reads_its_observation_history(tmp_path):
    """LeRobot's Diffusion Policy reads n_obs_steps frames; a held-out dataset of single frames
    failed its shape check. Each frame's item holds the previous frame and the frame (the first
    padded), from video as the robot data is; the MSE is repeatable (Diffusion samples noise) and
    in units of the actions' std, although Diffusion normalises actions by their range; a constant
    action dimension (a Meta-World gripper command) is left out, where it gave NaN."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from lerobot_arvrm.experiment import action_mse_by_episode, heldout_action_mse, heldout_dataset

    features = {"observation.image": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
                "action": {"dtype": "float32", "shape": (4,), "names": None}}  # fmt: skip
    rng = np.random.default_rng(0)
    ds = LeRobotDataset.create(repo_id="local/diffusion", fps=10, features=features, root=tmp_path / "ds", use_videos=True)
    for ep in range(3):
        for t in range(6):
            ds.add_frame({"observation.image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                          "observation.state": np.full(4, 10 * ep + t, np.float32),
                          "action": np.append(rng.normal(size=3), 1.0).astype(np.float32), "task": "task a"})  # fmt: skip
        ds.save_episode()
    ds.finalize()
    meta = LeRobotDatasetMetadata("local/diffusion", root=tmp_path / "ds")
    config = make_policy_config("diffusion", device="cpu", push_to_hub=False, pretrained_backbone_weights=None,
                                horizon=8, n_action_steps=4, drop_n_last_frames=3, down_dims=(16, 32),
                                noise_scheduler_type="DDIM", num_inference_steps=2)  # fmt: skip
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=meta).eval()
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=meta.stats)

    held = heldout_dataset(policy, "local/diffusion", tmp_path / "ds", [1, 2])
    states = torch.stack([held[i]["observation.state"][:, 0] for i in range(len(held))])
    frame = torch.arange(6).repeat(2)
    expected = (torch.tensor([10.0, 20.0]).repeat_interleave(6) + torch.stack([(frame - 1).clamp(min=0), frame], 1).T).T
    assert torch.equal(states, expected)
    assert [held[i]["observation.state_is_pad"].tolist() for i in range(len(held))] == [[t == 0, False] for t in frame.tolist()]
    assert held[0]["observation.image"].shape == (2, 3, 64, 64) and held[0]["action"].shape == (4,)

    checkpoint = tmp_path / "checkpoint"
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(checkpoint)
    first = heldout_action_mse(checkpoint, tmp_path / "ds", "local/diffusion", [1, 2])
    torch.manual_seed(123)  # what the process drew before does not change the MSE
    assert heldout_action_mse(checkpoint, tmp_path / "ds", "local/diffusion", [1, 2]) == first
    assert set(first) == {1, 2} and all(np.isfinite(v) for v in first.values())

    class Middle:  # acts 0 in Diffusion's normalised space: the middle of each action's range
        config = policy.config

        def predict_action_chunk(self, batch):
            return torch.zeros(len(batch["action"]), 1, 4)

    stats = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in meta.stats["action"].items()}
    actions = torch.stack([held[i]["action"] for i in range(len(held))])
    assert stats["std"][3] == 0
    error = (((stats["min"] + stats["max"]) / 2 - actions)[:, :3] / stats["std"][:3]).pow(2).mean(-1)
    assert action_mse_by_episode(Middle(), preprocessor, postprocessor, held) == pytest.approx(
        {1: float(error[:6].mean()), 2: float(error[6:].mean())}, rel=1e-5)


def test_a_row_with_steps_of_its_own_trains_them_and_says_so(tmp_path, monkeypatch):
    """A peer at arvrm's wall-clock trains fewer steps than the config's: its lerobot-train gets
    them, its cells record them (the other rows' cells stay as they were), the table names them."""
    from lerobot_arvrm import demo, experiment, pipeline
    from lerobot_arvrm.experiment import cell_settings

    trained = {}
    monkeypatch.setattr(experiment, "_robot_data", lambda cfg: (tmp_path / "robot", {"a-v3": [0, 1, 2]}))

    def train(train_dir, steps, args, config=None, **kwargs):
        trained[train_dir.name] = (steps, [a for a in args if a.startswith("--policy.type")])
        train_dir.mkdir(parents=True)
        return train_dir

    def finetune(root, name, robot, human, steps, batch_size, config, flags, **kwargs):
        trained[name] = (steps, "finetune")
        (root / name).mkdir(parents=True)
        return root / name

    monkeypatch.setattr(pipeline, "train", train)
    monkeypatch.setattr(demo, "finetune", finetune)
    monkeypatch.setattr(demo, "make_human_dataset", lambda out, variants, workers, tasks: out / "human")
    monkeypatch.setattr(demo, "pretrain", lambda out, human, steps, batch, config, target, **kwargs: out / "stage1")
    rows = [Row("no pretraining"), Row("ACT, same minutes", policy="act", steps=150), Row("ACT", policy="act"),
            Row("no pretraining, 300 steps", ["--policy.human_branch=none"], steps=300),
            Row("pretraining only, 200 steps", ["--policy.stage1_checkpoint={stage1}", "--policy.human_branch=none"], steps=200)]
    cfg = ExperimentConfig(tasks="a-v3", rows=rows, baseline="no pretraining", demos=2, heldout=1, steps=600,
                           out=tmp_path / "out", results=tmp_path / "res")  # fmt: skip
    for row in rows:
        experiment.train_row(cfg, row, 0)
    assert trained == {"no_pretraining_seed0": (600, []), "ACT,_same_minutes_seed0": (150, ["--policy.type=act"]),
                       "ACT_seed0": (600, ["--policy.type=act"]), "no_pretraining,_300_steps_seed0": (300, []),
                       "pretraining_only,_200_steps_seed0": (200, "finetune")}  # fmt: skip
    assert cell_settings(cfg, rows[1])["row_steps"] == 150
    assert "row_steps" not in cell_settings(cfg, rows[2]) and cell_settings(cfg, rows[2])["steps"] == 600
    experiment.run_experiment(cfg, fake_train, fake_eval)
    assert "(rows with steps of their own: ACT, same minutes: 150; no pretraining, 300 steps: 300; pretraining only, 200 steps: 200)" in (tmp_path / "res" / "table.md").read_text()
    with pytest.raises(ExperimentError, match=r"rows \['ACT, same minutes'\]: steps must be 0"):
        dataclasses.replace(cfg, rows=[rows[0], Row("ACT, same minutes", policy="act", steps=-1)]).validate()


def test_a_row_whose_policy_cannot_be_built_here_is_refused_before_any_work(tmp_path, monkeypatch):
    import importlib.util

    cfg = dataclasses.replace(_cfg(tmp_path), rows=[Row("no pretraining"), Row("peer", policy="actt")], baseline="no pretraining")
    with pytest.raises(ExperimentError, match=r"row 'peer': policy='actt' is not a LeRobot policy type \(.*\bact\b"):
        cfg.validate()
    diffusion = dataclasses.replace(cfg, rows=[Row("no pretraining"), Row("peer", policy="diffusion")])
    diffusion.validate()  # the peers extra is installed here
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "diffusers" else find_spec(name, *a))
    with pytest.raises(ExperimentError, match=r"needs diffusers, which is not installed: pip install 'lerobot_policy_arvrm\[peers\]'"):
        diffusion.validate()


def test_the_peer_choice_applies_its_rule_to_the_screens_cells(tmp_path, monkeypatch):
    """benchmarks/peer_choice.py on cells made up for the screen's rows: within 3 successes of the
    family's best, the lowest held-out MSE wins; executing a quarter of the chunk only with 3 or
    more successes more; a family without a success says so; the wall-clock measurement of the chosen rows."""
    import draccus

    from lerobot_arvrm import experiment
    from lerobot_arvrm.config_files import config_path

    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "benchmarks"))
    import peer_choice

    args = [f"--config_path={config_path('peer_screen')}", f"--results={tmp_path / 'res'}", f"--out={tmp_path / 'out'}"]
    cfg = draccus.parse(ExperimentConfig, args=args)
    # successes per task (4 tasks x 10 episodes), held-out MSE, training minutes
    made_up = {"no pretraining": (6, 0.12, 10.0), "ACT, chunk 20, 256 wide, lr 1e-5": (5, 0.30, 14.0),
               "ACT, chunk 20, 256 wide, lr 1e-4": (7, 0.10, 14.0), "ACT, chunk 10, 256 wide, lr 1e-4": (7.5, 0.15, 20.0),
               "ACT, chunk 50, 256 wide, lr 1e-4": (8, 0.25, 14.0), "ACT, chunk 20, 512 wide, lr 1e-4": (7.25, 0.18, 27.0),
               "ACT, chunk 20 executing 5, 256 wide, lr 1e-4": (7.75, 0.10, 14.0)}  # fmt: skip

    def train(cfg, row, seed):
        minutes = made_up.get(row.name, (0, 0.5 + 0.1 * len(row.flags), 25.0))[2]
        return Trained(Path("/nowhere"), f"{row.name}/{seed}", minutes)

    def evaluate(cfg, row, seed, task, trained, condition):
        per_task, mse, _ = made_up.get(row.name, (0, 0.5 + 0.1 * len(row.flags), 0))
        k = int(per_task) + (task == cfg.task_list()[0] and per_task % 1 > 0) * round(4 * (per_task % 1))
        return {"successes": [i < k for i in range(cfg.eval_episodes)], "heldout_mse": [mse, mse]}

    experiment.run_experiment(cfg, train, evaluate)
    peer_choice.main(args)
    chosen = (tmp_path / "res" / "CHOSEN.md").read_text()
    # ACT: best 32 (chunk 50); candidates >= 29: chunk 50 (0.25), chunk 10 (30, 0.15), 512 wide (29, 0.18);
    # the lowest MSE of all (chunk 20 at 1e-4, 0.10) is 4 successes below the best
    assert "**Chosen: ACT, chunk 10, 256 wide, lr 1e-4**" in chosen
    assert "| ACT, chunk 20, 256 wide, lr 1e-4 | 28/40 | 0.1000 | 14.0 | no |" in chosen
    assert "| ACT, chunk 20, 512 wide, lr 1e-4 | 29/40 | 0.1800 | 27.0 | yes |" in chosen
    assert "Executing 5 of 20: 31 successes, all 20: 28; so the table's ACT executes 3 of its 10 actions" in chosen
    assert ('At no pretraining\'s wall-clock: the steps `benchmarks/bench_peer_wallclock.py --config_path=<this config> --rows '
            '"no pretraining" "ACT, chunk 10, 256 wide, lr 1e-4" "Diffusion, horizon 16, U-Net 64-128-256, lr 1e-4"`') in chosen
    # Diffusion: no success anywhere; the lowest MSE (fewest flags here) is kept, with the note
    assert "**Chosen: Diffusion, horizon 16, U-Net 64-128-256, lr 1e-4**" in chosen
    assert "No Diffusion row succeeded on any episode" in chosen
    assert "2400 steps |" not in chosen  # a row with steps of its own is not a candidate


def test_the_wallclock_benchmark_recovers_planted_startup_and_step_costs(tmp_path, monkeypatch):
    """benchmarks/bench_peer_wallclock.py on trainings whose minutes follow a planted start-up plus
    cost per step (with a slower first round, as a loaded machine gives): the medians' line
    recovers both, and a peer gets the steps that take the reference's 800-step minutes."""
    from lerobot_arvrm.config_files import config_path

    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "benchmarks"))
    import bench_peer_wallclock

    planted = {"no pretraining": (1.0, 0.01), "ACT, chunk 20, 256 wide, lr 1e-4": (0.5, 0.015)}  # minutes: a, per step
    calls = []

    def timed_train(cfg, row, seed):
        (cfg.out / "train").mkdir(parents=True, exist_ok=True)
        startup, per_step = planted[row.name]
        slower = 1.5 if len(calls) < 2 * len(planted) else 1.0  # the first round of both budgets; medians of three drop it
        calls.append((row.name, row.steps, seed))
        return Trained(Path("/nowhere"), "w", slower * (startup + per_step * row.steps))

    monkeypatch.setattr(bench_peer_wallclock, "train_row", timed_train)
    bench_peer_wallclock.main([f"--config_path={config_path('peer_screen')}", "--rows", *planted, "--repeats=3",
                               f"--results={tmp_path}"])  # fmt: skip
    assert calls[:4] == [(name, n, 300) for n in (100, 300) for name in planted]  # rows in turn, budgets in turn
    reference, act = json.loads((tmp_path / "peer_wallclock.json").read_text())["rows"]
    assert reference["startup_minutes"] == pytest.approx(1.0) and reference["seconds_per_step"] == pytest.approx(0.6)
    assert act["startup_minutes"] == pytest.approx(0.5) and act["seconds_per_step"] == pytest.approx(0.9)
    assert act["steps_at_reference_wallclock"] == 570  # (1 + 8 - 0.5) / 0.015 = 566.7
    assert "| 570 |" in (tmp_path / "peer_wallclock.md").read_text()


def test_a_nan_heldout_mse_is_a_named_error_and_no_cell(tmp_path):
    def eval_nan(cfg, row, seed, task, trained, condition):
        return {"successes": [True] * cfg.eval_episodes, "heldout_mse": [0.1, float("nan")]}

    cfg = _cfg(tmp_path)
    with pytest.raises(ExperimentError, match=r"cell no pretraining/seed0/a-v3: held-out action MSE \[0.1, nan\] is not finite"):
        run_cells(cfg, fake_train, eval_nan)
    assert not list((tmp_path / "res").rglob("*.json"))
