"""The trainable core of AR-VRM: GR-1's token layout and causal transformer, AR-VRM's state head.

It consumes the *frozen* encoders' outputs (see ``encoders.py``), so the same module serves
training (whole windows) and cached step-by-step inference.

Per control step the sequence holds (GR-1 order, notes 1.5; one camera group per camera)::

    [lang | state | cam_0 patch x M | cam_0 CLS | ... | cam_{C-1} patch x M | cam_{C-1} CLS | ACT]

Every token but the ACT query gets the embedding of its step index inside the window; the
language token is repeated at every step. The ACT output of step t feeds the state head, which
predicts a_t (the state delta s_{t+1} - s_t in the paper's terms; normalised LeRobot actions here).
"""

import torch
from torch import nn

from ..configuration_arvrm import ARVRMConfig
from .backbone import CausalTransformer, attention_mask
from .heads import HEADS
from .resampler import PerceiverResampler


class ARVRM(nn.Module):
    def __init__(
        self,
        config: ARVRMConfig,
        state_dim: int,
        action_dim: int,
        num_cameras: int,
        text_dim: int,
        image_dim: int,
    ):
        super().__init__()
        d = config.dim_model
        self.config = config
        self.num_cameras = num_cameras
        self.gripper_dims = config.gripper_state_dims

        self.embed_lang = nn.Linear(text_dim, d)
        # State: GR-1 encodes arm and gripper separately, then fuses (plain Linear layers).
        self.embed_arm_state = nn.Linear(state_dim - self.gripper_dims, d)
        self.embed_gripper_state = nn.Linear(self.gripper_dims, d) if self.gripper_dims else None
        self.embed_state = nn.Linear(2 * d if self.gripper_dims else d, d)
        # Cameras share the resampler (as GR-1 shares it between static and gripper views) but
        # each has its own projections.
        width = config.resampler_width or image_dim
        self.project_patches = nn.Linear(image_dim, width) if width != image_dim else nn.Identity()
        self.resampler = PerceiverResampler(
            dim=width,
            depth=config.resampler_depth,
            dim_head=config.resampler_dim_head,
            heads=config.resampler_heads,
            num_latents=config.resampler_num_latents,
            ff_mult=config.resampler_ff_mult,
        )
        self.embed_img = nn.ModuleList(nn.Linear(image_dim, d) for _ in range(num_cameras))
        self.embed_patch = nn.ModuleList(nn.Linear(width, d) for _ in range(num_cameras))
        self.embed_timestep = nn.Embedding(config.history_length, d)
        self.action_query = nn.Parameter(torch.randn(1, d) * 0.02)
        self.transformer = CausalTransformer(
            d, config.n_layers, config.n_heads, config.feedforward_mult, config.dropout
        )
        self.heads = nn.ModuleDict({"state": HEADS["state"](d, config.num_robot_nodes, action_dim)})

        # Slots of one step: lang, state, C x (M patches + CLS), ACT.
        self.obs_tokens_per_step = 1 + num_cameras * (config.resampler_num_latents + 1)
        self.tokens_per_step = 1 + self.obs_tokens_per_step + 1
        is_query = torch.zeros(self.tokens_per_step, dtype=torch.bool)
        is_query[-1] = True
        self.register_buffer("is_query", is_query, persistent=False)

    def embed_observations(self, state: torch.Tensor, cls: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """Tokens of the observation slots of each step (no timestep embedding yet).

        Args:
            state: (B, T, state_dim) normalised robot state.
            cls: (B, T, C, D_img) global image features.
            patches: (B, T, C, P, D_img) patch features.
        Returns:
            (B, T, 1 + C * (M + 1), d): [state, cam_0 patches, cam_0 CLS, ...] per step.
        """
        b, t, c, p, dim = patches.shape
        if self.gripper_dims:
            arm = self.embed_arm_state(state[..., : -self.gripper_dims])
            grip = self.embed_gripper_state(state[..., -self.gripper_dims :])
            state_tok = self.embed_state(torch.cat([arm, grip], dim=-1))
        else:
            state_tok = self.embed_state(self.embed_arm_state(state))
        latents = self.resampler(self.project_patches(patches.reshape(b * t * c, p, dim)))
        latents = latents.view(b, t, c, *latents.shape[1:])
        groups = [state_tok.unsqueeze(2)]
        for cam in range(c):
            groups.append(self.embed_patch[cam](latents[:, :, cam]))
            groups.append(self.embed_img[cam](cls[:, :, cam]).unsqueeze(2))
        return torch.cat(groups, dim=2)

    def forward(self, lang: torch.Tensor, obs_tokens: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
        """Run the causal transformer over a window and return the ACT query outputs.

        Args:
            lang: (B, D_text) frozen language embedding.
            obs_tokens: (B, T, n_obs, d) from ``embed_observations``.
            step_valid: (B, T) bool; padded steps (LeRobot pads at the episode start) are False.
                Padding must be a prefix: valid steps get step indices 0, 1, ... from the first
                valid one, exactly as a rollout's growing history does.
        Returns:
            (B, T, d) ACT outputs; entry t has seen only steps <= t.
        """
        b, t, _, d = obs_tokens.shape
        if t > self.config.history_length:
            raise ValueError(f"window of {t} steps exceeds history_length={self.config.history_length}")
        lang_tok = self.embed_lang(lang)[:, None, None, :].expand(b, t, 1, d)
        n_pad = (~step_valid).sum(1, keepdim=True)
        step_index = (torch.arange(t, device=obs_tokens.device)[None] - n_pad).clamp(min=0)
        real = torch.cat([lang_tok, obs_tokens], dim=2) + self.embed_timestep(step_index)[:, :, None]
        query = self.action_query.expand(b, t, 1, d)
        tokens = torch.cat([real, query], dim=2).reshape(b, t * self.tokens_per_step, d)
        allowed = attention_mask(self.is_query, step_valid, self.tokens_per_step)
        out = self.transformer(tokens, allowed).view(b, t, self.tokens_per_step, d)
        return out[:, :, -1]

    def predict_actions(self, act_out: torch.Tensor) -> torch.Tensor:
        """(B, T, d) ACT outputs -> (B, T, action_dim) normalised actions (state head)."""
        return self.heads["state"](act_out)[0]
