"""The causal HandFormer-style hand-keypoint encoder: one token per step from the canonical keypoints."""

import pytest
import torch
import torch.nn.functional as F

from lerobot_arvrm.human.keypoints import LEFT, MIDDLE_MCP, RIGHT, WRIST
from lerobot_arvrm.model.keypoint_encoder import HandKeypointEncoder, MaskedBatchNorm1d, TemporalConv

SMALL = dict(channels=(8, 16, 32), blocks_per_stage=2)


def make_encoder(window=1, dim_model=16, seed=0, **overrides) -> HandKeypointEncoder:
    torch.manual_seed(seed)
    return HandKeypointEncoder(dim_model, window=window, **{**SMALL, **overrides})


def make_clip(batch, steps, seed=0, present_prob=0.75):
    """Canonical keypoints (B, T, 2, 21, 3) in [0, 1], absent hands zero-filled; presence (B, T, 2)."""
    g = torch.Generator().manual_seed(seed)
    keypoints = torch.rand(batch, steps, 2, 21, 3, generator=g)
    present = torch.rand(batch, steps, 2, generator=g) < present_prob
    return keypoints * present[..., None, None], present


@pytest.mark.parametrize("window", [1, 3])
@pytest.mark.parametrize("steps", [1, 10])
@pytest.mark.parametrize("batch", [1, 3])
def test_one_token_per_step(window, steps, batch):
    encoder = make_encoder(window).eval()
    keypoints, present = make_clip(batch, steps)
    with torch.no_grad():
        out = encoder(keypoints, present)
    assert out.shape == (batch, steps, 16)
    assert torch.isfinite(out).all()


def test_default_widths_give_a_dim_model_token():
    encoder = HandKeypointEncoder(384).eval()
    keypoints, present = make_clip(2, 3)
    with torch.no_grad():
        assert encoder(keypoints, present).shape == (2, 3, 384)


@pytest.mark.parametrize("window", [1, 3])
def test_future_steps_do_not_change_earlier_tokens(window):
    encoder = make_encoder(window).eval()
    keypoints, present = make_clip(2, 6, present_prob=1.0)
    t = 2
    changed = keypoints.clone()
    changed[:, t + 1 :] = torch.rand_like(changed[:, t + 1 :])
    with torch.no_grad():
        before, after = encoder(keypoints, present), encoder(changed, present)
    torch.testing.assert_close(after[:, : t + 1], before[:, : t + 1], rtol=0, atol=0)
    assert not torch.allclose(after[:, t + 1], before[:, t + 1])


def test_window_of_three_forgets_steps_three_back():
    encoder = make_encoder(window=3).eval()
    keypoints, present = make_clip(2, 8, present_prob=1.0)
    t = 5
    changed = keypoints.clone()
    changed[:, t - 3] = torch.rand_like(changed[:, t - 3])
    with torch.no_grad():
        before, after = encoder(keypoints, present), encoder(changed, present)
    # Step t-3 is inside the windows of steps t-3 .. t-1 and of none after them.
    for step in range(t - 3, t):
        assert not torch.allclose(after[:, step], before[:, step])
    torch.testing.assert_close(after[:, t:], before[:, t:], rtol=0, atol=0)
    torch.testing.assert_close(after[:, : t - 3], before[:, : t - 3], rtol=0, atol=0)


def test_window_before_the_first_step_repeats_the_first_frame():
    encoder = make_encoder(window=3).eval()
    keypoints, present = make_clip(2, 4, present_prob=1.0)
    # The same clip with frame 0 shown three times: its step 2 sees (k0, k0, k0), like step 0.
    held = torch.cat([keypoints[:, :1].expand(-1, 2, -1, -1, -1), keypoints], dim=1)
    with torch.no_grad():
        out_held = encoder(held, torch.ones(2, 6, 2, dtype=torch.bool))
        torch.testing.assert_close(out_held[:, 2], encoder(keypoints, present)[:, 0])


def test_a_dropped_frame_inside_the_window_holds_the_next_observed_pose():
    encoder = make_encoder(window=3).eval()
    keypoints, present = make_clip(2, 5, present_prob=1.0)
    dropped_present = present.clone()
    dropped_present[:, 3, LEFT] = False
    dropped = keypoints.clone()
    dropped[:, 3, LEFT] = 0.0
    held = keypoints.clone()
    held[:, 3, LEFT] = keypoints[:, 4, LEFT]
    with torch.no_grad():
        torch.testing.assert_close(encoder(dropped, dropped_present)[:, 4], encoder(held, present)[:, 4])


