"""``ARVRMPolicy``: LeRobot's PreTrainedPolicy around the AR-VRM core.

The policy owns the frozen encoders and the batch <-> tensor plumbing; ``model.arvrm.ARVRM`` owns
every trainable weight. Normalisation happens outside, in the processors of ``processor_arvrm``.

Stage ``finetune`` batch (after LeRobot's preprocessor), B samples, window of T = history_length
steps ``history_stride`` frames apart:
    observation.state          (B, T, S)        normalised
    observation.state_is_pad   (B, T)           True for steps before the episode start
    <camera key>               (B, T, 3, H, W)  float in [0, 1], one entry per camera (each camera
                                                its own size: frames are resized to the encoder's)
    action                     (B, T, A)        normalised targets, one per step
    action_is_pad              (B, T)
    task                       list[str] of length B
    observation.human.*        optional: the top-J human windows of each sample, attached by
                               ``retrieval.RetrievalCollate``; without them the policy retrieves
                               them itself (``human_branch`` "replay"/"ar"), as in lerobot-train.
At inference (``select_action``) the same keys come without the T axis, one control step a call.

Stage ``pretrain`` batch: one camera, ``observation.hand_keypoints`` (B, T+1, 126) (the stored
layout, reshaped to (B, T+1, 2, 21, 3) by ``human.keypoints.keypoints_from_feature``),
``observation.hand_present`` (B, T+1, 2), their ``_is_pad`` masks and ``task``: the query of step
t predicts the keypoints of step t+1.
"""

import contextvars
import json
from collections import deque
from pathlib import Path

import numpy as np
import safetensors.torch
import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from .configuration_arvrm import ARVRMConfig
from .human.keypoints import HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY, keypoints_from_feature
from .model import losses
from .model.arvrm import ARVRM
from .model.encoders import FrameFeatureCache, FrozenImageEncoder, FrozenTextEncoder
from .checkpoint import check_checkpoint_files, load_safetensors, refuse_non_finite
from .precision import Bf16MatmulCopy
from .retrieval.windows import HumanWindows
from .stage1 import load_stage1_weights

# Submodules that are loaded from their own spec and never saved in model.safetensors.
FROZEN_PREFIXES = ("text_encoder.", "image_encoder.")

# True while from_pretrained builds the policy: its weights then come from the checkpoint, so the
# stage-1 initialisation (and the human-data check) of a fresh training run is skipped.
_LOADING_CHECKPOINT = contextvars.ContextVar("arvrm_loading_checkpoint", default=False)


