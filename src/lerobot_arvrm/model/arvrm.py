"""The trainable core of AR-VRM: GR-1's token layout and causal transformer, AR-VRM's heads.

It consumes the *frozen* encoders' outputs (see ``encoders.py``), so the same module serves
training (whole windows) and cached step-by-step inference.

Per step the sequence holds (GR-1 order, notes 1.5 and A2; one camera group per camera)::

    robot: [lang | STATE | cam_0 patch x M | cam_0 CLS | ... | cam_{C-1} CLS | ACT query]
    human: [lang | KPT   | cam_0 patch x M | cam_0 CLS | KPT query]

Every token but the query gets the embedding of its step index inside the window; the language
token is repeated at every step; no token ever attends to a query (``backbone.attention_mask``).
The query output of step t predicts the next step: the action a_t = s_{t+1} - s_t through the
state head (robot), or the keypoints k_{t+1} through the keypoint head (human).

Modules and who owns them (notes A2, A11):

* shared ("VLM"): language projection, patch projection + resampler, camera-0 projections,
  timestep embedding, transformer. Stage 1 trains them; stage 2 starts from them.
* keypoint modules: HandFormer keypoint encoder, keypoint query, keypoint head (stage 1, and
  stage 2 when it uses human clips; frozen there by default).
* robot-only: state encoders, projections of cameras 1.., action query, state head, analogical
  map (stage 2). Human frames stand in for camera 0 (the first of ``ARVRMConfig.camera_keys``).
"""

import torch
from torch import nn

from ..configuration_arvrm import ARVRMConfig
from .analogy import AnalogicalMap
from .backbone import CausalTransformer, attention_mask
from .heads import KeypointHead, StateHead
from .keypoint_encoder import HandKeypointEncoder
from .resampler import PerceiverResampler

# Parameter-name prefixes of each module group (used for freezing and stage-1 -> stage-2 loading).
SHARED_PREFIXES = (
    "embed_lang.",
    "project_patches.",
    "resampler.",
    "embed_img.0.",
    "embed_patch.0.",
    "embed_timestep.",
    "transformer.",
)
KEYPOINT_PREFIXES = ("keypoint_encoder.", "keypoint_query", "heads.keypoint.")


