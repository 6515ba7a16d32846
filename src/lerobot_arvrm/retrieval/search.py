"""Top-J human windows for robot samples, by AR-VRM's similarity over frozen features.

The paper scores a human window H for a robot sample R as (its eq. 15; docs/design.md, "Retrieval")::

    sim(R, H) = cos(z_l^R, z_l^H) + sum_t cos(z_{o_t}^R, z_{o_t}^H)

over precomputed frozen-encoder features: one text embedding per human episode, one visual
embedding per human frame. A retrieval *unit* is the human window of T frames ending at frame i
(frames i-T+1..i of i's episode, like a LeRobot sample with history); steps before the episode's
first frame are padding. The robot window is aligned with it from the end: robot step T-1-s pairs
with human frame i-s, and the visual sum runs over the steps valid in both windows.

Search is two-stage, since a full scan of every window per robot sample is out of reach at
Ego4D's scale (8M frames):

1. Shortlist by language: rank the U distinct human texts by cosine to the query text and take
   whole texts, in that order, until their units add up to at least ``shortlist``. Many frames
   share one text, so a text is taken with all of its units or not at all; the shortlist can
   therefore exceed ``shortlist`` by up to the units of its last text. The search over texts is an
   exact matmul or a faiss IVF index (``backend``; :mod:`.text_index`). With a
   ``language_margin`` m, only texts within m of the query's best text are taken (fewer than
   ``shortlist`` units, then), and texts past it only as far as k windows need: the narration
   of the opposite action ("close the drawer" for "open a drawer") scores close to the right
   one, and without the margin the visual term alone decides between their windows.
   Stage 1 depends on the query's text alone, and a robot dataset has few instructions, so each
   index keeps its last ``SHORTLIST_CACHE_TEXTS`` shortlists, one per query text and settings
   (:class:`ShortlistCache`): in training, stage 1 runs once per instruction, not per sample.
2. Re-rank the shortlisted units by the full score, vectorised per query: the distinct frames of
   all its candidate windows are gathered once and scored against the T query steps with one
   matmul, then each window sums its valid pairs.

Scores are cosines: texts, frames and query steps are L2-normalised here (a no-op for normalised
inputs, so raw encoder features such as the feature store's ``cls.npy`` can be passed as they are).

Ties break deterministically: texts of equal language score by ascending text id, units of equal
score by ascending frame index. (With faiss, which of several equal texts it proposes at the edge
of its k is faiss's choice; equal embeddings share an IVF list, which keeps the lower id.)

``vis_sum_normalize`` divides the visual sum by the number of paired steps (the policy's default): without
it the visual part spans [-T, T] against [-1, 1] for language, which is the paper's formula.

``phase_weight`` w > 0 adds a term that is not the paper's: w * (1 - |p_R - p_H|), with p_R the
robot sample's progress through its episode (``query_progress``, 0 at its first frame, 1 at the
end of its task) and p_H the window's through its clip (its last frame's step / the clip's last
step). Language and vision say which motion a window shows; they say little of where in it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import warnings
from collections import OrderedDict
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..resumable import atomic_write_json, dir_identity, fingerprint_diff, publish_dir
from .text_index import BACKENDS, RETRIEVAL_EXTRA, ExactTexts, FaissTexts, try_import_faiss

logger = logging.getLogger(__name__)

# From benchmarks/results/retrieval.md (2 shared CPU cores; timings vary ~2x between runs there):
# exact search (bf16 scan) cost 2.5-4.8 ms per robot sample at 100k-250k texts and 9-13 ms at
# 500k, where faiss at nprobe 64 cost 9-14 ms and kept only 0.85 of the top-2 windows. At the
# paper's 800k texts / 8M frames (benchmarks/results/retrieval_8m/) the ShortlistCache makes
# stage 1 a cost per instruction: in robot batches a sample costs 0.4-1.4 ms at the policy's
# language margin (2.9-5.2 with the paper's shortlist) whatever the backend, and exact search
# keeps recall 1; a cold query costs 13-72 ms exact, and faiss needs nprobe 128 for 0.99. So
# exact search up to 1M texts, and faiss past it, where a scan per new instruction grows with U.
FAISS_MIN_TEXTS = 1_000_000
FORMAT_VERSION = 1
META_FILE = "index.json"
DERIVED_ARRAYS = ("units_by_text", "text_unit_offsets", "step_in_episode")
QUERY_SETTINGS = ("window", "shortlist", "vis_sum_normalize", "nprobe", "language_margin", "phase_weight")
# Rows of frame_visual hashed into the fingerprint: hashing all of an Ego4D-sized store (tens of
# GB, memory-mapped) at every load would cost minutes, and nothing saved depends on its values.
VISUAL_SAMPLE_ROWS = 1024
# Queries re-ranked together in stage 2. Their gathered frames (about 1.5k float32 rows of D_v per
# query at the default shortlist: ~24 MB for 8) stay under glibc's 32 MB mmap threshold, so the
# buffers are reused from the heap; at 16 queries each batch paid fresh page faults and converting
# the float16 rows took 4x longer.
RERANK_QUERIES = 8
# Stage-1 shortlists an index keeps (``ShortlistCache``), one per query text and settings (k
# included). A robot dataset has few instructions (Meta-World's MT10: 10, a LIBERO suite: 10), and
# the shortlist depends on the instruction alone. An entry holds its m shortlisted texts' ids and
# scores (12 bytes each) under a 16-byte key, with about 1.3 KB of Python and tensor overhead:
# measured 2.5 KB at Ego4D's ~100 texts per 1000-window shortlist, so the full cache is about
# 40 MB, and a dataset with an instruction per episode still fits.
SHORTLIST_CACHE_TEXTS = 16384


class SearchResult(NamedTuple):
    """Top-k human windows per query (B queries), best first.

    Attributes:
        frame_indices: (B, k) int64 global index of each window's last human frame.
        scores: (B, k) float32 ``language + visual``.
        language: (B, k) float32 cosine of the query text and the window's text.
        visual: (B, k) float32 sum (or mean, with ``vis_sum_normalize``) of the per-step cosines.
        paired_steps: (B, k) int64 number of steps valid in both windows.
        phase: (B, k) float32 ``phase_weight`` * (1 - |p_R - p_H|), part of ``scores`` (0 without a phase weight).
    """

    frame_indices: Tensor
    scores: Tensor
    language: Tensor
    visual: Tensor
    paired_steps: Tensor
    phase: Tensor


class ShortlistCache:
    """Stage 1's answer per query text and settings, least recently used first out, at most ``capacity`` entries.

    Stage 1 (the language shortlist) depends only on the query's text embedding and the index's
    settings, never on the robot window; training asks for the same few instructions millions of
    times. The key is a 128-bit hash of the embedding's bytes (float32, L2-normalised as ``search``
    normalises it) with every setting the shortlist depends on, so a changed ``nprobe`` or
    ``language_margin`` misses.
    """

    def __init__(self, capacity: int = SHORTLIST_CACHE_TEXTS):
        if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 0:
            raise ValueError(f"shortlist_cache must be an int >= 0 (0: no cache), got {capacity!r}")
        self.capacity = capacity
        self._entries: OrderedDict[tuple, tuple[Tensor, Tensor]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: tuple) -> tuple[Tensor, Tensor] | None:
        entry = self._entries.get(key)
        if entry is not None:
            self._entries.move_to_end(key)
        return entry

    def put(self, key: tuple, entry: tuple[Tensor, Tensor]) -> None:
        if not self.capacity:
            return
        # Clones: the entry's tensors are views of the whole batch's candidates, which they would
        # keep alive.
        self._entries[key] = tuple(t.clone() for t in entry)
        self._entries.move_to_end(key)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)


class IndexMismatchError(ValueError):
    """A saved index was built from other inputs or settings than the ones given."""


class HumanWindowIndex:
    """Search index over the human windows of a corpus of precomputed frozen features.

    Args:
        text_embeddings: (U, D_l) float, one embedding per distinct human text.
        frame_text: (N,) int, row of ``text_embeddings`` of each frame's episode text.
        frame_visual: (N, D_v) float (float16 is fine; a memory-mapped array is read only where
            windows are gathered), one visual embedding per human frame.
        frame_episode: (N,) int, episode of each frame; an episode's frames are contiguous and in
            time order (as in a LeRobotDataset).
        window: T, the number of steps of a window.
        shortlist: units to re-rank per query (stage 1 takes whole texts until it has that many).
        phase_weight: weight of the phase term (module docstring); 0 (the paper's score) or more.
        language_margin: stage 1 takes only texts whose language cosine is within this of the
            query's best text (and, if they hold fewer than k units, the next texts until k);
            None: texts in language order until ``shortlist``, whatever their score.
        backend: ``"exact"``, ``"faiss"`` or ``"auto"`` (faiss from ``FAISS_MIN_TEXTS`` texts on,
            when faiss is installed; a logged warning when it is needed but missing).
        vis_sum_normalize: divide the visual sum by the number of paired steps.
        valid_units: (N,) bool, the frames whose window may be returned (e.g. frames with a hand);
            frames outside it still serve as the earlier steps of other windows. Default: all.
        nlist: faiss inverted lists (default about sqrt(U), see ``text_index.default_nlist``).
        nprobe: faiss lists probed per query (widened automatically for queries whose probed
            lists hold fewer than ``shortlist`` units). On the benchmark's corpus at 800k texts
            (nlist 711) 128 kept 0.992 of the exact top-2 windows at the policy's language margin
            (0.02) and 0.93 with the paper's shortlist (64: 0.945 and 0.898; 256: 0.992 and 0.977), at
            100k-500k texts 0.92-0.97; the shortlist cache pays for it once per instruction.
            Measure it on the real corpus with :func:`measure_recall` against an exact index.
        progress: show progress bars while the faiss index is built (its k-means, then its
            assignment pass).
        build_dir: where a faiss build keeps its k-means iterations, so that a killed build
            resumes them (``text_index.train_centroids``); ``load_or_build`` gives one beside the
            index's directory and deletes it once the index is saved. None: nothing kept.
        shortlist_cache: stage-1 shortlists kept, one per query text and settings
            (``ShortlistCache``; 0: none). The results are bit for bit the same with or without it.
    """

    def __init__(
        self,
        text_embeddings,
        frame_text,
        frame_visual,
        frame_episode,
        *,
        window: int,
        shortlist: int = 1000,
        backend: str = "auto",
        vis_sum_normalize: bool = False,
        valid_units=None,
        nlist: int | None = None,
        nprobe: int = 128,
        language_margin: float | None = None,
        phase_weight: float = 0.0,
        progress: bool = True,
        shortlist_cache: int = SHORTLIST_CACHE_TEXTS,
        build_dir: str | Path | None = None,
    ):
        self.shortlist_cache = ShortlistCache(shortlist_cache)
        self._set_inputs(text_embeddings, frame_text, frame_visual, frame_episode, valid_units)
        self._set_query_settings(window=window, shortlist=shortlist, vis_sum_normalize=vis_sum_normalize, nprobe=nprobe,
                                 language_margin=language_margin, phase_weight=phase_weight)  # fmt: skip
        self._derive_units()
        self.backend = resolve_backend(backend, self.num_texts)
        searchable = self.text_unit_offsets.diff() > 0
        if self.backend == "faiss":
            self._texts = FaissTexts.build(self.text_embeddings, searchable, nlist, progress, build_dir)
        else:
            self._texts = ExactTexts(self.text_embeddings, searchable)
        logger.info(
            "Human window index: %d texts, %d frames, %d units, backend %s%s",
            self.num_texts, len(self.frame_text), self.num_units, self.backend,
            f" (IVF-Flat, nlist {self._texts.nlist}, nprobe {nprobe})" if self.backend == "faiss" else "",
        )  # fmt: skip

    # ------------------------------------------------------------------ inputs
    def _set_inputs(self, text_embeddings, frame_text, frame_visual, frame_episode, valid_units) -> None:
        texts = _tensor(text_embeddings, "text_embeddings")
        self.frame_visual = _tensor(frame_visual, "frame_visual")
        self.frame_text = _tensor(frame_text, "frame_text")
        self.frame_episode = _tensor(frame_episode, "frame_episode")
        n = len(self.frame_visual)
        if texts.ndim != 2 or len(texts) == 0 or not texts.is_floating_point():
            raise ValueError(f"text_embeddings must be a non-empty float (U, D_l) array, got {_describe(texts)}")
        if self.frame_visual.ndim != 2 or n == 0 or not self.frame_visual.is_floating_point():
            raise ValueError(
                f"frame_visual must be a non-empty float (N, D_v) array, got {_describe(self.frame_visual)}"
            )
        for name in ("frame_text", "frame_episode"):
            value = getattr(self, name)
            if value.shape != (n,) or value.is_floating_point() or value.dtype == torch.bool:
                raise ValueError(
                    f"{name} must be an integer (N,) = ({n},) array like frame_visual's rows, got {_describe(value)}"
                )
        self.frame_text, self.frame_episode = self.frame_text.long(), self.frame_episode.long()
        if valid_units is None:
            self.valid_units = torch.ones(n, dtype=torch.bool)
        else:
            self.valid_units = _tensor(valid_units, "valid_units")
            if self.valid_units.shape != (n,) or self.valid_units.dtype != torch.bool:
                raise ValueError(f"valid_units must be a bool (N,) = ({n},) mask, got {_describe(self.valid_units)}")
        bad = (self.frame_text < 0) | (self.frame_text >= len(texts))
        if bad.any():
            first = int(bad.nonzero()[0])
            raise ValueError(
                f"frame_text[{first}] = {int(self.frame_text[first])} is not a row of text_embeddings "
                f"(U = {len(texts)}); frame_text must index the rows of text_embeddings"
            )
        self.text_embeddings = _unit_rows(texts.float())

    def _set_query_settings(
        self, *, window: int, shortlist: int, vis_sum_normalize: bool, nprobe: int, language_margin: float | None = None,
        phase_weight: float = 0.0,
    ) -> None:
        # (language_margin and phase_weight default to the paper's for indexes saved before they existed.)
        for name, value in (("window", window), ("shortlist", shortlist), ("nprobe", nprobe)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if language_margin is not None and not (isinstance(language_margin, int | float) and 0 <= language_margin <= 2):
            raise ValueError(f"language_margin must be None or a cosine difference in [0, 2], got {language_margin!r}")
        self.window, self.shortlist, self.nprobe = window, shortlist, nprobe
        self.language_margin = None if language_margin is None else float(language_margin)
        if not (isinstance(phase_weight, int | float) and phase_weight >= 0):
            raise ValueError(f"phase_weight must be a number >= 0, got {phase_weight!r}")
        self.phase_weight = float(phase_weight)
        self.vis_sum_normalize = bool(vis_sum_normalize)

    def _derive_units(self) -> None:
        """Units grouped by text (CSR: ``units_by_text[text_unit_offsets[u]:text_unit_offsets[u+1]]``
        are the valid frames of text u, ascending) and each frame's step inside its episode."""
        episode = self.frame_episode
        run_starts = torch.cat([torch.zeros(1, dtype=torch.bool), episode[1:] != episode[:-1]]).nonzero().squeeze(1)
        run_starts = torch.cat([torch.zeros(1, dtype=torch.long), run_starts])
        if len(torch.unique(episode)) != len(run_starts):
            ids, counts = torch.unique(episode[run_starts], return_counts=True)
            split = int(ids[counts > 1][0])
            raise ValueError(
                f"frame_episode: the frames of episode {split} are not contiguous (it appears in "
                f"{int(counts[counts > 1][0])} separate runs); order the frames by episode, then time, as a "
                "LeRobotDataset stores them"
            )
        run_lengths = torch.diff(torch.cat([run_starts, torch.tensor([len(episode)])]))
        self.step_in_episode = torch.arange(len(episode)) - run_starts.repeat_interleave(run_lengths)
        valid_frames = self.valid_units.nonzero().squeeze(1)
        if len(valid_frames) == 0:
            raise ValueError("valid_units selects no frame: there is nothing to retrieve")
        order = torch.sort(self.frame_text[valid_frames], stable=True).indices
        self.units_by_text = valid_frames[order]
        counts = torch.bincount(self.frame_text[valid_frames], minlength=self.num_texts)
        self.text_unit_offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])

    @cached_property
    def frame_progress(self) -> Tensor:
        """(N,) float32 each frame's progress through its clip: its step / the clip's last step (0 for a one-frame clip)."""
        _, lengths = torch.unique_consecutive(self.frame_episode, return_counts=True)
        last_step = (lengths.repeat_interleave(lengths) - 1).clamp(min=1)
        return self.step_in_episode.float() / last_step

    @property
    def num_texts(self) -> int:
        return len(self.text_embeddings)

    @property
    def num_units(self) -> int:
        return len(self.units_by_text)

    # ------------------------------------------------------------------ search
    @torch.no_grad()
    def search(self, query_text, query_visual, query_valid, k: int, query_progress=None) -> SearchResult:
        """Top-k human windows of each robot sample.

        Args:
            query_text: (B, D_l) the robot instruction's embedding.
            query_visual: (B, T, D_v) the robot window's per-step visual embeddings.
            query_valid: (B, T) bool, False at padded steps.
            k: windows per query, at most ``num_units``.
            query_progress: (B,) each robot sample's progress through its episode in [0, 1];
                needed with a ``phase_weight``, ignored without one.

        Returns:
            A :class:`SearchResult` of CPU tensors, whatever device the queries are on.
        """
        text = F.normalize(_tensor(query_text, "query_text").cpu().float(), dim=-1)
        visual = F.normalize(_tensor(query_visual, "query_visual").cpu().float(), dim=-1)
        valid = _tensor(query_valid, "query_valid").cpu()
        b, t = len(text), self.window
        expected = {
            "query_text": (text, (b, self.text_embeddings.shape[1])),
            "query_visual": (visual, (b, t, self.frame_visual.shape[1])),
            "query_valid": (valid, (b, t)),
        }
        for name, (value, shape) in expected.items():
            if tuple(value.shape) != shape:
                raise ValueError(f"{name} must have shape {shape} (B={b}, window={t}), got {tuple(value.shape)}")
        if valid.dtype != torch.bool:
            raise ValueError(f"query_valid must be bool (False at padded steps), got {valid.dtype}")
        if not 1 <= k <= self.num_units:
            raise ValueError(f"k must be in [1, {self.num_units}] (the number of retrievable units), got {k}")
        if self.phase_weight:
            if query_progress is None:
                raise ValueError(
                    f"phase_weight={self.phase_weight} scores each window against the robot sample's progress: pass "
                    "query_progress (B,), the samples' progress through their episodes in [0, 1]"
                )
            progress = _tensor(query_progress, "query_progress").cpu().float()
            if progress.shape != (b,) or not bool(((progress >= 0) & (progress <= 1)).all()):
                raise ValueError(f"query_progress must be (B,) = ({b},) values in [0, 1], got {_describe(progress)}")
        else:
            progress = torch.zeros(b)
        if b == 0:
            empty = torch.empty(0, k)
            return SearchResult(empty.long(), empty, empty, empty, empty.long(), empty)
        chosen = self._shortlist(text, max(self.shortlist, k), k)
        parts = [
            self._rerank(chosen[start : start + RERANK_QUERIES], visual[start : start + RERANK_QUERIES],
                         valid[start : start + RERANK_QUERIES], progress[start : start + RERANK_QUERIES], k)
            for start in range(0, b, RERANK_QUERIES)
        ]  # fmt: skip
        return SearchResult(*(torch.cat(column) for column in zip(*parts, strict=True)))

    def _shortlist(self, text: Tensor, need: int, k: int) -> list[tuple[Tensor, Tensor]]:
        """Stage 1 (``_search_texts``) for the query texts (B, D_l) the cache does not hold, once per
        distinct text: a batch of one task's samples searches its texts once."""
        settings = (need, k, self.nprobe, self.language_margin)
        keys = [(hashlib.blake2b(row.numpy().tobytes(), digest_size=16).digest(), *settings) for row in text]
        found = {key: self.shortlist_cache.get(key) for key in dict.fromkeys(keys)}
        missing = [key for key, entry in found.items() if entry is None]
        if missing:
            first_row = {key: row for row, key in reversed(list(enumerate(keys)))}
            rows = torch.tensor([first_row[key] for key in missing])
            for key, entry in zip(missing, self._search_texts(text[rows], need, k), strict=True):
                found[key] = entry
                self.shortlist_cache.put(key, entry)
        return [found[key] for key in keys]

    def _search_texts(self, text: Tensor, need: int, k: int) -> list[tuple[Tensor, Tensor]]:
        """Stage 1: per query, the texts (m,) in rank order whose units first add up to ``need``,
        with their language scores (m,); with ``language_margin``, only those within the margin
        of the best text, and the next ones if these hold fewer than ``k`` units.

        The number of texts that holds ``need`` units varies per query, so the search asks for an
        estimate and doubles it (and faiss's probes) for the queries still short of units, or
        whose candidates all lie within the margin; at every text and every faiss list it is
        exhaustive.
        """
        units_per_text = self.text_unit_offsets.diff()
        searchable = int((units_per_text > 0).sum())
        k_texts = min(searchable, 2 * math.ceil(need * searchable / self.num_units))
        nprobe = self.nprobe
        chosen: list[tuple[Tensor, Tensor] | None] = [None] * len(text)
        pending = torch.arange(len(text))
        while len(pending):
            ids, ceiling = self._texts.candidates(text[pending], k_texts, nprobe)
            ids, language = self._rank_texts(text[pending], ids)
            units = torch.where(ids >= 0, units_per_text[ids.clamp(min=0)], 0).cumsum(1)
            proposed = (ids >= 0).sum(1)
            capped = _texts_holding(units, need)  # the texts that hold the shortlist's cap
            taken = torch.minimum(proposed, capped)
            done = units[:, -1] >= need
            if self.language_margin is not None:
                # language is sorted, so the texts within the margin are a prefix of the candidates.
                cutoff = language[:, :1] - self.language_margin
                within = (language >= cutoff).sum(1)
                # The shortlist's cap ends the search only where it is reached inside the margin.
                done &= capped <= within
                taken = torch.minimum(proposed, torch.maximum(torch.minimum(taken, within), _texts_holding(units, k)))
                # Otherwise a candidate past the margin must prove that no text left out is within
                # it (exact: the candidates are the top ones; a bf16 or int8 scan: only if its ceiling is past it).
                closed = within < proposed
                if ceiling is not None:
                    closed &= ceiling < cutoff.squeeze(1)
                done |= closed & (units[:, -1] >= k)
            exhaustive = k_texts == searchable and self._texts.is_exhaustive(nprobe)
            done |= exhaustive
            if ceiling is not None and not exhaustive:
                # Certified: no text left out can score as high as the last one taken.
                done &= language.gather(1, (taken - 1).clamp(min=0)[:, None]).squeeze(1) > ceiling
            for row in done.nonzero().squeeze(1).tolist():
                chosen[int(pending[row])] = (ids[row, : taken[row]], language[row, : taken[row]])
            pending = pending[~done]
            k_texts, nprobe = min(searchable, 2 * k_texts), 2 * nprobe
        return chosen

    def _rank_texts(self, text: Tensor, ids: Tensor) -> tuple[Tensor, Tensor]:
        """Candidate ids (B, k) -> (ids, language scores) sorted by score, then id; -1 ids last.

        Scores are recomputed here for both backends, so that rank, ties and the reported
        language score never depend on which backend proposed the texts. Each is a float64 sum
        of exact products, rounded to float32: a batched matmul (einsum) rounds a row differently
        with the batch's size and number of candidates, and the ShortlistCache keeps a text's
        shortlist from whichever batch saw it first."""
        candidates = self.text_embeddings[ids.clamp(min=0)].double()
        language = (candidates * text.double()[:, None]).sum(-1).float()
        language = language.masked_fill(ids < 0, -math.inf)
        ids, by_id = ids.sort(dim=1)
        language, by_score = language.gather(1, by_id).sort(dim=1, descending=True, stable=True)
        return ids.gather(1, by_score), language

    @cached_property
    def _frames_by_text(self) -> tuple[Tensor, Tensor, Tensor]:
        """Every frame grouped by text (CSR like the units: ``frames[offsets[u]:offsets[u+1]]`` are
        text u's frames, ascending) and each frame's position in it. An episode has one text and
        contiguous frames, so a window's frames are contiguous there too: the frame s steps before
        frame i sits at ``position[i] - s``. Derived on first search (not saved with the index)."""
        frames = torch.sort(self.frame_text, stable=True).indices
        offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.bincount(self.frame_text, minlength=self.num_texts).cumsum(0)])
        position = torch.empty_like(frames).scatter_(0, frames, torch.arange(len(frames)))
        return frames, offsets, position

    def _rerank(
        self, chosen: list[tuple[Tensor, Tensor]], visual: Tensor, valid: Tensor, progress: Tensor, k: int
    ) -> tuple[Tensor, ...]:
        """Stage 2 for a group of Q queries at once: the full score of every unit of each query's
        shortlisted texts, top k per query.

        Windows of one episode overlap, so a query's distinct frames are far fewer than its units
        x T: the frames of its texts are gathered once (texts share no frame, so there is nothing
        to deduplicate) and scored against its T steps with one matmul per query; each unit then
        sums its window's entries of that table.

        Args:
            chosen: per query, its shortlisted texts (m,) and their language scores (m,).
            visual: (Q, T, D_v) unit-norm query steps; valid: (Q, T) their mask.
            progress: (Q,) the queries' progress (used with a ``phase_weight``).
        Returns:
            (Q, k) frame indices, scores, language, visual, paired steps and phase terms.
        """
        q = len(chosen)
        texts = torch.cat([texts for texts, _ in chosen])
        texts_per_query = torch.tensor([len(texts) for texts, _ in chosen])
        text_query = torch.arange(q).repeat_interleave(texts_per_query)
        starts = self.text_unit_offsets[texts]
        counts = self.text_unit_offsets[texts + 1] - starts
        units = self.units_by_text.index_select(0, _ragged_arange(starts, counts))  # (C,) last frames
        unit_language = torch.cat([language for _, language in chosen]).repeat_interleave(counts)
        unit_query = text_query.repeat_interleave(counts)
        # The frames of every shortlisted text, as rows of one table (F, D_v), grouped by query.
        frames, frame_offsets, position = self._frames_by_text
        frame_starts = frame_offsets[texts]
        frame_counts = frame_offsets[texts + 1] - frame_starts
        row_starts = frame_counts.cumsum(0) - frame_counts  # first row of each text in the table
        # (index_select: measured ~6x faster than fancy indexing on float16 rows.)
        rows = self.frame_visual.index_select(0, frames[_ragged_arange(frame_starts, frame_counts)]).float()
        per_query = torch.zeros(q, dtype=torch.long).index_add_(0, text_query, frame_counts).tolist()
        steps = visual.flip(1)  # (Q, T, D_v): step s pairs with human frame i - s
        step_cos = torch.cat([part @ steps[i].T for i, part in enumerate(rows.split(per_query))])  # (F, T)
        step_cos /= rows.norm(dim=1, keepdim=True).clamp(min=1e-12)
        back = torch.arange(self.window)
        paired = (back <= self.step_in_episode[units][:, None]) & valid.flip(1)[unit_query]  # (C, T)
        unit_row = position[units] - frame_starts.repeat_interleave(counts) + row_starts.repeat_interleave(counts)
        window_rows = (unit_row[:, None] - back).clamp(min=0)  # (C, T); clamped entries are unpaired
        unit_visual = (step_cos[window_rows, back] * paired).sum(1)
        paired_steps = paired.sum(1)
        if self.vis_sum_normalize:
            unit_visual = unit_visual / paired_steps.clamp(min=1)
        if self.phase_weight:
            unit_phase = self.phase_weight * (1 - (progress[unit_query] - self.frame_progress[units]).abs())
        else:
            unit_phase = torch.zeros_like(unit_visual)
        scores = unit_language + unit_visual + unit_phase
        # Order by query, then score (descending), then frame: three stable sorts, last key first.
        order = units.sort(stable=True).indices
        order = order[scores[order].sort(descending=True, stable=True).indices]
        order = order[unit_query[order].sort(stable=True).indices]
        # Every query has at least k units (the shortlist holds max(shortlist, k), or all units).
        first = torch.cat([torch.zeros(1, dtype=torch.long), torch.bincount(unit_query, minlength=q).cumsum(0)[:-1]])
        pick = order[first[:, None] + torch.arange(k)]  # (Q, k)
        return units[pick], scores[pick], unit_language[pick], unit_visual[pick], paired_steps[pick], unit_phase[pick]

    # ------------------------------------------------------------------ save / load
    @cached_property
    def fingerprint(self) -> dict[str, str]:
        """What a saved index depends on: dtype, shape and hash of each input."""
        n = len(self.frame_visual)
        rows = torch.linspace(0, n - 1, min(n, VISUAL_SAMPLE_ROWS)).long()
        return {
            "format_version": str(FORMAT_VERSION),
            "text_embeddings": _digest(self.text_embeddings),
            "frame_text": _digest(self.frame_text),
            "frame_episode": _digest(self.frame_episode),
            "valid_units": _digest(self.valid_units),
            "frame_visual": _digest(self.frame_visual[rows], self.frame_visual.shape) + f" ({len(rows)} rows hashed)",
        }

    @property
    def build_settings(self) -> dict:
        return {"backend": self.backend, "nlist": self._texts.nlist if self.backend == "faiss" else None}

    @property
    def query_settings(self) -> dict:
        return {name: getattr(self, name) for name in QUERY_SETTINGS}

    def save(self, directory: str | Path) -> None:
        """Write the index to ``directory``: ``index.json`` (fingerprint and settings), the unit
        arrays as ``.npy`` and, for faiss, ``texts.faiss``. The directory is replaced in one
        rename, so it is never seen half-written (a killed save leaves the old one)."""
        directory = Path(directory)
        if directory.exists() and not (directory / META_FILE).is_file():
            raise FileExistsError(
                f"{directory} exists and holds no saved HumanWindowIndex ({META_FILE}); saving replaces the "
                "directory, so give the index a directory of its own (e.g. <human root>/arvrm_retrieval)"
            )
        for stale in directory.parent.glob(f".{directory.name}.tmp*"):
            shutil.rmtree(stale)  # left by a save that was killed
        build = directory.with_name(f".{directory.name}.tmp{os.getpid()}")
        build.mkdir(parents=True)
        for name in DERIVED_ARRAYS:
            np.save(build / f"{name}.npy", getattr(self, name).numpy())
        self._texts.save(build)
        meta = {"fingerprint": self.fingerprint, "build": self.build_settings, "settings": self.query_settings}
        atomic_write_json(build / META_FILE, meta)  # written last: its presence marks a complete index
        publish_dir(build, directory, replaces=dir_identity(directory))  # checked above

    @classmethod
    def load(
        cls,
        directory: str | Path,
        text_embeddings,
        frame_text,
        frame_visual,
        frame_episode,
        *,
        valid_units=None,
        shortlist_cache: int = SHORTLIST_CACHE_TEXTS,
        **settings,
    ) -> HumanWindowIndex:
        """The index saved in ``directory`` for these inputs (the same arguments as the
        constructor's); ``settings`` override the saved query settings (``QUERY_SETTINGS``).

        Raises:
            IndexMismatchError: the directory was built from other inputs.
        """
        directory = Path(directory)
        meta_path = directory / META_FILE
        if not meta_path.is_file():
            raise FileNotFoundError(
                f"{meta_path} not found: {directory} holds no saved HumanWindowIndex; "
                f"build one with HumanWindowIndex(...).save({str(directory)!r})"
            )
        unknown = sorted(set(settings) - set(QUERY_SETTINGS))
        if unknown:
            raise TypeError(
                f"load() takes only the query settings {QUERY_SETTINGS} (the rest is fixed by {meta_path}), "
                f"got {unknown}"
            )
        meta = json.loads(meta_path.read_text())
        index = cls.__new__(cls)
        index.shortlist_cache = ShortlistCache(shortlist_cache)
        index._set_inputs(text_embeddings, frame_text, frame_visual, frame_episode, valid_units)
        if index.fingerprint != meta["fingerprint"]:
            raise IndexMismatchError(
                f"{directory} was built from other inputs "
                f"({fingerprint_diff(meta['fingerprint'], index.fingerprint)}). "
                "Pass the inputs it was built from, or delete the directory to build an index for these."
            )
        index._set_query_settings(**{**meta["settings"], **settings})
        for name in DERIVED_ARRAYS:
            # Memory-mapped, like the feature store: read on demand (64 MB each at Ego4D's 8M
            # frames), and every process that loads this index (DataLoader workers, runs side by
            # side) shares one copy in the page cache.
            # Copy-on-write ("c"): a write into a read-only map would kill the process.
            setattr(index, name, _tensor(np.load(directory / f"{name}.npy", mmap_mode="c"), name))
        index.backend = meta["build"]["backend"]
        if index.backend == "faiss":
            index._texts = FaissTexts.load(directory)
        else:
            index._texts = ExactTexts(index.text_embeddings, index.text_unit_offsets.diff() > 0)
        return index

    @classmethod
    def load_or_build(
        cls,
        directory: str | Path,
        text_embeddings,
        frame_text,
        frame_visual,
        frame_episode,
        *,
        window: int,
        valid_units=None,
        backend: str = "auto",
        nlist: int | None = None,
        progress: bool = True,
        **settings,
    ) -> HumanWindowIndex:
        """The index saved in ``directory`` when there is one (it must have been built from these
        inputs, with this backend and nlist), else a new index, saved there for the next run; a
        build killed in its k-means resumes it (``build_dir``: ``.<directory name>.build``)."""
        directory = Path(directory)
        if not (directory / META_FILE).is_file():
            build_dir = directory.with_name(f".{directory.name}.build")
            index = cls(
                text_embeddings, frame_text, frame_visual, frame_episode, window=window, valid_units=valid_units,
                backend=backend, nlist=nlist, progress=progress, build_dir=build_dir, **settings,
            )  # fmt: skip
            index.save(directory)
            shutil.rmtree(build_dir, ignore_errors=True)
            return index
        inputs = (text_embeddings, frame_text, frame_visual, frame_episode)
        index = cls.load(directory, *inputs, valid_units=valid_units, window=window, **settings)
        saved = index.build_settings
        wanted = {"backend": resolve_backend(backend, index.num_texts), "nlist": nlist or saved["nlist"]}
        if wanted != saved:
            raise IndexMismatchError(
                f"{directory} was built with other settings ({fingerprint_diff(saved, wanted)}). "
                "Delete the directory to rebuild it with these settings."
            )
        return index


