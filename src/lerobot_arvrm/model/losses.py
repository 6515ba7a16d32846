"""AR-VRM's training losses, one function per equation of the paper (docs/design.md, "Losses").

Every loss is a masked mean: windows are padded at their episode start (LeRobot's ``_is_pad``),
human hands are often missing, and a padded step or a missing hand must neither count nor
dilute the mean. ``reduction="none"`` keeps the batch axis (LeRobot's per-sample losses).
"""

import torch.nn.functional as F
from torch import Tensor


def masked_mean(values: Tensor, weight: Tensor, reduction: str, over: tuple[int, ...] | None = None) -> Tensor:
    """Mean of ``values`` over the entries where ``weight`` is True.

    ``reduction="none"`` keeps the batch axis 0; ``over`` (default: all axes but the batch axis
    for "none", all axes otherwise) names the axes averaged, the others are kept.
    """
    weight = weight.to(values.dtype)
    if over is None:
        over = tuple(range(1, values.ndim)) if reduction == "none" else tuple(range(values.ndim))
    elif reduction != "none":
        over = (0, *over)
    return (values * weight).sum(over) / weight.sum(over).clamp(min=1.0)


def keypoint_loss(pred: Tensor, target: Tensor, hand_mask: Tensor, reduction: str = "mean") -> Tensor:
    """L_pretrain = sum_t MSE(KeypointHead(z_k_t), k_t) (paper eq. 11), over present hands only.

    Args:
        pred, target: (.., 2, 21, 3) next-step keypoints, hand-first.
        hand_mask: (..,  2) bool: the hand is present in the target frame and the step is valid.
    """
    per_hand = F.mse_loss(pred, target, reduction="none").mean((-2, -1))
    return masked_mean(per_hand, hand_mask, reduction)


def frame_loss(pred: Tensor, next_features: Tensor, step_weight: Tensor, reduction: str = "mean") -> Tensor:
    """L_video of GR-1's pretraining, on features: MSE(FrameHead(z_t), LN(o_{t+1})), over the
    steps whose next frame is real.

    GR-1 regresses the next frame's pixels, normalised per patch (MAE's target); here the target is
    the frozen image encoder's global feature of frame t+1, normalised per vector the same way
    (zero mean, unit variance over its D values), so that its scale is the encoder's choice in
    neither direction.

    Args:
        pred: (B, T, D) predicted features; next_features: (B, T, D) the frozen features of the
            frames one step later.
        step_weight: (B, T) bool: the step and its next frame are not padding.
    """
    target = F.layer_norm(next_features, next_features.shape[-1:])
    return masked_mean(F.mse_loss(pred, target, reduction="none").mean(-1), step_weight, reduction)


def state_loss(actions: Tensor, target: Tensor, step_weight: Tensor, reduction: str = "mean") -> Tensor:
    """L_state = MSE(StateHead(z_s_t), s_t) (paper eq. 14), over the valid steps of the window.

    Args:
        actions, target: (B, T, A) normalised actions (the state deltas a_t = s_{t+1} - s_t).
        step_weight: (B, T) bool: the step and its action are not padding.
    """
    return masked_mean(F.mse_loss(actions, target, reduction="none").mean(-1), step_weight, reduction)


def analogical_loss(
    ar_actions: Tensor, target: Tensor, step_weight: Tensor, human_valid: Tensor, reduction: str = "mean"
) -> Tensor:
    """L_AR = sum_j MSE(Linear(f*_j), s_T) (paper eq. 17): the sum over the J retrieved windows of
    each window's mean over the steps valid in both the robot and the human window.

    Args:
        ar_actions: (B, J, T, A) the analogical readout of each retrieved window.
        target: (B, T, A) the robot's normalised actions.
        step_weight: (B, T) bool, the robot steps that count (all valid ones, or the last only).
        human_valid: (B, J, T) bool, the human window's valid steps.
    """
    per_step = F.mse_loss(ar_actions, target[:, None].expand_as(ar_actions), reduction="none").mean(-1)
    per_window = masked_mean(per_step, step_weight[:, None] & human_valid, reduction, over=(2,))  # (B, J) or (J,)
    return per_window.sum(1 if reduction == "none" else 0)


def replay_loss(pred: Tensor, next_keypoints: Tensor, next_present: Tensor, step_valid: Tensor, reduction: str = "mean") -> Tensor:
    """L_kpt on the retrieved human windows (the ablation row "+ retrieval": data replay through
    the keypoint head, no analogical map): ``keypoint_loss`` of each window's next keypoints.

    Args:
        pred, next_keypoints: (B, J, T, 2, 21, 3); next_present: (B, J, T, 2); step_valid: (B, J, T).
    """
    return keypoint_loss(pred, next_keypoints, next_present & step_valid[..., None], reduction)