@pytest.mark.parametrize("window", [1, 3])
def test_absent_hands_values_change_nothing_not_even_batchnorm_statistics(window):
    keypoints, present = make_clip(4, 5, present_prob=0.6)
    garbage = torch.where(present[..., None, None], keypoints, 100 * torch.randn_like(keypoints))
    garbage[..., WRIST, :] = torch.where(present[..., None], garbage[..., WRIST, :], float("nan"))
    outputs, states = [], []
    for kp in (keypoints, garbage):
        encoder = make_encoder(window).train()
        out = encoder(kp, present)
        out.square().mean().backward()
        assert all(torch.isfinite(p.grad).all() for p in encoder.parameters())
        outputs.append(out)
        states.append(encoder.state_dict())
    torch.testing.assert_close(outputs[1], outputs[0])
    for name, value in states[0].items():
        torch.testing.assert_close(states[1][name], value, msg=f"buffer or parameter {name} differs")


def test_masked_batchnorm_with_every_entry_valid_is_batchnorm():
    torch.manual_seed(0)
    masked, plain = MaskedBatchNorm1d(5), torch.nn.BatchNorm1d(5)
    x = torch.randn(6, 5) * 3 + 1
    torch.testing.assert_close(masked(x, torch.ones(1, 1, dtype=torch.bool)), plain(x))
    torch.testing.assert_close(masked.running_mean, plain.running_mean)
    torch.testing.assert_close(masked.running_var, plain.running_var)
    # An invalid sample leaves the statistics as if it were not in the batch.
    valid = torch.ones(7, 5, dtype=torch.bool)
    valid[6] = False
    out = masked(torch.cat([x, torch.full((1, 5), 1e6)]), valid)
    torch.testing.assert_close(out[:6], plain(x))
    assert (out[6] == 0).all()
    torch.testing.assert_close(masked.running_var, plain.running_var)


def test_steps_without_hands_get_the_learned_no_hand_token():
    encoder = make_encoder().eval()
    keypoints, present = make_clip(3, 4)
    present[0, 1] = False
    present[2, 3] = False
    keypoints = torch.where(present[..., None, None], keypoints, torch.randn_like(keypoints))
    with torch.no_grad():
        out = encoder(keypoints, present)
        no_hand = encoder.mlp(encoder.no_hand)
    torch.testing.assert_close(out[0, 1], no_hand)
    torch.testing.assert_close(out[2, 3], no_hand)
    assert not torch.allclose(out[1, 1], no_hand)
    # A batch with no hand at all takes the same path.
    with torch.no_grad():
        empty = encoder(keypoints, torch.zeros_like(present))
    torch.testing.assert_close(empty, no_hand.expand_as(empty))


def test_a_step_is_the_mlp_of_the_mean_over_its_present_hands():
    encoder = make_encoder().eval()
    keypoints, present = make_clip(1, 2, present_prob=1.0)
    present[0, 1, LEFT] = False
    with torch.no_grad():
        out = encoder(keypoints, present)[0]
        for step, hands in ((0, [LEFT, RIGHT]), (1, [RIGHT])):
            kp = keypoints[0, step]  # (2, 21, 3); w = 1, so each window is the step itself
            direction = F.normalize(kp[:, MIDDLE_MCP] - kp[:, WRIST], dim=-1)
            wrist = torch.cat([kp[:, WRIST], direction], dim=-1)[None, :, None]  # (1, 2, 1, 6)
            wrist_token = encoder.wrist_encoder(wrist, present[0, step][None])
            per_hand = [encoder.hand_encoder(kp[h][None, None], wrist_token) for h in hands]
            torch.testing.assert_close(out[step], encoder.mlp(torch.cat(per_hand).mean(0)))


def test_wrist_token_tells_an_absent_hand_from_a_hand_at_the_mean_wrist():
    # A fresh eval-mode BatchNorm has mean 0 and variance 1, so a present left wrist whose six
    # channels are 0 normalises to exactly what an absent one is set to; only the presence bits differ.
    wrist_encoder = make_encoder().wrist_encoder.eval()
    wrist = torch.rand(3, 2, 1, 6)
    wrist[:, LEFT] = 0.0
    right_only = torch.tensor([[False, True]]).expand(3, 2)
    with torch.no_grad():
        absent = wrist_encoder(wrist, right_only)
        at_mean = wrist_encoder(wrist, torch.ones(3, 2, dtype=torch.bool))
    assert not torch.allclose(absent, at_mean)