class ARVRMPolicy(PreTrainedPolicy):
    config_class = ARVRMConfig
    name = "arvrm"

    def __init__(self, config: ARVRMConfig, **kwargs):
        # kwargs: LeRobot's make_policy passes dataset_stats / dataset_meta; normalisation lives
        # in the processors, so neither is needed here.
        super().__init__(config)
        config.validate_features()
        self.config = config
        precision = config.frozen_encoder_precision
        # Building draws nothing from the global random stream (the core's modules have streams of
        # their own, ``random_streams.own_random_stream``): every row of one seed then draws its robot
        # windows' dropout masks and random shifts from the same stream.
        with torch.random.fork_rng(devices=[]):
            self.text_encoder = FrozenTextEncoder(config.text_encoder, precision=precision)
            self.image_encoder = FrozenImageEncoder(config.image_encoder, config.image_encoder_size, precision=precision)
        self.camera_keys = config.camera_keys
        robot = config.stage == "finetune"
        self.model = ARVRM(
            config,
            num_cameras=len(self.camera_keys),
            text_dim=self.text_encoder.out_dim,
            image_dim=self.image_encoder.out_dim,
            state_dim=config.robot_state_feature.shape[0] if robot else None,
            action_dim=config.action_feature.shape[0] if robot else None,
        )
        self._feature_cache = FrameFeatureCache(config.feature_cache_mb * 2**20) if config.feature_cache_mb else None
        # Oracle and phase-weighted retrieval: each robot episode's first dataset index and the step
        # that ends its task, for its samples' progress (LeRobot's make_policy passes the training
        # dataset's metadata).
        self._episode_spans = None
        if config.retrieval_mode == "oracle" or config.retrieval_phase_weight:
            self.set_robot_episodes(kwargs.get("dataset_meta"))
        if not _LOADING_CHECKPOINT.get():
            # A fresh training run (a checkpoint brings its own weights and may be evaluated
            # where neither the stage-1 checkpoint nor the human data exist).
            _check_fresh_run(config)
            if config.stage1_checkpoint:
                load_stage1_weights(self.model, config)
        self.model.freeze(self._frozen_groups())
        self._human_source = None  # retrieval over the human dataset, opened on first use
        self._bf16_core = Bf16MatmulCopy()  # inference_precision bf16: made on first use
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        """LeRobot's loading, after checking a local checkpoint's files: a config.json that is
        not JSON, and normaliser statistics that lack a feature, are named errors here."""
        check_checkpoint_files(Path(pretrained_name_or_path))
        token = _LOADING_CHECKPOINT.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, *args, **kwargs)
        finally:
            _LOADING_CHECKPOINT.reset(token)

    def _frozen_groups(self) -> set[str]:
        """Stage 2's frozen module groups: keypoint modules by default, the VLM optionally."""
        cfg = self.config
        if cfg.stage == "pretrain":
            if cfg.freeze_backbone:
                raise ValueError("freeze_backbone is a stage-2 ablation; stage 'pretrain' trains the backbone.")
            return set()
        return {group for group, frozen in (("keypoint", cfg.freeze_keypoint_modules), ("shared", cfg.freeze_backbone)) if frozen}

    # ------------------------------------------------------------------ LeRobot interface
    def get_optim_params(self) -> list[dict]:
        """Parameter groups by learning rate: the modules stage 2 adds (``model.parameter_group``
        "robot") train at ``new_module_lr_multiplier`` times the stage's learning rate (the
        analogical map's own weights at ``analogy_lr_multiplier`` when it is set), the pretrained
        ones at it."""
        groups: dict[float, list[Tensor]] = {}
        for name, param in self.model.named_parameters():
            if param.requires_grad:
                groups.setdefault(self._lr_multiplier(name), []).append(param)
        return [{"params": params, "lr": self.config.peak_lr * multiplier} for multiplier, params in groups.items()]

    def _lr_multiplier(self, name: str) -> float:
        cfg = self.config
        if cfg.stage != "finetune" or self.model.parameter_group(name) != "robot":
            return 1.0
        if name.startswith("analogy.") and cfg.analogy_lr_multiplier is not None:
            return cfg.analogy_lr_multiplier
        return cfg.new_module_lr_multiplier

    def reset(self):
        """Forget the rollout history (call at every episode start)."""
        # One entry per past control step: that step's observation tokens, so a step encodes
        # only its new frames instead of re-encoding the whole window (GR-1's reference does).
        # The window reads every history_stride-th entry, back from the newest.
        span = (self.config.history_length - 1) * self.config.history_stride + 1
        self._history: deque[Tensor] = deque(maxlen=span)
        # Camera 0's frozen global feature per past step: the visual query of retrieval for the
        # "ar" / "mean" inference heads.
        self._history_cls: deque[Tensor] = deque(maxlen=span)

    def forward(self, batch: dict, reduction: str = "mean") -> tuple[Tensor, dict]:
        """The training loss of the configured stage and its logging metrics.

        Stage 1: L_kpt, the masked MSE of the next keypoints. Stage 2: L_state, plus
        ``ar_loss_weight * L_AR`` (human_branch "ar") or ``replay_loss_weight * L_kpt`` on the
        top-J human windows (human_branch "replay"); ``model/losses.py`` has the equations.
        Returns the loss (scalar, or (B,) with ``reduction="none"``).
        """
        loss, metrics = self._pretrain_loss(batch, reduction) if self.config.stage == "pretrain" else self._finetune_loss(batch, reduction)
        if not torch.isfinite(loss).all():
            frames = batch.get("index")
            raise FloatingPointError(
                f"non-finite training loss ({metrics}) on the batch of dataset frames "
                f"{frames.flatten().tolist()[:8] if torch.is_tensor(frames) else '?'}: training stops here rather than "
                "write NaN weights. Check the dataset for NaN/inf or out-of-range values (hand keypoints are image "
                "fractions and depth / 0.4 m), or lower the learning rate."
            )
        return loss, metrics

    def _finetune_loss(self, batch: dict, reduction: str) -> tuple[Tensor, dict]:
        lang, state, cls, patches, step_valid = self._robot_inputs(batch, augment=self.training)
        human = self._human_windows(batch, lang, cls[:, :, 0], step_valid) if self.config.uses_human_clips else None
        pred = self.model(lang, state, cls, patches, step_valid, human)
        target = self._require(batch, ACTION)
        weight = step_valid & ~batch.get(f"{ACTION}_is_pad", torch.zeros_like(step_valid))
        last_step = torch.arange(weight.shape[1], device=weight.device) == weight.shape[1] - 1
        l_state = losses.state_loss(pred.actions, target, weight & last_step if self.config.loss_last_only else weight, reduction)
        metrics = {"l_state": l_state.mean().item()}
        if human is None:
            return l_state, metrics
        if pred.ar_actions is not None:
            ar_weight = weight & last_step if self.config.ar_loss_steps == "last" else weight
            aux = losses.analogical_loss(pred.ar_actions, target, ar_weight, human.step_valid, reduction)
            # At beta = 0, L_AR stays out of the graph: the analogical map then has no gradient at
            # all (None, not zeros), so gradient clipping sees exactly the tensors pretraining only has.
            total = l_state + self.config.ar_loss_weight * aux if self.config.ar_loss_weight else l_state
            metrics.update(l_ar=aux.mean().item(), alpha=self.model.analogy.alpha.item())
        else:
            aux = losses.replay_loss(pred.human_keypoints, human.next_keypoints, human.next_present, human.step_valid, reduction)
            total = l_state + self.config.replay_loss_weight * aux
            metrics["l_kpt"] = aux.mean().item()
        metrics["retrieval_score"] = human.scores.mean().item()
        return total, metrics

    def _pretrain_loss(self, batch: dict, reduction: str) -> tuple[Tensor, dict]:
        if self.config.pretrain_target == "frames":
            return self._pretrain_frames_loss(batch, reduction)
        stored = self._require(batch, HAND_KEYPOINTS_KEY)
        keypoints = keypoints_from_feature(stored)
        if keypoints.ndim != 5:
            raise ValueError(f"`{HAND_KEYPOINTS_KEY}` must be (batch, time, 126) in training, got {tuple(stored.shape)}.")
        present = self._require(batch, HAND_PRESENT_KEY) > 0.5  # (B, T+1, 2)
        pad = batch.get(f"{HAND_KEYPOINTS_KEY}_is_pad")
        if pad is None:
            pad = torch.zeros(keypoints.shape[:2], dtype=torch.bool, device=keypoints.device)
        t = keypoints.shape[1] - 1  # inputs 0..T-1, targets 1..T
        step_valid = ~pad[:, :t]
        frames = self._camera_frames(batch, has_time=True)[:, :t]
        if self.training and self.config.random_shift_ratio > 0:
            frames = random_shift(frames, self.config.random_shift_ratio)
        cls, patches = self._encode_frames(frames, step_valid, self._window_frame_ids(batch, t, stride=1))
        # Padded steps carry LeRobot's copy of an edge frame: mark their hands absent.
        inputs_present = present[:, :t] & step_valid[..., None]
        pred = self.model.forward_pretrain(self._language(batch), keypoints[:, :t], inputs_present, cls, patches, step_valid)
        target_mask = present[:, 1:] & (step_valid & ~pad[:, 1:])[..., None]
        loss = losses.keypoint_loss(pred, keypoints[:, 1:], target_mask, reduction)
        return loss, {"l_kpt": loss.mean().item(), "hands_per_step": target_mask.float().sum(-1).mean().item()}

    def _pretrain_frames_loss(self, batch: dict, reduction: str) -> tuple[Tensor, dict]:
        """Stage 1, GR-1-style: the query of step t predicts the frozen features of frame t+1."""
        frames = self._camera_frames(batch, has_time=True)  # (B, T+1, 1, 3, H, W)
        pad = batch.get(f"{HAND_KEYPOINTS_KEY}_is_pad")  # the clip's padding, shared by its frames
        if pad is None:
            pad = torch.zeros(frames.shape[:2], dtype=torch.bool, device=frames.device)
        t = frames.shape[1] - 1  # inputs 0..T-1, targets 1..T
        if self.training and self.config.random_shift_ratio > 0:
            frames = random_shift(frames, self.config.random_shift_ratio)  # one offset: targets shift with inputs
        # The T+1 frames end one past the sample's frame.
        ids = self._window_frame_ids(batch, t + 1, stride=1)
        cls, patches = self._encode_frames(frames, ~pad, None if ids is None else ids + 1)
        step_valid = ~pad[:, :t]
        pred = self.model.forward_pretrain_frames(self._language(batch), cls[:, :t], patches[:, :t], step_valid)
        loss = losses.frame_loss(pred, cls[:, 1:, 0], step_valid & ~pad[:, 1:], reduction)
        return loss, {"l_frame": loss.mean().item()}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict) -> Tensor:
        """Action for the current step from the rolling history; (B, 1, action_dim).

        ``batch`` holds one control step (no time axis). Its frames are encoded once and kept in
        the history; the transformer then runs over the last ``history_length`` steps.
        """
        state = self._require(batch, OBS_STATE)
        expected = tuple(self.config.robot_state_feature.shape)
        if state.ndim != 2 or tuple(state.shape[1:]) != expected:
            raise ValueError(
                f"`{OBS_STATE}` must be (batch, {expected[0]}) at inference (the policy was trained on a "
                f"{expected[0]}-d state), got {tuple(state.shape)}."
            )
        frames = self._camera_frames(batch, has_time=False)  # (B, 1, C, 3, H, W)
        # A NaN here would reach every action of the next history_length steps through the cache.
        for key, value in ((OBS_STATE, state), *((k, batch[k]) for k in self.camera_keys)):
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise ValueError(
                    f"`{key}` holds non-finite values (NaN or inf) at this control step; the policy refuses to "
                    "act on them. Check the sensor or the env's observation."
                )
        cls, patches = self._encode_frames(frames)
        with self._acting_core() as core:
            tokens = core.embed_observations(state[:, None], cls, patches).float()
            if self._history and self._history[-1].shape[0] != tokens.shape[0]:
                raise ValueError(
                    f"batch size changed from {self._history[-1].shape[0]} to {tokens.shape[0]} within an "
                    "episode; call policy.reset() between episodes."
                )
            self._history.append(tokens[:, 0])
            self._history_cls.append(cls[:, 0, 0])
            window = torch.stack(self._window_of(self._history), dim=1)
            step_valid = torch.ones(window.shape[:2], dtype=torch.bool, device=window.device)
            lang = self._language(batch)
            actions, state_nodes = (out.float() for out in core.act(lang, window, step_valid))
        if self.config.inference_head == "state":
            return actions[:, None]
        ar_actions = self._analogical_actions(lang, state_nodes)
        return (ar_actions if self.config.inference_head == "ar" else (actions + ar_actions) / 2)[:, None]

    def _window_of(self, history: deque) -> list[Tensor]:
        """The entries of the rollout history that form the window: every ``history_stride``-th,
        back from the newest, oldest first (what the training window's delta indices load)."""
        return list(history)[::-1][:: self.config.history_stride][::-1]

    def _analogical_actions(self, lang: Tensor, state_nodes: Tensor) -> Tensor:
        """Inference heads "ar"/"mean": the analogical readout of the top-J human
        windows retrieved for the live instruction and observation history, averaged over j.

        state_nodes (B, S, d) of the current step -> (B, action_dim).
        """
        t = self.config.history_length
        history = torch.stack(self._window_of(self._history_cls), dim=1)  # (B, h, D), h <= T
        pad = t - history.shape[1]
        query = F.pad(history, (0, 0, pad, 0))  # padded at the start, like a training window
        valid = (torch.arange(t, device=query.device) >= pad).expand(query.shape[0], t)
        human = self.human_source().retrieve(lang, query, valid)
        kpt_out = self.model.human_window(human)[:, :, -1]  # (B, J, d): the windows' last steps
        _, keypoint_nodes = self.model.predict_keypoints(kpt_out)
        return self.model.analogy(keypoint_nodes, state_nodes[:, None]).mean(1)

    @torch.no_grad()
    def select_action(self, batch: dict) -> Tensor:
        """One action per control step; (B, action_dim)."""
        return self.predict_action_chunk(batch)[:, 0]

    @torch.no_grad()
    def predict_window(self, batch: dict) -> Tensor:
        """Actions for every step of a full window, re-encoding all its frames; (B, T, action_dim).

        The reference (uncached) computation: ``select_action`` over the same steps gives the same
        last-step actions.
        """
        lang, state, cls, patches, step_valid = self._robot_inputs(batch, augment=False)
        with self._acting_core() as core:
            return core(lang, state, cls, patches, step_valid).actions.float()

    def _acting_core(self):
        """The core to act with, in ``config.inference_precision`` (``Bf16MatmulCopy.running``:
        in bf16 its outputs are bf16, and callers convert what they keep with ``.float()``)."""
        # acting never reads the human branch's keypoint-token cache: not copied
        cache = self.model.keypoint_token_cache
        return self._bf16_core.running(self.model, self.config.inference_precision, without=(cache,))

    # ------------------------------------------------------------------ internals
    def _robot_inputs(self, batch: dict, augment: bool) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """A robot training window as the core takes it: language (B, D_text), state (B, T, S),
        frozen camera features cls (B, T, C, D_img) and patches (B, T, C, P, D_img), and the
        valid-step mask (B, T)."""
        state = self._require(batch, OBS_STATE)
        if state.ndim != 3:
            raise ValueError(
                f"`{OBS_STATE}` must be (batch, time, dim) in training, got {tuple(state.shape)}; "
                "the window comes from the policy's observation_delta_indices."
            )
        step_valid = self._step_valid(batch)
        frames = self._camera_frames(batch, has_time=True)  # (B, T, C, 3, H, W)
        if augment and self.config.random_shift_ratio > 0:
            frames = random_shift(frames, self.config.random_shift_ratio)
        frame_ids = self._window_frame_ids(batch, frames.shape[1], self.config.history_stride)
        cls, patches = self._encode_frames(frames, step_valid, frame_ids)
        return self._language(batch), state, cls, patches, step_valid

    def _human_windows(self, batch: dict, lang: Tensor, primary_cls: Tensor, step_valid: Tensor) -> HumanWindows:
        """The batch's attached human windows (``RetrievalCollate``), else retrieved here."""
        human = HumanWindows.from_batch(batch)
        if human is not None:
            return human
        if self.config.retrieval_mode == "oracle":
            return self._oracle_windows(batch, lang.device)
        return self.human_source().retrieve(lang, primary_cls, step_valid, self.phase_progress(batch))

    def _oracle_windows(self, batch: dict, device: torch.device) -> HumanWindows:
        """retrieval_mode "oracle": the windows of the robot samples' Meta-World tasks (from their
        instructions) at their progress through their episodes (frame / the step that ends the
        task, ``_episode_spans``; the frame from the sample's dataset ``index``, which LeRobot's
        processors keep)."""
        from .envs.paraphrases import task_of_instruction
        from .retrieval.oracle import OracleError

        try:
            tasks = [task_of_instruction(text) for text in batch["task"]]
        except KeyError as err:
            raise OracleError(f"retrieval_mode='oracle' cannot place a robot sample: {err.args[0]}") from None
        progress = self._robot_progress(batch, "retrieval_mode='oracle'", OracleError)
        return self.human_source().retrieve_oracle(tasks, progress, device)

    def set_robot_episodes(self, dataset_meta) -> None:
        """The robot dataset (its ``LeRobotDatasetMetadata``) whose samples oracle and
        phase-weighted retrieval place in their episodes; lerobot-train passes it to the
        constructor, a policy loaded to look at its retrieval is given it here."""
        self._episode_spans = _episode_spans(dataset_meta)

    def phase_progress(self, batch: dict) -> np.ndarray | None:
        """(B,) the robot samples' progress for ``retrieval_phase_weight`` (None without one)."""
        if not self.config.retrieval_phase_weight:
            return None
        # Frames past the task's end (a collected episode runs on a few steps after its success) are at its end.
        return np.minimum(self._robot_progress(batch, f"retrieval_phase_weight={self.config.retrieval_phase_weight}", ValueError), 1.0)

    def _robot_progress(self, batch: dict, why: str, error: type[Exception]) -> np.ndarray:
        """(B,) each robot sample's progress through its episode: frame / the step that ends its
        task (``_episode_spans``: above 1 after it); the frame from the sample's dataset ``index``,
        which LeRobot's processors keep."""
        if self._episode_spans is None:
            raise error(
                f"{why} needs the robot dataset's episodes: build the policy with dataset_meta=<LeRobotDataset>.meta "
                "(lerobot-train's make_policy does), or call set_robot_episodes(<LeRobotDataset>.meta)."
            )
        if "index" not in batch or "episode_index" not in batch:
            raise error(f"{why} places each robot sample by its `index` and `episode_index`, which this batch lacks.")
        try:
            spans = np.array([self._episode_spans[int(e)] for e in batch["episode_index"].reshape(-1)]).reshape(-1, 2)
        except KeyError as err:
            raise error(f"{why} cannot place a robot sample: episode {err.args[0]} is not in the robot dataset") from None
        frame = batch["index"].reshape(-1).cpu().numpy() - spans[:, 0]
        return frame / np.maximum(spans[:, 1], 1)

    @torch.no_grad()
    def retrieval_query(self, batch: dict) -> tuple[Tensor, Tensor, Tensor]:
        """What retrieval compares for each robot window of ``batch``: the language
        embedding (B, D_text), camera 0's frozen global feature per step (B, T, D_img) and the
        valid-step mask (B, T)."""
        step_valid = self._step_valid(batch)
        frames = self._camera_frames(batch, has_time=True)[:, :, :1]
        cls, _ = self._encode_frames(frames, step_valid)
        return self._language(batch), cls[:, :, 0], step_valid

    @torch.no_grad()
    def retrieve_human_windows(self, batch: dict) -> HumanWindows:
        """The top-J human windows of each robot window of ``batch`` (language + camera 0, or
        ``retrieval_mode``'s control)."""
        if self.config.retrieval_mode == "oracle":
            return self._oracle_windows(batch, batch[OBS_STATE].device)
        return self.human_source().retrieve(*self.retrieval_query(batch), self.phase_progress(batch))

    def human_source(self):
        """The retrieval over ``config.human_root`` (built or loaded on first use)."""
        if self._human_source is None:
            from .retrieval.source import HumanClipSource

            self._human_source = HumanClipSource.open(self.config, self.text_encoder, self.image_encoder)
        return self._human_source

    def _window_frame_ids(self, batch: dict, t: int, stride: int) -> Tensor | None:
        """(B, t) dataset index of every window step (the window ends at the sample's frame, its
        steps ``stride`` frames apart), for the training feature cache; None when it is off."""
        if self._feature_cache is None or not self.training or "index" not in batch:
            return None
        return batch["index"].view(-1, 1) - stride * torch.arange(t - 1, -1, -1, device=batch["index"].device)

    @staticmethod
    def _step_valid(batch: dict) -> Tensor:
        """(B, T) bool: False for the steps LeRobot padded before the episode start."""
        pad = batch.get(f"{OBS_STATE}_is_pad")
        return torch.ones(batch[OBS_STATE].shape[:2], dtype=torch.bool, device=batch[OBS_STATE].device) if pad is None else ~pad

    def _encode_frames(
        self, frames: Tensor, step_valid: Tensor | None = None, frame_ids: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Frozen image features of the frames of valid steps.

        Args:
            frames: (B, T, C, 3, H, W).
            step_valid: (B, T) bool or None (all valid). Padded steps are never encoded: their
                tokens are hidden from every valid token by the attention mask, so they stay zero.
            frame_ids: (B, T) dataset frame indices, to serve repeated frames from the training
                feature cache, or None.
        Returns:
            cls (B, T, C, D), patches (B, T, C, P, D).
        """
        b, t, c = frames.shape[:3]
        flat = frames.flatten(0, 2)
        need = torch.ones(b * t * c, dtype=torch.bool, device=frames.device)
        if step_valid is not None:
            need &= step_valid.repeat_interleave(c, dim=1).flatten()
        keys = None
        if frame_ids is not None:
            cams = torch.arange(c, device=frames.device).repeat(b * t)
            keys = list(zip(frame_ids.repeat_interleave(c, dim=1).flatten().tolist(), cams.tolist(), strict=True))
        cached = {} if keys is None else self._feature_cache.lookup(keys, need)
        todo = need.clone()
        if cached:
            todo[list(cached)] = False
        dim, num_patches = self.image_encoder.out_dim, self.image_encoder.num_patches
        cls = flat.new_zeros(b * t * c, dim)
        patches = flat.new_zeros(b * t * c, num_patches, dim)
        if todo.any():
            cls[todo], patches[todo] = self.image_encoder(flat[todo])
            if keys is not None:
                rows = todo.nonzero().flatten().tolist()
                self._feature_cache.store([keys[i] for i in rows], cls[rows], patches[rows])
        for row, (cls_row, patch_row) in cached.items():
            cls[row], patches[row] = cls_row, patch_row
        return cls.view(b, t, c, dim), patches.view(b, t, c, num_patches, dim)

    def _language(self, batch: dict) -> Tensor:
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError(
                "The batch has no `task` string. ARVRM is language-conditioned: every dataset frame "
                "needs a task (LeRobotDataset.add_frame(..., task='pick up the cube')) and an env must "
                "expose `task_description`."
            )
        if isinstance(tasks, str):
            tasks = [tasks]
        empty = [i for i, t in enumerate(tasks) if not isinstance(t, str) or not t.strip()]
        if empty:
            raise ValueError(
                f"Empty or non-string `task` for batch entries {empty}: ARVRM needs an instruction per "
                "sample (an env without `task_description` gives empty strings)."
            )
        return self.text_encoder(list(tasks)).to(self.model.embed_lang.weight.dtype)

    def _camera_frames(self, batch: dict, has_time: bool) -> Tensor:
        """Stack the configured cameras: (B, T, C, 3, S, S) float in [0, 1] (T = 1 without time).

        Each camera is checked against its own training size, then resized to the image encoder's
        input S on its own, so cameras of different sizes (CALVIN: 200 px static, 84 px gripper)
        stack."""
        frames = []
        for key in self.camera_keys:
            if key not in batch:
                present = sorted(k for k in batch if k.startswith("observation.image"))
                raise KeyError(
                    f"Camera `{key}` is missing from the batch (it has {present}); the policy was trained "
                    f"on cameras {self.camera_keys}. Map a differently named camera with "
                    "--rename_map='{\"<your key>\": \"" + key + "\"}'."
                )
            img = batch[key]
            if img.dtype == torch.uint8:
                img = img.float() / 255.0
            if not has_time:
                img = img.unsqueeze(1)
            expected = tuple(self.config.image_features[key].shape)
            if img.ndim != 5 or img.shape[2] != 3:
                raise ValueError(
                    f"Camera `{key}` must be (batch, {'time, ' if has_time else ''}3, H, W), got "
                    f"{tuple(batch[key].shape)}."
                )
            if tuple(img.shape[-3:]) != expected:
                if not self.config.resize_mismatched_images:
                    raise ValueError(
                        f"Camera `{key}` frames are {tuple(img.shape[-2:])} but the policy was trained on "
                        f"{expected[1:]}. Render the env at the training resolution (e.g. "
                        "--env.type=arvrm_metaworld --env.observation_height=H --env.observation_width=W) or "
                        "pass --policy.resize_mismatched_images=true to resize frames on the fly."
                    )
                b, t = img.shape[:2]
                img = F.interpolate(
                    img.flatten(0, 1), size=expected[1:], mode="bilinear", antialias=True, align_corners=False
                ).view(b, t, *expected)
            frames.append(self.image_encoder.resize(img))
        return torch.stack(frames, dim=2)

    @staticmethod
    def _require(batch: dict, key: str) -> Tensor:
        if key not in batch:
            raise KeyError(f"The batch has no `{key}` (keys: {sorted(k for k in batch if isinstance(k, str))}).")
        return batch[key]

    # ------------------------------------------------------------------ checkpoint format
    def trainable_state_dict(self) -> dict[str, Tensor]:
        """The state dict without the frozen encoders (what model.safetensors holds)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(FROZEN_PREFIXES)}

    def _save_pretrained(self, save_directory, state_dict: dict[str, Tensor] | None = None) -> None:
        self.config._save_pretrained(save_directory)
        state = self.trainable_state_dict() if state_dict is None else state_dict
        state = {k: v.detach().contiguous() for k, v in state.items() if not k.startswith(FROZEN_PREFIXES)}
        safetensors.torch.save_file(state, str(save_directory / "model.safetensors"), metadata={"format": "pt"})

    @classmethod
    def _load_as_safetensor(cls, model: "ARVRMPolicy", model_file: str, map_location: str, strict: bool):
        state = load_safetensors(model_file)
        refuse_non_finite(state, model_file)
        missing, unexpected = model.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.startswith(FROZEN_PREFIXES)]
        if missing or unexpected:
            raise RuntimeError(
                f"{model_file} does not match this ARVRM configuration: missing {missing[:8]}"
                f"{'...' if len(missing) > 8 else ''}, unexpected {unexpected[:8]}"
                f"{'...' if len(unexpected) > 8 else ''}. Was it saved with a different config.json?"
            )
        return model


