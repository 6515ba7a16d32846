"""Stage 1 (keypoint pretraining) and stage 2 (fine-tuning with retrieved human windows)."""

import shutil

import pytest
import torch
from conftest import (
    HUMAN_CAMERA,
    random_batch,
    random_human_batch,
    random_human_windows,
    small_config,
    small_human_config,
)
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_arvrm import ARVRMPolicy
from lerobot_arvrm.human.keypoints import keypoints_from_feature


def make_stage1(tiny_vit_dir, path, **overrides):
    """A stage-1 checkpoint of ``small_human_config`` (with ``overrides``) at ``path``."""
    torch.manual_seed(0)
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir, **overrides))
    # One training step so that HandFormer's BatchNorm statistics differ from their init.
    policy.train()
    policy.forward(random_human_batch(policy.config, 4))
    policy.save_pretrained(path)
    return path


@pytest.fixture
def stage1_dir(tiny_vit_dir, tmp_path):
    return make_stage1(tiny_vit_dir, tmp_path / "stage1")


def stage2_policy(tiny_vit_dir, stage1_dir, human_root, **overrides) -> ARVRMPolicy:
    torch.manual_seed(1)
    fields = dict(stage1_checkpoint=str(stage1_dir), human_branch="ar", human_root=str(human_root))
    return ARVRMPolicy(small_config(tiny_vit_dir, **{**fields, **overrides}))


def with_human_windows(policy: ARVRMPolicy, batch_size: int = 2, seed: int = 0) -> dict:
    batch = random_batch(policy.config, batch_size=batch_size, seed=seed)
    batch.update(random_human_windows(policy, batch_size, policy.config.num_retrieved, seed).to_batch())
    return batch


def test_stage_one_loss_falls_on_moving_hands(tiny_vit_dir):
    torch.manual_seed(0)
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir, pretrain_optimizer_lr=3e-3)).train()
    batch = random_human_batch(policy.config, batch_size=4)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    losses = []
    for _ in range(40):
        loss, metrics = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert "l_kpt" in metrics
    assert losses[-1] < 0.3 * losses[0]


def test_stage_one_loss_counts_only_present_hands_of_valid_next_steps(tiny_vit_dir):
    torch.manual_seed(0)
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir)).eval()
    batch = random_human_batch(policy.config, batch_size=2)
    base = policy.forward(batch)[0]

    absent = {**batch, "observation.hand_keypoints": batch["observation.hand_keypoints"].clone()}
    keypoints_from_feature(absent["observation.hand_keypoints"])[0, 1:, 0] += 5.0  # sample 0's left hand is absent throughout
    torch.testing.assert_close(policy.forward(absent)[0], base)

    padded = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in batch.items()}
    padded["observation.hand_keypoints_is_pad"][:, -1] = True  # past the clip's end
    padded["observation.hand_keypoints"][:, -1] += 5.0
    torch.testing.assert_close(policy.forward(padded)[0], policy.forward({**batch, "observation.hand_keypoints_is_pad": padded["observation.hand_keypoints_is_pad"]})[0])

    present = {**batch, "observation.hand_keypoints": batch["observation.hand_keypoints"].clone()}
    keypoints_from_feature(present["observation.hand_keypoints"])[0, -1, 1] += 5.0  # a present hand's target
    assert policy.forward(present)[0] > base


def test_keypoint_query_reads_only_the_past(tiny_vit_dir):
    torch.manual_seed(0)
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir)).eval()
    batch = random_human_batch(policy.config, batch_size=2)
    t = policy.config.history_length

    def predictions(b):
        frames = b["observation.images.ego"][:, :t, None]
        cls, patches = policy._encode_frames(frames)
        kp, present = keypoints_from_feature(b["observation.hand_keypoints"][:, :t]), b["observation.hand_present"][:, :t] > 0.5
        valid = torch.ones(2, t, dtype=torch.bool)
        return policy.model.forward_pretrain(policy._language(b), kp, present, cls, patches, valid)

    changed = {**batch, "observation.hand_keypoints": batch["observation.hand_keypoints"].clone()}
    changed["observation.hand_keypoints"][:, 2] += 0.3
    before, after = predictions(batch), predictions(changed)
    torch.testing.assert_close(before[:, :2], after[:, :2])
    assert not torch.allclose(before[:, 2:], after[:, 2:])


