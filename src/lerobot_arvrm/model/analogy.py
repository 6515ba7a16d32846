"""The analogical map between hand keypoints and robot components (paper eq. 16-17).

For a retrieved human window j, the keypoint head's node features f_k (K hand-joint nodes) are
mapped onto the S robot-component nodes by a learnable m (S x K) and mixed with the robot's own
state-head node features f_s:

    f*_j = (1 - alpha) * m @ f_k,j + alpha * f_s

and a new linear layer (the shape of the state head's readout, its own weights) reads the action
from vec(f*_j). ``model.losses.analogical_loss`` trains it (L_AR).
"""

import torch
from torch import nn


class AnalogicalMap(nn.Module):
    """m (S x K), alpha and the AR readout.

    m starts at the uniform average over hand joints, 1/K, times (1 + init_noise * N(0, 1)) per
    entry: every robot component initially sees the whole hand, and the noise gives the S rows
    (and K columns) different starting points, so that they need not move together.
    """

    def __init__(
        self, dim: int, num_robot_nodes: int, num_keypoint_nodes: int, action_dim: int, alpha_init: float, init_noise: float
    ):
        super().__init__()
        uniform = torch.full((num_robot_nodes, num_keypoint_nodes), 1.0 / num_keypoint_nodes)
        self.m = nn.Parameter(uniform * (1 + init_noise * torch.randn_like(uniform)))
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))
        self.readout = nn.Linear(num_robot_nodes * dim, action_dim)

    def mix(self, keypoint_nodes: torch.Tensor, state_nodes: torch.Tensor) -> torch.Tensor:
        """f* = (1 - alpha) m f_k + alpha f_s (paper eq. 16).

        keypoint_nodes (.., K, d), state_nodes (.., S, d) (broadcastable) -> f* (.., S, d).
        """
        mapped = torch.einsum("sk,...kd->...sd", self.m, keypoint_nodes)
        return (1 - self.alpha) * mapped + self.alpha * state_nodes

    def forward(self, keypoint_nodes: torch.Tensor, state_nodes: torch.Tensor) -> torch.Tensor:
        """-> actions (.., action_dim) = Linear(vec(f*)) (paper eq. 17)."""
        return self.readout(self.mix(keypoint_nodes, state_nodes).flatten(-2))
