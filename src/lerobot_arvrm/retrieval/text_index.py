"""Stage 1 of retrieval: candidate human texts for a query text, exact or through faiss.

Both backends answer ``candidates(queries (B, D_l), k, nprobe) -> (B, k) int64`` text ids (-1
where fewer than k were found), over the *searchable* texts only (those with at least one
retrieval unit). They only propose: :class:`~.search.HumanWindowIndex` re-scores the proposed
texts itself and orders them, so both backends rank the texts they propose identically and break
ties the same way.

* :class:`ExactTexts`: one matmul against all U texts (torch). Exact top-k; among texts of equal
  score the lower id is kept at the k-th place.
* :class:`FaissTexts`: a faiss ``IndexIVFFlat`` over inner products (``faiss-cpu``, the extra
  ``lerobot_policy_arvrm[retrieval]``), approximate.

IVF-Flat rather than HNSW, from ``benchmarks/results/retrieval.md`` (2 CPU cores, 100k texts):
what counts is the recall of the final top-J windows, and HNSW32 kept 0.55-0.61 of the exact
top-2 (efSearch 160-640) against IVF-Flat's 0.72-0.97 (nprobe 16-128), though both found 95-97%
of the shortlisted texts (measured once on the benchmark's corpus). The texts an index misses are
not random: a query's best windows often come from texts that share its object but not its verb
(their frames look alike), which lie away from the query in the index's structure; probing more
IVF lists reaches them, a wider HNSW beam barely does. IVF-Flat also builds faster (k-means on a
40-per-list sample, then one assignment pass), and ``nprobe = nlist`` makes it an exact scan, so
a query that needs more texts can always be widened until it has them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

RETRIEVAL_EXTRA = "pip install 'lerobot_policy_arvrm[retrieval]'"
# The text search of retrieval's first stage: "auto" picks one by corpus size (``search.resolve_backend``).
BACKENDS = ("auto", "exact", "faiss")
FAISS_FILE = "texts.faiss"
# faiss's k-means asks for at least 39 points per list; 40 keeps it quiet and training short.
TRAIN_POINTS_PER_LIST = 40
ADD_CHUNK = 65536


def try_import_faiss():
    """The faiss module, or None when faiss-cpu is not installed."""
    try:
        import faiss
    except ImportError:
        return None
    return faiss


def import_faiss():
    faiss = try_import_faiss()
    if faiss is None:
        raise ImportError(f"The faiss retrieval backend needs faiss-cpu: {RETRIEVAL_EXTRA}")
    return faiss


def default_nlist(num_texts: int) -> int:
    """About sqrt(U) inverted lists, and never fewer than 40 texts per list to train on."""
    return max(1, min(round(math.sqrt(num_texts)), num_texts // TRAIN_POINTS_PER_LIST))


class ExactTexts:
    """Exact top-k over all texts: ``queries @ texts.T``."""

    def __init__(self, text_embeddings: Tensor, searchable: Tensor):
        self.text_embeddings = text_embeddings  # (U, D_l) float32, unit rows
        # Texts without a unit can never be returned: -inf keeps them out of every top-k.
        self.bias = None if bool(searchable.all()) else torch.where(searchable, 0.0, -math.inf)

    def candidates(self, queries: Tensor, k: int, nprobe: int) -> Tensor:
        """queries (B, D_l) -> (B, k) text ids (``nprobe`` is faiss's; there is nothing to probe here)."""
        scores = queries @ self.text_embeddings.T  # (B, U)
        if self.bias is not None:
            scores.add_(self.bias)
        # One more than asked: the (k+1)-th score is the best left out, so a tie across the k-th
        # place shows as the two being equal. topk leaves open which of equal scores it keeps;
        # there a stable sort of the row keeps the lowest ids, as the documented order says.
        values, ids = scores.topk(min(k + 1, scores.shape[1]), dim=1)
        if values.shape[1] > k:
            tied = values[:, k] == values[:, k - 1]
            values, ids = values[:, :k], ids[:, :k]
            if tied.any():
                ids[tied] = scores[tied].sort(dim=1, descending=True, stable=True).indices[:, :k]
        return torch.where(torch.isfinite(values), ids, -1)

    def is_exhaustive(self, nprobe: int) -> bool:
        return True

    def save(self, directory: Path) -> None:
        """Nothing to store: the matrix is the caller's ``text_embeddings``."""


class FaissTexts:
    """Approximate top-k through a faiss IVF-Flat inner-product index over the searchable texts."""

    def __init__(self, index):
        self.index = index

    @classmethod
    def build(
        cls, text_embeddings: Tensor, searchable: Tensor, nlist: int | None, progress: bool
    ) -> FaissTexts:
        from tqdm.auto import tqdm

        faiss = import_faiss()
        ids = torch.nonzero(searchable).squeeze(1).numpy()
        vectors = text_embeddings.numpy()
        dim = vectors.shape[1]
        nlist = default_nlist(len(ids)) if nlist is None else nlist
        if not 1 <= nlist <= len(ids):
            raise ValueError(f"nlist={nlist} must be in [1, {len(ids)}] (the number of texts with a retrieval unit)")
        index = faiss.IndexIVFFlat(faiss.IndexFlatIP(dim), dim, nlist, faiss.METRIC_INNER_PRODUCT)
        # A fixed-seed sample keeps the build reproducible and bounds k-means' cost (it grows
        # with sample size x nlist, which dominates the build at hundreds of thousands of texts).
        rng = np.random.default_rng(0)
        sample = np.sort(rng.choice(ids, size=min(len(ids), TRAIN_POINTS_PER_LIST * nlist), replace=False))
        index.train(np.ascontiguousarray(vectors[sample]))
        for start in tqdm(
            range(0, len(ids), ADD_CHUNK),
            desc="faiss text index",
            unit="chunk",
            disable=not progress or len(ids) <= ADD_CHUNK,
            leave=False,
        ):
            chunk = ids[start : start + ADD_CHUNK]
            index.add_with_ids(np.ascontiguousarray(vectors[chunk]), chunk.astype(np.int64))
        return cls(index)

    @classmethod
    def load(cls, directory: Path) -> FaissTexts:
        return cls(import_faiss().read_index(str(directory / FAISS_FILE)))

    def save(self, directory: Path) -> None:
        import_faiss().write_index(self.index, str(directory / FAISS_FILE))

    @property
    def nlist(self) -> int:
        return self.index.nlist

    def candidates(self, queries: Tensor, k: int, nprobe: int) -> Tensor:
        """queries (B, D_l) -> (B, k) text ids, -1 where the ``nprobe`` lists held fewer than k."""
        faiss = import_faiss()
        params = faiss.SearchParametersIVF(nprobe=min(nprobe, self.nlist))
        _, ids = self.index.search(np.ascontiguousarray(queries.numpy()), k, params=params)
        return torch.from_numpy(ids)

    def is_exhaustive(self, nprobe: int) -> bool:
        return nprobe >= self.nlist
