"""Behaviour of the ARVRM policy on tiny generated inputs."""

import pytest
import torch

from lerobot_arvrm.model.backbone import attention_mask
from conftest import IMAGE_SIZE, random_batch, small_config

TWO_CAMERAS = ("observation.images.front", "observation.images.wrist")


def single_steps(batch: dict) -> list[dict]:
    """Split a windowed batch into the per-step batches a rollout would send."""
    steps = []
    for t in range(batch["observation.state"].shape[1]):
        step = {k: v[:, t] for k, v in batch.items() if k.startswith("observation.") and not k.endswith("_is_pad")}
        step["task"] = batch["task"]
        steps.append(step)
    return steps


@pytest.mark.parametrize("cameras", [("observation.image",), TWO_CAMERAS])
def test_output_shapes(make_policy, cameras):
    policy = make_policy(cameras=cameras)
    batch = random_batch(policy.config, batch_size=3)
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert policy.forward(batch, reduction="none")[0].shape == (3,)
    assert policy.predict_window(batch).shape == (3, policy.config.history_length, 4)
    policy.eval()
    assert policy.select_action(single_steps(batch)[0]).shape == (3, 4)


def test_changing_a_future_frame_leaves_earlier_predictions_unchanged(make_policy):
    policy = make_policy(cameras=TWO_CAMERAS).eval()
    batch = random_batch(policy.config, batch_size=2)
    t = 1
    before = policy.predict_window(batch)
    changed = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in batch.items()}
    changed["observation.images.front"][:, t + 1] = torch.rand_like(changed["observation.images.front"][:, t + 1])
    changed["observation.state"][:, t + 1] += 5.0
    after = policy.predict_window(changed)
    torch.testing.assert_close(after[:, : t + 1], before[:, : t + 1])
    assert not torch.allclose(after[:, t + 1], before[:, t + 1])


def test_no_token_attends_to_a_query_token():
    tokens_per_step, steps = 5, 3
    is_query = torch.tensor([False, False, False, False, True])
    valid = torch.tensor([[True, True, True], [False, True, True]])
    allowed = attention_mask(is_query, valid, tokens_per_step)
    query_positions = is_query.repeat(steps)
    valid_rows = valid.repeat_interleave(tokens_per_step, dim=1)
    for b in range(2):
        rows = allowed[b][valid_rows[b]]
        assert not rows[:, query_positions].any(), "a valid token reads a query token"
        assert not rows[:, ~valid_rows[b]].any(), "a valid token reads a padded step"
    # Causal: nothing reads a later token.
    assert not torch.triu(allowed[0], diagonal=1).any()
    # Every row has a key (finite softmax), padded rows included.
    assert allowed.any(-1).all()


def test_padded_prefix_matches_a_short_history(make_policy):
    """LeRobot pads the window's start at an episode start; that must equal a shorter rollout history."""
    policy = make_policy().eval()
    batch = random_batch(policy.config, batch_size=1)
    n_pad = 2
    batch["observation.state_is_pad"][:, :n_pad] = True
    padded = policy.predict_window(batch)[:, -1]
    short = {k: (v[:, n_pad:] if torch.is_tensor(v) else v) for k, v in batch.items()}
    short["observation.state_is_pad"] = torch.zeros(1, policy.config.history_length - n_pad, dtype=torch.bool)
    torch.testing.assert_close(padded, policy.predict_window(short)[:, -1])


def test_a_few_optimizer_steps_lower_the_loss_on_a_fixed_batch(make_policy):
    policy = make_policy(optimizer_lr=3e-3, new_module_lr_multiplier=1.0)
    batch = random_batch(policy.config, batch_size=4)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    losses = []
    for _ in range(100):  # 60 sufficed at some initialisations only (0.57 of the start at seed 0)
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_frozen_encoders_get_no_gradient_and_are_not_optimised(make_policy):
    policy = make_policy()
    trainable = {id(p) for group in policy.get_optim_params() for p in group["params"]}
    for module in (policy.text_encoder, policy.image_encoder):
        assert all(not p.requires_grad and id(p) not in trainable for p in module.parameters())
    policy.train()
    assert not policy.image_encoder.training and not policy.text_encoder.model.training


