"""HandFormer's micro-action encoder as AR-VRM's causal hand-keypoint tokenizer: z_k = MLP(HandFormer(k_t)).

Re-implements HandFormer's ``MicroactionEncoder`` with its global wrist token (Shamil et al., ECCV
2024) as a one-token-per-step encoder (docs/design.md, "HandFormer for one frame"):

* Each step t is encoded from the window of ``w`` frames ending at t (default 1; 3 is the other
  option), so the token at t depends on steps t-w+1 .. t only. The wrist token is computed from the
  same window, never from the whole clip as in HandFormer (that would leak future frames).
* Per hand (shared weights): input BatchNorm over joints x xyz, then three stages of MS-TCN blocks
  (64/128/256 channels, temporal strides 1/2/2) each followed by a trajectory self-attention over
  the 21 joints plus the wrist node; mean over time and joints -> 256-d.
* Hands present at t are averaged; the 256-d result goes through ``MLP(256 -> d -> d)``.

Choices HandFormer's paper and AR-VRM's leave open:

* **Window start and gaps.** A window frame that lies before the first step, or in which the hand
  is absent, holds the next later frame of the window where the hand is present (the window ends at
  t, where it is present by construction). So the earliest frame is repeated at the clip start and
  a dropped detection repeats its successor: the TCNs only ever see real poses, never the zeros an
  absent hand is stored as.
* **Absent hands.** Only hands present at t are encoded (absent ones are skipped, which also
  saves their compute) and averaged. A step with no hand present gets a learned "no hand" 256-d
  vector in place of the average: an absent hand is zero-filled, and zeros are not a pose, so
  encoding them would hand the backbone an arbitrary fake hand.
* **Wrist token of absent hands.** The wrist input is HandFormer's 12 channels (per hand: wrist xyz
  and the unit wrist -> middle-MCP direction) plus two presence bits. An absent hand's 6 channels
  are set to 0 after the input normalisation (a neutral value among normalised present wrists, not
  the image corner that a raw zero would be), and the presence bits tell the TCN they carry nothing.
* **BatchNorm.** Absent hands never reach a BatchNorm: the hand encoder runs on present hands only
  and the wrist input BatchNorm takes its statistics from present hands only
  (:class:`MaskedBatchNorm1d`). In eval mode (the frozen stage-2 encoder) every BatchNorm uses its
  running statistics, so a sample's token does not depend on the rest of the batch. In training
  mode, as in any BatchNorm model, batch statistics are shared across the batch, so the per-step
  causality above is exact in eval mode.
* **Hands are not interchangeable.** The encoder is shared, but the wrist token lists the left hand's
  channels before the right hand's, so swapping the two hands changes the token.
* Convolutions before a BatchNorm have no bias (the BatchNorm's shift makes it redundant), and the
  trajectory attention applies one LayerNorm after attention and none after its FFN, as
  HandFormer's forward does (its second LayerNorm is built but never called). Parameter names do
  not follow HandFormer's: its Assembly101 weights are not available offline.
"""

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from ..human.keypoints import MIDDLE_MCP, NUM_HANDS, NUM_JOINTS, WRIST

COORDS = 3
# HandFormer's temporal strides of the three stages and the dilations of the MS-TCN conv branches.
STAGE_STRIDES = (1, 2, 2)
TCN_DILATIONS = (1, 2)
# Per hand: wrist xyz + unit wrist -> middle-MCP direction.
WRIST_FEATURES = 2 * COORDS