def test_stage_two_starts_from_the_stage_one_weights(tiny_vit_dir, stage1_dir, tiny_human_root):
    import safetensors.torch

    stage1 = {k.removeprefix("model."): v for k, v in safetensors.torch.load_file(stage1_dir / "model.safetensors").items()}
    policy = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root)
    state = policy.model.state_dict()
    shared_and_keypoint = [k for k in state if k.startswith(("transformer.", "resampler.", "embed_lang.", "keypoint_encoder.", "heads.keypoint.", "embed_img.0."))]
    assert shared_and_keypoint
    for key in shared_and_keypoint:
        torch.testing.assert_close(state[key], stage1[key], msg=key)
    # BatchNorm running statistics come along (they were updated by stage 1's training step).
    running = [k for k in shared_and_keypoint if k.endswith("running_mean")]
    assert running and any(stage1[k].abs().sum() > 0 for k in running)
    torch.testing.assert_close(state["action_query"], stage1["keypoint_query"])
    assert not any(k.startswith(("heads.state.", "analogy.", "embed_state.")) for k in stage1)


def test_stage_two_without_pretraining_and_without_human_branch_has_no_keypoint_modules(make_policy):
    policy = make_policy()  # human_branch="none", no stage-1 checkpoint: GR-1-style training
    names = [n for n, _ in policy.model.named_parameters()]
    assert not any(n.startswith(("keypoint_encoder.", "heads.keypoint.", "analogy.")) for n in names)


def test_stage_one_checkpoint_of_another_architecture_is_refused(tiny_vit_dir, stage1_dir, tiny_human_root):
    with pytest.raises(ValueError, match="dim_model: 32 in the checkpoint, 64 here"):
        stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root, dim_model=64)


def test_human_branch_without_a_human_dataset_is_refused(tiny_vit_dir):
    with pytest.raises(ValueError, match="--policy.human_root"):
        ARVRMPolicy(small_config(tiny_vit_dir, human_branch="ar"))


def test_a_human_root_that_holds_no_dataset_is_refused_at_once_and_left_alone(tiny_vit_dir, stage1_dir, tmp_path):
    typo = tmp_path / "humna"
    with pytest.raises(FileNotFoundError, match="--policy.human_root=.*humna: no LeRobotDataset there"):
        stage2_policy(tiny_vit_dir, stage1_dir, typo)
    assert not typo.exists()


@pytest.mark.parametrize("branch", ["ar", "replay"])
def test_human_branch_without_stage_one_is_refused_unless_allowed(tiny_vit_dir, tiny_human_root, branch):
    fields = dict(human_branch=branch, human_root=str(tiny_human_root))
    with pytest.raises(ValueError, match="no --policy.stage1_checkpoint"):
        ARVRMPolicy(small_config(tiny_vit_dir, **fields))
    ARVRMPolicy(small_config(tiny_vit_dir, allow_untrained_keypoint_modules=True, **fields))


