"""Hand-keypoint estimators: frames of one clip -> both hands' 21 keypoints per frame.

Every estimator returns :class:`HandKeypoints` in the canonical convention of
:mod:`lerobot_arvrm.human.keypoints` (hands ``(left, right)``, MediaPipe joint order, canonical
coordinates, absent hands zero-filled).

:class:`PrecomputedKeypoints` reads keypoints computed elsewhere (HaMeR, an InterHand2.6M model,
ground truth of a generated corpus), one file per clip, ``<directory>/<clip_id>.npz``, with fields

* ``keypoints`` (required), float: ``(T, 2, 21, 3)`` hands (left, right) in MediaPipe order with
  ``joint_order="mediapipe"`` (the default), or ``(T, 42, 3)`` in InterHand's layout (right hand
  0-20, left 21-41, InterHand joint order) with ``joint_order="interhand"``;
* ``present`` (required), bool or 0/1 ``(T, 2)``, hands (left, right) whatever the joint order;
* ``confidence`` (optional), float ``(T, 2)``, hands (left, right); defaults to ``present`` as 0/1.

``T`` must equal the number of frames the clip is sampled to, and coordinates must already be
the canonical ones (``x = u/W``, ``y = v/H``, ``z`` = wrist-relative depth / 0.4 m; see
``keypoints.pixels_to_canonical``). Present hands are checked: finite, x/y in [-0.5, 1.5] (image
fractions, not pixels), |z| <= 2 (not millimetres), confidence in [0, 1]; a file that fails is
refused naming the file and the field. Absent hands may hold anything, NaN included: they are
zeroed on load.
"""

from __future__ import annotations

import abc
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .keypoints import NUM_HANDS, NUM_JOINTS, interhand42_to_canonical

__all__ = ["HandKeypoints", "KeypointEstimator", "PrecomputedKeypoints"]

JOINT_ORDERS = ("mediapipe", "interhand")

# Present-hand x/y outside this range cannot be the canonical [0, 1] image fractions (a hand may reach a
# little past the frame edge); it almost surely means pixel coordinates.
_XY_PLAUSIBLE = (-0.5, 1.5)
# Present-hand z is depth relative to the wrist in units of 0.4 m; no joint of a hand is 0.8 m
# from its wrist, so a larger |z| means other units (millimetres, metres not divided by 0.4).
_Z_PLAUSIBLE = 2.0


@dataclass(frozen=True)
class HandKeypoints:
    """Both hands' keypoints for ``T`` frames, canonical convention.

    Attributes:
        keypoints: float32 ``(T, 2, 21, 3)``; zeros where the hand is absent.
        present: bool ``(T, 2)``, hands ``(left, right)``.
        confidence: float32 ``(T, 2)`` in ``[0, 1]``; 0 where the hand is absent.
    """

    keypoints: np.ndarray
    present: np.ndarray
    confidence: np.ndarray

    def __post_init__(self) -> None:
        t = self.keypoints.shape[0] if self.keypoints.ndim else 0
        expected = {
            "keypoints": ((t, NUM_HANDS, NUM_JOINTS, 3), np.float32),
            "present": ((t, NUM_HANDS), np.bool_),
            "confidence": ((t, NUM_HANDS), np.float32),
        }
        for name, (shape, dtype) in expected.items():
            value = getattr(self, name)
            if value.shape != shape or value.dtype != dtype:
                raise ValueError(
                    f"HandKeypoints.{name}: expected {np.dtype(dtype).name} {shape}, "
                    f"got {value.dtype} {value.shape}"
                )

    @property
    def num_frames(self) -> int:
        return self.keypoints.shape[0]


class KeypointEstimator(abc.ABC):
    """Estimates both hands' keypoints on the frames of one clip."""

    @abc.abstractmethod
    def estimate(
        self, frames: Iterable[np.ndarray], fps: float, *, clip_id: str | None = None
    ) -> HandKeypoints:
        """Keypoints for each frame.

        Args:
            frames: the uint8 ``(H, W, 3)`` RGB frames of one clip, in time order, at their
                original resolution (canonical coordinates are fractions of the original frame): a
                ``(T, H, W, 3)`` array, or an iterator (the converter streams them, so that a
                long clip is never held in memory), consumed once, frame by frame.
            fps: the rate the frames were sampled at (trackers use it for timestamps).
            clip_id: the clip's ``HumanClip.clip_id``; estimators that look results up per clip
                need it, image-based ones ignore it.
        Returns:
            :class:`HandKeypoints` with ``T`` frames.
        """


