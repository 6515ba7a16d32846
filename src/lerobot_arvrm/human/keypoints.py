"""The project's one hand-keypoint convention, and conversions into it from InterHand2.6M.

Canonical convention (everything inside the project: estimators, datasets, the policy)
--------------------------------------------------------------------------------------
* **Layout** ``(..., 2, 21, 3)``: hand axis first, in the order ``(left, right)`` (:data:`HANDS`),
  then 21 joints, then 3 coordinates. This is ``k_t in R^{21x2x3}`` (docs/design.md, "Both hands") with the hand
  axis in front, so one hand is a contiguous ``(21, 3)`` block. "Left" and "right" are the
  person's own hands, not the image sides.
* **Stored layout** (datasets, batches): ``(..., 126)``, the same values flattened hand-major
  (``KEYPOINT_NAMES``: ``left_wrist_x``, ``left_wrist_y``, ...). LeRobot's dataset tools
  (``lerobot-edit-dataset``) fail on features of two or more dimensions (a bug in ``datasets``),
  so a dataset stores one flat float feature; :func:`keypoints_from_feature` is the one place that
  turns it back into ``(..., 2, 21, 3)``, :func:`keypoints_to_feature` the writers' inverse.
* **Presence** ``(..., 2)`` bool per hand. An absent hand's keypoints are zero-filled (never NaN, so
  nothing propagates through a masked loss); the mask, not the values, says the hand is missing.
* **Joint order**: MediaPipe / OpenPose (:data:`JOINT_NAMES`): 0 wrist; 1-4 thumb CMC, MCP, IP,
  tip; 5-8 index MCP, PIP, DIP, tip; 9-12 middle; 13-16 ring; 17-20 pinky (MCP, PIP, DIP, tip).
  The paper's figure numbers joints this way (fingertips 4, 8, 12, (16,) 20; palm 0, 1, 5, 9, 17),
  which InterHand's native order does not match (docs/design.md, "Keypoint conventions").
* **Coordinates**: ``x = u / W`` and ``y = v / H`` in ``[0, 1]``, the joint's position in
  the *original* frame (so resizing frames for the dataset changes nothing); ``z`` = depth
  relative to the wrist (the root, joint 0), in units of :data:`DEPTH_SCALE_M` = 0.4 m
  (InterHand's ``bbox_3d_size`` of 400 mm), positive away from the camera.
  :func:`pixels_to_canonical` does this conversion.

InterHand2.6M order (:data:`INTERHAND_JOINT_NAMES`): per hand, each finger from tip to base
(thumb 0-3, index 4-7, middle 8-11, ring 12-15, pinky 16-19), wrist 20; its 42-joint arrays hold
the right hand at 0-20 and the left hand at 21-41.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DEPTH_SCALE_M",
    "FINGERTIPS",
    "HAND_KEYPOINTS_KEY",
    "HAND_PRESENT_KEY",
    "HANDS",
    "INTERHAND_JOINT_NAMES",
    "INTERHAND_TO_MEDIAPIPE",
    "JOINT_NAMES",
    "KEYPOINTS_SHAPE",
    "KEYPOINT_FEATURE_SHAPE",
    "KEYPOINT_NAMES",
    "LEFT",
    "MEDIAPIPE_TO_INTERHAND",
    "MIDDLE_MCP",
    "NUM_HANDS",
    "NUM_JOINTS",
    "PALM",
    "RIGHT",
    "WRIST",
    "canonical_to_interhand42",
    "interhand42_to_canonical",
    "interhand_to_mediapipe",
    "keypoints_from_feature",
    "keypoints_to_feature",
    "mediapipe_to_interhand",
    "pixels_to_canonical",
]

NUM_HANDS = 2
NUM_JOINTS = 21
#: LeRobotDataset keys of a human dataset (``arvrm-convert-human``): float32 ``(126,)``
#: canonical keypoints (the stored layout) and float32 ``(2,)`` presence (1.0 = present), per frame.
HAND_KEYPOINTS_KEY = "observation.hand_keypoints"
HAND_PRESENT_KEY = "observation.hand_present"
HANDS = ("left", "right")
LEFT, RIGHT = 0, 1
DEPTH_SCALE_M = 0.4

#: Canonical (MediaPipe ``HandLandmark``) joint names, index = joint id.
JOINT_NAMES = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_finger_mcp", "index_finger_pip", "index_finger_dip", "index_finger_tip",
    "middle_finger_mcp", "middle_finger_pip", "middle_finger_dip", "middle_finger_tip",
    "ring_finger_mcp", "ring_finger_pip", "ring_finger_dip", "ring_finger_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)  # fmt: skip

KEYPOINTS_SHAPE = (NUM_HANDS, NUM_JOINTS, 3)
KEYPOINT_FEATURE_SHAPE = (NUM_HANDS * NUM_JOINTS * 3,)
#: The ``names`` of the stored feature, one per value, in storage order.
KEYPOINT_NAMES = tuple(f"{hand}_{joint}_{axis}" for hand in HANDS for joint in JOINT_NAMES for axis in "xyz")

#: InterHand2.6M per-hand joint names (``skeleton.txt``; 1 = base ... 4 = tip), index = joint id.
INTERHAND_JOINT_NAMES = (
    "thumb4", "thumb3", "thumb2", "thumb1",
    "index4", "index3", "index2", "index1",
    "middle4", "middle3", "middle2", "middle1",
    "ring4", "ring3", "ring2", "ring1",
    "pinky4", "pinky3", "pinky2", "pinky1",
    "wrist",
)  # fmt: skip

#: ``MEDIAPIPE_TO_INTERHAND[m]`` is the InterHand index of MediaPipe joint ``m``, so
#: ``canonical = interhand[..., MEDIAPIPE_TO_INTERHAND, :]``. Wrist 0 -> 20; otherwise with finger
#: ``f = (m - 1) // 4`` and ``q = (m - 1) % 4`` (0 = base, 3 = tip), IH = ``4 f + 3 - q``.
MEDIAPIPE_TO_INTERHAND = (20, 3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8, 15, 14, 13, 12, 19, 18, 17, 16)
#: The inverse table: ``interhand = canonical[..., INTERHAND_TO_MEDIAPIPE, :]``. The mapping is not
#: its own inverse, hence two tables.
INTERHAND_TO_MEDIAPIPE = (4, 3, 2, 1, 8, 7, 6, 5, 12, 11, 10, 9, 16, 15, 14, 13, 20, 19, 18, 17, 0)

#: Fingertips (thumb, index, middle, ring, pinky). The paper highlights 4, 8, 12, 20.
FINGERTIPS = (4, 8, 12, 16, 20)
#: The paper's palm points: wrist, thumb CMC and the index, middle and pinky MCPs.
PALM = (0, 1, 5, 9, 17)
#: HandFormer's root and scale joints (its Assembly101 indices 5 and 11 become these).
WRIST = 0
MIDDLE_MCP = 9

# InterHand's 42-joint arrays: right hand first.
_IH_HAND_OFFSET = {"right": 0, "left": NUM_JOINTS}


def _check_joint_axis(x: np.ndarray, joints: int, name: str) -> None:
    if x.ndim < 2 or x.shape[-2] != joints:
        raise ValueError(f"{name}: expected shape (..., {joints}, C), got {x.shape}")


def interhand_to_mediapipe(x: np.ndarray) -> np.ndarray:
    """One hand, InterHand order -> canonical (MediaPipe) order, ``(..., 21, C)``."""
    x = np.asarray(x)
    _check_joint_axis(x, NUM_JOINTS, "interhand_to_mediapipe")
    return x[..., MEDIAPIPE_TO_INTERHAND, :]


def mediapipe_to_interhand(x: np.ndarray) -> np.ndarray:
    """One hand, canonical (MediaPipe) order -> InterHand order, ``(..., 21, C)``."""
    x = np.asarray(x)
    _check_joint_axis(x, NUM_JOINTS, "mediapipe_to_interhand")
    return x[..., INTERHAND_TO_MEDIAPIPE, :]


def interhand42_to_canonical(x: np.ndarray) -> np.ndarray:
    """InterHand's ``(..., 42, C)`` (right 0-20, left 21-41) -> canonical ``(..., 2, 21, C)``."""
    x = np.asarray(x)
    _check_joint_axis(x, 2 * NUM_JOINTS, "interhand42_to_canonical")
    hands = [x[..., _IH_HAND_OFFSET[h] : _IH_HAND_OFFSET[h] + NUM_JOINTS, :] for h in HANDS]
    return np.stack([interhand_to_mediapipe(h) for h in hands], axis=-3)


