"""Retrieval of human windows: faiss (IVF-Flat) against exact search, on synthetic clustered corpora.

For each scale (U texts, N frames) three indexes are built on the same corpus and measured side
by side: exact search with stage 1's scan in fp32 (the reference, and the path of CPUs without
bf16 matmuls), exact search as this machine runs it (the bf16 scan with its fp32 re-scoring where
the CPU has AMX / AVX-512-BF16, see ``text_index.ExactTexts``), and faiss:
  * build time, and the memory the index adds to its inputs (unit arrays, faiss index: the size
    of the saved index);
  * stage 1 alone (the language shortlist) and the whole search, per robot sample, batched;
  * recall@J against the fp32 exact search, J = 2 and 4.
At the larger scales faiss's ``nprobe`` is swept, and at one scale an HNSW32 index takes the
IVF-Flat index's place in stage 1, to compare build time, speed and recall (the choice documented
in ``lerobot_arvrm.retrieval.text_index``).

Corpus: texts are "verb + noun" directions plus noise (sentence embeddings cluster by action and
object, with graded similarity between neighbours); an episode of ``--frames-per-episode`` frames
takes one text, and its frames scatter around a scene vector tied to the text's noun, so language
and vision agree as they do in real clips. Robot queries are new verb + noun combinations with
windows of T steps, some padded at the start. Frames are stored as float16, like the feature
store's ``cls.npy``.

    python benchmarks/bench_retrieval.py [--scales 10000:100000 100000:1000000 250000:1250000 500000:2500000]
        [--dim-text 384] [--dim-visual 512] [--window 10] [--out benchmarks/results]
"""

import argparse
import json
import os
import platform
import resource
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from lerobot_arvrm.retrieval import FAISS_MIN_TEXTS, HumanWindowIndex, measure_recall
from lerobot_arvrm.retrieval.text_index import ExactTexts, import_faiss

VERBS, NOUNS = 100, 3000
RECALL_J = (2, 4)
NPROBES = (16, 32, 64, 128, 256)
EF_SEARCH = (160, 640)
# Indexes measured side by side; the first is the reference of every recall.
BACKENDS = ("exact_fp32", "exact", "faiss")