class BatchNormLast(nn.BatchNorm1d):
    """BatchNorm over the last axis: x (..., C) -> (..., C), statistics over all other axes.

    On (N, L, C) it is ``nn.BatchNorm1d`` on the (N, C, L) layout, without the transposes.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.reshape(-1, x.shape[-1])).view(x.shape)


class MaskedBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d whose training statistics come from valid entries only; invalid entries come out 0.

    x (M, C), valid bool broadcastable to (M, C) -> (M, C). Eval mode normalises with the running
    statistics like ``nn.BatchNorm1d``. A channel with fewer than two valid entries in a batch keeps
    its running statistics unchanged.
    """

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        valid = valid.expand_as(x)
        x = torch.where(valid, x, 0.0)  # whatever an invalid entry holds (even NaN) goes no further
        if not self.training:
            return torch.where(valid, super().forward(x), 0.0)
        count = valid.sum(0)
        mean = x.sum(0) / count.clamp(min=1)
        centred = torch.where(valid, x - mean, 0.0)
        var = centred.square().sum(0) / count.clamp(min=1)
        with torch.no_grad():
            update = count > 1
            unbiased = var * count / (count - 1).clamp(min=1)
            for running, batch in ((self.running_mean, mean), (self.running_var, unbiased)):
                running.copy_(torch.where(update, torch.lerp(running, batch, self.momentum), running))
            self.num_batches_tracked += 1
        return torch.where(valid, centred * torch.rsqrt(var + self.eps) * self.weight + self.bias, 0.0)