def canonical_to_interhand42(x: np.ndarray) -> np.ndarray:
    """Canonical ``(..., 2, 21, C)`` -> InterHand's ``(..., 42, C)`` (right 0-20, left 21-41)."""
    x = np.asarray(x)
    if x.ndim < 3 or x.shape[-3:-1] != (NUM_HANDS, NUM_JOINTS):
        raise ValueError(f"canonical_to_interhand42: expected shape (..., 2, 21, C), got {x.shape}")
    by_hand = {h: mediapipe_to_interhand(x[..., i, :, :]) for i, h in enumerate(HANDS)}
    return np.concatenate([by_hand["right"], by_hand["left"]], axis=-2)


def pixels_to_canonical(
    uv_px: np.ndarray, depth_m: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Image positions and camera depths -> canonical coordinates.

    Args:
        uv_px: ``(..., 21, 2)`` pixel positions ``(u, v)`` in the original ``width x height`` frame,
            joints in canonical order.
        depth_m: ``(..., 21)`` camera-space depth of each joint in metres.
    Returns:
        ``(..., 21, 3)`` float32: ``(u / W, v / H, (depth - depth[wrist]) / 0.4)``.
    """
    uv_px = np.asarray(uv_px, dtype=np.float64)
    depth_m = np.asarray(depth_m, dtype=np.float64)
    _check_joint_axis(uv_px, NUM_JOINTS, "pixels_to_canonical uv_px")
    if uv_px.shape[-1] != 2 or depth_m.shape != uv_px.shape[:-1]:
        raise ValueError(
            f"pixels_to_canonical: uv_px must be (..., 21, 2) and depth_m (..., 21); "
            f"got {uv_px.shape} and {depth_m.shape}"
        )
    z = (depth_m - depth_m[..., WRIST : WRIST + 1]) / DEPTH_SCALE_M
    out = np.stack([uv_px[..., 0] / width, uv_px[..., 1] / height, z], axis=-1)
    return out.astype(np.float32)


def keypoints_from_feature(x):
    """Stored ``(..., 126)`` -> canonical ``(..., 2, 21, 3)`` (NumPy array or tensor; a view of it
    when its memory allows, as for a dataset's or batch's contiguous rows).

    Everything that reads ``observation.hand_keypoints`` from a dataset or batch calls this.
    """
    if tuple(x.shape[-1:]) != KEYPOINT_FEATURE_SHAPE:
        raise ValueError(
            f"`{HAND_KEYPOINTS_KEY}` must be stored flat, (..., {KEYPOINT_FEATURE_SHAPE[0]}), got shape "
            f"{tuple(x.shape)}. A dataset with (..., 2, 21, 3) keypoints was written by an older "
            "arvrm-convert-human: convert it again with --overwrite."
        )
    return x.reshape(*x.shape[:-1], *KEYPOINTS_SHAPE)


def keypoints_to_feature(x):
    """Canonical ``(..., 2, 21, 3)`` -> the stored ``(..., 126)`` (NumPy array or tensor)."""
    if tuple(x.shape[-3:]) != KEYPOINTS_SHAPE:
        raise ValueError(f"keypoints_to_feature: expected shape (..., 2, 21, 3), got {tuple(x.shape)}")
    return x.reshape(*x.shape[:-3], *KEYPOINT_FEATURE_SHAPE)
