"""Stage 1 of retrieval: candidate human texts for a query text, exact or through faiss.

Both backends answer ``candidates(queries (B, D_l), k, nprobe) -> ((B, k) int64, ceiling)``: text
ids (-1 where fewer than k were found), over the *searchable* texts only (those with at least one
retrieval unit), and either None or a (B,) bound on the score of every text not proposed. They only propose: :class:`~.search.HumanWindowIndex` re-scores the proposed
texts itself and orders them, so both backends rank the texts they propose identically and break
ties the same way.

* :class:`ExactTexts`: one matmul against the searchable texts (torch), in bf16 where the CPU
  has bf16 matmuls, else in int8 on x86, else in fp32, the first two with a ceiling that makes
  the result exact: exact top-k, among texts of equal score the lower id kept at the k-th place.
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
a query that needs more texts can always be widened until it has them. At 800k texts with the
policy's language margin (``benchmarks/results/retrieval_8m/``), where stage 1 needs only the few
texts nearest the instruction, HNSW32 still kept 0.844 of the top-2 windows at efSearch 160 and
640 alike, and IVF-Flat 0.992 at nprobe 128; more lists (4096 against about sqrt(U)) scan fewer
texts per probe but stopped at 0.90-0.95.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..precision import bf16_is_fast
from ..resumable import atomic_write_npz

RETRIEVAL_EXTRA = "pip install 'lerobot_policy_arvrm[retrieval]'"
# The text search of retrieval's first stage: "auto" picks one by corpus size (``search.resolve_backend``).
BACKENDS = ("auto", "exact", "faiss")
FAISS_FILE = "texts.faiss"
# faiss's k-means asks for at least 39 points per list; 40 keeps it quiet and training short.
TRAIN_POINTS_PER_LIST = 40
ADD_CHUNK = 65536
# faiss IndexIVF's own k-means: 10 iterations (its ClusteringParameters.niter), spherical for
# inner products, here run one iteration at a time so that a build can show and save its progress.
KMEANS_ITERATIONS = 10
KMEANS_FILE = "kmeans.npz"
# Bound on |bf16 score - fp32 score| for unit vectors: rounding both inputs to bf16 moves an inner
# product by at most 2u + u^2 (u = 2^-8, Cauchy-Schwarz), rounding the result by u|s| <= u, and
# oneDNN accumulates in fp32; 2^-6 covers all three with room.
BF16_SCORE_ERROR = 2.0**-6
# Text scans of ``ExactTexts``.
SCANS = ("fp32", "bf16", "int8")
# Queries per int8 matmul. On a 2-core AVX2 EPYC at 505k x 384 (load 5-8), a call took 3.3-5.2 ms
# per row at 5-9 rows and 6.5-6.6 at 17-65 in one run, 8.4-9.8 and 7.1-17.6 in another
# (benchmarks/results/text_scan.md; the grid row included). With all 64 queries in one call the
# int8 scan was 2x slower than fp32 (retrieval_8m, paper's shortlist); in calls of 8, 1.07-1.2x faster.
INT8_QUERIES = 8
# Bound on the float rounding of fbgemm's int8 output, in units of a max_i |t_i| (a: the query's
# scale): it converts an exact int32 sum (|sum| < 2^24 at D_l <= 1024) to float and multiplies by
# two scales, a few ulps of a score |x . s_i c_i| <= |x| |t_i| <= 33 |t_i| at D_l <= 1024; 1e-4
# covers it with room.
INT8_OUTPUT_SLACK = 1e-4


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
    """Exact top-k over the searchable texts: one scan of ``texts @ queries.T``.

    The scan only proposes; the caller re-scores the proposals exactly. At B = 8 queries the fp32
    scan of 505k texts x 384 reads 776 MB per batch and is bound by memory bandwidth, so where the
    CPU allows, the scan reads a smaller copy of the texts and returns, per query, a ceiling on
    the exact score of every text it did not propose:

    * ``"bf16"`` where bf16 matmuls are fast (``precision.bf16_is_fast``: AMX / AVX-512-BF16):
      about 4x faster than fp32 on the benchmark's 100k texts; ceiling = the k-th bf16 score plus
      ``BF16_SCORE_ERROR``.
    * ``"int8"`` elsewhere on x86 (PyTorch's fbgemm int8 matmul, ``torch.ops.quantized``): each
      text row quantised to int8 with its own scale, the queries put on an int8 grid that the
      matmul reproduces exactly (:meth:`_int8_scores`); the ceiling is a per-query bound from the
      rounding residuals (Cauchy-Schwarz). It reads a quarter of fp32's bytes; at 505k x 384 it
      was 1.5-4.1x faster than the fp32 scan at B = 8 on a loaded AVX2 CPU
      (``benchmarks/results/retrieval_8m``, ``benchmarks/results/text_scan.md``).
    * ``"fp32"``: the scan is the exact score; no ceiling.

    A query whose last taken text does not clear the ceiling is widened, so the result is the
    exact top of the fp32 ranking whichever scan runs.
    """

    WIDEN = 2

    def __init__(self, text_embeddings: Tensor, searchable: Tensor, scan: str | None = None):
        # Texts without a unit can never be returned: they are left out of the matrix.
        self.ids = torch.nonzero(searchable).squeeze(1)
        self.scan = default_scan() if scan is None else scan
        if self.scan not in SCANS:
            raise ValueError(f"scan must be one of {SCANS}, got {self.scan!r}")
        self.dim = text_embeddings.shape[1]
        self.matrix = None  # (S, D_l) unit rows in fp32 or bf16; None for int8, which scans its int8 copy
        self._texts, self._int8 = None, None
        if self.scan == "int8":
            self._texts = text_embeddings  # the caller's, not copied: the int8 copy is built from it
        else:
            matrix = text_embeddings if len(self.ids) == len(text_embeddings) else text_embeddings[self.ids]
            self.matrix = matrix.bfloat16() if self.scan == "bf16" else matrix

    def __getstate__(self) -> dict:
        # Pickled (to a spawned DataLoader worker) without the int8 copy, rebuilt there by its
        # first scan (about a second at 505k texts): the copy would be 200 MB more to send, and
        # pickling quantised tensors warns of a deprecated storage API.
        return {**self.__dict__, "_int8": None}

    @property
    def size(self) -> int:
        return len(self.ids)

    @property
    def scan_bytes(self) -> int:
        """The bytes the scan reads per batch, held beside the caller's texts (for int8: the packed
        matrix and its row scales)."""
        if self.scan == "int8":
            return self.size * (self.dim + 8)
        return self.matrix.nbytes

    def candidates(self, queries: Tensor, k: int, nprobe: int) -> tuple[Tensor, Tensor | None]:
        """queries (B, D_l) unit rows -> (B, k') text ids and the (B,) ceiling on the score of the
        texts left out (None: the ids are the exact fp32 top-k, k' = k). ``nprobe`` is faiss's.

        With a ceiling k' = ``WIDEN`` x k: on the benchmark's corpus (100k texts) the caller takes
        about k/2 texts, and the bf16 ceiling at 2k clears them by 0.02 or more for every query,
        where at k a third of the queries fell within the error bound and had to be scanned again."""
        k = min(k if self.scan == "fp32" else self.WIDEN * k, self.size)
        if self.scan == "int8":
            scores, error = self._int8_scores(queries)
        else:
            # (S, B) then transposed: about 2x faster than queries @ matrix.T at B = 8 (oneDNN).
            scores, error = (self.matrix @ queries.to(self.matrix.dtype).T).T.contiguous(), BF16_SCORE_ERROR
        # One more than asked: the (k+1)-th score is the best left out, so a tie across the k-th
        # place shows as the two being equal. topk leaves open which of equal scores it keeps;
        # there a stable sort of the row keeps the lowest ids, as the documented order says.
        values, rows = scores.topk(min(k + 1, scores.shape[1]), dim=1)
        ceiling = None
        if values.shape[1] > k:
            if self.scan != "fp32":
                ceiling = values[:, k].float() + error
            else:
                tied = values[:, k] == values[:, k - 1]
                if tied.any():
                    rows[tied] = scores[tied].sort(dim=1, descending=True, stable=True).indices[:, : k + 1]
            rows = rows[:, :k]
        return self.ids[rows], ceiling

    def _int8_scores(self, queries: Tensor) -> tuple[Tensor, Tensor]:
        """Int8 scores (B, S) of the queries against the texts, and a (B,) bound on their error.

        The texts: t_i = s_i c_i + r_i, with int8 codes c_i, scale s_i = max|t_i| / 127 and
        residual r_i. fbgemm quantises its input per tensor on the grid
        ``(code - zero point) x (max - min) / 127``, codes 0..127: with ``reduce_range``, which
        its AVX2 kernel needs (it sums pairs of uint8 x int8 products in int16, and full 8-bit
        inputs saturate it: errors of 0.2 on unit vectors). Each query q is put on that grid
        itself: x = round(63 q / max|q|) / 64, and a last row holding -1 and 63/64 fixes the grid
        at step 1/64 with zero point 64, both exact in binary, so the matmul's own quantisation
        leaves x unchanged (``tests/test_retrieval_search.py`` checks the bound on this
        machine's kernel). With a = max|q| x 64/63 and d = q - a x (known exactly):

            q . t_i = a x . (s_i c_i) + a x . r_i + d . t_i,
            |a x . r_i + d . t_i| <= a |x| max_i |r_i| + |d| max_i |t_i|  (Cauchy-Schwarz),

        plus the float rounding of the kernel's int32 -> float output (``INT8_OUTPUT_SLACK``).
        On unit texts of 384 dimensions the bound is about 0.027, against measured errors of
        at most 0.004. (Splitting q over two rows, x and its rounding residual, halves the bound
        but doubles the rows, and fbgemm's time grows with them.)
        """
        if self._int8 is None:
            self._int8 = _int8_texts(self._texts, self.ids)
        packed, residual, norm = self._int8
        q = queries.float()
        peak = q.abs().amax(1, keepdim=True).clamp(min=torch.finfo(torch.float32).tiny)  # (B, 1)
        x = torch.round(63 * q / peak) / 64
        grid = torch.zeros(1 if self.dim > 1 else 2, self.dim)  # both ends of the grid (two rows at D_l = 1)
        grid.view(-1)[0], grid.view(-1)[-1] = -1.0, 63 / 64
        a = peak * (64 / 63)  # (B, 1): q ~ a x
        # In chunks of INT8_QUERIES: fbgemm's time per row doubles past about 8 rows (here).
        scores = torch.cat([torch.ops.quantized.linear_dynamic(torch.cat([chunk, grid]), packed, True)[: len(chunk)]
                            for chunk in x.split(INT8_QUERIES)]) * a  # fmt: skip
        d = (q.double() - a.double() * x.double()).norm(dim=1)
        error = a.squeeze(1).double() * x.double().norm(dim=1) * residual + d * norm
        return scores, (error + INT8_OUTPUT_SLACK * a.squeeze(1).double() * norm).float()

    def is_exhaustive(self, nprobe: int) -> bool:
        return True

    def save(self, directory: Path) -> None:
        """Nothing to store: the matrix is the caller's ``text_embeddings``."""


class _Int8Texts(NamedTuple):
    """The int8 copy of the texts fbgemm scans, with the bounds :meth:`ExactTexts._int8_scores`
    takes: the largest residual norm max_i |t_i - s_i c_i| and the largest text norm."""

    packed: object
    residual: float
    norm: float


def _int8_texts(texts: Tensor, ids: Tensor) -> _Int8Texts:
    """fbgemm's packed int8 copy of ``texts[ids]``, built in chunks: no fp32 or float64 copy of
    all the texts is held (at 505k x 384: 198 MB of codes, where an fp32 copy is 776 MB)."""
    codes = torch.empty(len(ids), texts.shape[1], dtype=torch.int8)
    scale = torch.empty(len(ids), dtype=torch.float64)
    residual, norm = 0.0, 0.0
    for start in range(0, len(ids), ADD_CHUNK):
        rows = texts[ids[start : start + ADD_CHUNK]].double()
        step = (rows.abs().amax(1) / 127).float().clamp(min=torch.finfo(torch.float32).tiny).double()  # as fbgemm stores it
        chunk = torch.round(rows / step[:, None]).clamp(-127, 127)
        codes[start : start + ADD_CHUNK], scale[start : start + ADD_CHUNK] = chunk.to(torch.int8), step
        residual = max(residual, float((rows - chunk * step[:, None]).norm(dim=1).max()))
        norm = max(norm, float(rows.norm(dim=1).max()))
    quantized = torch._make_per_channel_quantized_tensor(codes, scale, torch.zeros(len(ids), dtype=torch.long), 0)
    return _Int8Texts(torch.ops.quantized.linear_prepack(quantized, None), residual, norm)


def default_scan() -> str:
    """The exact scan this machine runs fastest (``ExactTexts``): bf16 where bf16 matmuls are
    fast, else int8 where PyTorch's x86 int8 kernels are the quantized engine, else fp32."""
    if bf16_is_fast("cpu"):
        return "bf16"
    return "int8" if torch.backends.quantized.engine in ("x86", "fbgemm") else "fp32"


class FaissTexts:
    """Approximate top-k through a faiss IVF-Flat inner-product index over the searchable texts."""

    def __init__(self, index):
        self.index = index

    @classmethod
    def build(
        cls, text_embeddings: Tensor, searchable: Tensor, nlist: int | None, progress: bool, work_dir: Path | None = None
    ) -> FaissTexts:
        """IVF-Flat over the searchable texts; with ``work_dir``, k-means resumes there after a
        kill (``train_centroids``), and the assignment pass that follows runs again."""
        from tqdm.auto import tqdm

        faiss = import_faiss()
        ids = torch.nonzero(searchable).squeeze(1).numpy()
        vectors = text_embeddings.numpy()
        dim = vectors.shape[1]
        nlist = default_nlist(len(ids)) if nlist is None else nlist
        if not 1 <= nlist <= len(ids):
            raise ValueError(f"nlist={nlist} must be in [1, {len(ids)}] (the number of texts with a retrieval unit)")
        # A fixed-seed sample keeps the build reproducible and bounds k-means' cost (it grows
        # with sample size x nlist, which dominates the build at hundreds of thousands of texts).
        rng = np.random.default_rng(0)
        sample = np.sort(rng.choice(ids, size=min(len(ids), TRAIN_POINTS_PER_LIST * nlist), replace=False))
        shown = progress and len(ids) > ADD_CHUNK
        centroids = train_centroids(np.ascontiguousarray(vectors[sample]), nlist, work_dir, shown)
        quantizer = faiss.IndexFlatIP(dim)
        quantizer.add(centroids)
        index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
        for start in tqdm(
            range(0, len(ids), ADD_CHUNK),
            desc="faiss text index",
            unit="chunk",
            disable=not shown,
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

    def candidates(self, queries: Tensor, k: int, nprobe: int) -> tuple[Tensor, None]:
        """queries (B, D_l) -> (B, k) text ids, -1 where the ``nprobe`` lists held fewer than k;
        no ceiling (approximate: texts outside the probed lists are not bounded)."""
        faiss = import_faiss()
        params = faiss.SearchParametersIVF(nprobe=min(nprobe, self.nlist))
        _, ids = self.index.search(np.ascontiguousarray(queries.numpy()), k, params=params)
        return torch.from_numpy(ids), None

    def is_exhaustive(self, nprobe: int) -> bool:
        return nprobe >= self.nlist


def train_centroids(sample: np.ndarray, nlist: int, work_dir: Path | None = None, progress: bool = True) -> np.ndarray:
    """(nlist, D) unit centroids: faiss's spherical k-means on ``sample`` (n, D) unit rows, one
    iteration at a time for ``KMEANS_ITERATIONS``.

    Its cost grows as sample x nlist = 40 nlist^2 x D, so it is the part of a build that grows
    fastest with nlist. With ``work_dir`` each iteration's centroids are saved there
    (``kmeans.npz``, atomically, keyed on a digest of the sample and nlist): a killed build
    continues from its last saved iteration and ends with the centroids an uninterrupted build
    gets, and a build from another sample starts over. The centroids are bit for bit those of
    faiss's own ``IndexIVFFlat.train`` (tests/test_retrieval_search.py).
    """
    from tqdm.auto import tqdm

    faiss = import_faiss()
    key = f"{hashlib.blake2b(sample.tobytes(), digest_size=16).hexdigest()} nlist={nlist} iterations={KMEANS_ITERATIONS}"
    state = Path(work_dir) / KMEANS_FILE if work_dir is not None else None
    done, centroids = 0, None
    if state is not None and state.is_file():
        with np.load(state) as saved:
            if str(saved["key"]) == key:
                done, centroids = int(saved["iterations"]), saved["centroids"]
    for iteration in tqdm(
        range(done, KMEANS_ITERATIONS), initial=done, total=KMEANS_ITERATIONS, desc=f"faiss k-means, {nlist} lists",
        unit="iteration", disable=not progress, leave=False,
    ):  # fmt: skip
        centroids = _kmeans_iteration(faiss, sample, nlist, centroids)
        if state is not None:
            arrays = {"key": np.array(key), "iterations": np.array(iteration + 1), "centroids": centroids}
            atomic_write_npz(state, arrays, compressed=False)
    return centroids


def _kmeans_iteration(faiss, sample: np.ndarray, nlist: int, centroids: np.ndarray | None) -> np.ndarray:
    """One k-means iteration from ``centroids`` (None: faiss's seeded pick of nlist sample rows)."""
    parameters = faiss.ClusteringParameters()
    parameters.niter = 1
    parameters.spherical = True
    clustering = faiss.Clustering(sample.shape[1], nlist, parameters)
    if centroids is not None:
        faiss.copy_array_to_vector(np.ascontiguousarray(centroids, dtype=np.float32).ravel(), clustering.centroids)
    clustering.train(sample, faiss.IndexFlatIP(sample.shape[1]))
    return faiss.vector_to_array(clustering.centroids).reshape(nlist, sample.shape[1])
