"""The main job's helpers: lerobot-train log parsing, the success table, the loss plot, the eval command."""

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
    pipeline.evaluate(checkpoint, tmp_path / "b", "reach-v3", episodes=3, episode_length=500)
    assert f"--eval.batch_size={pipeline.EVAL_BATCH_SIZE}" in commands[0]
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