class TemporalConv(nn.Module):
    """Temporal conv, same padding, no bias, channels last: (N, L, c_in) -> (N, ceil(L / stride), c_out).

    ``nn.Conv1d``'s computation and default init, done as one Linear over the ``kernel`` dilated taps
    stacked along channels (tap-major), so the sequence stays in the (joints, time, channels) layout
    the trajectory attention uses. On a one-frame input (w = 1) only the centre tap meets data,
    the others meet padding, so it runs as the centre tap's point-wise Linear.
    """

    def __init__(self, c_in: int, c_out: int, kernel: int = 1, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.c_in, self.kernel, self.stride, self.dilation = c_in, kernel, stride, dilation
        self.linear = nn.Linear(kernel * c_in, c_out, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        length = x.shape[1]
        centre = self.kernel // 2
        if self.kernel == 1 or length == 1:
            weight = self.linear.weight[:, centre * self.c_in : (centre + 1) * self.c_in]
            return F.linear(x[:, :: self.stride], weight)
        pad = self.dilation * centre
        padded = F.pad(x, (0, 0, pad, pad))
        span = (-(-length // self.stride) - 1) * self.stride + 1
        taps = [padded[:, j * self.dilation : j * self.dilation + span : self.stride] for j in range(self.kernel)]
        return self.linear(torch.cat(taps, dim=-1))


class TemporalMaxPool(nn.Module):
    """Max over 3 frames, same padding, channels last: (N, L, C) -> (N, ceil(L / stride), C)."""

    def __init__(self, stride: int):
        super().__init__()
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[1] == 1:  # the padding is -inf: one frame is its own maximum
            return x
        return F.max_pool1d(x.transpose(1, 2), 3, self.stride, padding=1).transpose(1, 2)


def conv_bn(c_in: int, c_out: int, kernel: int = 1, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """TemporalConv + BatchNorm: (N, L, c_in) -> (N, ceil(L / stride), c_out)."""
    return nn.Sequential(TemporalConv(c_in, c_out, kernel, stride, dilation), BatchNormLast(c_out))


class MultiScaleTemporalConv(nn.Module):
    """MS-TCN block (MS-G3D's, as HandFormer uses it): (N, L, c_in) -> (N, ceil(L / stride), c_out).

    Four branches of c_out / 4 channels each, concatenated: a 1x1 reduction followed by a kernel-3
    conv of dilation 1 and of dilation 2, a 1x1 reduction followed by a max-pool, and a plain 1x1
    conv; plus a residual (a strided 1x1 conv where the shape changes), then ReLU.
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        num_branches = len(TCN_DILATIONS) + 2
        if c_out % num_branches:
            raise ValueError(f"MS-TCN output channels must be a multiple of {num_branches}, got {c_out}")
        width = c_out // num_branches

        def reduce() -> list[nn.Module]:
            return [*conv_bn(c_in, width), nn.ReLU()]

        dilated = [nn.Sequential(*reduce(), conv_bn(width, width, 3, stride, d)) for d in TCN_DILATIONS]
        pooled = nn.Sequential(*reduce(), TemporalMaxPool(stride), BatchNormLast(width))
        self.branches = nn.ModuleList([*dilated, pooled, conv_bn(c_in, width, 1, stride)])
        self.residual = nn.Identity() if c_in == c_out and stride == 1 else conv_bn(c_in, c_out, 1, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(torch.cat([branch(x) for branch in self.branches], dim=-1) + self.residual(x))


def temporal_stages(c_in: int, channels: tuple[int, ...], blocks_per_stage: int) -> nn.ModuleList:
    """One ``nn.Sequential`` of MS-TCN blocks per stage; the first block of stage i widens and strides."""
    stages, width = [], c_in
    for c_out, stride in zip(channels, STAGE_STRIDES, strict=True):
        blocks = [MultiScaleTemporalConv(width, c_out, stride)]
        blocks += [MultiScaleTemporalConv(c_out, c_out) for _ in range(blocks_per_stage - 1)]
        stages.append(nn.Sequential(*blocks))
        width = c_out
    return nn.ModuleList(stages)


class TrajectorySelfAttention(nn.Module):
    """Self-attention whose tokens are whole trajectories: x (N, V, L, D) -> (N, V, L, D).

    Node v's query and key are its L frames' features flattened (L * d_k per head, scale
    (d_k L)^-1/2), so nodes attend by trajectory similarity. HandFormer's extras: a learned per-node
    embedding added to queries and keys (not values), learned per-head weights and an additive
    learned adjustment of the attention maps, a post-norm LayerNorm over (V, L, D), a 4x ReLU FFN.
    """

    def __init__(self, dim: int, num_frames: int, num_nodes: int, head_dim: int, dropout: float):
        super().__init__()
        if dim % head_dim:
            raise ValueError(f"trajectory attention width {dim} is not a multiple of tsa_head_dim={head_dim}")
        self.heads = dim // head_dim
        self.scale = (head_dim * num_frames) ** -0.5
        self.query_key = nn.Linear(dim, 2 * dim)
        self.value = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.node_embed = nn.Parameter(torch.randn(num_nodes, 1, dim))
        self.head_weight = nn.Parameter(torch.ones(self.heads, 1, 1))
        self.attn_adjust = nn.Parameter(torch.empty(self.heads, num_nodes, num_nodes).uniform_(-1e-6, 1e-6))
        self.norm = nn.LayerNorm([num_nodes, num_frames, dim])
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(4 * dim, dim))
        self.attn_dropout = nn.Dropout(dropout)
        self.resid_dropout = nn.Dropout(dropout)
        self.ffn_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, v, frames, dim = x.shape

        def per_head(t: torch.Tensor) -> torch.Tensor:  # (N, V, L, D) -> (N, H, V, L * d_k)
            return t.view(n, v, frames, self.heads, -1).permute(0, 3, 1, 2, 4).reshape(n, self.heads, v, -1)

        q, k = self.query_key(x + self.node_embed).chunk(2, dim=-1)
        q, k, values = per_head(q * self.scale), per_head(k), per_head(self.value(x))
        # Scaling q rather than the (N, H, V, V) scores, and one addcmul for the weighting and the
        # adjustment: the maps are the largest tensors here (64 heads at stage 3).
        attn = torch.addcmul(self.attn_adjust, (q @ k.transpose(-1, -2)).softmax(dim=-1), self.head_weight)
        out = self.attn_dropout(attn) @ values  # (N, H, V, L * d_k)
        out = out.view(n, self.heads, v, frames, -1).permute(0, 2, 3, 1, 4).reshape(n, v, frames, dim)
        x = self.norm(x + self.resid_dropout(self.proj(out)))
        return x + self.ffn_dropout(self.ffn(x))


def stage_lengths(window: int) -> list[int]:
    """Time length after each stage's strided first block: ceil(L / stride), e.g. 3 -> [3, 2, 1]."""
    lengths, length = [], window
    for stride in STAGE_STRIDES:
        length = -(-length // stride)
        lengths.append(length)
    return lengths


class MicroactionEncoder(nn.Module):
    """One hand's window plus the wrist token -> a feature: hand (P, w, 21, 3), wrist (P, C) -> (P, C).

    C = channels[-1]. The wrist token is projected to each stage's width and joins the trajectory
    attention as a 22nd node with a constant trajectory; it is dropped after each attention (it is
    context, not a joint).
    """

    def __init__(self, window: int, channels: tuple[int, ...], blocks_per_stage: int, head_dim: int, dropout: float):
        super().__init__()
        self.input_norm = nn.BatchNorm1d(NUM_JOINTS * COORDS)
        self.stages = temporal_stages(COORDS, channels, blocks_per_stage)
        self.attentions = nn.ModuleList(
            TrajectorySelfAttention(c, length, NUM_JOINTS + 1, head_dim, dropout)
            for c, length in zip(channels, stage_lengths(window), strict=True)
        )
        self.wrist_proj = nn.ModuleList(nn.Linear(channels[-1], c) for c in channels)
        for module in [*self.attentions.modules(), *self.wrist_proj]:  # HandFormer's init of its linear layers
            if isinstance(module, nn.Linear):
                nn.init.xavier_normal_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, hand: torch.Tensor, wrist_token: torch.Tensor) -> torch.Tensor:
        p, w, joints, coords = hand.shape
        x = self.input_norm(hand.reshape(p * w, joints * coords)).view(p, w, joints, coords)
        x = x.transpose(1, 2).reshape(p * joints, w, coords)
        for tcn, attention, wrist_proj in zip(self.stages, self.attentions, self.wrist_proj, strict=True):
            x = tcn(x)  # (P * 21, L_i, C_i): each joint's trajectory on its own
            _, length, width = x.shape
            wrist = wrist_proj(wrist_token)[:, None, None, :].expand(p, 1, length, width)
            nodes = attention(torch.cat([x.view(p, joints, length, width), wrist], dim=1))[:, :joints]
            x = nodes.reshape(p * joints, length, width)
        return nodes.mean(dim=(1, 2))


class GlobalWristEncoder(nn.Module):
    """Both wrists over the window -> the wrist token: wrist (S, 2, w, 6), present (S, 2) -> (S, C).

    BatchNorm of the 12 wrist channels over present hands only, two presence bits appended, then
    HandFormer's 9 MS-TCN blocks (12 + 2 -> 64 -> 128 -> 256, strides 1/2/2) and a mean over time.
    """

    def __init__(self, channels: tuple[int, ...], blocks_per_stage: int):
        super().__init__()
        self.input_norm = MaskedBatchNorm1d(NUM_HANDS * WRIST_FEATURES)
        self.stages = nn.Sequential(*temporal_stages(NUM_HANDS * (WRIST_FEATURES + 1), channels, blocks_per_stage))

    def forward(self, wrist: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        s, hands, w, features = wrist.shape
        x = wrist.transpose(1, 2).reshape(s * w, hands * features)  # hand-major: left 6, right 6
        valid = present.repeat_interleave(features, dim=1).repeat_interleave(w, dim=0)
        x = self.input_norm(x, valid).view(s, w, hands * features)
        x = torch.cat([x, present[:, None, :].to(x.dtype).expand(s, w, hands)], dim=-1)
        return self.stages(x).mean(dim=1)


def delayed(x: torch.Tensor, lag: int) -> torch.Tensor:
    """x (B, T, ...) -> y (B, T, ...) with y[:, t] = x[:, t - lag], zeros (False) where t < lag."""
    pad = x.new_zeros((x.shape[0], min(lag, x.shape[1]), *x.shape[2:]))
    return torch.cat([pad, x[:, : max(x.shape[1] - lag, 0)]], dim=1)


def causal_windows(keypoints: torch.Tensor, present: torch.Tensor, window: int) -> torch.Tensor:
    """The ``window`` frames ending at each step, for hands present at that step.

    keypoints (B, T, 2, 21, 3), present (B, T, 2) bool -> (B, T, 2, w, 21, 3), frame w-1 = step t.
    A frame before the first step or with the hand absent holds the next later frame of the window
    (so the first frame is repeated at the start); for a hand absent at t the window is meaningless.
    """
    frames = [keypoints]
    for lag in range(1, window):
        seen = delayed(present, lag)[..., None, None]
        frames.append(torch.where(seen, delayed(keypoints, lag), frames[-1]))
    return torch.stack(frames[::-1], dim=3)


class HandKeypointEncoder(nn.Module):
    """Hand keypoints of each step -> one token per step (z_k of AR-VRM's keypoint pretraining).

    Args:
        dim_model: d, the token width.
        window: w, frames per step's micro-action window, ending at the step.
        channels: widths of the three stages (the last is the 256-d hand feature).
        blocks_per_stage: MS-TCN blocks per stage (hand and wrist encoders alike).
        tsa_head_dim: channels per trajectory-attention head (heads = width / tsa_head_dim).
        dropout: dropout inside the trajectory attentions.
    """

    def __init__(
        self,
        dim_model: int,
        window: int = 1,
        channels: tuple[int, ...] = (64, 128, 256),
        blocks_per_stage: int = 3,
        tsa_head_dim: int = 4,
        dropout: float = 0.0,
    ):
        super().__init__()
        channels = tuple(channels)
        if window < 1 or len(channels) != len(STAGE_STRIDES) or blocks_per_stage < 1:
            raise ValueError(
                f"HandKeypointEncoder: need window >= 1, {len(STAGE_STRIDES)} stage channels and "
                f"blocks_per_stage >= 1; got window={window}, channels={channels}, blocks_per_stage={blocks_per_stage}"
            )
        self.window = window
        feature_dim = channels[-1]
        self.hand_encoder = MicroactionEncoder(window, channels, blocks_per_stage, tsa_head_dim, dropout)
        self.wrist_encoder = GlobalWristEncoder(channels, blocks_per_stage)
        self.no_hand = nn.Parameter(torch.randn(feature_dim) * 0.02)
        self.mlp = nn.Sequential(nn.Linear(feature_dim, dim_model), nn.ReLU(), nn.Linear(dim_model, dim_model))

    def forward(self, keypoints: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """keypoints (B, T, 2, 21, 3) canonical; present (B, T, 2) bool or 0/1 -> (B, T, dim_model).

        The output at t depends only on steps t-w+1 .. t (in eval mode; see the module docstring
        for BatchNorm in training), and not at all on the values of absent hands.
        """
        if keypoints.ndim != 5 or keypoints.shape[2:] != (NUM_HANDS, NUM_JOINTS, COORDS):
            raise ValueError(
                f"HandKeypointEncoder (keypoint_encoder.py): keypoints must be (B, T, {NUM_HANDS}, "
                f"{NUM_JOINTS}, {COORDS}) in the canonical layout of human/keypoints.py, got {tuple(keypoints.shape)}"
            )
        if present.shape != keypoints.shape[:3]:
            raise ValueError(
                f"HandKeypointEncoder (keypoint_encoder.py): present must be (B, T, {NUM_HANDS}) to match "
                f"keypoints {tuple(keypoints.shape)}, got {tuple(present.shape)}"
            )
        present = present.bool()
        b, t = present.shape[:2]
        any_hand = present.any(dim=-1)  # (B, T)
        num_steps = int(any_hand.sum())
        no_hand = self.no_hand.expand(b, t, -1)
        if num_steps == 0:
            return self.mlp(no_hand)
        if self.training and num_steps < 2:
            # The wrist TCN's last stage has one frame per step, and BatchNorm needs two values.
            raise ValueError(
                "HandKeypointEncoder (keypoint_encoder.py): training-mode BatchNorm needs more than one "
                f"step with a present hand in the batch, got {num_steps}; train on a larger batch, or "
                "call .eval() to use the running statistics"
            )
        windows = causal_windows(keypoints, present, self.window)  # (B, T, 2, w, 21, 3)
        # The wrist token of each step with a hand, from both hands' windows.
        wrists = windows[..., WRIST, :]
        direction = F.normalize(windows[..., MIDDLE_MCP, :] - wrists, dim=-1)
        wrist_token = self.wrist_encoder(torch.cat([wrists, direction], dim=-1)[any_hand], present[any_hand])
        # Each present hand through the shared encoder, with its step's wrist token.
        step_row = torch.cumsum(any_hand.flatten(), 0).view(b, t) - 1  # row of (b, t) in wrist_token
        bi, ti, hi = present.nonzero(as_tuple=True)
        features = self.hand_encoder(windows[bi, ti, hi], wrist_token[step_row[bi, ti]])  # (P, C)
        summed = features.new_zeros(b, t, features.shape[-1]).index_put((bi, ti), features, accumulate=True)
        mean = summed / present.sum(dim=-1, keepdim=True).clamp(min=1)
        return self.mlp(torch.where(any_hand[..., None], mean, no_hand))


class KeypointTokenCache:
    """Keypoint tokens of a *frozen* one-frame encoder per human frame, least recently used out.

    With a window of one frame and fixed weights in eval mode, a frame's token depends on that
    frame alone, so it is computed the first time the frame is retrieved and reused: HandFormer is
    the costliest part of a human window on a CPU. Bounded by ``max_bytes`` (256 MiB holds about
    170k tokens at d = 384).
    """

    def __init__(self, max_bytes: int = 256 * 2**20):
        self.max_bytes = max_bytes
        self._tokens: OrderedDict[int, torch.Tensor] = OrderedDict()

    def __len__(self) -> int:
        return len(self._tokens)

    @torch.no_grad()
    def tokens(self, encoder: "HandKeypointEncoder", windows) -> torch.Tensor:
        """Tokens (N, T, d) of flattened human windows (``HumanWindows.flatten()``: keypoints
        (N, T, 2, 21, 3), present (N, T, 2), step_valid (N, T), frame_index (N,) of the last step).

        Padded steps share the no-hand token (key -1).
        """
        n, t = windows.step_valid.shape
        frame_ids = windows.frame_index[:, None] - torch.arange(t - 1, -1, -1, device=windows.frame_index.device)
        keys = torch.where(windows.step_valid, frame_ids, -1).flatten()
        unique, inverse = torch.unique(keys, return_inverse=True)
        first_row = torch.full((len(unique),), len(keys), dtype=torch.long, device=keys.device)
        first_row.scatter_reduce_(0, inverse, torch.arange(len(keys), device=keys.device), reduce="amin")
        unique_keys = unique.tolist()
        missing = [i for i, key in enumerate(unique_keys) if key not in self._tokens]
        found = {}
        if missing:
            rows = first_row[missing]
            keypoints = windows.keypoints.flatten(0, 1)[rows][:, None]
            present = (windows.present & windows.step_valid[..., None]).flatten(0, 1)[rows][:, None]
            computed = encoder(keypoints, present)[:, 0]
            found = {unique_keys[i]: token for i, token in zip(missing, computed, strict=True)}
        table = []
        for key in unique_keys:
            token = found.get(key)
            if token is None:
                token = self._tokens[key]
                self._tokens.move_to_end(key)
            table.append(token)
        for key, token in found.items():
            self._tokens[key] = token
        per_token = table[0].numel() * table[0].element_size()
        while len(self._tokens) * per_token > self.max_bytes:
            self._tokens.popitem(last=False)
        return torch.stack(table)[inverse].view(n, t, -1)