@pytest.mark.parametrize("freeze_backbone", [False, True])
def test_stage_two_step_changes_only_the_trainable_modules(tiny_vit_dir, stage1_dir, freeze_backbone, tiny_human_root):
    policy = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root, freeze_backbone=freeze_backbone, optimizer_lr=1e-2).train()
    before = {k: v.clone() for k, v in policy.model.state_dict().items()}
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    loss, metrics = policy.forward(with_human_windows(policy))
    loss.backward()
    optimizer.step()
    after = policy.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}

    frozen = [k for k in before if k.startswith(("keypoint_encoder.", "heads.keypoint.", "keypoint_query"))]
    assert frozen and not changed & set(frozen), sorted(changed & set(frozen))  # BN statistics included
    for key in ("analogy.m", "analogy.alpha", "analogy.readout.weight", "embed_state.weight", "heads.state.out.weight"):
        assert key in changed, key
    transformer = {k for k in before if k.startswith("transformer.")}
    assert (transformer <= changed) if not freeze_backbone else not (transformer & changed)
    assert {"l_state", "l_ar", "alpha"} <= set(metrics)


def test_ar_loss_pairs_only_valid_steps_of_both_windows(tiny_vit_dir, stage1_dir, tiny_human_root):
    policy = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root).eval()
    batch = with_human_windows(policy)
    base = policy.forward(batch)[1]["l_ar"]
    # Sample 0's first window starts at its clip's first frame after 2 padded steps: values
    # there must not matter.
    edited = dict(batch)
    edited["observation.human.cls"] = batch["observation.human.cls"].clone()
    edited["observation.human.cls"][0, 0, :2] += 100.0
    assert policy.forward(edited)[1]["l_ar"] == pytest.approx(base, rel=1e-6)
    edited["observation.human.cls"][0, 0, 2] += 100.0
    assert policy.forward(edited)[1]["l_ar"] != pytest.approx(base, rel=1e-6)


def test_replay_branch_trains_the_keypoint_head_on_retrieved_windows(tiny_vit_dir, stage1_dir, tiny_human_root):
    policy = stage2_policy(
        tiny_vit_dir, stage1_dir, tiny_human_root, human_branch="replay", freeze_keypoint_modules=False
    ).train()
    loss, metrics = policy.forward(with_human_windows(policy))
    loss.backward()
    assert {"l_state", "l_kpt"} <= set(metrics) and "l_ar" not in metrics
    assert not hasattr(policy.model, "analogy")
    assert policy.model.heads["keypoint"].out.weight.grad.abs().sum() > 0


def test_stage_two_checkpoint_acts_without_human_data_or_stage_one(tiny_vit_dir, stage1_dir, tmp_path, tiny_human_root):
    human = shutil.copytree(tiny_human_root, tmp_path / "human")
    policy = stage2_policy(tiny_vit_dir, stage1_dir, human).eval()
    policy.save_pretrained(tmp_path / "stage2")
    shutil.rmtree(stage1_dir)  # neither the stage-1 checkpoint nor the human data exist at eval
    shutil.rmtree(human)
    loaded = ARVRMPolicy.from_pretrained(tmp_path / "stage2").eval()
    step = {k: (v[:, 0] if torch.is_tensor(v) else v) for k, v in random_batch(loaded.config, 2).items()}
    policy.reset(), loaded.reset()
    torch.testing.assert_close(loaded.select_action(step), policy.select_action(step))


def test_the_keypoint_token_cache_is_bounded_and_serves_the_same_tokens(tiny_vit_dir, stage1_dir, tiny_human_root):
    from lerobot_arvrm.model.keypoint_encoder import KeypointTokenCache

    policy = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root).eval()
    token_bytes = policy.config.dim_model * 4
    policy.model.keypoint_token_cache = KeypointTokenCache(max_bytes=5 * token_bytes)
    batch = with_human_windows(policy)  # 2 x 2 windows of 4 steps: more than 5 distinct frames
    first = policy.forward(batch)[0]
    assert len(policy.model.keypoint_token_cache) == 5
    torch.testing.assert_close(policy.forward(batch)[0], first)
    assert len(policy.model.keypoint_token_cache) == 5