class PrecomputedKeypoints(KeypointEstimator):
    """Reads ``<directory>/<clip_id>.npz`` (format: module docstring) instead of estimating."""

    def __init__(self, directory: str | Path, joint_order: str = "mediapipe") -> None:
        if joint_order not in JOINT_ORDERS:
            raise ValueError(f"joint_order must be one of {JOINT_ORDERS}, got {joint_order!r}")
        self.directory = Path(directory)
        self.joint_order = joint_order

    def path_for(self, clip_id: str) -> Path:
        return self.directory / f"{clip_id}.npz"

    def estimate(
        self, frames: Iterable[np.ndarray], fps: float, *, clip_id: str | None = None
    ) -> HandKeypoints:
        if clip_id is None:
            raise ValueError("PrecomputedKeypoints.estimate needs clip_id= to find the clip's file")
        # The frames are only counted, but all of them: a video that cannot be decoded fails
        # here, before the file is looked at, as with an estimator that reads the pixels.
        count = sum(1 for _ in frames)
        result = self.load(clip_id)
        if result.num_frames != count:
            raise ValueError(
                f"{self.path_for(clip_id)}: holds {result.num_frames} frames but the clip was "
                f"sampled to {count} frames at {fps} fps; recompute the file at the same "
                f"sampling (same clip window and fps)"
            )
        return result

    def load(self, clip_id: str) -> HandKeypoints:
        """The clip's file as canonical :class:`HandKeypoints` (no frames needed)."""
        path = self.path_for(clip_id)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no precomputed keypoints for clip {clip_id!r}")
        try:
            with np.load(path, allow_pickle=False) as data:
                fields = {name: data[name] for name in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise ValueError(
                f"{path}: not a readable .npz file ({e}); rewrite it with numpy.savez"
            ) from e

        for name in ("keypoints", "present"):
            if name not in fields:
                raise ValueError(
                    f"{path}: missing field {name!r} (has {sorted(fields)}); "
                    f"save it with numpy.savez(path, keypoints=..., present=...)"
                )
        keypoints = self._canonical_keypoints(path, fields["keypoints"])
        t = keypoints.shape[0]
        present = _check_shape(
            path, "present", fields["present"], (t, NUM_HANDS), "hands (left, right)"
        )
        if present.dtype != np.bool_:
            if not np.isin(present, (0, 1)).all():
                raise ValueError(
                    f"{path}: field 'present' must be bool (or 0/1), "
                    f"got values {np.unique(present)}"
                )
            present = present.astype(bool)
        if "confidence" in fields:
            confidence = _check_shape(
                path, "confidence", fields["confidence"], (t, NUM_HANDS), "hands (left, right)"
            )
            confidence = confidence.astype(np.float32)
            shown = confidence[present]
            if not (np.isfinite(shown).all() and ((shown >= 0) & (shown <= 1)).all()):
                raise ValueError(
                    f"{path}: field 'confidence' must be in [0, 1] for the hands marked present, "
                    f"got values in [{np.nanmin(shown):.3g}, {np.nanmax(shown):.3g}]"
                    f"{' and NaN/inf' if not np.isfinite(shown).all() else ''}"
                )
        else:
            confidence = present.astype(np.float32)

        visible = keypoints[present]  # (N, 21, 3): the present hands only
        if not np.isfinite(visible).all():
            raise ValueError(
                f"{path}: field 'keypoints' has NaN/inf in hands marked present; mark them absent"
            )
        if visible.size and (
            visible[..., :2].min() < _XY_PLAUSIBLE[0] or visible[..., :2].max() > _XY_PLAUSIBLE[1]
        ):
            raise ValueError(
                f"{path}: field 'keypoints' x/y range [{visible[..., :2].min():.3g}, "
                f"{visible[..., :2].max():.3g}] is not image fractions; divide pixel positions by "
                f"the frame width/height (keypoints.pixels_to_canonical)"
            )
        if visible.size and np.abs(visible[..., 2]).max() > _Z_PLAUSIBLE:
            raise ValueError(
                f"{path}: field 'keypoints' z range [{visible[..., 2].min():.3g}, "
                f"{visible[..., 2].max():.3g}] is not wrist-relative depth in units of 0.4 m "
                f"(|z| <= {_Z_PLAUSIBLE}); subtract the wrist's depth and divide metres by 0.4 "
                "(keypoints.pixels_to_canonical)"
            )
        keypoints = np.where(present[..., None, None], keypoints, 0.0).astype(np.float32)
        confidence = np.where(present, confidence, 0.0).astype(np.float32)
        return HandKeypoints(keypoints=keypoints, present=present, confidence=confidence)

    def _canonical_keypoints(self, path: Path, keypoints: np.ndarray) -> np.ndarray:
        """The file's ``keypoints`` -> float ``(T, 2, 21, 3)`` canonical."""
        if not np.issubdtype(keypoints.dtype, np.floating):
            raise ValueError(f"{path}: field 'keypoints' must be float, got {keypoints.dtype}")
        if self.joint_order == "mediapipe":
            return _check_shape(
                path, "keypoints", keypoints, (None, NUM_HANDS, NUM_JOINTS, 3),
                "frames, hands (left, right), MediaPipe joints, xyz; for InterHand files pass "
                "joint_order='interhand'",
            )  # fmt: skip
        keypoints = _check_shape(
            path, "keypoints", keypoints, (None, 2 * NUM_JOINTS, 3),
            "frames, InterHand joints (right 0-20, left 21-41), xyz; for (T, 2, 21, 3) files in "
            "MediaPipe order pass joint_order='mediapipe'",
        )  # fmt: skip
        return interhand42_to_canonical(keypoints)


def _check_shape(
    path: Path, name: str, value: np.ndarray, shape: tuple, meaning: str
) -> np.ndarray:
    """``value`` if its shape matches ``shape`` (``None``: any length), else a ValueError."""
    ok = value.ndim == len(shape) and all(
        s is None or s == v for s, v in zip(shape, value.shape, strict=True)
    )
    if not ok:
        wanted = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ")"
        raise ValueError(
            f"{path}: field {name!r} has shape {value.shape}, expected {wanted} ({meaning})"
        )
    return value
