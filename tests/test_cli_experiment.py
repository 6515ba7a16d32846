"""arvrm-experiment end to end: real collection, lerobot-train, held-out MSE and lerobot-eval on a tiny table."""

import json

import pytest
from cli import run_cli

from lerobot_arvrm.experiment import Trained

pytestmark = pytest.mark.slow

TINY = {
    "tasks": "button-press-topdown-v3",
    "rows": [{"name": "no pretraining", "flags": ["--policy.human_branch=none"]}],
    "seeds": [0], "eval_episodes": 1, "eval_batch_size": 1, "demos": 1, "heldout": 1, "steps": 4, "batch_size": 2,
    "resolution": 64,
}  # fmt: skip


def test_a_run_of_another_budget_on_the_same_out_trains_again_and_a_finished_table_is_left_alone(tmp_path):
    """The probe of the issue: an --out holding a longer training, a run asking for fewer steps.
    It printed "already trained" and wrote the longer training's results into cells saying the shorter."""
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    cell = "cells/no_pretraining/seed0/button-press-topdown-v3.json"
    common = [f"--config_path={config}", f"--out={tmp_path / 'out'}"]
    run_cli("arvrm-experiment", *common, f"--results={tmp_path / 'four'}")
    output = run_cli("arvrm-experiment", *common, "--steps=2", f"--results={tmp_path / 'two'}")
    four, two = (json.loads((tmp_path / name / cell).read_text()) for name in ("four", "two"))
    assert "already trained" not in output
    assert two["settings"]["steps"] == 2 and two["checkpoint"] != four["checkpoint"]
    recipes = {json.loads(p.read_text())["steps"]: p for p in (tmp_path / "out" / "train").glob("*.recipe.json")}
    assert sorted(recipes) == [2, 4]
    two_steps = recipes[2].with_name(recipes[2].name.removesuffix(".recipe.json")) / "checkpoints/last/pretrained_model"
    assert Trained.of(two_steps).digest == two["checkpoint"]  # the 2-step training was evaluated
    again = run_cli("arvrm-experiment", *common, f"--results={tmp_path / 'four'}")
    assert "lerobot-train" not in again and "lerobot-eval" not in again and "cell done" not in again
    assert json.loads((tmp_path / "four" / cell).read_text()) == four


@pytest.mark.libero
def test_a_libero_table_collects_trains_and_evaluates_with_lerobots_libero_env_and_counts_subgoals(tmp_path):
    """--benchmark=libero: arvrm-collect-libero data of libero_10's two-step task 0, lerobot-train
    with LIBERO's 2-D gripper, lerobot-eval --env.type=arvrm_libero; the cell holds each episode's
    subgoal count and the table reports them."""
    pytest.importorskip("libero", reason="LIBERO runs in its own venv: make test-libero")
    config = tmp_path / "tiny_libero.json"
    config.write_text(json.dumps({**TINY, "benchmark": "libero", "tasks": "libero_10/0", "resolution": 32}))
    results = tmp_path / "results"
    run_cli("arvrm-experiment", f"--config_path={config}", f"--out={tmp_path / 'out'}", f"--results={results}", timeout=1800)
    cell = json.loads((results / "cells/no_pretraining/seed0/libero_10-0.json").read_text())
    assert len(cell["successes"]) == 1 and cell["subgoals"][0] in (0.0, 1.0, 2.0)
    assert cell["settings"]["benchmark"] == "libero" and len(cell["heldout_mse"]) == 1
    table = json.loads((results / "table.json").read_text())
    assert "subgoals" in table["rows"]["no pretraining"]
    assert "few-shot LIBERO" in (results / "table.md").read_text()
