"""The canonical keypoint convention and the MediaPipe <-> InterHand2.6M joint-order tables."""

import numpy as np
import pytest

from lerobot_arvrm.human.keypoints import (
    FINGERTIPS,
    INTERHAND_JOINT_NAMES,
    INTERHAND_TO_MEDIAPIPE,
    JOINT_NAMES,
    KEYPOINT_NAMES,
    MEDIAPIPE_TO_INTERHAND,
    PALM,
    canonical_to_interhand42,
    interhand42_to_canonical,
    interhand_to_mediapipe,
    keypoints_from_feature,
    keypoints_to_feature,
    mediapipe_to_interhand,
    pixels_to_canonical,
)


def test_tables_match_the_notes_formula_and_invert_each_other():
    # Notes section 4: wrist 0 -> 20; else finger f, position q (0 base .. 3 tip) -> 4 f + 3 - q.
    expected = [20] + [4 * ((m - 1) // 4) + 3 - (m - 1) % 4 for m in range(1, 21)]
    assert list(MEDIAPIPE_TO_INTERHAND) == expected
    assert [MEDIAPIPE_TO_INTERHAND[i] for i in INTERHAND_TO_MEDIAPIPE] == list(range(21))
    assert [INTERHAND_TO_MEDIAPIPE[m] for m in MEDIAPIPE_TO_INTERHAND] == list(range(21))
    assert MEDIAPIPE_TO_INTERHAND != INTERHAND_TO_MEDIAPIPE  # not its own inverse


def test_tables_map_joint_names_onto_each_other():
    finger_of = {
        "thumb": "thumb",
        "index": "index_finger",
        "middle": "middle_finger",
        "ring": "ring_finger",
        "pinky": "pinky",
    }
    joint_of = {"thumb": ["cmc", "mcp", "ip", "tip"], "other": ["mcp", "pip", "dip", "tip"]}
    for m, ih in enumerate(MEDIAPIPE_TO_INTERHAND):
        ih_name = INTERHAND_JOINT_NAMES[ih]
        if ih_name == "wrist":
            assert JOINT_NAMES[m] == "wrist"
            continue
        finger, level = ih_name[:-1], int(ih_name[-1])  # level 1 = base .. 4 = tip
        joints = joint_of["thumb" if finger == "thumb" else "other"]
        assert JOINT_NAMES[m] == f"{finger_of[finger]}_{joints[level - 1]}"
    assert all(JOINT_NAMES[i].endswith("tip") for i in FINGERTIPS)
    assert [JOINT_NAMES[i] for i in PALM] == [
        "wrist",
        "thumb_cmc",
        "index_finger_mcp",
        "middle_finger_mcp",
        "pinky_mcp",
    ]


def test_stored_layout_is_flat_hand_major_and_named():
    import torch

    canonical = np.random.default_rng(0).normal(size=(4, 5, 2, 21, 3)).astype(np.float32)
    stored = keypoints_to_feature(canonical)
    assert stored.shape == (4, 5, 126)
    assert stored[1, 2, KEYPOINT_NAMES.index("right_index_finger_tip_y")] == canonical[1, 2, 1, 8, 1]
    assert np.array_equal(keypoints_from_feature(stored), canonical)
    tensor = torch.from_numpy(stored)
    keypoints_from_feature(tensor)[0, 0, 0, 0, 0] = 7.0  # a view: batch edits reach the batch
    assert tensor[0, 0, 0] == 7.0
    with pytest.raises(ValueError, match="older arvrm-convert-human: convert it again with --overwrite"):
        keypoints_from_feature(canonical)


def test_array_round_trips():
    rng = np.random.default_rng(0)
    one_hand = rng.normal(size=(4, 5, 21, 3))
    assert np.array_equal(interhand_to_mediapipe(mediapipe_to_interhand(one_hand)), one_hand)
    assert np.array_equal(mediapipe_to_interhand(interhand_to_mediapipe(one_hand)), one_hand)
    both = rng.normal(size=(4, 42, 3))
    assert np.array_equal(canonical_to_interhand42(interhand42_to_canonical(both)), both)
    canonical = rng.normal(size=(4, 2, 21, 3))
    assert np.array_equal(interhand42_to_canonical(canonical_to_interhand42(canonical)), canonical)


def test_interhand42_hands_and_joints_land_where_expected():
    # Encode (hand, IH joint) in the values: right hand 0-20, left 21-41.
    ih = np.arange(42, dtype=float)[None, :, None].repeat(3, axis=-1)  # (1, 42, 3)
    canonical = interhand42_to_canonical(ih)
    assert canonical.shape == (1, 2, 21, 3)
    left, right = canonical[0, 0, :, 0], canonical[0, 1, :, 0]
    assert right[0] == 20 and left[0] == 41  # wrists
    assert right[4] == 0 and left[4] == 21  # thumb tips
    assert right[20] == 16 and right[17] == 19  # pinky tip, pinky MCP (pinky1)


def test_wrong_joint_axis_is_an_error():
    with pytest.raises(ValueError, match=r"\(\.\.\., 21, C\)"):
        interhand_to_mediapipe(np.zeros((3, 20, 3)))
    with pytest.raises(ValueError, match="42"):
        interhand42_to_canonical(np.zeros((3, 21, 3)))


def test_pixels_to_canonical():
    uv = np.zeros((21, 2))
    uv[:, 0], uv[:, 1] = 320.0, 120.0
    depth = np.full(21, 0.5)
    depth[8] = 0.6  # index tip 10 cm behind the wrist
    out = pixels_to_canonical(uv, depth, width=640, height=480)
    assert out.dtype == np.float32 and out.shape == (21, 3)
    np.testing.assert_allclose(out[0], [0.5, 0.25, 0.0])
    np.testing.assert_allclose(out[8], [0.5, 0.25, 0.25], rtol=1e-6)
