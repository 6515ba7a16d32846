"""Perceiver resampler (Flamingo), as GR-1 uses it from flamingo-pytorch 0.1.0.

Reduces the image encoder's P patch tokens to ``num_latents`` tokens. Keeps flamingo-pytorch
0.1.0's parameter names (``latents``, ``media_pos_emb``, ``layers.i.{0,1}``) so GR-1 resampler
weights map one to one. With one media embedding the module is permutation invariant over patches.
"""

import torch
from torch import nn


class PerceiverAttention(nn.Module):
    def __init__(self, dim: int, dim_head: int, heads: int):
        super().__init__()
        self.heads = heads
        self.scale = dim_head**-0.5
        inner = dim_head * heads
        self.norm_media = nn.LayerNorm(dim)
        self.norm_latents = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(dim, inner * 2, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def forward(self, media: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """media (N, P, D), latents (N, L, D) -> (N, L, D)."""
        media = self.norm_media(media)
        latents = self.norm_latents(latents)
        n, num_latents, _ = latents.shape
        q = self.to_q(latents)
        # Flamingo: the latents attend to the media and to themselves.
        k, v = self.to_kv(torch.cat([media, latents], dim=1)).chunk(2, dim=-1)

        def split(t):
            return t.view(n, t.shape[1], self.heads, -1).transpose(1, 2)

        q, k, v = split(q), split(k), split(v)
        attn = (q * self.scale) @ k.transpose(-1, -2)
        out = attn.softmax(dim=-1) @ v
        return self.to_out(out.transpose(1, 2).reshape(n, num_latents, -1))


def feed_forward(dim: int, mult: int) -> nn.Sequential:
    return nn.Sequential(
        nn.LayerNorm(dim),
        nn.Linear(dim, dim * mult, bias=False),
        nn.GELU(),
        nn.Linear(dim * mult, dim, bias=False),
    )


class PerceiverResampler(nn.Module):
    def __init__(self, dim: int, depth: int, dim_head: int, heads: int, num_latents: int, ff_mult: int = 4):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(num_latents, dim))
        self.media_pos_emb = nn.Parameter(torch.randn(1, 1, dim))
        self.layers = nn.ModuleList(
            nn.ModuleList([PerceiverAttention(dim, dim_head, heads), feed_forward(dim, ff_mult)])
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, media: torch.Tensor) -> torch.Tensor:
        """media (N, P, D) patch tokens -> (N, num_latents, D)."""
        media = media + self.media_pos_emb[0]
        latents = self.latents.expand(media.shape[0], -1, -1)
        for attn, ff in self.layers:
            latents = attn(media, latents) + latents
            latents = ff(latents) + latents
        return self.norm(latents)
