"""PrecomputedKeypoints: per-clip keypoint files -> canonical layout, with clear errors."""

import numpy as np
import pytest

from lerobot_arvrm.human.estimators import HandKeypoints, KeypointEstimator, PrecomputedKeypoints
from lerobot_arvrm.human.keypoints import canonical_to_interhand42

T = 4


def canonical_keypoints(seed=0):
    """float32 (T, 2, 21, 3) with x, y in [0, 1]."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(T, 2, 21, 3)).astype(np.float32)


def frames(n=T):
    return np.zeros((n, 8, 8, 3), dtype=np.uint8)


def test_precomputed_mediapipe_order(tmp_path):
    keypoints = canonical_keypoints()
    present = np.ones((T, 2), dtype=bool)
    present[1, 0] = False  # left hand absent in frame 1: its values are junk and get zeroed
    keypoints[1, 0] = np.nan
    np.savez(tmp_path / "clip_a.npz", keypoints=keypoints, present=present)

    estimator = PrecomputedKeypoints(tmp_path)
    assert isinstance(estimator, KeypointEstimator)
    result = estimator.estimate(frames(), fps=3.0, clip_id="clip_a")
    assert isinstance(result, HandKeypoints)
    assert result.keypoints.dtype == np.float32 and result.keypoints.shape == (T, 2, 21, 3)
    np.testing.assert_array_equal(result.present, present)
    np.testing.assert_array_equal(result.keypoints[1, 0], 0.0)
    np.testing.assert_array_equal(result.keypoints[present], keypoints[present])
    np.testing.assert_array_equal(result.confidence, present.astype(np.float32))


def test_precomputed_interhand_order_is_converted(tmp_path):
    canonical = canonical_keypoints(1)
    interhand = canonical_to_interhand42(canonical)  # (T, 42, 3), right hand first
    present = np.array([[1, 1], [1, 0], [0, 1], [0, 0]], dtype=np.uint8)  # 0/1 is accepted too
    confidence = np.full((T, 2), 0.7, dtype=np.float64)
    np.savez(tmp_path / "clip_b.npz", keypoints=interhand, present=present, confidence=confidence)

    result = PrecomputedKeypoints(tmp_path, joint_order="interhand").load("clip_b")
    mask = present.astype(bool)
    np.testing.assert_array_equal(result.keypoints[mask], canonical[mask])
    np.testing.assert_array_equal(result.keypoints[~mask], 0.0)
    np.testing.assert_allclose(result.confidence, np.where(mask, 0.7, 0.0))
    assert result.confidence.dtype == np.float32 and result.present.dtype == bool


def save(tmp_path, **fields):
    np.savez(tmp_path / "c.npz", **fields)
    return PrecomputedKeypoints(tmp_path)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"present": np.ones((T, 2), bool)}, r"c\.npz: missing field 'keypoints'.*numpy\.savez"),
        ({"keypoints": canonical_keypoints()}, r"c\.npz: missing field 'present'"),
        (
            {"keypoints": np.zeros((T, 42, 3), np.float32), "present": np.ones((T, 2), bool)},
            r"c\.npz: field 'keypoints' has shape \(4, 42, 3\), expected \(T, 2, 21, 3\)"
            r".*joint_order='interhand'",
        ),
        (
            {"keypoints": canonical_keypoints(), "present": np.ones((T, 3), bool)},
            r"c\.npz: field 'present' has shape \(4, 3\), expected \(4, 2\)",
        ),
        (
            {
                "keypoints": canonical_keypoints(),
                "present": np.ones((T, 2), bool),
                "confidence": np.ones(T),
            },
            r"field 'confidence' has shape \(4,\), expected \(4, 2\)",
        ),
        (
            {"keypoints": np.zeros((T, 2, 21, 3), np.int64), "present": np.ones((T, 2), bool)},
            "must be float",
        ),
        ({"keypoints": canonical_keypoints(), "present": np.full((T, 2), 2)}, "must be bool"),
        (
            {"keypoints": canonical_keypoints() * 640, "present": np.ones((T, 2), bool)},
            "not image fractions; divide pixel positions",
        ),
        (
            {
                "keypoints": np.full((T, 2, 21, 3), np.nan, np.float32),
                "present": np.ones((T, 2), bool),
            },
            "NaN/inf in hands marked present",
        ),
    ],
)
def test_bad_files_say_file_field_and_fix(tmp_path, fields, message):
    with pytest.raises(ValueError, match=message):
        save(tmp_path, **fields).load("c")


def test_missing_unreadable_and_mismatched_files(tmp_path):
    estimator = PrecomputedKeypoints(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"nope\.npz.*'nope'"):
        estimator.load("nope")
    (tmp_path / "torn.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match=r"torn\.npz: not a readable \.npz"):
        estimator.load("torn")
    np.savez(tmp_path / "c.npz", keypoints=canonical_keypoints(), present=np.ones((T, 2), bool))
    with pytest.raises(
        ValueError, match=r"c\.npz: holds 4 frames but the clip was sampled to 5 frames"
    ):
        estimator.estimate(frames(5), fps=3.0, clip_id="c")
    with pytest.raises(ValueError, match="clip_id="):
        estimator.estimate(frames(), fps=3.0)
    with pytest.raises(ValueError, match="joint_order"):
        PrecomputedKeypoints(tmp_path, joint_order="openpose")


def test_hand_keypoints_checks_shapes():
    with pytest.raises(ValueError, match=r"HandKeypoints\.present"):
        HandKeypoints(
            np.zeros((T, 2, 21, 3), np.float32), np.ones((T, 1), bool), np.ones((T, 2), np.float32)
        )
