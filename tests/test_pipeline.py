"""The main job's helpers: lerobot-train log parsing, the success table, the loss plot, the eval command."""

import signal
from pathlib import Path

import pytest

from lerobot_arvrm.pipeline import parse_train_log, plot_losses, success_table

LOG = """$ lerobot-train --config_path=x
INFO 2026-12-14 22:51:55 ot_train.py:641 step:1 smpl:2 ep:0 epch:0.08 loss:1.705 grdn:4.902 lr:8.6e-06 updt_s:0.878 data_s:0.153 smp/s:2 l_state:0.572 l_ar:1.133 alpha:0.500
Training:  50%|#####     | 2/4 [00:01<00:01,  1.23step/s]INFO 2026-12-14 22:51:56 ot_train.py:641 step:2 smpl:4 ep:0 epch:0.17 loss:1.557 grdn:1.427 lr:5.1e-06 l_state:0.540 l_ar:1.017 alpha:0.498
$ lerobot-train --config_path=y --resume=true
INFO 2026-12-14 22:53:00 ot_train.py:641 step:2K smpl:16K ep:3 epch:1.2 loss:0.9 l_state:0.4 l_ar:0.5
"""


def test_train_log_rows_keep_every_metric_per_step(tmp_path):
    log = tmp_path / "stage2.log"
    log.write_text(LOG)
    rows = parse_train_log(log)
    assert [r["step"] for r in rows] == [1, 2, 2000]
    assert rows[0]["l_ar"] == 1.133 and rows[1]["alpha"] == 0.498 and rows[0]["lr"] == 8.6e-06
    assert rows[2]["loss"] == 0.9 and "smpl" not in rows[2]
    assert parse_train_log(tmp_path / "missing.log") == []


def test_success_table_lists_each_task_with_its_episodes():
    info = lambda per_task: {  # noqa: E731
        "per_group": {t: {"pc_success": s, "n_episodes": n} for t, (s, n) in per_task.items()},
        "overall": {"pc_success": sum(s * n for s, n in per_task.values()) / sum(n for _, n in per_task.values()),
                    "n_episodes": sum(n for _, n in per_task.values())},
    }
    table = success_table({"a": info({"reach-v3": (100.0, 3), "push-v3": (0.0, 3)}), "b": info({"reach-v3": (33.3, 3)})})
    lines = table.splitlines()
    assert lines[0] == "| run | mean success | push-v3 | reach-v3 | eval episodes |"
    assert lines[2] == "| a | 50.0% | 0.0% (3) | 100.0% (3) | 6 |"
    assert lines[3] == "| b | 33.3% | - | 33.3% (3) | 3 |"


def test_loss_plot_is_written(tmp_path):
    log = tmp_path / "stage2.log"
    log.write_text(LOG)
    plot_losses({"AR": parse_train_log(log)}, tmp_path / "loss.png", ("l_state", "l_ar", "l_kpt"))
    assert (tmp_path / "loss.png").stat().st_size > 5000


def _checkpoint_trained_on(tmp_path: Path, fingerprint: dict | None) -> Path:
    """A checkpoint directory whose train_config.json names a dataset with this collection fingerprint."""
    import json

    root = tmp_path / "data"
    (root / "meta").mkdir(parents=True)
    if fingerprint is not None:
        (root / "meta" / "arvrm_collect.json").write_text(json.dumps({"fingerprint": fingerprint}))
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    (checkpoint / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "local/x", "root": str(root)}}))
    return checkpoint


@pytest.fixture
def lerobot_eval_commands(monkeypatch):
    import json

    from lerobot_arvrm import pipeline

    commands = []

    def fake_run(cmd, log=None):
        commands.append(cmd)
        out = Path(next(a for a in cmd if a.startswith("--output_dir=")).split("=", 1)[1])
        out.mkdir(parents=True)
        (out / "eval_info.json").write_text(json.dumps({"overall": {}}))

    monkeypatch.setattr(pipeline, "run", fake_run)
    return commands


LOOK = {"resolution": 64, "camera": "corner2", "shadows": False, "multisamples": 0, "reflections": False}