class SyntheticCorpus:
    """Directions shared by corpus and queries: verbs and nouns (text), one scene per noun (vision)."""

    def __init__(self, dim_text: int, dim_visual: int, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.verbs = self.rng.standard_normal((VERBS, dim_text), dtype=np.float32)
        self.nouns = self.rng.standard_normal((NOUNS, dim_text), dtype=np.float32)
        self.scenes = self.rng.standard_normal((NOUNS, dim_visual), dtype=np.float32)

    def texts(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(count, D_l) unit text embeddings and (count,) the noun of each."""
        verb, noun = self.rng.integers(0, VERBS, count), self.rng.integers(0, NOUNS, count)
        noise = self.rng.standard_normal((count, self.verbs.shape[1]), dtype=np.float32)
        return _unit(self.verbs[verb] + self.nouns[noun] + noise), noun

    def frames(self, noun: np.ndarray, chunk: int = 262144) -> np.ndarray:
        """(len(noun), D_v) float16 frames around each noun's scene."""
        out = np.empty((len(noun), self.scenes.shape[1]), dtype=np.float16)
        for start in range(0, len(noun), chunk):
            part = noun[start : start + chunk]
            noise = self.rng.standard_normal((len(part), self.scenes.shape[1]), dtype=np.float32)
            out[start : start + chunk] = _unit(self.scenes[part] + noise)
        return out

    def corpus(self, num_texts: int, num_frames: int, frames_per_episode: int) -> dict:
        text_embeddings, text_noun = self.texts(num_texts)
        episodes = -(-num_frames // frames_per_episode)
        episode_text = self.rng.integers(0, num_texts, episodes)
        frame_episode = np.repeat(np.arange(episodes), frames_per_episode)[:num_frames]
        frame_text = episode_text[frame_episode]
        return {
            "text_embeddings": text_embeddings,
            "frame_text": frame_text,
            "frame_visual": self.frames(text_noun[frame_text]),
            "frame_episode": frame_episode,
        }

    def queries(self, batch: int, window: int) -> tuple[torch.Tensor, ...]:
        text, noun = self.texts(batch)
        steps = self.frames(np.repeat(noun, window)).astype(np.float32).reshape(batch, window, -1)
        padded = self.rng.integers(0, window // 2, batch)  # up to half the window before the episode start
        valid = np.arange(window)[None] >= padded[:, None]
        return torch.from_numpy(text), torch.from_numpy(steps), torch.from_numpy(valid)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def timed(fn, repeats: int = 3) -> tuple[float, object]:
    """Median seconds of ``repeats`` calls after one warm-up call, and the last result."""
    result = fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), result


def saved_mib(index: HumanWindowIndex, directory: Path) -> float:
    """Size of the saved index (unit arrays, faiss index): what the index holds beyond its inputs."""
    index.save(directory)
    return sum(f.stat().st_size for f in directory.iterdir()) / 2**20


def measure_backend(
    name: str, index: HumanWindowIndex, queries, batches: tuple[int, ...], build_s: float, workdir: Path
) -> dict:
    text, visual, valid = queries
    row = {"backend": name, "build_s": build_s, "index_mib": saved_mib(index, workdir / name)}
    if index.backend == "exact":
        row["scan"] = "bf16" if index._texts.bf16 else "fp32"
        # The matrix the scan reads (held in memory, not saved): the bf16 copy beside the fp32 texts.
        row["scan_matrix_mib"] = index._texts.matrix.nbytes / 2**20
    if index.backend == "faiss":
        row.update(nlist=index._texts.nlist, nprobe=index.nprobe)
    for b in batches:
        shortlist_s, _ = timed(lambda: index._shortlist(F.normalize(text[:b], dim=-1), index.shortlist))  # noqa: B023
        search_s, result = timed(lambda: index.search(text[:b], visual[:b], valid[:b], k=max(RECALL_J)))  # noqa: B023
        row[f"stage1_ms_b{b}"] = 1e3 * shortlist_s / b
        row[f"search_ms_b{b}"] = 1e3 * search_s / b
    return row


class HNSWTexts:
    """Stage 1 through a faiss HNSW32 index, for the comparison only: it stands in for the IVF-Flat
    backend of an index, with ``nprobe`` read as efSearch (doubled, like nprobe, for queries short
    of units)."""

    def __init__(self, index: HumanWindowIndex):
        faiss = import_faiss()
        ids = torch.nonzero(index.text_unit_offsets.diff() > 0).squeeze(1).numpy()
        dim = index.text_embeddings.shape[1]
        self.hnsw = faiss.IndexIDMap(faiss.IndexHNSWFlat(dim, 32, faiss.METRIC_INNER_PRODUCT))
        self.hnsw.add_with_ids(np.ascontiguousarray(index.text_embeddings.numpy()[ids]), ids.astype(np.int64))
        self.size = len(ids)

    def candidates(self, queries: torch.Tensor, k: int, nprobe: int) -> tuple[torch.Tensor, None]:
        params = import_faiss().SearchParametersHNSW(efSearch=max(k, nprobe))
        return torch.from_numpy(self.hnsw.search(np.ascontiguousarray(queries.numpy()), k, params=params)[1]), None

    def is_exhaustive(self, nprobe: int) -> bool:
        return nprobe >= self.size


def sweep(index: HumanWindowIndex, exact: HumanWindowIndex, queries, values: tuple[int, ...]) -> list[dict]:
    """Stage-1 time, search time and recall@J against ``exact`` for each nprobe (or efSearch)."""
    text = F.normalize(queries[0], dim=-1)
    points = []
    for value in values:
        index.nprobe = value
        stage1_s, _ = timed(lambda: index._shortlist(text, index.shortlist))  # noqa: B023
        search_s, _ = timed(lambda: index.search(*queries, k=max(RECALL_J)))  # noqa: B023
        point = {"nprobe": value, "stage1_ms": 1e3 * stage1_s / len(text), "search_ms": 1e3 * search_s / len(text)}
        point.update({f"recall@{j}": measure_recall(index, exact, queries, j) for j in RECALL_J})
        points.append(point)
    return points


def run_scale(source: SyntheticCorpus, num_texts: int, num_frames: int, args, workdir: Path) -> dict:
    start = time.perf_counter()
    inputs = source.corpus(num_texts, num_frames, args.frames_per_episode)
    queries = source.queries(max(args.batches), args.window)
    scale = {
        "texts": num_texts,
        "frames": num_frames,
        "generate_s": time.perf_counter() - start,
        "inputs_mib": sum(v.nbytes for v in inputs.values()) / 2**20,
    }
    settings = dict(window=args.window, shortlist=args.shortlist, progress=False)
    built = {}
    for name in BACKENDS:
        start = time.perf_counter()
        built[name] = HumanWindowIndex(**inputs, backend="faiss" if name == "faiss" else "exact", **settings)
        if name == "exact_fp32":
            built[name]._texts = ExactTexts(built[name].text_embeddings, built[name].text_unit_offsets.diff() > 0, bf16=False)
        built[name].fingerprint  # hashed once here, outside the recall measurement
        build_s = time.perf_counter() - start
        scale[name] = measure_backend(name, built[name], queries, tuple(args.batches), build_s, workdir)
    reference = built["exact_fp32"]
    scale["units"] = reference.num_units
    scale["recall"] = {
        name: {f"@{j}": measure_recall(built[name], reference, queries, j) for j in RECALL_J} for name in BACKENDS[1:]
    }
    if num_texts in args.sweep_scales:
        scale["nprobe_sweep"] = sweep(built["faiss"], reference, queries, NPROBES)
    if num_texts == args.hnsw_scale:
        start = time.perf_counter()
        hnsw = HumanWindowIndex(**inputs, backend="exact", **settings)
        hnsw._texts = HNSWTexts(hnsw)
        build_s = time.perf_counter() - start
        scale["hnsw"] = {"build_s": build_s, "sweep": sweep(hnsw, built["exact"], queries, EF_SEARCH)}
    return scale


def markdown(report: dict) -> str:
    lines = [
        "# Retrieval: faiss IVF-Flat vs exact search",
        "",
        f"Command: `{report['command']}`",
        "",
        f"Machine: {report['machine']}. Corpus: synthetic, clustered (see the script's docstring); "
        f"D_l={report['args']['dim_text']}, D_v={report['args']['dim_visual']} (float16 frames), "
        f"T={report['args']['window']}, {report['args']['frames_per_episode']} frames per episode, "
        f"shortlist={report['args']['shortlist']} units, {max(report['args']['batches'])} robot queries "
        "with up to T/2 padded steps. Times are medians of 3 runs after a warm-up, per robot sample. "
        "Index MiB: what an index holds beyond its inputs (its saved arrays; for a bf16 scan also its "
        "bf16 copy of the texts, kept in memory).",
        "",
    ]
    batches = report["args"]["batches"]
    head = "| U texts | N frames | backend | build s | index MiB | " + " | ".join(
        f"stage 1 ms (B={b}) | search ms (B={b})" for b in batches
    )
    lines += [head + " | recall@2 | recall@4 |", "|" + "---:|" * (5 + 2 * len(batches) + 2)]
    for s in report["scales"]:
        for backend in BACKENDS:
            r = s[backend]
            if backend == "faiss":
                name, memory = f"faiss (nlist {r['nlist']}, nprobe {r['nprobe']})", f"{r['index_mib']:.0f}"
            else:
                name, memory = f"exact, {r['scan']} scan", f"{r['index_mib'] + r['scan_matrix_mib']:.0f}"
            cells = [f"{s['texts']:,}", f"{s['frames']:,}", name, f"{r['build_s']:.1f}", memory]
            for b in batches:
                cells += [f"{r[f'stage1_ms_b{b}']:.2f}", f"{r[f'search_ms_b{b}']:.2f}"]
            if backend == "exact_fp32":
                cells += ["1 (reference)"] * 2
            else:
                cells += [f"{s['recall'][backend][f'@{j}']:.3f}" for j in RECALL_J]
            lines.append("| " + " | ".join(cells) + " |")
    sweep_head = ["| nprobe | stage 1 ms | search ms | recall@2 | recall@4 |", "|---:|---:|---:|---:|---:|"]
    sweep_row = "| {nprobe} | {stage1_ms:.2f} | {search_ms:.2f} | {recall@2:.3f} | {recall@4:.3f} |"
    for s in report["scales"]:
        if "nprobe_sweep" in s:
            title = f"## IVF-Flat nprobe at U = {s['texts']:,} (nlist {s['faiss']['nlist']}, B = {max(batches)})"
            lines += ["", title, ""]
            lines += sweep_head + [sweep_row.format(**p) for p in s["nprobe_sweep"]]
        if "hnsw" in s:
            title = f"## HNSW32 instead of IVF-Flat at U = {s['texts']:,} (build {s['hnsw']['build_s']:.1f} s)"
            lines += ["", title, ""]
            lines += [sweep_head[0].replace("nprobe", "efSearch"), sweep_head[1]]
            lines += [sweep_row.format(**p) for p in s["hnsw"]["sweep"]]
    lines += ["", f"Peak resident memory of the run: {report['peak_rss_mib']:.0f} MiB.", ""]
    lines += [f"Load average (1, 5, 15 min) at the start: {report['load_start']}, at the end: {report['load_end']}.", ""]
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    scales = ["10000:100000", "100000:1000000", "250000:1250000", "500000:2500000"]
    parser.add_argument("--scales", nargs="+", default=scales, help="TEXTS:FRAMES per scale")
    parser.add_argument("--sweep-scales", type=int, nargs="*", default=[100000, 500000], help="U to sweep nprobe at")
    parser.add_argument("--hnsw-scale", type=int, default=100000, help="U to compare HNSW at")
    parser.add_argument("--dim-text", type=int, default=384)
    parser.add_argument("--dim-visual", type=int, default=512)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--frames-per-episode", type=int, default=10)
    parser.add_argument("--shortlist", type=int, default=1000)
    parser.add_argument("--batches", type=int, nargs="+", default=[8, 64])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()

    torch.manual_seed(0)
    load_start = os.getloadavg()
    source = SyntheticCorpus(args.dim_text, args.dim_visual)
    scales = []
    with tempfile.TemporaryDirectory() as workdir:
        for spec in tqdm(args.scales, desc="scales"):
            num_texts, num_frames = (int(x) for x in spec.split(":"))
            scales.append(run_scale(source, num_texts, num_frames, args, Path(workdir)))
            tqdm.write(json.dumps(scales[-1]))
    report = {
        "command": shlex.join(["python", "benchmarks/bench_retrieval.py", *sys.argv[1:]]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads), faiss {import_faiss().__version__}",
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "faiss_min_texts": FAISS_MIN_TEXTS,
        "scales": scales,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "load_start": [round(x, 2) for x in load_start],
        "load_end": [round(x, 2) for x in os.getloadavg()],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "retrieval.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.out / "retrieval.md").write_text(markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    main()