def resolve_backend(backend: str, num_texts: int) -> str:
    """``"exact"`` or ``"faiss"`` for a corpus of ``num_texts`` texts (see ``HumanWindowIndex``)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "faiss" and try_import_faiss() is None:
        raise ImportError(f"backend='faiss' needs faiss-cpu: {RETRIEVAL_EXTRA}")
    if backend != "auto":
        return backend
    if num_texts < FAISS_MIN_TEXTS:
        return "exact"
    if try_import_faiss() is None:
        logger.warning(
            "Retrieval over %d human texts uses faiss from %d texts on, but faiss-cpu is not installed "
            "(%s): searching exactly instead, at a cost per query that grows with the number of texts.",
            num_texts, FAISS_MIN_TEXTS, RETRIEVAL_EXTRA,
        )  # fmt: skip
        return "exact"
    return "faiss"


def measure_recall(index_approx: HumanWindowIndex, index_exact: HumanWindowIndex, queries, k: int) -> float:
    """Recall@k of one search against a reference over the same corpus: the mean fraction of each
    query's reference top-k windows that ``index_approx`` also returns.

    Args:
        queries: ``(query_text, query_visual, query_valid)`` as :meth:`HumanWindowIndex.search` takes.
    """
    if index_approx.fingerprint != index_exact.fingerprint:
        raise ValueError(
            "measure_recall compares two indexes of one corpus; these differ in "
            + fingerprint_diff(index_exact.fingerprint, index_approx.fingerprint)
        )
    found = index_approx.search(*queries, k).frame_indices
    truth = index_exact.search(*queries, k).frame_indices
    return float((found[:, :, None] == truth[:, None, :]).any(1).float().mean())


def _tensor(value, name: str) -> Tensor:
    """A tensor over ``value``'s memory (no copy for numpy arrays, memory maps included)."""
    if isinstance(value, Tensor):
        return value
    with warnings.catch_warnings():
        # Read-only memory maps (np.load(..., mmap_mode="r")) are fine: nothing here writes to them.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        try:
            return torch.from_numpy(np.asarray(value))
        except TypeError as err:
            raise ValueError(f"{name}: cannot be read as a tensor ({err})") from None