def test_evaluate_batches_episodes_and_passes_the_episode_cap(tmp_path, lerobot_eval_commands):
    from lerobot_arvrm import pipeline

    commands = lerobot_eval_commands
    checkpoint = _checkpoint_trained_on(tmp_path, LOOK)
    pipeline.evaluate(checkpoint, tmp_path / "a", "reach-v3", episodes=25)
    pipeline.evaluate(checkpoint, tmp_path / "b", "reach-v3", episodes=3, episode_length=500,
                      policy_flags=("--policy.inference_head=ar",))  # fmt: skip
    assert f"--eval.batch_size={pipeline.EVAL_BATCH_SIZE}" in commands[0]
    assert "--policy.inference_head=ar" in commands[1] and not any("inference_head" in a for a in commands[0])
    assert not any(a.startswith("--env.episode_length") for a in commands[0])  # the task's own cap
    assert "--eval.batch_size=3" in commands[1] and "--env.episode_length=500" in commands[1]
    assert all("--eval.use_async_envs=false" in c for c in commands)


@pytest.mark.parametrize(
    "fingerprint, flags",
    [
        ({**LOOK, "multisamples": 4}, ["--env.observation_height=64", "--env.multisamples=4", "--env.reflections=false"]),
        # collected before the look was recorded: MuJoCo's anti-aliasing and reflections were on
        ({"resolution": 128, "camera": "corner2", "shadows": True},
         ["--env.observation_width=128", "--env.shadows=true", "--env.multisamples=4", "--env.reflections=true"]),
    ],
)  # fmt: skip
def test_evaluate_renders_as_the_training_data_was_rendered(tmp_path, lerobot_eval_commands, fingerprint, flags):
    from lerobot_arvrm import pipeline

    pipeline.evaluate(_checkpoint_trained_on(tmp_path, fingerprint), tmp_path / "eval", "reach-v3", episodes=2)
    assert set(flags) <= set(lerobot_eval_commands[0])


def test_evaluate_refuses_training_data_of_unknown_look_before_running(tmp_path, lerobot_eval_commands):
    from lerobot_arvrm import pipeline

    checkpoint = _checkpoint_trained_on(tmp_path, None)
    with pytest.raises(FileNotFoundError, match=r"data/meta/arvrm_collect\.json.*arvrm-carry-sidecars.*look="):
        pipeline.evaluate(checkpoint, tmp_path / "eval", "reach-v3", episodes=2)
    assert lerobot_eval_commands == []
    # ... unless the caller says how to render
    pipeline.evaluate(checkpoint, tmp_path / "eval", "reach-v3", episodes=2, look={"multisamples": 4})
    assert "--env.multisamples=4" in lerobot_eval_commands[0]


def test_a_relative_data_root_is_found_from_where_training_ran(tmp_path, lerobot_eval_commands, monkeypatch):
    import json

    from lerobot_arvrm import pipeline

    checkpoint = _checkpoint_trained_on(tmp_path, {**LOOK, "multisamples": 4})
    config = json.loads((checkpoint / "train_config.json").read_text())
    config["dataset"]["root"] = "data"  # as typed on lerobot-train's command line in tmp_path
    (checkpoint / "train_config.json").write_text(json.dumps(config))
    monkeypatch.chdir(tmp_path)
    pipeline.evaluate(checkpoint, tmp_path / "eval", "reach-v3", episodes=2)
    assert "--env.multisamples=4" in lerobot_eval_commands[0]
    monkeypatch.chdir(checkpoint)  # elsewhere, the error says what was looked for and why
    with pytest.raises(FileNotFoundError, match=r"ckpt/data .*dataset\.root='data'.*is not a directory"):
        pipeline.evaluate(checkpoint, tmp_path / "eval2", "reach-v3", episodes=2)


def test_reuse_returns_only_an_evaluation_made_by_the_same_command(tmp_path, lerobot_eval_commands):
    from lerobot_arvrm import pipeline

    checkpoint = _checkpoint_trained_on(tmp_path, LOOK)
    (checkpoint / "model.safetensors").write_bytes(b"")
    pipeline.evaluate(checkpoint, tmp_path / "eval", "reach-v3", episodes=2, reuse=True)
    pipeline.evaluate(checkpoint, tmp_path / "eval", "reach-v3", episodes=2, reuse=True)
    assert len(lerobot_eval_commands) == 1  # the second call reused the first
    pipeline.evaluate(checkpoint, tmp_path / "eval", "reach-v3", episodes=2, reuse=True, look={"multisamples": 4})
    assert len(lerobot_eval_commands) == 2  # another look is another evaluation