def test_cached_frozen_keypoint_tokens_equal_the_encoder(tiny_vit_dir, stage1_dir, tiny_human_root):
    cached = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root).eval()  # frozen: tokens cached per frame
    direct = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root, freeze_keypoint_modules=False).eval()
    batch = with_human_windows(cached)
    first = cached.forward(batch)[0]
    torch.testing.assert_close(cached.forward(batch)[0], first)  # served from the cache
    torch.testing.assert_close(direct.forward(batch)[0], first)


def test_stage_one_refuses_the_old_keypoint_layout(tiny_vit_dir):
    config = small_human_config(tiny_vit_dir)
    config.input_features["observation.hand_keypoints"] = PolicyFeature(FeatureType.STATE, (2, 21, 3))
    with pytest.raises(ValueError, match=r"must have shape \(126,\), got \(2, 21, 3\).*arvrm-convert-human"):
        ARVRMPolicy(config)


def test_repeated_retrieved_windows_give_what_running_every_copy_gives(tiny_vit_dir, stage1_dir, tiny_human_root):
    # Samples of one task retrieve the same clips; each distinct window runs once and is shared.
    # Outputs and gradients must equal those of running every copy (copies told apart by index).
    from lerobot_arvrm.retrieval.windows import HumanWindows

    policy = stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root, freeze_keypoint_modules=False).eval()
    windows = random_human_windows(policy, 3, 2, seed=4)
    rows = torch.tensor([0, 1, 0, 1, 4, 0])  # sample 1 retrieved sample 0's pair, sample 2 one of them again
    shared = HumanWindows(**{k: v.view(3, 2, *v.shape[1:]) for k, v in vars(windows.flatten().select(rows)).items()})
    apart = HumanWindows(**{**vars(shared), "frame_index": torch.arange(6).view(3, 2) * 100 + 7})

    def out_and_grads(w):
        policy.zero_grad()
        out = policy.model.human_window(w)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        return out.detach(), {n: p.grad.clone() for n, p in policy.model.named_parameters() if p.grad is not None}

    (out_shared, grads_shared), (out_apart, grads_apart) = out_and_grads(shared), out_and_grads(apart)
    torch.testing.assert_close(out_shared, out_apart, rtol=1e-5, atol=1e-5)
    assert grads_shared.keys() == grads_apart.keys() and grads_shared
    for name, grad in grads_shared.items():
        torch.testing.assert_close(grad, grads_apart[name], rtol=1e-4, atol=1e-5, msg=name)
    assert not torch.allclose(out_shared[2, 0], out_shared[0, 0])  # distinct windows stay distinct


# ---------------------------------------------------------------------------------------------
# seeds that pair: one training seed gives every row the same start and the same random draws

PAIRED_FIELDS = dict(dropout=0.1, random_shift_ratio=0.05, optimizer_lr=1e-2)


def row_policy(tiny_vit_dir, stage1_dir, human_root, branch: str, seed: int = 3, **overrides) -> ARVRMPolicy:
    """The policy a row of the ladder builds at one training seed (lerobot-train seeds first)."""
    torch.manual_seed(seed)
    stage1 = {} if branch == "scratch" else dict(stage1_checkpoint=str(stage1_dir))
    human = dict(human_root=str(human_root)) if branch in ("ar", "replay") else {}
    fields = dict(human_branch="none" if branch in ("scratch", "none") else branch, **stage1, **human, **PAIRED_FIELDS)
    return ARVRMPolicy(small_config(tiny_vit_dir, **{**fields, **overrides}))


def robot_weights(policy: ARVRMPolicy) -> dict[str, torch.Tensor]:
    """The shared modules and the state head (every parameter but the keypoint modules and the
    analogical map)."""
    return {
        name: p.detach().clone()
        for name, p in policy.model.named_parameters()
        if policy.model.parameter_group(name) != "keypoint" and not name.startswith("analogy.")
    }


def assert_same_weights(a: dict, b: dict):
    assert a.keys() == b.keys()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, differ