def test_left_and_right_hands_are_not_interchangeable():
    # The shared per-hand encoder sees each hand alike, but the wrist token lists left then right.
    encoder = make_encoder().eval()
    keypoints, present = make_clip(2, 3, present_prob=1.0)
    with torch.no_grad():
        out = encoder(keypoints, present)
        swapped = encoder(keypoints.flip(2), present.flip(2))
    assert not torch.allclose(out, swapped, atol=1e-4)


def test_gradients_reach_every_parameter_in_training():
    encoder = make_encoder(window=3).train()
    keypoints, present = make_clip(3, 4, present_prob=0.7)
    present[0, 0] = False  # a no-hand step, so the no-hand vector is used
    present[1, 1] = torch.tensor([True, False])  # a one-hand step
    encoder(keypoints, present).square().mean().backward()
    missing = [n for n, p in encoder.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient for {missing}"


def test_eval_mode_is_deterministic_and_independent_of_the_batch():
    encoder = make_encoder(dropout=0.2)
    keypoints, present = make_clip(4, 3)
    # Training mode first: it moves the running statistics and shows dropout is live.
    train_a, train_b = encoder(keypoints, present), encoder(keypoints, present)
    assert not torch.allclose(train_a, train_b)
    encoder.eval()
    with torch.no_grad():
        first, second = encoder(keypoints, present), encoder(keypoints, present)
        alone = encoder(keypoints[1:2], present[1:2])
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    torch.testing.assert_close(alone[0], first[1])


def test_learns_to_read_the_wrist_height_of_unseen_clips():
    encoder = make_encoder(dim_model=32, channels=(8, 16, 32), blocks_per_stage=1)
    readout = torch.nn.Linear(32, 1)
    optimizer = torch.optim.Adam([*encoder.parameters(), *readout.parameters()], lr=5e-3)
    present = torch.ones(16, 2, 2, dtype=torch.bool)
    seeds = iter(range(100))

    def batch():  # fresh clips every step; target (B, T, 1): the right wrist's image height
        keypoints, _ = make_clip(16, 2, seed=next(seeds), present_prob=1.0)
        return keypoints, keypoints[:, :, RIGHT, WRIST, 1:2]

    def held_out_mse(keypoints, target):
        with torch.no_grad():
            return (readout(encoder.eval()(keypoints, present)) - target).square().mean().item()

    held_out = batch()
    before = held_out_mse(*held_out)
    encoder.train()
    for _ in range(40):
        keypoints, target = batch()
        loss = (readout(encoder(keypoints, present)) - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = held_out_mse(*held_out)
    # Predicting the mean would score the target's variance (about 1/12 for a uniform height).
    assert after < 0.4 * held_out[1].var().item() and after < before, (before, after)


def test_bad_shapes_and_too_small_training_batches_are_refused():
    encoder = make_encoder()
    keypoints, present = make_clip(2, 3)
    with pytest.raises(ValueError, match="keypoints must be"):
        encoder(keypoints[..., :2], present)
    with pytest.raises(ValueError, match="present must be"):
        encoder(keypoints, present[:, :2])
    one = torch.zeros(1, 1, 2, dtype=torch.bool)
    one[0, 0, RIGHT] = True
    for window in (1, 3):
        with pytest.raises(ValueError, match="more than one"):
            make_encoder(window).train()(keypoints[:1, :1], one)


@pytest.mark.parametrize("length", [1, 2, 3, 5])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("dilation", [1, 2])
def test_temporal_conv_is_conv1d_with_same_padding(length, stride, dilation):
    torch.manual_seed(0)
    conv = TemporalConv(4, 6, kernel=3, stride=stride, dilation=dilation)
    x = torch.randn(2, length, 4)
    weight = conv.linear.weight.view(6, 3, 4).transpose(1, 2)  # tap-major columns -> (c_out, c_in, k)
    expected = F.conv1d(x.transpose(1, 2), weight, stride=stride, padding=dilation, dilation=dilation)
    torch.testing.assert_close(conv(x), expected.transpose(1, 2))
