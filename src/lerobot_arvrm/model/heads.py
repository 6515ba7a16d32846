"""Node-structured prediction heads (docs/design.md, "Node-structured heads").

A head turns the transformer output of a query token, z (.., d), into N node features
f[i] = phi(z + e_i) (shared 2-layer MLP phi, learned node embeddings e) and reads its prediction
from them with one final linear layer. The node features are "the features of the last layer" that
the analogical map m (S x K) mixes between the keypoint head (K hand nodes) and the state head
(S robot-component nodes), which is why both heads share this form.

The node embeddings start at ``node_init_std``. z comes out of the transformer's final LayerNorm,
about 1 per element; at GPT-2's usual 0.02 the N node features would differ by about 2% of their
size, so m @ f_k would be close to (row sum of m) x (the mean node) and no map could tell the hand
joints apart. At the token's scale they differ from the first step.
"""

import torch
from torch import nn


class NodeHead(nn.Module):
    """z (.., d) -> node features (.., N, d) -> prediction (.., out_dim)."""

    def __init__(self, dim: int, num_nodes: int, out_dim: int, per_node_output: bool, node_init_std: float):
        super().__init__()
        self.node_embed = nn.Parameter(torch.randn(num_nodes, dim) * node_init_std)
        self.phi = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))
        # per-node output: each node predicts its own values (keypoints: node i -> joint i);
        # otherwise one linear map reads all nodes together (state: S nodes -> the action vector).
        self.per_node_output = per_node_output
        self.out = nn.Linear(dim, out_dim) if per_node_output else nn.Linear(num_nodes * dim, out_dim)

    def node_features(self, z: torch.Tensor) -> torch.Tensor:
        """z (.., d) -> (.., N, d)."""
        return self.phi(z.unsqueeze(-2) + self.node_embed)

    def readout(self, nodes: torch.Tensor) -> torch.Tensor:
        """(.., N, d) -> (.., out_dim) or, per node, (.., N, out_dim)."""
        return self.out(nodes if self.per_node_output else nodes.flatten(-2))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        nodes = self.node_features(z)
        return self.readout(nodes), nodes


class StateHead(NodeHead):
    """S robot-component nodes; reads the next action (the state delta) from all of them."""

    def __init__(self, dim: int, num_nodes: int, action_dim: int, node_init_std: float):
        super().__init__(dim, num_nodes, action_dim, per_node_output=False, node_init_std=node_init_std)


class KeypointHead(NodeHead):
    """K hand-joint nodes; node i predicts joint i of both hands: (.., K, 2 * 3) (left xyz, right xyz).

    Each node carries both hands (K = 21 joint-type nodes, targets masked per hand).
    """

    def __init__(self, dim: int, num_nodes: int, node_init_std: float):
        super().__init__(dim, num_nodes, 2 * 3, per_node_output=True, node_init_std=node_init_std)

    def keypoints(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z (.., d) -> keypoints (.., 2, K, 3) in the canonical hand-first layout, nodes (.., K, d)."""
        out, nodes = self(z)
        per_hand = out.unflatten(-1, (2, 3)).transpose(-3, -2)  # (.., K, 2, 3) -> (.., 2, K, 3)
        return per_hand, nodes


class FrameHead(nn.Module):
    """Stage 1's "frames" target: z (.., d) -> the next frame's frozen global image feature (.., D_img).

    GR-1-style video pretraining with a feature in place of pixels: a 2-layer MLP like the node
    heads' phi, with no nodes (a frame feature has no joints for a map to mix).
    """

    def __init__(self, dim: int, image_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, image_dim))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.mlp(z)