# ------------------------------------------------------------------ trainings keyed on their recipe
@pytest.fixture
def lerobot_train_commands(monkeypatch):
    """``pipeline.run`` standing in for lerobot-train: a fresh run saves its final checkpoint (its
    weights name its command), a resume continues to ``--steps``; returns the commands run."""
    import hashlib
    import json

    import safetensors.torch
    import torch

    from lerobot_arvrm import pipeline

    commands = []

    def fake_run(cmd, log=None):
        commands.append(cmd)
        flags = dict(a.split("=", 1) for a in cmd[1:] if "=" in a)
        if flags.get("--resume") == "true":
            out = Path(flags["--config_path"]).parents[3]
        else:
            out = Path(flags["--output_dir"])
            assert not out.exists(), "lerobot-train refuses an existing output_dir"
        last = out / "checkpoints" / "last"
        (last / "training_state").mkdir(parents=True, exist_ok=True)
        (last / "pretrained_model").mkdir(parents=True, exist_ok=True)
        (last / "training_state" / "training_step.json").write_text(json.dumps({"step": int(flags["--steps"])}))
        named = torch.tensor(list(hashlib.sha1(" ".join(cmd[1:]).encode()).digest()), dtype=torch.float32)
        safetensors.torch.save_file({"weights": named}, str(last / "pretrained_model" / "model.safetensors"))

    monkeypatch.setattr(pipeline, "run", fake_run)
    return commands


def _robot_dataset(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "data").mkdir()
    (root / "meta" / "info.json").write_text("{}")
    (root / "data" / "file-000.parquet").write_bytes(b"frames")
    return root


def test_a_training_of_other_settings_is_never_reused(tmp_path, lerobot_train_commands):
    """The probe: a directory holding a 20-step training, asked for 10 steps, said "already trained"."""
    from lerobot_arvrm.pipeline import TrainingMismatchError, train

    data = _robot_dataset(tmp_path / "robot")
    args = [f"--dataset.root={data}", "--seed=0"]
    train(tmp_path / "run", 20, args, config=None)
    assert train(tmp_path / "run", 20, args, config=None) and len(lerobot_train_commands) == 1  # the same: reused
    with pytest.raises(TrainingMismatchError, match=r"run was trained with other settings.*steps: 20 \(there\) != 10 \(now\)"):
        train(tmp_path / "run", 10, args, config=None)
    with pytest.raises(TrainingMismatchError, match=r"args"):
        train(tmp_path / "run", 20, [*args[:1], "--seed=1"], config=None)
    (data / "data" / "file-000.parquet").write_bytes(b"other frames")  # the dataset changed in place
    with pytest.raises(TrainingMismatchError, match=r"inputs\.--dataset\.root\.dataset"):
        train(tmp_path / "run", 20, args, config=None)
    assert len(lerobot_train_commands) == 1


def test_a_training_records_its_minutes_and_a_reused_one_keeps_them(tmp_path, lerobot_train_commands, monkeypatch):
    from lerobot_arvrm import pipeline

    clock = iter([100.0, 100.0 + 7.5 * 60])  # lerobot-train ran 7.5 minutes
    monkeypatch.setattr(pipeline.time, "monotonic", lambda: next(clock))
    args = [f"--dataset.root={_robot_dataset(tmp_path / 'robot')}", "--seed=0"]
    checkpoint = pipeline.train(tmp_path / "run", 20, args, config=None)
    assert pipeline.training_minutes(checkpoint) == pytest.approx(7.5)
    assert pipeline.train(tmp_path / "run", 20, args, config=None) == checkpoint and len(lerobot_train_commands) == 1
    assert pipeline.training_minutes(checkpoint) == pytest.approx(7.5)  # reused: the time of its training
    assert pipeline.training_minutes(tmp_path / "elsewhere" / "checkpoints" / "last" / "pretrained_model") is None


