"""The trainable core of AR-VRM: GR-1's token layout and causal transformer, AR-VRM's heads.

It consumes the *frozen* encoders' outputs (see ``encoders.py``), so the same module serves
training (whole windows) and cached step-by-step inference. ``forward`` (a robot window and its
retrieved human windows) and ``forward_pretrain`` (a human window) return what the losses of
``losses.py`` need; the policy computes them.

Per step the sequence holds (GR-1 order; one camera group per camera)::

    robot: [lang | STATE | cam_0 patch x M | cam_0 CLS | ... | cam_{C-1} CLS | ACT query]
    human: [lang | KPT   | cam_0 patch x M | cam_0 CLS | KPT query]
    human, stage 1 with pretrain_target "frames": [lang | cam_0 patch x M | cam_0 CLS | FRAME query]

Every token but the query gets the embedding of its step index inside the window; the language
token is repeated at every step; no token ever attends to a query (``backbone.attention_mask``).
The query output of step t predicts the next step: the action a_t = s_{t+1} - s_t through the
state head (robot), the keypoints k_{t+1} through the keypoint head (human), or the frozen image
feature of frame t+1 through the frame head (GR-1-style video pretraining).

Modules and who owns them (docs/design.md, "Module groups"):

* shared ("VLM"): language projection, patch projection + resampler, camera-0 projections,
  timestep embedding, transformer. Stage 1 trains them; stage 2 starts from them.
* keypoint modules: HandFormer keypoint encoder, keypoint query, keypoint head (stage 1, and
  stage 2 when it uses human clips; frozen there by default).
* frame modules: frame query and frame head (stage 1 with pretrain_target "frames" only).
* robot-only: state encoders, projections of cameras 1.., action query, state head, analogical
  map (stage 2). Human frames stand in for camera 0 (the first of ``ARVRMConfig.camera_keys``).

Each module is initialised from a random stream of its own, so that one training seed gives every
row of the ladder the same start wherever the rows share a module (docs/design.md, "Seeds that
pair").
"""

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import torch
from torch import nn

from ..configuration_arvrm import ARVRMConfig
from ..random_streams import drawing_from, own_random_stream, stream_seed
from .analogy import AnalogicalMap
from .backbone import CausalTransformer, attention_mask
from .heads import FrameHead, KeypointHead, StateHead
from ..retrieval.windows import HumanWindows
from .keypoint_encoder import HandKeypointEncoder, KeypointTokenCache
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
FRAME_PREFIXES = ("frame_query", "heads.frame.")
GROUPS = ("shared", "keypoint", "frame", "robot")