def test_building_a_policy_draws_nothing_from_the_global_random_stream(tiny_vit_dir, stage1_dir, tiny_human_root):
    for branch in ("scratch", "none", "replay", "ar"):
        torch.manual_seed(3)
        before = torch.get_rng_state()
        row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, branch)
        assert torch.equal(torch.get_rng_state(), before), branch


def test_rows_of_one_seed_start_stage_two_from_the_same_weights(tiny_vit_dir, stage1_dir, tiny_human_root):
    pretrained = robot_weights(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "none"))
    for branch in ("replay", "ar"):
        assert_same_weights(robot_weights(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, branch)), pretrained)
    # No pretraining has no keypoint modules built before its state head, and the same state head.
    scratch = robot_weights(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "scratch"))
    for name in ("embed_arm_state.weight", "embed_state.weight", "heads.state.node_embed", "heads.state.out.weight"):
        assert torch.equal(scratch[name], pretrained[name]), name
    assert not torch.equal(scratch["transformer.blocks.0.attn.qkv.weight"], pretrained["transformer.blocks.0.attn.qkv.weight"])
    # Another seed starts elsewhere.
    other = robot_weights(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "none", seed=4))
    assert not torch.equal(other["heads.state.out.weight"], pretrained["heads.state.out.weight"])


def train_steps(policy: ARVRMPolicy, steps: int = 3) -> dict[str, torch.Tensor]:
    """``steps`` steps of lerobot-train's update (AdamW over the policy's groups, gradients clipped
    over ``policy.parameters()`` to the config's norm) on fixed batches, their human windows
    attached, with dropout and random shifts on; the robot weights after them."""
    policy.train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    for step in range(steps):
        loss, _ = policy.forward(with_human_windows(policy, batch_size=2, seed=step))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
        optimizer.step()
    return robot_weights(policy)


def test_a_row_trained_twice_at_one_seed_gives_the_same_weights(tiny_vit_dir, stage1_dir, tiny_human_root):
    first = train_steps(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "ar"))
    assert_same_weights(train_steps(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "ar")), first)


@pytest.mark.parametrize("n_layers", [1, 2, 3])
def test_ar_at_beta_zero_trains_exactly_what_pretraining_only_trains(tiny_vit_dir, tmp_path, tiny_human_root, n_layers):
    """The null control: L_AR weighted 0 keeps the analogical branch's modules, retrieval and human
    windows (their dropout included) and changes nothing else, so its robot weights, and the global
    random stream its later steps draw from, are those of pretraining only. (With zero gradients on
    the map rather than none, the clipped norm's sum ran in another order and 1 and 3 layers
    drifted by 1e-5.)"""
    stage1_dir = make_stage1(tiny_vit_dir, tmp_path / "stage1", n_layers=n_layers)
    pretrained_only = row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "none", n_layers=n_layers)
    expected = train_steps(pretrained_only)
    expected_stream = torch.get_rng_state()
    null = row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "ar", ar_loss_weight=0.0, n_layers=n_layers)
    assert_same_weights(train_steps(null), expected)
    assert torch.equal(torch.get_rng_state(), expected_stream)
    # ... while beta = 1 trains other weights from the same start.
    full = train_steps(row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "ar", n_layers=n_layers))
    assert not torch.equal(full["transformer.blocks.0.attn.qkv.weight"], expected["transformer.blocks.0.attn.qkv.weight"])


# ---------------------------------------------------------------------------------------------
# the controls of the analogical branch: where L_AR's gradient stops, its learning rate


def gradients(policy: ARVRMPolicy) -> dict[str, torch.Tensor]:
    """Every trainable parameter's gradient of one training loss on a fixed batch (zeros where
    the loss does not reach it)."""
    policy.train()
    torch.manual_seed(5)  # the same robot dropout masks and shifts for every policy compared
    policy.zero_grad()
    loss, _ = policy.forward(with_human_windows(policy, batch_size=2, seed=0))
    loss.backward()
    return {n: (p.grad if p.grad is not None else torch.zeros_like(p)).clone() for n, p in policy.model.named_parameters() if p.requires_grad}