def test_a_dataset_sidecar_edit_keeps_the_training_and_a_new_stage_one_checkpoint_does_not(tmp_path, lerobot_train_commands):
    from lerobot_arvrm.pipeline import TrainingMismatchError, train

    data = _robot_dataset(tmp_path / "robot")
    stage1 = tmp_path / "stage1"
    stage1.mkdir()
    (stage1 / "model.safetensors").write_bytes(b"weights")
    args = [f"--dataset.root={data}", f"--policy.stage1_checkpoint={stage1}"]
    train(tmp_path / "run", 4, args, config=None)
    (data / "meta" / "arvrm_collect.json").write_text("{}")  # arvrm-carry-sidecars: no training reads it
    train(tmp_path / "run", 4, args, config=None)
    (stage1 / "model.safetensors").write_bytes(b"other weights")  # stage 1 trained again, same path
    with pytest.raises(TrainingMismatchError, match=r"inputs\.--policy\.stage1_checkpoint\.files"):
        train(tmp_path / "run", 4, args, config=None)
    assert len(lerobot_train_commands) == 1


def test_keyed_trainings_of_other_settings_train_beside(tmp_path, lerobot_train_commands):
    from lerobot_arvrm.pipeline import train

    data = _robot_dataset(tmp_path / "robot")
    twenty = train(tmp_path / "run", 20, [f"--dataset.root={data}"], config=None, keyed=True)
    ten = train(tmp_path / "run", 10, [f"--dataset.root={data}"], config=None, keyed=True)
    assert ten != twenty and (twenty / "model.safetensors").read_bytes() != (ten / "model.safetensors").read_bytes()
    assert train(tmp_path / "run", 20, [f"--dataset.root={data}"], config=None, keyed=True) == twenty
    assert len(lerobot_train_commands) == 2


def test_a_training_without_a_recipe_is_refused(tmp_path, lerobot_train_commands):
    """A directory trained by an older lerobot-arvrm (no recipe beside it) is not taken as this run's."""
    from lerobot_arvrm.pipeline import TrainingMismatchError, recipe_path, train

    train(tmp_path / "run", 4, ["--seed=0"], config=None)
    recipe_path(tmp_path / "run").unlink()
    with pytest.raises(TrainingMismatchError, match=r"no record of the settings that made it"):
        train(tmp_path / "run", 4, ["--seed=0"], config=None)
    recipe_path(tmp_path / "run").write_text('{"steps": 4, "ar')
    with pytest.raises(TrainingMismatchError, match=r"run\.recipe\.json is truncated or not JSON"):
        train(tmp_path / "run", 4, ["--seed=0"], config=None)


