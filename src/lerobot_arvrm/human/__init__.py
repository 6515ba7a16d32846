"""Human egocentric video for AR-VRM's keypoint pretraining: clips, task strings, hand keypoints.

* :mod:`.clips`: clip readers (Ego4D layout, CSV/JSONL manifests) -> ``HumanClip`` + ``SkipReport``.
* :mod:`.narration`: narrations -> task strings ("#C C picks up a knife" -> "pick up a knife").
* :mod:`.keypoints`: the canonical hand-keypoint convention and InterHand2.6M conversions.
* :mod:`.estimators`: the keypoint-estimator interface and precomputed keypoint files;
  :mod:`.mediapipe_estimator`: :class:`MediaPipeHandEstimator` (MediaPipe HandLandmarker).
* :mod:`.video`: a clip's sampling timestamps and their frames (PyAV).
* :mod:`.convert` (``arvrm-convert-human``): clips -> a LeRobotDataset of hand-keypoint episodes;
  :mod:`.view` (``arvrm-view-human``): keypoints drawn over a converted episode.
* :mod:`.corpus` (``arvrm-make-human-corpus``, import it explicitly): an offline Ego4D-layout
  corpus of rendered egocentric hand videos with exact keypoints (MuJoCo).

Importing the package loads nothing but itself: the policy imports :mod:`.keypoints` (plain
constants) on every LeRobot CLI start, so the readers, video decoding and estimators listed above, the
data tooling, are imported on first access to their names.
"""

import importlib

# name -> the submodule that defines it
_EXPORTS = {
    "CleanedNarration": "narration",
    "ClipWindowRule": "clips",
    "HandKeypoints": "estimators",
    "HumanClip": "clips",
    "KeypointEstimator": "estimators",
    "MediaPipeHandEstimator": "mediapipe_estimator",
    "PrecomputedKeypoints": "estimators",
    "SkipReport": "clips",
    "clean_narration": "narration",
    "lemmatize_verb": "narration",
    "read_ego4d": "clips",
    "read_manifest": "clips",
    "sample_timestamps": "video",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value