def ar_gradients(tiny_vit_dir, stage1_dir, human_root, **overrides) -> dict[str, torch.Tensor]:
    return gradients(row_policy(tiny_vit_dir, stage1_dir, human_root, "ar", **overrides))


def differing(a: dict, b: dict, prefixes: tuple[str, ...]) -> list[str]:
    return [n for n in a if n.startswith(prefixes) and not torch.allclose(a[n], b[n], atol=1e-7, rtol=0)]


ROBOT_PATH = ("heads.state.", "embed_arm_state.", "embed_gripper_state.", "embed_state.", "action_query")
SHARED = ("transformer.", "embed_img.0.", "embed_patch.0.", "resampler.", "embed_lang.")


@pytest.mark.parametrize("freeze_keypoint_modules", [True, False])
def test_l_ar_stopped_at_both_ends_trains_the_map_alone(tiny_vit_dir, stage1_dir, tiny_human_root, freeze_keypoint_modules):
    fields = dict(freeze_keypoint_modules=freeze_keypoint_modules)
    null = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, ar_loss_weight=0.0, **fields)
    full = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, **fields)
    both = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, ar_stop_gradient="both", **fields)
    assert differing(full, null, ROBOT_PATH + SHARED)  # without a stop, L_AR reaches them
    others = tuple(n for n in both if not n.startswith("analogy."))
    assert not differing(both, null, others)  # the keypoint head too, when it trains
    assert all(both[n].abs().sum() > 0 for n in ("analogy.m", "analogy.alpha", "analogy.readout.weight"))


def test_l_ar_stopped_at_f_s_reaches_the_shared_modules_through_the_human_windows_only(tiny_vit_dir, stage1_dir, tiny_human_root):
    null = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, ar_loss_weight=0.0)
    stopped = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, ar_stop_gradient="state_nodes")
    assert not differing(stopped, null, ROBOT_PATH)
    assert differing(stopped, null, ("transformer.",))


def test_l_ar_stopped_at_the_human_windows_leaves_what_only_they_reach(tiny_vit_dir, stage1_dir, tiny_human_root):
    # With trainable keypoint modules, the keypoint encoder is reached by the human windows alone.
    fields = dict(freeze_keypoint_modules=False)
    full = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, **fields)
    stopped = ar_gradients(tiny_vit_dir, stage1_dir, tiny_human_root, ar_stop_gradient="human_windows", **fields)
    encoder = [n for n in full if n.startswith("keypoint_encoder.")]
    assert any(full[n].abs().sum() > 0 for n in encoder)
    assert all(stopped[n].abs().sum() == 0 for n in encoder)
    assert stopped["heads.keypoint.node_embed"].abs().sum() > 0  # the head reads the detached outputs
    assert differing(stopped, full, ("transformer.",))


def test_the_ar_warm_up_trains_the_map_alone_for_its_steps_then_the_configured_paths(tiny_vit_dir, stage1_dir, tiny_human_root, tmp_path):
    # Three calls each (the human windows' dropout stream moves on at every call).
    both, full, policy = (row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "ar", **fields)
                          for fields in (dict(ar_stop_gradient="both"), {}, dict(ar_warmup_steps=2)))  # fmt: skip
    both, full, steps = ([gradients(p) for _ in range(3)] for p in (both, full, policy))
    for i in (0, 1):  # the warm-up's two steps: L_AR stops as "both" stops it
        assert not differing(steps[i], both[i], tuple(steps[i]))
    assert differing(full[2], both[2], ("transformer.",))
    assert not differing(steps[2], full[2], tuple(full[2]))  # then ar_stop_gradient ("none") applies
    # The count is saved with the weights: a policy loaded from step 3 does not warm up again.
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ARVRMPolicy.from_pretrained(tmp_path / "ckpt")
    assert int(loaded.model.ar_steps_trained) == 3 and loaded.model.ar_stop_gradient_now() == "none"
    policy.eval()
    assert policy.model.ar_stop_gradient_now() == "none" and int(policy.model.ar_steps_trained) == 3  # eval counts nothing


