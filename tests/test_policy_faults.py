"""What the policy refuses: non-finite losses, weights and inputs, wrong shapes, broken
checkpoint files, and normalisation without statistics (a "blind" policy)."""

import json

import pytest
import safetensors.torch
import torch
from conftest import random_batch, random_human_batch, small_config, small_human_config
from test_policy import single_steps

from lerobot_arvrm import ARVRMPolicy
from lerobot_arvrm.processor_arvrm import MissingStatsError, make_arvrm_pre_post_processors


def stats(config, drop: str | None = None) -> dict:
    features = {**config.input_features, **config.output_features}
    out = {k: {"mean": torch.zeros(f.shape[-1:]), "std": torch.ones(f.shape[-1:])} for k, f in features.items() if f.type.value != "VISUAL"}
    out.pop(drop, None)
    return out


def test_a_non_finite_loss_stops_training_with_a_named_error(tiny_vit_dir):
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir)).train()
    batch = random_human_batch(policy.config, batch_size=2)
    batch["observation.hand_keypoints"][0, 1, 5] = 1e30  # z in the wrong unit: the MSE overflows
    batch["index"] = torch.tensor([7, 8])
    with pytest.raises(FloatingPointError, match=r"non-finite training loss .* frames \[7, 8\]"):
        policy.forward(batch)


def test_nan_weights_are_refused_at_load_and_as_a_stage_one_start(tiny_vit_dir, tmp_path):
    stage1 = ARVRMPolicy(small_human_config(tiny_vit_dir))
    with torch.no_grad():
        stage1.model.transformer.ln_f.weight[0] = float("nan")
    stage1.save_pretrained(tmp_path / "stage1")
    with pytest.raises(ValueError, match="hold NaN or inf"):
        ARVRMPolicy.from_pretrained(tmp_path / "stage1")
    with pytest.raises(ValueError, match="stage1_checkpoint=.*hold NaN or inf"):
        ARVRMPolicy(small_config(tiny_vit_dir, stage1_checkpoint=str(tmp_path / "stage1")))


@pytest.mark.parametrize("key", ["observation.state", "observation.images.front"])
def test_select_action_refuses_non_finite_inputs_naming_the_key(make_policy, key):
    policy = make_policy().eval()
    steps = single_steps(random_batch(policy.config, batch_size=2, time=2))
    policy.select_action(steps[0])
    steps[1][key] = steps[1][key].clone()
    steps[1][key].view(-1)[3] = float("nan")
    with pytest.raises(ValueError, match=f"`{key}` holds non-finite values"):
        policy.select_action(steps[1])


def test_a_state_of_the_wrong_size_is_a_named_error(make_policy):
    policy = make_policy().eval()
    step = single_steps(random_batch(policy.config, batch_size=2, time=1))[0]
    step["observation.state"] = torch.zeros(2, 7)
    with pytest.raises(ValueError, match=r"must be \(batch, 4\) at inference .* got \(2, 7\)"):
        policy.select_action(step)


def test_a_truncated_config_json_is_a_named_error(make_policy, tmp_path):
    make_policy().save_pretrained(tmp_path)
    config = tmp_path / "config.json"
    config.write_text(config.read_text()[:40])
    with pytest.raises(ValueError, match="config.json is not valid JSON"):
        ARVRMPolicy.from_pretrained(tmp_path)


def test_processors_refuse_features_without_statistics_unless_allowed(tiny_vit_dir):
    config = small_config(tiny_vit_dir)
    make_arvrm_pre_post_processors(config, stats(config))
    for missing in (None, "observation.state", "action"):
        given = None if missing is None else stats(config, drop=missing)
        with pytest.raises(MissingStatsError, match=(missing or "observation.state") + r"\.mean"):
            make_arvrm_pre_post_processors(config, given)
    config.allow_missing_stats = True
    make_arvrm_pre_post_processors(config, stats(config, drop="action"))


def test_a_checkpoint_whose_statistics_lack_a_feature_is_refused(make_policy, tmp_path):
    policy = make_policy()
    policy.save_pretrained(tmp_path)
    pre, _ = make_arvrm_pre_post_processors(policy.config, stats(policy.config))
    pre.save_pretrained(tmp_path)
    ARVRMPolicy.from_pretrained(tmp_path)
    [stats_file] = tmp_path.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    kept = {k: v for k, v in safetensors.torch.load_file(stats_file).items() if not k.startswith("observation.state.")}
    safetensors.torch.save_file(kept, stats_file)
    with pytest.raises(MissingStatsError, match=r"observation\.state\.mean"):
        ARVRMPolicy.from_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["type"] == "arvrm"


def truncate(path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("keep", [0.0, 0.5])
def test_a_truncated_model_safetensors_names_the_file_as_policy_path_and_as_stage_one(tiny_vit_dir, tmp_path, keep):
    from lerobot_arvrm.checkpoint import DamagedCheckpointError

    ARVRMPolicy(small_human_config(tiny_vit_dir)).save_pretrained(tmp_path / "stage1")
    truncate(tmp_path / "stage1" / "model.safetensors", keep)
    damaged = rf"{tmp_path / 'stage1' / 'model.safetensors'} cannot be read .* checkpoint is damaged"
    with pytest.raises(DamagedCheckpointError, match=damaged):
        ARVRMPolicy.from_pretrained(tmp_path / "stage1")
    with pytest.raises(DamagedCheckpointError, match=damaged):
        ARVRMPolicy(small_config(tiny_vit_dir, stage1_checkpoint=str(tmp_path / "stage1")))


@pytest.mark.parametrize("processor", ["policy_preprocessor", "policy_postprocessor"])
def test_a_truncated_statistics_file_names_the_file(make_policy, tmp_path, processor):
    """lerobot-eval and the runner load the policy (checked here) before its processors."""
    from lerobot_arvrm.checkpoint import DamagedCheckpointError

    policy = make_policy()
    policy.save_pretrained(tmp_path)
    for pipeline in make_arvrm_pre_post_processors(policy.config, stats(policy.config)):
        pipeline.save_pretrained(tmp_path)
    [stats_file] = tmp_path.glob(f"{processor}_step_*.safetensors")
    truncate(stats_file, 0.5)
    with pytest.raises(DamagedCheckpointError, match=rf"{stats_file} cannot be read .* checkpoint is damaged"):
        ARVRMPolicy.from_pretrained(tmp_path)
