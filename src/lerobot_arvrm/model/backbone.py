"""The causal transformer: GR-1's GPT-2 copy (pre-LN blocks, ReLU MLP, no positional embedding).

Position information comes only from the per-step timestep embedding added to the tokens and from
the attention mask, which the caller builds (``attention_mask`` below): GR-1 combines a token-level
causal mask with a key mask that hides padded steps and every query token.
"""

import torch
import torch.nn.functional as F
from torch import nn


class CausalSelfAttention(nn.Module):
    def __init__(self, dim: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.attn_dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        """x (B, L, D); allowed (B, L, L) bool, True where query i may attend to key j."""
        b, length, dim = x.shape
        q, k, v = self.qkv(x).split(dim, dim=2)
        q, k, v = (t.view(b, length, self.n_heads, dim // self.n_heads).transpose(1, 2) for t in (q, k, v))
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=allowed[:, None], dropout_p=self.attn_dropout if self.training else 0.0
        )
        return self.resid_dropout(self.proj(out.transpose(1, 2).reshape(b, length, dim)))


class Block(nn.Module):
    def __init__(self, dim: int, n_heads: int, ff_mult: int, dropout: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(dim)
        self.attn = CausalSelfAttention(dim, n_heads, dropout)
        self.ln_2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, ff_mult * dim), nn.ReLU(), nn.Linear(ff_mult * dim, dim), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), allowed)
        return x + self.mlp(self.ln_2(x))


class CausalTransformer(nn.Module):
    """embed LayerNorm + dropout, ``n_layers`` pre-LN blocks, final LayerNorm (GR-1 / GPT-2)."""

    def __init__(self, dim: int, n_layers: int, n_heads: int, ff_mult: int, dropout: float):
        super().__init__()
        self.embed_ln = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(dim, n_heads, ff_mult, dropout) for _ in range(n_layers))
        self.ln_f = nn.LayerNorm(dim)
        self.apply(_init_gpt2)

    def forward(self, tokens: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        """tokens (B, L, D), allowed (B, L, L) bool -> (B, L, D)."""
        x = self.drop(self.embed_ln(tokens))
        for block in self.blocks:
            x = block(x, allowed)
        return self.ln_f(x)


def _init_gpt2(module: nn.Module) -> None:
    # GPT-2 / GR-1 initialisation: N(0, 0.02) weights, zero biases.
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def attention_mask(is_query: torch.Tensor, step_valid: torch.Tensor, tokens_per_step: int) -> torch.Tensor:
    """GR-1's attention rule over a flattened, step-major token sequence.

    Args:
        is_query: (n,) bool, which of the ``tokens_per_step`` slots of a step are query tokens.
        step_valid: (B, T) bool, False for padded steps.
    Returns:
        (B, T*n, T*n) bool: token i may attend to token j iff j <= i, j belongs to a valid step and
        j is not a query token. So no token ever reads a query (not even a query itself), and a
        query at step t reads only the real tokens of steps <= t. Rows left without any key
        (tokens of padded steps before the first valid one) attend to themselves, which keeps the
        softmax finite and affects no valid token.
    """
    b, t = step_valid.shape
    length = t * tokens_per_step
    causal = torch.ones(length, length, dtype=torch.bool, device=step_valid.device).tril_()
    key_ok = step_valid.repeat_interleave(tokens_per_step, dim=1) & ~is_query.repeat(t)[None]
    allowed = causal[None] & key_ok[:, None, :]
    lonely = ~allowed.any(-1)
    eye = torch.eye(length, dtype=torch.bool, device=step_valid.device)[None]
    return allowed | (lonely[..., None] & eye)