def test_freeze_backbone_trains_only_the_robot_modules(make_policy):
    policy = make_policy(freeze_backbone=True, cameras=TWO_CAMERAS)
    names = {n for n, p in policy.model.named_parameters() if p.requires_grad}
    robot_only = ("embed_arm_state", "embed_gripper_state", "embed_state", "heads.state", "action_query",
                  "embed_img.1", "embed_patch.1")  # the second camera's projections are new in stage 2
    assert names and all(n.startswith(robot_only) for n in names)
    assert {n.split(".")[0] for n in names} >= {"embed_state", "heads", "action_query", "embed_img"}


def test_cached_select_action_equals_full_recompute(make_policy):
    policy = make_policy(cameras=TWO_CAMERAS).eval()
    steps_total = policy.config.history_length + 3  # the history window slides past its length
    batch = random_batch(policy.config, batch_size=2, time=steps_total)
    policy.reset()
    for t, step in enumerate(single_steps(batch)):
        cached = policy.select_action(step)
        start = max(0, t + 1 - policy.config.history_length)
        window = {k: (v[:, start : t + 1] if torch.is_tensor(v) else v) for k, v in batch.items()}
        full = policy.predict_window(window)[:, -1]
        torch.testing.assert_close(cached, full, rtol=1e-5, atol=1e-6)


def test_strided_rollout_reads_every_stride_th_step_as_the_training_window(make_policy):
    stride = 2
    policy = make_policy(history_stride=stride).eval()
    t = policy.config.history_length
    assert policy.config.observation_delta_indices == [stride * i for i in range(1 - t, 1)]
    total = (t - 1) * stride + 4  # past the span of one window
    batch = random_batch(policy.config, batch_size=2, time=total)
    policy.reset()
    for now, step in enumerate(single_steps(batch)):
        cached = policy.select_action(step)
        frames = list(range(now, -1, -stride))[:t][::-1]  # what the delta indices load, unpadded
        window = {k: (v[:, frames] if torch.is_tensor(v) else v) for k, v in batch.items()}
        torch.testing.assert_close(cached, policy.predict_window(window)[:, -1], rtol=1e-5, atol=1e-6)


