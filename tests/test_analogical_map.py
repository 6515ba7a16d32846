"""The analogical map: the f* formula, and that m learns a planted hand-joint -> robot-component map."""

import pytest
import torch
from conftest import random_batch, small_config, small_human_config

from lerobot_arvrm import ARVRMPolicy
from lerobot_arvrm.model import losses
from lerobot_arvrm.model.analogy import AnalogicalMap

S, K, D, A = 4, 21, 8, 3
# Robot component s follows hand joint JOINT_OF[s]: the four fingertips of the paper's figure.
JOINT_OF = (4, 8, 12, 20)


def test_alpha_one_reads_only_the_state_nodes_and_alpha_zero_only_the_mapped_hand():
    torch.manual_seed(0)
    analogy = AnalogicalMap(D, S, K, A, alpha_init=1.0, init_noise=0.5)
    keypoint_nodes, state_nodes = torch.randn(5, K, D), torch.randn(5, S, D)
    other_hand = torch.randn(5, K, D)
    torch.testing.assert_close(analogy.mix(keypoint_nodes, state_nodes), state_nodes)
    torch.testing.assert_close(analogy(keypoint_nodes, state_nodes), analogy(other_hand, state_nodes))

    with torch.no_grad():
        analogy.alpha.fill_(0.0)
    mapped = torch.einsum("sk,bkd->bsd", analogy.m, keypoint_nodes)
    torch.testing.assert_close(analogy.mix(keypoint_nodes, state_nodes), mapped)
    torch.testing.assert_close(analogy(keypoint_nodes, state_nodes), analogy(keypoint_nodes, torch.randn(5, S, D)))
    torch.testing.assert_close(analogy(keypoint_nodes, state_nodes), analogy.readout(mapped.flatten(-2)))


def test_the_map_starts_near_uniform_with_distinct_rows():
    torch.manual_seed(0)
    m = AnalogicalMap(D, S, K, A, alpha_init=0.5, init_noise=0.5).m.detach()
    assert m.mean().item() == pytest.approx(1 / K, rel=0.2)
    assert all(not torch.allclose(m[0], m[s]) for s in range(1, S))
    assert torch.equal(AnalogicalMap(D, S, K, A, alpha_init=0.5, init_noise=0.0).m, torch.full((S, K), 1 / K))


def planted_map_run(policy, steps: int, train_m: bool = True, seed: int = 0) -> tuple[torch.Tensor, float]:
    """Stage 2's L_AR on targets made from hand-joint node features f_k through the sparse map m*:
    target = R(vec(m* f_k)), R the policy's AR readout at the start (rescaled to unit-variance
    targets, as normalised actions). f_k is drawn independently per joint, so each joint carries
    its own information, and f_s comes from robot observations that are noise: only m can route
    joint j(s)'s information to robot component s.

    The optimizer is LeRobot's preset over the policy's parameter groups. Returns the learned m
    and the mean L_AR over the last 20 steps.
    """
    g = torch.Generator().manual_seed(seed)
    analogy = policy.model.analogy
    d, batch_size = policy.config.dim_model, 16
    m_star = torch.zeros(S, K)
    m_star[torch.arange(S), torch.tensor(JOINT_OF)] = 1.0
    with torch.no_grad():
        probe = analogy.readout(torch.einsum("sk,bkd->bsd", m_star, torch.randn(256, K, d, generator=g)).flatten(-2))
        analogy.readout.weight.div_(probe.std(0)[:, None])
        analogy.readout.bias.sub_(probe.mean(0)).div_(probe.std(0))
    readout_at_start = torch.nn.Linear(analogy.readout.in_features, analogy.readout.out_features)
    readout_at_start.load_state_dict(analogy.readout.state_dict())
    analogy.m.requires_grad_(train_m)
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    policy.train()
    late = []
    for step in range(steps):
        batch = random_batch(policy.config, batch_size=batch_size, seed=seed * 10_000 + step)
        keypoint_nodes = torch.randn(batch_size, 1, policy.config.history_length, K, d, generator=g)  # (B, J, T, K, d)
        with torch.no_grad():
            target = readout_at_start(torch.einsum("sk,bjtkd->bjtsd", m_star, keypoint_nodes).flatten(-2))[:, 0]
        lang, state, cls, patches, step_valid = policy._robot_inputs(batch, augment=False)
        state_nodes = policy.model(lang, state, cls, patches, step_valid).state_nodes
        ar_actions = analogy(keypoint_nodes, state_nodes[:, None])
        loss = losses.analogical_loss(ar_actions, target, step_valid, torch.ones_like(ar_actions[..., 0], dtype=torch.bool))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step >= steps - 20:
            late.append(loss.item())
    return analogy.m.detach().clone(), sum(late) / len(late)


def test_the_analogical_map_recovers_a_planted_sparse_map(tiny_vit_dir, tiny_human_root):
    fields = dict(
        human_branch="ar", human_root=str(tiny_human_root), allow_untrained_keypoint_modules=True,
        optimizer_lr=3e-4,  # the small CPU configuration's rate
    )  # fmt: skip
    torch.manual_seed(0)
    learned, l_ar = planted_map_run(ARVRMPolicy(small_config(tiny_vit_dir, **fields)), steps=150)
    torch.manual_seed(0)
    _, l_ar_fixed_m = planted_map_run(ARVRMPolicy(small_config(tiny_vit_dir, **fields)), steps=150, train_m=False)

    # Each robot component's largest entry is its planted joint, and m as a whole is m*. (Not the
    # argmax of column-normalised |m|: a joint no component follows has a column near 0, and
    # dividing by its sum inflates noise: it failed at 2 of 6 seeds whose m has corr 0.97-0.995 to m*.)
    assert learned.argmax(1).tolist() == list(JOINT_OF), learned
    m_star = torch.zeros(S, K)
    m_star[torch.arange(S), torch.tensor(JOINT_OF)] = 1.0
    assert torch.corrcoef(torch.stack([learned.flatten(), m_star.flatten()]))[0, 1] > 0.9
    # What the same budget reaches with m held at its start: only m can go below it.
    assert l_ar < 0.5 * l_ar_fixed_m, (l_ar, l_ar_fixed_m)


def test_hand_joint_nodes_are_distinct_from_the_first_step(tiny_vit_dir, tmp_path):
    """The keypoint head's 21 node features of one query output differ by a good fraction of their
    size at initialisation, so that m f_k is not (row sum of m) x (the mean node)."""
    torch.manual_seed(0)
    policy = ARVRMPolicy(small_human_config(tiny_vit_dir))
    z = torch.nn.functional.layer_norm(torch.randn(64, policy.config.dim_model), (policy.config.dim_model,))
    _, nodes = policy.model.predict_keypoints(z)  # (64, K, d)
    mean = nodes.mean(-2, keepdim=True)
    spread = ((nodes - mean).norm(dim=-1) / mean.norm(dim=-1)).mean()
    assert spread > 0.3, spread
