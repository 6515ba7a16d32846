"""lerobot-train end to end: train, resume, fine-tune from --policy.path, reload, push folder."""

import json
from types import SimpleNamespace

import pytest
import torch

from cli import run_cli, tiny_policy_args
from synthetic import make_robot_dataset

pytestmark = pytest.mark.slow


def common_args(root, out) -> list[str]:
    return [
        "--dataset.repo_id=local/synthetic",
        f"--dataset.root={root}",
        "--batch_size=4",
        "--num_workers=0",
        "--wandb.enable=false",
        "--log_freq=2",
        f"--output_dir={out}",
    ]


def test_train_resume_finetune_reload_and_push(tmp_path, tiny_vit_dir, monkeypatch):
    root = tmp_path / "dataset"
    dataset = make_robot_dataset(root, episodes=4, frames=10)
    out = tmp_path / "train"

    log = run_cli("lerobot-train", *tiny_policy_args(tiny_vit_dir), *common_args(root, out), "--steps=4", "--save_freq=2")
    assert "l_state" in log
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    files = {p.name for p in checkpoint.iterdir()}
    assert {"config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json", "policy_postprocessor.json"} <= files
    assert json.loads((checkpoint / "config.json").read_text())["type"] == "arvrm"

    # --resume continues from step 4 to 6 in the same output dir.
    run_cli("lerobot-train", f"--config_path={checkpoint / 'train_config.json'}", "--resume=true", "--steps=6")
    step = json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert step["step"] == 6
    assert (out / "checkpoints" / "000004").is_dir() and (out / "checkpoints" / "000006").is_dir()

    # Fine-tune from the checkpoint into a new output dir.
    finetuned = tmp_path / "finetune"
    run_cli("lerobot-train", f"--policy.path={checkpoint}", "--policy.push_to_hub=false", *common_args(root, finetuned), "--steps=2")

    # The reloaded policy + processors predict from a dataset sample, with the training stats.
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_arvrm import ARVRMPolicy

    policy = ARVRMPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    normalizer = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
    torch.testing.assert_close(
        torch.as_tensor(normalizer.stats["observation.state"]["mean"]).float(),
        torch.as_tensor(dataset.meta.stats["observation.state"]["mean"]).float(),
    )
    sample = dataset[0]
    obs = {k: v for k, v in sample.items() if k.startswith("observation.")}
    obs["task"] = sample["task"]
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()

    # push_to_hub: everything up to the upload, with the folder LeRobot would upload captured.
    from lerobot.configs.train import TrainPipelineConfig
    import lerobot.policies.pretrained as pretrained

    captured = tmp_path / "would_upload"

    class OfflineHub:
        def create_repo(self, repo_id, **_):
            return SimpleNamespace(repo_id=repo_id)

        def upload_folder(self, folder_path, allow_patterns, **_):
            import shutil

            shutil.copytree(folder_path, captured)
            return SimpleNamespace(repo_url=SimpleNamespace(url=f"offline://{captured}"))

    monkeypatch.setattr(pretrained, "HfApi", OfflineHub)
    # The model card's YAML check is a hub API call too.
    monkeypatch.setattr(pretrained.ModelCard, "validate", lambda self, *a, **k: None)
    cfg = TrainPipelineConfig.from_pretrained(checkpoint)
    policy.config.repo_id = "someone/arvrm-test"
    policy.push_model_to_hub(cfg)
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= {p.name for p in captured.iterdir()}
    reloaded = ARVRMPolicy.from_pretrained(captured)
    policy.reset()
    torch.testing.assert_close(reloaded.select_action(pre(obs)), policy.select_action(pre(obs)), rtol=0, atol=0)
