"""Human egocentric video for AR-VRM's keypoint pretraining: clips, task strings, hand keypoints.

* :mod:`.clips`: clip readers (Ego4D layout, CSV/JSONL manifests) -> ``HumanClip`` + ``SkipReport``.
* :mod:`.narration`: narrations -> task strings ("#C C picks up a knife" -> "pick up a knife").
* :mod:`.keypoints`: the canonical hand-keypoint convention and InterHand2.6M conversions.
* :mod:`.estimators`: the keypoint-estimator interface and precomputed keypoint files.

Pure Python and NumPy: nothing here imports video decoders or pose estimators.
"""

from .clips import ClipWindowRule, HumanClip, SkipReport, read_ego4d, read_manifest
from .estimators import HandKeypoints, KeypointEstimator, PrecomputedKeypoints
from .narration import CleanedNarration, clean_narration, lemmatize_verb

__all__ = [
    "CleanedNarration",
    "ClipWindowRule",
    "HandKeypoints",
    "HumanClip",
    "KeypointEstimator",
    "PrecomputedKeypoints",
    "SkipReport",
    "clean_narration",
    "lemmatize_verb",
    "read_ego4d",
    "read_manifest",
]