def test_cameras_of_different_sizes_train_act_and_reload(tiny_vit_dir, tmp_path):
    """CALVIN's layout: a 200 px static camera and an 84 px gripper camera."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_arvrm import ARVRMPolicy

    sizes = {"observation.images.static": 200, "observation.images.gripper": 84}
    config = small_config(tiny_vit_dir, cameras=tuple(sizes))
    for key, side in sizes.items():
        config.input_features[key] = PolicyFeature(FeatureType.VISUAL, (3, side, side))
    torch.manual_seed(0)
    policy = ARVRMPolicy(config)
    batch = random_batch(config, batch_size=2)
    for key, side in sizes.items():
        batch[key] = torch.rand(2, config.history_length, 3, side, side)
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)
    policy.eval().save_pretrained(tmp_path)
    loaded = ARVRMPolicy.from_pretrained(tmp_path).eval()
    policy.reset()
    for step in single_steps(batch)[:3]:
        torch.testing.assert_close(loaded.select_action(step), policy.select_action(step))


def test_reset_clears_the_history(make_policy):
    policy = make_policy().eval()
    steps = single_steps(random_batch(policy.config, batch_size=2, time=3))
    first = policy.select_action(steps[0])
    policy.select_action(steps[1])
    policy.reset()
    torch.testing.assert_close(policy.select_action(steps[0]), first)


def test_save_load_round_trip_gives_identical_actions(make_policy, tmp_path):
    from lerobot_arvrm import ARVRMPolicy

    policy = make_policy().eval()
    policy.save_pretrained(tmp_path)
    saved = {p.name for p in tmp_path.iterdir()}
    assert {"config.json", "model.safetensors"} <= saved
    loaded = ARVRMPolicy.from_pretrained(tmp_path)
    steps = single_steps(random_batch(policy.config, batch_size=2, time=5))
    policy.reset()
    for step in steps:
        torch.testing.assert_close(loaded.select_action(step), policy.select_action(step), rtol=0, atol=0)


def test_checkpoint_holds_no_frozen_encoder_weights(make_policy, tmp_path):
    import safetensors.torch

    policy = make_policy()
    policy.save_pretrained(tmp_path)
    keys = safetensors.torch.load_file(tmp_path / "model.safetensors").keys()
    assert keys == policy.trainable_state_dict().keys()
    assert not any(k.startswith(("text_encoder.", "image_encoder.")) for k in keys)


def test_loading_a_checkpoint_of_another_architecture_fails(make_policy, tmp_path):
    from lerobot_arvrm import ARVRMPolicy

    make_policy(n_layers=1).save_pretrained(tmp_path)
    with pytest.raises(RuntimeError, match="does not match"):
        ARVRMPolicy._load_as_safetensor(make_policy(), str(tmp_path / "model.safetensors"), "cpu", False)


# ------------------------------------------------------------------ bad inputs
def test_missing_task_string_is_a_clear_error(make_policy):
    policy = make_policy()
    batch = random_batch(policy.config)
    del batch["task"]
    with pytest.raises(KeyError, match="no `task` string"):
        policy.forward(batch)
    batch["task"] = ["", "open the drawer"]
    with pytest.raises(ValueError, match="Empty or non-string `task`"):
        policy.forward(batch)


def test_wrong_image_size_is_a_clear_error_unless_resizing_is_asked_for(make_policy):
    policy = make_policy().eval()
    step = single_steps(random_batch(policy.config, batch_size=2, time=1))[0]
    step["observation.images.front"] = torch.rand(2, 3, 2 * IMAGE_SIZE, 2 * IMAGE_SIZE)
    with pytest.raises(ValueError, match="resize_mismatched_images"):
        policy.select_action(step)
    resizing = make_policy(resize_mismatched_images=True).eval()
    assert resizing.select_action(step).shape == (2, 4)


def test_missing_camera_is_a_clear_error(make_policy):
    policy = make_policy(cameras=TWO_CAMERAS)
    batch = random_batch(policy.config)
    del batch["observation.images.wrist"]
    with pytest.raises(KeyError, match="observation.images.wrist.*rename_map"):
        policy.forward(batch)


def test_dataset_without_state_is_rejected_with_the_fix(tiny_vit_dir):
    from lerobot_arvrm import ARVRMPolicy

    config = small_config(tiny_vit_dir)
    del config.input_features["observation.state"]
    with pytest.raises(ValueError, match="observation.state"):
        ARVRMPolicy(config)


def test_unloadable_encoder_names_the_offline_options(tiny_vit_dir):
    from lerobot_arvrm import ARVRMPolicy
    from lerobot_arvrm.model.encoders import EncoderLoadError

    with pytest.raises(EncoderLoadError, match="offline:minilm") as err:
        ARVRMPolicy(small_config(tiny_vit_dir, text_encoder="no-such-org/no-such-text-model"))
    assert "arvrm_offline.json" in str(err.value)


def test_feature_cache_serves_repeated_frames_without_changing_the_loss(make_policy, monkeypatch):
    plain = make_policy()
    cached = make_policy(feature_cache_mb=16)
    batch = random_batch(plain.config, batch_size=2)
    batch["index"] = torch.tensor([10, 30])
    batch["observation.state_is_pad"][1, :2] = True  # the second window starts at its episode start
    loss_plain, _ = plain.forward(batch)
    loss_cached, _ = cached.forward(batch)
    torch.testing.assert_close(loss_cached, loss_plain)
    # Only the frames of valid steps were encoded and stored.
    assert len(cached._feature_cache) == 2 * cached.config.history_length - 2

    def no_encoding(*_):
        raise AssertionError("the frozen encoder ran for a cached frame")

    monkeypatch.setattr(cached.image_encoder, "forward", no_encoding)
    torch.testing.assert_close(cached.forward(batch)[0], loss_plain)


def test_feature_cache_and_random_shift_cannot_be_combined(tiny_vit_dir):
    with pytest.raises(ValueError, match="random_shift_ratio"):
        small_config(tiny_vit_dir, feature_cache_mb=16, random_shift_ratio=0.05)