@dataclass
class RobotPrediction:
    """What ``ARVRM.forward`` predicts for a robot window (B samples, T steps, J human windows).

    Attributes:
        actions: (B, T, A) normalised actions of the state head.
        state_nodes: (B, T, S, d) the state head's robot-component node features f_s.
        ar_actions: (B, J, T, A) the analogical readout Linear(f*_j) of each human window
            (human_branch "ar"), else None.
        human_keypoints: (B, J, T, 2, 21, 3) the keypoint head's next-keypoint prediction on each
            human window (human_branch "replay"), else None.
    """

    actions: torch.Tensor
    state_nodes: torch.Tensor
    ar_actions: torch.Tensor | None = None
    human_keypoints: torch.Tensor | None = None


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
        # Every module is built inside ``own_random_stream(<its name>)``: see there.

        # --- shared
        with own_random_stream("embed_lang"):
            self.embed_lang = nn.Linear(text_dim, d)
        # Cameras share the resampler (as GR-1 shares it between static and gripper views) but
        # each has its own projections.
        width = config.resampler_width or image_dim
        with own_random_stream("project_patches"):
            self.project_patches = nn.Linear(image_dim, width) if width != image_dim else nn.Identity()
        with own_random_stream("resampler"):
            self.resampler = PerceiverResampler(
                dim=width,
                depth=config.resampler_depth,
                dim_head=config.resampler_dim_head,
                heads=config.resampler_heads,
                num_latents=config.resampler_num_latents,
                ff_mult=config.resampler_ff_mult,
            )
        self.embed_img = nn.ModuleList()
        self.embed_patch = nn.ModuleList()
        for cam in range(num_cameras):
            with own_random_stream(f"embed_img.{cam}"):
                self.embed_img.append(nn.Linear(image_dim, d))
            with own_random_stream(f"embed_patch.{cam}"):
                self.embed_patch.append(nn.Linear(width, d))
        with own_random_stream("embed_timestep"):
            self.embed_timestep = nn.Embedding(config.history_length, d)
        with own_random_stream("transformer"):
            self.transformer = CausalTransformer(
                d, config.n_layers, config.n_heads, config.feedforward_mult, config.dropout
            )
        self.heads = nn.ModuleDict()

        # --- keypoint modules
        if config.has_keypoint_modules:
            with own_random_stream("keypoint_encoder"):
                self.keypoint_encoder = HandKeypointEncoder(
                    d,
                    window=config.keypoint_window,
                    channels=tuple(config.keypoint_encoder_channels),
                    blocks_per_stage=config.keypoint_encoder_blocks,
                )
            with own_random_stream("keypoint_query"):
                self.keypoint_query = nn.Parameter(torch.randn(1, d) * 0.02)
            with own_random_stream("heads.keypoint"):
                self.heads["keypoint"] = KeypointHead(d, config.num_keypoint_nodes, config.node_init_std)
        # --- frame modules (stage 1, GR-1-style video pretraining)
        if config.has_frame_modules:
            with own_random_stream("frame_query"):
                self.frame_query = nn.Parameter(torch.randn(1, d) * 0.02)
            with own_random_stream("heads.frame"):
                self.heads["frame"] = FrameHead(d, image_dim)
        # Keypoint tokens per human frame, while the keypoint encoder is frozen (see ``freeze``).
        self.keypoint_token_cache: KeypointTokenCache | None = None
        self.frozen_groups: frozenset[str] = frozenset()
        # The human windows' dropout masks (see ``human_window``).
        self.human_dropout_generator = torch.Generator().manual_seed(stream_seed("human windows' dropout"))

        # --- robot-only modules
        if config.stage == "finetune":
            if state_dim is None or action_dim is None:
                raise ValueError("stage 'finetune' needs state_dim and action_dim")
            # State: GR-1 encodes arm and gripper separately, then fuses (plain Linear layers).
            with own_random_stream("embed_arm_state"):
                self.embed_arm_state = nn.Linear(state_dim - self.gripper_dims, d)
            with own_random_stream("embed_gripper_state"):
                self.embed_gripper_state = nn.Linear(self.gripper_dims, d) if self.gripper_dims else None
            with own_random_stream("embed_state"):
                self.embed_state = nn.Linear(2 * d if self.gripper_dims else d, d)
            with own_random_stream("action_query"):
                self.action_query = nn.Parameter(torch.randn(1, d) * 0.02)
            with own_random_stream("heads.state"):
                self.heads["state"] = StateHead(d, config.num_robot_nodes, action_dim, config.node_init_std)
            if config.human_branch == "ar":
                with own_random_stream("analogy"):
                    self.analogy = AnalogicalMap(
                        d, config.num_robot_nodes, config.num_keypoint_nodes, action_dim, config.alpha_init,
                        config.analogy_init_noise,
                    )  # fmt: skip
                if config.ar_warmup_steps:
                    # Training steps seen by the analogical branch (``ar_stop_gradient_now``); saved with the weights.
                    self.register_buffer("ar_steps_trained", torch.zeros((), dtype=torch.long))

    # ------------------------------------------------------------------ the two stages
    def forward(
        self,
        lang: torch.Tensor,
        state: torch.Tensor,
        cls: torch.Tensor,
        patches: torch.Tensor,
        step_valid: torch.Tensor,
        human: HumanWindows | None = None,
    ) -> RobotPrediction:
        """Stage 2 on a robot window and, with ``human``, its retrieved human windows.

        Args:
            lang: (B, D_text) frozen language embedding.
            state: (B, T, state_dim) normalised robot state.
            cls: (B, T, C, D_img), patches: (B, T, C, P, D_img): frozen camera features.
            step_valid: (B, T) bool, False at padded steps.
            human: the top-J human windows of each sample (``HumanWindows``, B x J), or None.
        """
        act_out = self.run(lang, self.embed_observations(state, cls, patches), step_valid, self.action_query)
        actions, state_nodes = self.heads["state"](act_out)
        if human is None:
            return RobotPrediction(actions, state_nodes)
        ar = self.config.human_branch == "ar"
        stop = self.ar_stop_gradient_now() if ar else "none"
        # Detached human windows need no graph (their dropout masks are drawn all the same).
        with torch.no_grad() if stop in ("human_windows", "both") else nullcontext():
            kpt_out = self.human_window(human)
        human_keypoints, keypoint_nodes = self.predict_keypoints(kpt_out)  # (B, J, T, ...)
        if ar:
            if stop == "both":  # nor the keypoint head, when it trains (freeze_keypoint_modules=false)
                keypoint_nodes = keypoint_nodes.detach()
            f_s = state_nodes.detach() if stop in ("state_nodes", "both") else state_nodes
            return RobotPrediction(actions, state_nodes, ar_actions=self.analogy(keypoint_nodes, f_s[:, None]))
        return RobotPrediction(actions, state_nodes, human_keypoints=human_keypoints)

    def ar_stop_gradient_now(self) -> str:
        """Where L_AR's gradient stops at this step: "both" during ``ar_warmup_steps`` (counting
        this training step), ``ar_stop_gradient`` after them and outside training."""
        if not (self.training and self.config.ar_warmup_steps):
            return self.config.ar_stop_gradient
        warming_up = int(self.ar_steps_trained) < self.config.ar_warmup_steps
        self.ar_steps_trained += 1
        return "both" if warming_up else self.config.ar_stop_gradient

    def forward_pretrain(
        self,
        lang: torch.Tensor,
        keypoints: torch.Tensor,
        present: torch.Tensor,
        cls: torch.Tensor,
        patches: torch.Tensor,
        step_valid: torch.Tensor,
    ) -> torch.Tensor:
        """Stage 1 on a human window: the next step's keypoints (B, T, 2, 21, 3).

        Args:
            keypoints: (B, T, 2, 21, 3), present: (B, T, 2) bool: the inputs k_1..k_T.
            cls: (B, T, 1, D_img), patches: (B, T, 1, P, D_img): the egocentric camera.
            lang, step_valid: as ``forward``.
        """
        tokens = self.embed_human_observations(self.encode_keypoints(keypoints, present), cls, patches)
        return self.predict_keypoints(self.run(lang, tokens, step_valid, self.keypoint_query))[0]

    def forward_pretrain_frames(
        self, lang: torch.Tensor, cls: torch.Tensor, patches: torch.Tensor, step_valid: torch.Tensor
    ) -> torch.Tensor:
        """Stage 1, GR-1-style (``pretrain_target`` "frames"), on a human window: the next frame's
        global image feature (B, T, D_img), from language and the frames alone (no keypoints).

        Args:
            cls: (B, T, 1, D_img), patches: (B, T, 1, P, D_img): the egocentric camera, steps 0..T-1.
            lang, step_valid: as ``forward``.
        """
        return self.heads["frame"](self.run(lang, self.embed_cameras(cls, patches), step_valid, self.frame_query))

    def human_window(self, human: HumanWindows) -> torch.Tensor:
        """KPT query outputs (B, J, T, d) of retrieved human windows.

        Robot samples of one task retrieve the same clips, so a batch's B x J windows repeat: each
        distinct window runs through the transformer once and its output is shared by its copies
        (autograd sums their gradients, as it would over the copies). In training, copies then
        share one dropout mask, and a trainable keypoint encoder's BatchNorm statistics come from
        the distinct windows.
        """
        b, j, t = human.step_valid.shape
        flat, copies = human.flatten().distinct()
        if self.keypoint_token_cache is not None:
            keypoint_tokens = self.keypoint_token_cache.tokens(self.keypoint_encoder, flat)
        else:
            keypoint_tokens = self.encode_keypoints(flat.keypoints, flat.present)
        tokens = self.embed_human_observations(keypoint_tokens, flat.cls, flat.patches)
        lang = flat.text_embedding.to(self.embed_lang.weight.dtype)
        with self._human_dropout_stream(tokens.device):
            out = self.run(lang, tokens, flat.step_valid, self.keypoint_query)
        return out[copies].view(b, j, t, -1)

    @contextmanager
    def _human_dropout_stream(self, device: torch.device) -> Iterator[None]:
        """In training, the human windows' dropout masks come from a stream of their own
        (``human_dropout_generator``), and the global stream is left where it was.

        The global stream draws the robot windows' dropout masks and random shifts; without this,
        turning the human branch on (or changing J) would change every later one of them, and
        two rows of one seed would not pair.
        """
        if not self.training:
            yield
            return
        with drawing_from(self.human_dropout_generator, device):
            yield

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
        """Human observation tokens: the keypoint token takes the state slot.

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

    def act(self, lang: torch.Tensor, obs_tokens: torch.Tensor, step_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rollout step: the ACT query of the window's last step -> actions (B, A), f_s (B, S, d).

        ``obs_tokens`` (B, T, n_obs, d) are the cached ``embed_observations`` of the history.
        """
        return self.heads["state"](self.run(lang, obs_tokens, step_valid, self.action_query)[:, -1])

    # ------------------------------------------------------------------ heads
    def predict_keypoints(self, kpt_out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(.., d) KPT outputs -> next keypoints (.., 2, 21, 3), hand-joint node features f_k (.., K, d)."""
        return self.heads["keypoint"].keypoints(kpt_out)

    # ------------------------------------------------------------------ module groups
    def parameter_group(self, name: str) -> str:
        """"shared", "keypoint", "frame" or "robot" for a parameter name of this module."""
        if name.startswith(KEYPOINT_PREFIXES):
            return "keypoint"
        if name.startswith(FRAME_PREFIXES):
            return "frame"
        if name.startswith(SHARED_PREFIXES):
            return "shared"
        return "robot"

    def freeze(self, groups: set[str]) -> None:
        """Stop training the parameters of ``groups`` (a subset of ``GROUPS``).

        A frozen keypoint encoder stays in eval mode (its BatchNorm statistics are stage 1's), and
        with a one-frame HandFormer window its token of a human frame never changes: it is then
        computed once per frame and served from a bounded cache.
        """
        unknown = set(groups) - set(GROUPS)
        if unknown:
            raise ValueError(f"unknown module groups {sorted(unknown)}; the groups are {GROUPS}")
        self.frozen_groups = frozenset(groups)
        for name, param in self.named_parameters():
            param.requires_grad_(self.parameter_group(name) not in self.frozen_groups)
        frozen_encoder = "keypoint" in self.frozen_groups and hasattr(self, "keypoint_encoder")
        self.keypoint_token_cache = KeypointTokenCache() if frozen_encoder and self.config.keypoint_window == 1 else None
        self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        if "keypoint" in self.frozen_groups and hasattr(self, "keypoint_encoder"):
            self.keypoint_encoder.eval()
        return self