class ARVRM(nn.Module):
    def __init__(
        self,
        config: ARVRMConfig,
        *,
        num_cameras: int,
        text_dim: int,
        image_dim: int,
        state_dim: int | None = None,
        action_dim: int | None = None,
    ):
        super().__init__()
        d = config.dim_model
        self.config = config
        self.num_cameras = num_cameras
        self.gripper_dims = config.gripper_state_dims
        self.camera_tokens = config.resampler_num_latents + 1

        # --- shared
        self.embed_lang = nn.Linear(text_dim, d)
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
        self.transformer = CausalTransformer(
            d, config.n_layers, config.n_heads, config.feedforward_mult, config.dropout
        )
        self.heads = nn.ModuleDict()

        # --- keypoint modules
        if config.has_keypoint_modules:
            self.keypoint_encoder = HandKeypointEncoder(
                d,
                window=config.keypoint_window,
                channels=tuple(config.keypoint_encoder_channels),
                blocks_per_stage=config.keypoint_encoder_blocks,
            )
            self.keypoint_query = nn.Parameter(torch.randn(1, d) * 0.02)
            self.heads["keypoint"] = KeypointHead(d, config.num_keypoint_nodes)

        # --- robot-only modules
        if config.stage == "finetune":
            if state_dim is None or action_dim is None:
                raise ValueError("stage 'finetune' needs state_dim and action_dim")
            # State: GR-1 encodes arm and gripper separately, then fuses (plain Linear layers).
            self.embed_arm_state = nn.Linear(state_dim - self.gripper_dims, d)
            self.embed_gripper_state = nn.Linear(self.gripper_dims, d) if self.gripper_dims else None
            self.embed_state = nn.Linear(2 * d if self.gripper_dims else d, d)
            self.action_query = nn.Parameter(torch.randn(1, d) * 0.02)
            self.heads["state"] = StateHead(d, config.num_robot_nodes, action_dim)
            if config.human_branch == "ar":
                self.analogy = AnalogicalMap(
                    d, config.num_robot_nodes, config.num_keypoint_nodes, action_dim, config.alpha_init
                )

    @property
    def tokens_per_step(self) -> int:
        """Tokens of one robot step: lang, state, C camera groups, ACT."""
        return 2 + self.num_cameras * self.camera_tokens + 1

    # ------------------------------------------------------------------ observation tokens
    def embed_cameras(self, cls: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """Camera tokens of each step.

        Args:
            cls: (B, T, C, D_img) global image features.
            patches: (B, T, C, P, D_img) patch features; camera c uses projections c.
        Returns:
            (B, T, C * (M + 1), d): [cam_0 patches, cam_0 CLS, cam_1 patches, ...] per step.
        """
        b, t, c, p, dim = patches.shape
        latents = self.resampler(self.project_patches(patches.reshape(b * t * c, p, dim)))
        latents = latents.view(b, t, c, *latents.shape[1:])
        groups = []
        for cam in range(c):
            groups.append(self.embed_patch[cam](latents[:, :, cam]))
            groups.append(self.embed_img[cam](cls[:, :, cam]).unsqueeze(2))
        return torch.cat(groups, dim=2)

    def embed_observations(self, state: torch.Tensor, cls: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """Robot observation tokens (no timestep embedding yet).

        Args:
            state: (B, T, state_dim) normalised robot state.
            cls, patches: as ``embed_cameras``, all robot cameras.
        Returns:
            (B, T, 1 + C * (M + 1), d): [state, camera tokens] per step.
        """
        if self.gripper_dims:
            arm = self.embed_arm_state(state[..., : -self.gripper_dims])
            grip = self.embed_gripper_state(state[..., -self.gripper_dims :])
            state_tok = self.embed_state(torch.cat([arm, grip], dim=-1))
        else:
            state_tok = self.embed_state(self.embed_arm_state(state))
        return torch.cat([state_tok.unsqueeze(2), self.embed_cameras(cls, patches)], dim=2)

    def encode_keypoints(self, keypoints: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """HandFormer keypoint tokens: keypoints (B, T, 2, 21, 3), present (B, T, 2) -> (B, T, d)."""
        return self.keypoint_encoder(keypoints, present)

    def embed_human_observations(
        self, keypoint_tokens: torch.Tensor, cls: torch.Tensor, patches: torch.Tensor
    ) -> torch.Tensor:
        """Human observation tokens: the keypoint token takes the state slot (notes A2).

        Args:
            keypoint_tokens: (B, T, d) from ``encode_keypoints``.
            cls: (B, T, 1, D_img), patches: (B, T, 1, P, D_img): the egocentric camera, which uses
                camera 0's projections.
        Returns:
            (B, T, 1 + M + 1, d).
        """
        return torch.cat([keypoint_tokens.unsqueeze(2), self.embed_cameras(cls, patches)], dim=2)

    # ------------------------------------------------------------------ transformer
    def run(self, lang: torch.Tensor, obs_tokens: torch.Tensor, step_valid: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        """Run the causal transformer over a window and return the query outputs.

        Args:
            lang: (B, D_text) frozen language embedding.
            obs_tokens: (B, T, n_obs, d) from ``embed_observations`` / ``embed_human_observations``.
            step_valid: (B, T) bool; padded steps (LeRobot pads at the episode start) are False.
                Padding must be a prefix: valid steps get step indices 0, 1, ... from the first
                valid one, exactly as a rollout's growing history does.
            query: (1, d) the query token of every step (action or keypoint query).
        Returns:
            (B, T, d) query outputs; entry t has seen only steps <= t.
        """
        b, t, n_obs, d = obs_tokens.shape
        if t > self.config.history_length:
            raise ValueError(f"window of {t} steps exceeds history_length={self.config.history_length}")
        tokens_per_step = n_obs + 2
        lang_tok = self.embed_lang(lang)[:, None, None, :].expand(b, t, 1, d)
        n_pad = (~step_valid).sum(1, keepdim=True)
        step_index = (torch.arange(t, device=obs_tokens.device)[None] - n_pad).clamp(min=0)
        real = torch.cat([lang_tok, obs_tokens], dim=2) + self.embed_timestep(step_index)[:, :, None]
        tokens = torch.cat([real, query.expand(b, t, 1, d)], dim=2).reshape(b, t * tokens_per_step, d)
        is_query = torch.zeros(tokens_per_step, dtype=torch.bool, device=tokens.device)
        is_query[-1] = True
        allowed = attention_mask(is_query, step_valid, tokens_per_step)
        out = self.transformer(tokens, allowed).view(b, t, tokens_per_step, d)
        return out[:, :, -1]

    def forward(self, lang: torch.Tensor, obs_tokens: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
        """Robot window -> (B, T, d) ACT query outputs (see ``run``)."""
        return self.run(lang, obs_tokens, step_valid, self.action_query)

    def forward_human(self, lang: torch.Tensor, obs_tokens: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
        """Human window -> (B, T, d) KPT query outputs (see ``run``)."""
        return self.run(lang, obs_tokens, step_valid, self.keypoint_query)

    # ------------------------------------------------------------------ heads
    def predict_actions(self, act_out: torch.Tensor) -> torch.Tensor:
        """(B, T, d) ACT outputs -> (B, T, action_dim) normalised actions (state head)."""
        return self.heads["state"](act_out)[0]

    def state_nodes(self, act_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(.., d) -> actions (.., action_dim), robot-component node features f_s (.., S, d)."""
        return self.heads["state"](act_out)

    def predict_keypoints(self, kpt_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(.., d) KPT outputs -> next keypoints (.., 2, 21, 3), hand-joint node features f_k (.., K, d)."""
        return self.heads["keypoint"].keypoints(kpt_out)

    # ------------------------------------------------------------------ module groups
    def parameter_group(self, name: str) -> str:
        """"shared", "keypoint" or "robot" for a parameter name of this module."""
        if name.startswith(KEYPOINT_PREFIXES):
            return "keypoint"
        if name.startswith(SHARED_PREFIXES):
            return "shared"
        return "robot"