def test_an_interrupted_training_resumes_or_restarts_as_asked(tmp_path, lerobot_train_commands):
    import json

    from lerobot_arvrm.pipeline import train

    def interrupt(run_dir: Path) -> None:  # a kill after the step-5 checkpoint of a 20-step run
        (run_dir / "checkpoints" / "last" / "training_state" / "training_step.json").write_text(json.dumps({"step": 5}))

    train(tmp_path / "a", 20, ["--seed=0"], config=None)
    interrupt(tmp_path / "a")
    train(tmp_path / "a", 20, ["--seed=0"], config=None)
    assert "--resume=true" in lerobot_train_commands[-1]
    train(tmp_path / "b", 20, ["--seed=0"], config=None, resume_interrupted=False)
    assert "--save_freq=20" in lerobot_train_commands[-1]  # nothing to resume from is saved
    interrupt(tmp_path / "b")
    train(tmp_path / "b", 20, ["--seed=0"], config=None, resume_interrupted=False)
    assert "--resume=true" not in lerobot_train_commands[-1] and f"--output_dir={tmp_path / 'b'}" in lerobot_train_commands[-1]


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("logged", [True, False])
def test_a_command_and_what_it_started_die_with_the_job_that_runs_it(tmp_path, logged, signum):
    """A killed runner must not leave its lerobot-train writing on into a directory the rerun trains
    in again, nor the processes lerobot-train started (its DataLoader workers block in their queues
    when it dies): here a child that starts a grandchild ignoring SIGTERM and its parent's death."""
    import os
    import subprocess
    import sys
    import textwrap
    import time

    from processes import alive

    pids = tmp_path / "pids"
    grandchild = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(120)"
    child = (
        f"import os, subprocess, sys, time; g = subprocess.Popen([sys.executable, '-c', {grandchild!r}]); "
        f"open({str(pids)!r}, 'w').write(f'{{os.getpid()}} {{g.pid}}'); time.sleep(120)"
    )
    job = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from lerobot_arvrm.pipeline import run
        run([sys.executable, "-c", {child!r}], log=Path({str(tmp_path / 'log')!r}) if {logged} else None)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    # A shell's background jobs (CI's) inherit SIGINT ignored, and a job that ignores the signal
    # outlives the test's sleeps and then passes: restore Ctrl-C's default, as in a terminal.
    proc = subprocess.Popen(
        [sys.executable, "-c", job], env=env, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
    )
    deadline = time.time() + 60
    while not (pids.is_file() and len(pids.read_text().split()) == 2) and time.time() < deadline:
        time.sleep(0.05)
    started = [int(p) for p in pids.read_text().split()]
    proc.send_signal(signum)
    proc.wait(timeout=60)  # the command sleeps 120 s: a job that waited for it has not ended it
    deadline = time.time() + 10
    while any(alive(p) for p in started) and time.time() < deadline:
        time.sleep(0.05)
    left = [p for p in started if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"{len(left)} of the command's processes (the command, its child) outlived the job that ran it"


def test_a_failing_command_is_named_by_its_own_command_line(tmp_path):
    import subprocess
    import sys

    from lerobot_arvrm.pipeline import run

    for log in (None, tmp_path / "log"):
        with pytest.raises(subprocess.CalledProcessError) as failed:
            run([sys.executable, "-c", "raise SystemExit(3)"], log=log)
        assert failed.value.returncode == 3 and failed.value.cmd == [sys.executable, "-c", "raise SystemExit(3)"]


def test_a_reused_training_with_a_truncated_checkpoint_is_refused_or_trained_again(tmp_path, lerobot_train_commands):
    from lerobot_arvrm.pipeline import TrainingMismatchError, checkpoint_of, train

    for resume_interrupted in (True, False):
        run = tmp_path / f"run_{resume_interrupted}"
        train(run, 4, ["--seed=0"], config=None, resume_interrupted=resume_interrupted)
        (checkpoint_of(run) / "model.safetensors").write_bytes(b"\x10")  # a copy cut short
        if resume_interrupted:
            with pytest.raises(TrainingMismatchError, match=r"model\.safetensors is truncated or damaged.*delete it to train it again"):
                train(run, 4, ["--seed=0"], config=None)
        else:
            before = len(lerobot_train_commands)
            train(run, 4, ["--seed=0"], config=None, resume_interrupted=False)
            assert len(lerobot_train_commands) == before + 1 and "--resume=true" not in lerobot_train_commands[-1]


def test_the_code_digest_follows_what_the_code_does_not_its_docstrings(tmp_path):
    import shutil

    from lerobot_arvrm.pipeline import code_digest

    package = tmp_path / "package"
    package.mkdir()
    module = package / "module.py"
    module.write_text('"""A module."""\n\ndef f(x):\n    """Double."""\n    return 2 * x  # twice\n')
    (package / "config.json").write_text('{"a": 1, "b": 2}')
    before = code_digest(package)
    copy = tmp_path / "copy"
    shutil.copytree(package, copy)
    (copy / "module.py").write_text('"""The module, documented better."""\n\n\ndef f(x):\n    """Twice x."""\n\n    return 2 * x\n')
    (copy / "config.json").write_text('{\n  "b": 2,\n  "a": 1\n}')
    assert code_digest(copy) == before  # docstrings, comments, layout
    changed = tmp_path / "changed"  # another directory: the digest is computed once per process
    shutil.copytree(package, changed)
    (changed / "module.py").write_text('"""A module."""\n\ndef f(x):\n    """Double."""\n    return 3 * x  # twice\n')
    assert code_digest(changed) != before