def test_the_analogy_learning_rate_applies_to_the_map_alone(tiny_vit_dir, stage1_dir, tiny_human_root):
    policy = row_policy(
        tiny_vit_dir, stage1_dir, tiny_human_root, "ar", new_module_lr_multiplier=1.0, analogy_lr_multiplier=10.0
    )
    lr_of = {id(p): group["lr"] for group in policy.get_optim_params() for p in group["params"]}
    base = policy.config.peak_lr
    for name, param in policy.model.named_parameters():
        if param.requires_grad:
            assert lr_of[id(param)] == pytest.approx(base * (10.0 if name.startswith("analogy.") else 1.0)), name


@pytest.mark.parametrize("field", [dict(ar_stop_gradient="both"), dict(analogy_lr_multiplier=3.0), dict(ar_warmup_steps=10)])
def test_analogy_controls_without_the_analogical_branch_are_refused(tiny_vit_dir, stage1_dir, tiny_human_root, field):
    with pytest.raises(ValueError, match="only act on stage 2's analogical branch"):
        row_policy(tiny_vit_dir, stage1_dir, tiny_human_root, "replay", **field)
    with pytest.raises(ValueError, match="only act on stage 2's analogical branch"):
        small_human_config(tiny_vit_dir, human_branch="ar", **field)  # stage 1 has no analogical map


def test_a_negative_loss_weight_is_refused(tiny_vit_dir):
    with pytest.raises(ValueError, match="must be >= 0"):
        small_config(tiny_vit_dir, ar_loss_weight=-1.0)


# ---------------------------------------------------------------------- GR-1-style video pretraining
def brightening_clips(config, clips: int, seed: int) -> dict:
    """A stage-1 batch whose frames change colour at a per-clip rate: the next frame follows from
    the ones before it, and differs between clips (unlike a moving square, which barely moves the
    tiny random ViT's global feature)."""
    batch = random_human_batch(config, clips, seed)
    g = torch.Generator().manual_seed(seed)
    steps, size = config.history_length + 1, batch[HUMAN_CAMERA].shape[-1]
    level = torch.rand(clips, 1, 3, 1, 1, generator=g) * 0.4 + 0.3
    rate = (torch.rand(clips, 1, 3, 1, 1, generator=g) - 0.5) * 0.12
    step = torch.arange(steps).view(1, steps, 1, 1, 1)
    batch[HUMAN_CAMERA] = (level + rate * step).clamp(0, 1).expand(clips, steps, 3, size, size).contiguous()
    return batch


def test_frame_pretraining_targets_the_next_frames_features_from_the_frames_before(tiny_vit_dir, monkeypatch):
    import torch.nn.functional as F

    policy = ARVRMPolicy(small_human_config(tiny_vit_dir, pretrain_target="frames")).eval()
    batch = random_human_batch(policy.config, batch_size=2)
    t = policy.config.history_length
    cls, _ = policy._encode_frames(batch[HUMAN_CAMERA][:, :, None])  # (B, T+1, 1, D): every frame's feature
    seen = {}

    def predicting(features):
        def forward(lang, cls_in, patches_in, step_valid):
            seen["cls"] = cls_in
            return F.layer_norm(features, features.shape[-1:])

        return forward

    monkeypatch.setattr(policy.model, "forward_pretrain_frames", predicting(cls[:, 1:, 0]))
    assert policy.forward(batch)[0].item() == pytest.approx(0.0, abs=1e-6)  # the next frames are the target
    torch.testing.assert_close(seen["cls"], cls[:, :t])  # from frames 0..T-1 only
    monkeypatch.setattr(policy.model, "forward_pretrain_frames", predicting(cls[:, :t, 0]))
    assert policy.forward(batch)[0].item() > 0.05  # the current frames are not


