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

Importing the package loads Python and NumPy only: video decoders, pose estimators and plotting
are imported by the functions that use them.
"""

from .clips import ClipWindowRule, HumanClip, SkipReport, read_ego4d, read_manifest
from .estimators import HandKeypoints, KeypointEstimator, PrecomputedKeypoints
from .mediapipe_estimator import MediaPipeHandEstimator
from .narration import CleanedNarration, clean_narration, lemmatize_verb
from .video import sample_timestamps

__all__ = [
    "CleanedNarration",
    "ClipWindowRule",
    "HandKeypoints",
    "HumanClip",
    "KeypointEstimator",
    "MediaPipeHandEstimator",
    "PrecomputedKeypoints",
    "SkipReport",
    "clean_narration",
    "lemmatize_verb",
    "read_ego4d",
    "read_manifest",
    "sample_timestamps",
]
