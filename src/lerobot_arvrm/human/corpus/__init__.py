"""An offline egocentric hand-video corpus in Ego4D's layout, with exact keypoints (MuJoCo).

* :mod:`.hand`: the procedural human hand (MJCF, 20 joints, 21 keypoint sites) and its arm.
* :mod:`.scenes`: tasks, objects, scripted actions, narrations; :func:`draw_video_spec`.
* :mod:`.render`: :class:`VideoRenderer`, frames and ground truth of one video.
* :mod:`.generate`: the ``arvrm-make-human-corpus`` command (layout in its docstring).

Importing this package imports NumPy only; MuJoCo and PyAV are imported when rendering.
"""

from .generate import CorpusConfig, CorpusError, CorpusResult, action_at, corpus_actions, make_corpus
from .render import FrameTruth, VideoRenderer
from .scenes import (
    LIBERO_TASKS,
    METAWORLD_TASKS,
    MT10_TASKS,
    TASKS,
    VideoSpec,
    draw_video_spec,
    is_dropped_narration,
    libero_corpus_task,
)

__all__ = [
    "LIBERO_TASKS",
    "METAWORLD_TASKS",
    "MT10_TASKS",
    "TASKS",
    "CorpusConfig",
    "CorpusError",
    "CorpusResult",
    "FrameTruth",
    "VideoRenderer",
    "VideoSpec",
    "action_at",
    "corpus_actions",
    "draw_video_spec",
    "is_dropped_narration",
    "libero_corpus_task",
    "make_corpus",
]