def _episode_spans(dataset_meta) -> dict[int, tuple[int, int]] | None:
    """{episode index: (first dataset index, the step that ends its task)} of a
    LeRobotDatasetMetadata, or None without one.

    The task ends at the first success that ``arvrm-collect-metaworld`` records in its sidecar
    (``meta/arvrm_collect.json``: its episodes run on a few steps past it), else at the last
    frame: progress 1 is then where the human hand lets go (``human.corpus.action_at``).
    """
    if dataset_meta is None:
        return None
    episodes = dataset_meta.episodes
    columns = (episodes["episode_index"], episodes["dataset_from_index"], episodes["length"])
    spans = {int(e): (int(first), int(n) - 1) for e, first, n in zip(*columns, strict=True)}
    sidecar = Path(getattr(dataset_meta, "root", "") or "") / "meta" / "arvrm_collect.json"
    if sidecar.is_file():
        for entry in json.loads(sidecar.read_text()).get("episodes", []):
            if entry.get("first_success_step") and int(entry["episode_index"]) in spans:
                first, _ = spans[int(entry["episode_index"])]
                spans[int(entry["episode_index"])] = (first, int(entry["first_success_step"]))
    return spans


def _check_fresh_run(config: ARVRMConfig) -> None:
    """Refuse a training run whose human branch could not work, before any data is read."""
    if not config.uses_human_clips:
        return
    if not (config.human_root or config.human_repo_id):
        raise ValueError(
            f"human_branch={config.human_branch!r} retrieves human clips, but no human dataset is "
            "given: pass --policy.human_root=<dir> (and --policy.human_repo_id=<id>) of a dataset made "
            "by arvrm-convert-human, or --policy.human_branch=none to train on robot data only."
        )
    if config.oracle_corpus_root and not (Path(config.oracle_corpus_root) / "ego4d.json").is_file():
        raise FileNotFoundError(
            f"--policy.oracle_corpus_root={config.oracle_corpus_root}: no ego4d.json there. Point it at the --root of "
            "the arvrm-make-human-corpus run that the human dataset was converted from."
        )
    if config.human_root and not (Path(config.human_root) / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"--policy.human_root={config.human_root}: no LeRobotDataset there (no meta/info.json). Point it at "
            "the --output directory of arvrm-convert-human."
        )
    if not config.stage1_checkpoint and not config.allow_untrained_keypoint_modules:
        raise ValueError(
            f"human_branch={config.human_branch!r} reads human windows through the keypoint encoder and head, "
            "but no --policy.stage1_checkpoint is given: they would be random"
            + (" and frozen (freeze_keypoint_modules=true)" if config.freeze_keypoint_modules else "")
            + ". Pass the stage-1 checkpoint (outputs/<stage 1 run>/checkpoints/last/pretrained_model), "
            "--policy.human_branch=none for the 'no pretraining' row, or "
            "--policy.allow_untrained_keypoint_modules=true to train this way on purpose."
        )


def random_shift(frames: Tensor, ratio: float) -> Tensor:
    """GR-1's random-shift augmentation: replicate-pad, crop back at a random integer offset.

    frames (B, T, C, 3, H, W); one offset per sample and camera, shared by all T frames.
    """
    b, t, c, ch, h, w = frames.shape
    pad = max(1, round(ratio * max(h, w)))
    x = frames.permute(0, 2, 1, 3, 4, 5).reshape(b * c, t * ch, h, w)
    x = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy = torch.randint(0, 2 * pad + 1, (b * c,), device=x.device)
    dx = torch.randint(0, 2 * pad + 1, (b * c,), device=x.device)
    rows = (dy[:, None] + torch.arange(h, device=x.device))[:, None, :, None].expand(-1, t * ch, h, w + 2 * pad)
    x = x.gather(2, rows)
    cols = (dx[:, None] + torch.arange(w, device=x.device))[:, None, None, :].expand(-1, t * ch, h, w)
    x = x.gather(3, cols)
    return x.view(b, c, t, ch, h, w).permute(0, 2, 1, 3, 4, 5)
