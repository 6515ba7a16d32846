"""Retrieval of human windows for AR-VRM's stage 2 (ARVRM-NOTES A8).

* :mod:`.search`: :class:`HumanWindowIndex`, the two-stage search (language shortlist, then the
  paper's full language + visual score) over precomputed frozen features; :func:`measure_recall`.
* :mod:`.text_index`: stage 1's exact and faiss (``lerobot_policy_arvrm[retrieval]``) backends.
"""

from .search import FAISS_MIN_TEXTS, HumanWindowIndex, IndexMismatchError, SearchResult, measure_recall

__all__ = ["FAISS_MIN_TEXTS", "HumanWindowIndex", "IndexMismatchError", "SearchResult", "measure_recall"]
