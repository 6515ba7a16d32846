"""The bf16 choice: "auto" is bf16 on CUDA and on CPUs with bf16 matmul instructions, else fp32."""

import pytest
import torch

from lerobot_arvrm import precision


@pytest.mark.parametrize(
    ("flags", "expected"),
    [("fpu avx512f amx_bf16 amx_tile", True), ("fpu avx512f avx512_bf16", True), ("fpu avx2 avx512f", False)],
)
def test_cpu_bf16_is_read_from_the_cpuinfo_flags(tmp_path, flags, expected):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
    assert precision.cpu_has_bf16(str(cpuinfo)) is expected


def test_no_cpuinfo_means_no_bf16(tmp_path):
    assert precision.cpu_has_bf16(str(tmp_path / "missing")) is False


@pytest.mark.parametrize("has_bf16", [False, True])
def test_auto_follows_the_hardware_and_explicit_settings_do_not(monkeypatch, has_bf16):
    monkeypatch.setattr(precision, "cpu_has_bf16", lambda: has_bf16)
    assert precision.resolve_precision("auto", "cpu") == (torch.bfloat16 if has_bf16 else torch.float32)
    assert precision.resolve_precision("bf16", "cpu") == torch.bfloat16
    assert precision.resolve_precision("fp32", "cpu") == torch.float32


def test_unknown_precision_names_the_choices():
    with pytest.raises(ValueError, match="auto"):
        precision.resolve_precision("fp16", "cpu")


def test_frozen_encoders_compute_in_the_configured_precision_and_return_float32():
    from lerobot_arvrm.model.encoders import FrozenImageEncoder, FrozenTextEncoder

    images = torch.rand(3, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    image = FrozenImageEncoder("offline:efficientnet_lite0", 64)
    text = FrozenTextEncoder("offline:minilm")
    tasks = ["pick up the red block", "open the drawer"]
    out = {}
    for setting in ("fp32", "bf16"):
        image.precision = text.precision = setting
        out[setting] = (*image(images), text._encode(tasks))
    for fp32, bf16 in zip(out["fp32"], out["bf16"], strict=True):
        assert bf16.dtype == torch.float32
        assert not torch.equal(fp32, bf16)  # bf16 did run
        cos = torch.nn.functional.cosine_similarity(fp32.flatten(0, -2), bf16.flatten(0, -2), dim=-1)
        assert cos.min() > 0.99


def test_policy_config_refuses_an_unknown_encoder_precision():
    from lerobot_arvrm import ARVRMConfig

    with pytest.raises(ValueError, match="frozen_encoder_precision"):
        ARVRMConfig(frozen_encoder_precision="fp16")
    assert ARVRMConfig().frozen_encoder_precision == "auto"


def test_the_bf16_weight_copy_computes_what_autocast_computes_and_leaves_fp32_unrounded():
    # The frozen encoders run bf16 from a copy with bf16 matmul weights (autocast would cast the
    # frozen fp32 weights again at every call); results must equal autocast over the fp32 model,
    # bit for bit, and "fp32" afterwards must still run the unrounded weights.
    from lerobot_arvrm.model.encoders import FrozenImageEncoder, FrozenTextEncoder

    images = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    image, text = FrozenImageEncoder("offline:efficientnet_lite0", 64), FrozenTextEncoder("offline:minilm")
    tasks = ["open the drawer", "press the button"]
    state_before = {k: v.clone() for k, v in image.state_dict().items()}
    image.precision = text.precision = "fp32"
    fp32 = (*image(images), text._encode(tasks))
    image.precision = text.precision = "bf16"
    copied = (*image(images), text._encode(tasks))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fmap = image.backbone.forward_features((image.resize(images) - image.mean) / image.std).float()
        autocast_text = text.model(**text.tokenizer(tasks, padding=True, return_tensors="pt"))
    assert torch.equal(copied[1], fmap.flatten(2).transpose(1, 2))
    mask = text.tokenizer(tasks, padding=True, return_tensors="pt")["attention_mask"].unsqueeze(-1).float()
    pooled = (autocast_text.last_hidden_state.float() * mask).sum(1) / mask.sum(1)
    assert torch.allclose(copied[2], torch.nn.functional.normalize(pooled, dim=-1), atol=0, rtol=0)
    image.precision = text.precision = "fp32"
    for before, after in zip(fp32, (*image(images), text._encode(tasks)), strict=True):
        assert torch.equal(before, after)
    assert image.state_dict().keys() == state_before.keys()
    assert all(torch.equal(v, state_before[k]) and v.dtype == state_before[k].dtype for k, v in image.state_dict().items())
    assert {v.dtype for v in image.backbone.parameters()} == {torch.float32}


def test_bf16_inference_acts_close_to_fp32_and_follows_every_weight_update(make_policy):
    # inference_precision="bf16" acts from a bf16 copy of the core's matmul weights; the copy
    # must be made again after the weights change (a training step, a loaded checkpoint), or a
    # policy evaluated between training steps would act with stale weights.
    from conftest import random_batch

    policy = make_policy(inference_precision="bf16")
    window = random_batch(policy.config, batch_size=2)

    def last_actions(precision: str) -> torch.Tensor:
        policy.config.inference_precision = precision
        return policy.eval().predict_window(window)[:, -1]

    fp32, bf16 = last_actions("fp32"), last_actions("bf16")
    assert bf16.dtype == torch.float32 and not torch.equal(fp32, bf16)
    assert torch.allclose(fp32, bf16, atol=0.05 * fp32.abs().max().item())

    trained = {k: v.clone() for k, v in policy.model.state_dict().items()}
    with torch.no_grad():  # what an optimizer step does: every weight changed in place
        for param in policy.model.parameters():
            param.add_(torch.randn_like(param), alpha=0.2)
    moved_fp32, moved_bf16 = last_actions("fp32"), last_actions("bf16")
    scale = moved_fp32.abs().max().item()
    assert (moved_fp32 - fp32).abs().max() > 0.2 * scale  # the update moved the actions
    assert torch.allclose(moved_fp32, moved_bf16, atol=0.05 * scale)  # and bf16 followed
    policy.model.load_state_dict(trained)
    assert torch.equal(last_actions("bf16"), bf16)


def test_bf16_inference_keeps_the_cached_rollout_equal_to_the_window(make_policy):
    from conftest import random_batch

    policy = make_policy(inference_precision="bf16").eval()
    window = random_batch(policy.config, batch_size=2)
    policy.reset()
    with torch.no_grad():
        for t in range(policy.config.history_length):
            step = {k: v[:, t] for k, v in window.items() if isinstance(v, torch.Tensor) and not k.endswith("_is_pad")}
            action = policy.select_action({**step, "task": window["task"]})
    assert action.dtype == torch.float32
    torch.testing.assert_close(action, policy.predict_window(window)[:, -1], atol=2e-2, rtol=0)


def test_the_bf16_copy_follows_the_policy_into_eval_mode(make_policy):
    # A copy made while training (dropout on) must not keep dropping activations after eval().
    from conftest import random_batch

    policy = make_policy(inference_precision="bf16", dropout=0.5)
    window = random_batch(policy.config, batch_size=2)
    policy.train().predict_window(window)  # the copy is made in train mode
    policy.eval()
    assert torch.equal(policy.predict_window(window), policy.predict_window(window))
