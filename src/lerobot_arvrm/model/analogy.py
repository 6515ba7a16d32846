"""The analogical map between hand keypoints and robot components (paper eq. 6-7, notes A9).

For a retrieved human window j, the keypoint head's node features f_k (K hand-joint nodes) are
mapped onto the S robot-component nodes by a learnable m (S x K) and mixed with the robot's own
state-head node features f_s:

    f*_j = (1 - alpha) * m @ f_k,j + alpha * f_s

and a new linear layer (the shape of the state head's readout, its own weights) reads the action
from vec(f*_j). Trained by L_AR = sum_j MSE(readout(f*_j), target).
"""

import torch
from torch import nn


class AnalogicalMap(nn.Module):
    def __init__(self, dim: int, num_robot_nodes: int, num_keypoint_nodes: int, action_dim: int, alpha_init: float):
        super().__init__()
        # m starts as the uniform average over hand joints (notes A9), so every robot component
        # initially sees the whole hand and the map learns which joints matter for which part.
        self.m = nn.Parameter(torch.full((num_robot_nodes, num_keypoint_nodes), 1.0 / num_keypoint_nodes))
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))
        self.readout = nn.Linear(num_robot_nodes * dim, action_dim)

    def mix(self, keypoint_nodes: torch.Tensor, state_nodes: torch.Tensor) -> torch.Tensor:
        """keypoint_nodes (.., K, d), state_nodes (.., S, d) (broadcastable) -> f* (.., S, d)."""
        mapped = torch.einsum("sk,...kd->...sd", self.m, keypoint_nodes)
        return (1 - self.alpha) * mapped + self.alpha * state_nodes

    def forward(self, keypoint_nodes: torch.Tensor, state_nodes: torch.Tensor) -> torch.Tensor:
        """-> actions (.., action_dim) read from the mixed robot-component nodes."""
        return self.readout(self.mix(keypoint_nodes, state_nodes).flatten(-2))