def test_frame_pretraining_has_no_keypoint_modules_and_its_query_reads_only_the_past(tiny_vit_dir):
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir, pretrain_target="frames")).eval()
    assert not hasattr(policy.model, "keypoint_encoder") and "keypoint" not in policy.model.heads
    batch = random_human_batch(policy.config, batch_size=2)
    t = policy.config.history_length
    cls, patches = policy._encode_frames(batch[HUMAN_CAMERA][:, :t, None])
    valid = torch.ones(2, t, dtype=torch.bool)
    before = policy.model.forward_pretrain_frames(policy._language(batch), cls, patches, valid)
    changed = cls.clone()
    changed[:, 2] += 1.0
    after = policy.model.forward_pretrain_frames(policy._language(batch), changed, patches, valid)
    torch.testing.assert_close(before[:, :2], after[:, :2])
    assert not torch.allclose(before[:, 2:], after[:, 2:])


def test_frame_pretraining_loss_falls_on_held_out_clips(tiny_vit_dir):
    import torch.nn.functional as F

    torch.manual_seed(0)
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir, pretrain_target="frames", pretrain_optimizer_lr=3e-3))
    train, held_out = brightening_clips(policy.config, 32, seed=0), brightening_clips(policy.config, 8, seed=1)

    def held_out_loss() -> float:
        policy.eval()
        with torch.no_grad():
            return policy.forward(held_out)[0].item()

    # What predicting the training clips' mean next-frame feature, whatever the frames, would score.
    targets = lambda b: F.layer_norm(c := policy._encode_frames(b[HUMAN_CAMERA][:, 1:, None])[0][:, :, 0], c.shape[-1:])  # noqa: E731
    mean_only = F.mse_loss(targets(train).mean((0, 1)).expand_as(targets(held_out)), targets(held_out)).item()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    before = held_out_loss()
    for _ in range(80):
        policy.train()
        loss, metrics = policy.forward(train)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert "l_frame" in metrics
    after = held_out_loss()
    assert after < 0.5 * before and after < 0.25 * mean_only, (before, after, mean_only)


def test_stage_two_starts_from_a_frame_pretrained_checkpoint(tiny_vit_dir, tmp_path, tiny_human_root):
    import safetensors.torch

    stage1_dir = make_stage1(tiny_vit_dir, tmp_path / "frames", pretrain_target="frames")
    stage1 = {k.removeprefix("model."): v for k, v in safetensors.torch.load_file(stage1_dir / "model.safetensors").items()}
    assert "frame_query" in stage1 and not any(k.startswith("keypoint") for k in stage1)
    policy = ARVRMPolicy(small_config(tiny_vit_dir, stage1_checkpoint=str(stage1_dir), human_branch="none"))
    state = policy.model.state_dict()
    shared = [k for k in state if k.startswith(("transformer.", "resampler.", "embed_lang.", "embed_img.0.", "embed_timestep."))]
    assert shared
    for key in shared:
        torch.testing.assert_close(state[key], stage1[key], msg=key)
    torch.testing.assert_close(state["action_query"], stage1["frame_query"])
    assert not any(k.startswith(("heads.frame.", "frame_query")) for k in state)  # the frame head stays behind
    with pytest.raises(ValueError, match="pretrained on frames.*human_branch=none"):
        stage2_policy(tiny_vit_dir, stage1_dir, tiny_human_root, human_branch="ar")


def test_pretrain_target_is_a_stage_one_setting(tiny_vit_dir):
    with pytest.raises(ValueError, match="pretrain_target"):
        small_config(tiny_vit_dir, pretrain_target="frames")
    with pytest.raises(ValueError, match="pretrain_target"):
        small_human_config(tiny_vit_dir, pretrain_target="pixels")
