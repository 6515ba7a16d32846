"""Retrieval of human windows for AR-VRM's stage 2 (docs/design.md, "Retrieval").

* :mod:`.store`: :class:`HumanFeatureStore`, every frame of a human dataset encoded once by the
  frozen encoders and kept next to the dataset (memory-mapped).
* :mod:`.search`: :class:`HumanWindowIndex`, the two-stage search (language shortlist, then the
  paper's full language + visual score) over precomputed frozen features; :func:`measure_recall`.
* :mod:`.text_index`: stage 1's exact and faiss (``lerobot_policy_arvrm[retrieval]``) backends.
* :mod:`.source`: :class:`HumanClipSource`, store + index: robot windows in, top-J human windows out.
* :mod:`.windows`: :class:`HumanWindows`, the windows as tensors and as ``observation.human.*`` keys.
* :mod:`.collate`: :class:`RetrievalCollate`, a ``collate_fn`` that attaches them to robot batches.
"""

from .collate import RetrievalCollate
from .search import FAISS_MIN_TEXTS, HumanWindowIndex, IndexMismatchError, SearchResult, measure_recall
from .source import HumanClipSource
from .store import HumanFeatureStore
from .windows import HumanWindows

__all__ = [
    "FAISS_MIN_TEXTS",
    "HumanClipSource",
    "HumanFeatureStore",
    "HumanWindowIndex",
    "HumanWindows",
    "IndexMismatchError",
    "RetrievalCollate",
    "SearchResult",
    "measure_recall",
]