def _unit_rows(x: Tensor) -> Tensor:
    """``x`` (R, D) with rows of norm 1; ``x`` itself (no copy) when they already are."""
    if bool(((x.norm(dim=1) - 1).abs() < 1e-4).all()):
        return x
    return F.normalize(x, dim=1)


def _texts_holding(units: Tensor, n: int) -> Tensor:
    """(B,) how many of each row's first texts hold ``n`` units, from their cumulative counts (B, m)."""
    return torch.searchsorted(units, torch.full_like(units[:, :1], n)).squeeze(1) + 1


def _ragged_arange(starts: Tensor, counts: Tensor) -> Tensor:
    """Concatenation of ``arange(s, s + c)`` for each (s, c), without a Python loop."""
    ends = counts.cumsum(0)
    return torch.arange(int(ends[-1]) if len(ends) else 0) + (starts - (ends - counts)).repeat_interleave(counts)


def _digest(x: Tensor, shape=None) -> str:
    data = np.ascontiguousarray(x.numpy())
    digest = hashlib.blake2b(data.data, digest_size=16).hexdigest()
    return f"{x.dtype} {tuple(x.shape if shape is None else shape)} blake2b:{digest}"


def _describe(x: Tensor) -> str:
    return f"{x.dtype} {tuple(x.shape)}"
