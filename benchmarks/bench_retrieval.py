"""Retrieval of human windows: faiss (IVF-Flat) against exact search, on synthetic clustered corpora.

For each scale (U texts, N frames) three indexes are built on the same corpus and measured side
by side: exact search with stage 1's scan in fp32 (the reference, and the path of CPUs without
bf16 matmuls), exact search as this machine runs it (the bf16 scan with its fp32 re-scoring where
the CPU has AMX / AVX-512-BF16, see ``text_index.ExactTexts``), and faiss:
  * build time, the memory the index adds to its inputs (unit arrays, faiss index: the size of
    the saved index), and the process's peak resident memory while building and searching it;
  * cold, every robot sample with an instruction of its own and no shortlist cache: stage 1
    alone (the language shortlist) and the whole search, per robot sample, batched;
  * robot batches drawn from ``--robot-tasks`` instructions, as a robot dataset's are, through the
    index's shortlist cache (``search.ShortlistCache``): the first pass, which searches each
    instruction's texts once, and later (warm) passes, which only re-rank;
  * recall@J against the fp32 exact search, J = 2 and 4.
At the larger scales faiss's ``nprobe`` is swept, and at one scale an HNSW32 index takes the
IVF-Flat index's place in stage 1, to compare build time, speed and recall (the choice documented
in ``lerobot_arvrm.retrieval.text_index``).

Corpus: texts are "verb + noun" directions plus noise (sentence embeddings cluster by action and
object, with graded similarity between neighbours); an episode of ``--frames-per-episode`` frames
takes one text, and its frames scatter around a scene vector tied to the text's noun, so language
and vision agree as they do in real clips. Robot queries are new verb + noun combinations with
windows of T steps, some padded at the start. Frames are float16, like the feature store's
``cls.npy``, and memory-mapped from a ``.npy`` as the store serves them (``--no-frames-on-disk``:
in memory).

    python benchmarks/bench_retrieval.py [--scales 10000:100000 100000:1000000 250000:1250000 500000:2500000]
        [--dim-text 384] [--dim-visual 512] [--window 10] [--robot-tasks 40] [--out benchmarks/results]
"""

import argparse
import json
import os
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

from lerobot_arvrm.precision import cpu_has_bf16, cpu_name
from lerobot_arvrm.retrieval import FAISS_MIN_TEXTS, HumanWindowIndex, measure_recall
from lerobot_arvrm.retrieval.search import ShortlistCache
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

    def frames(self, noun: np.ndarray, out: np.ndarray | None = None, chunk: int = 262144) -> np.ndarray:
        """(len(noun), D_v) float16 frames around each noun's scene, written into ``out`` when given."""
        out = np.empty((len(noun), self.scenes.shape[1]), dtype=np.float16) if out is None else out
        for start in range(0, len(noun), chunk):
            part = noun[start : start + chunk]
            noise = self.rng.standard_normal((len(part), self.scenes.shape[1]), dtype=np.float32)
            out[start : start + chunk] = _unit(self.scenes[part] + noise)
        return out

    def corpus(self, num_texts: int, num_frames: int, frames_per_episode: int, frames_file: Path | None) -> dict:
        """The index's inputs; with ``frames_file``, the frames are written there and memory-mapped
        read-only, as ``HumanFeatureStore`` serves ``cls.npy`` (only the rows a search gathers are read)."""
        text_embeddings, text_noun = self.texts(num_texts)
        episodes = -(-num_frames // frames_per_episode)
        episode_text = self.rng.integers(0, num_texts, episodes)
        frame_episode = np.repeat(np.arange(episodes), frames_per_episode)[:num_frames]
        frame_text = episode_text[frame_episode]
        if frames_file is None:
            frame_visual = self.frames(text_noun[frame_text])
        else:
            shape = (num_frames, self.scenes.shape[1])
            written = np.lib.format.open_memmap(frames_file, mode="w+", dtype=np.float16, shape=shape)
            self.frames(text_noun[frame_text], out=written)
            written.flush()
            del written  # its dirty pages would count as this process's memory
            frame_visual = np.load(frames_file, mmap_mode="r")
        return {
            "text_embeddings": text_embeddings,
            "frame_text": frame_text,
            "frame_visual": frame_visual,
            "frame_episode": frame_episode,
        }

    def queries(self, batch: int, window: int) -> tuple[torch.Tensor, ...]:
        """Robot samples of ``batch`` new instructions (no two alike): stage 1 runs for each."""
        text, noun = self.texts(batch)
        return (torch.from_numpy(text), *self._windows(noun, window))

    def robot_batches(self, tasks: int, batches: int, batch: int, window: int) -> list[tuple[torch.Tensor, ...]]:
        """``batches`` batches of robot samples drawn from ``tasks`` instructions, as a robot dataset's
        are (Meta-World MT10: 10, a LIBERO suite: 10, LIBERO-90: 90), each with a new window."""
        text, noun = self.texts(tasks)
        out = []
        for _ in range(batches):
            task = self.rng.integers(0, tasks, batch)
            out.append((torch.from_numpy(text[task]), *self._windows(noun[task], window)))
        return out

    def _windows(self, noun: np.ndarray, window: int) -> tuple[torch.Tensor, torch.Tensor]:
        batch = len(noun)
        steps = self.frames(np.repeat(noun, window)).astype(np.float32).reshape(batch, window, -1)
        padded = self.rng.integers(0, window // 2, batch)  # up to half the window before the episode start
        valid = np.arange(window)[None] >= padded[:, None]
        return torch.from_numpy(steps), torch.from_numpy(valid)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def timed(fn, repeats: int = 3, warmup: bool = True) -> tuple[float, object]:
    """Median seconds of ``repeats`` calls (after one warm-up call), and the last result."""
    result = fn() if warmup else None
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


def reset_peak_rss() -> None:
    """Start a new peak of this process's resident memory (Linux: ``clear_refs`` 5 resets VmHWM)."""
    Path("/proc/self/clear_refs").write_text("5")


def _status_mib(field: str) -> float:
    line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith(f"{field}:"))
    return int(line.split()[1]) / 1024


def peak_rss_mib() -> float:
    """This process's peak resident memory since ``reset_peak_rss`` (VmHWM: anonymous and mapped file pages)."""
    return _status_mib("VmHWM")


def rss_parts_mib() -> dict[str, float]:
    """Resident memory now, split: anonymous (the process's own) and file pages (the memory-mapped
    frames: page cache the kernel can drop, and which a fault maps with its neighbours)."""
    return {"rss_anon_mib": _status_mib("RssAnon"), "rss_file_mib": _status_mib("RssFile")}


def measure_backend(
    name: str, index: HumanWindowIndex, queries, robot: list, batches: tuple[int, ...], build: dict, workdir: Path
) -> dict:
    """Cold: every query a new instruction, no cache (stage 1 runs for each). Robot batches: ``robot``
    run twice through a fresh ``ShortlistCache``, the first pass searching each instruction once."""
    text, visual, valid = queries
    row = {"backend": name, **build, "index_mib": saved_mib(index, workdir / name)}
    if index.backend == "exact":
        row["scan"] = index._texts.scan
        # The matrix the scan reads (held in memory, not saved): for bf16 and int8 a copy beside
        # the fp32 texts.
        row["scan_matrix_mib"] = index._texts.scan_bytes / 2**20
    if index.backend == "faiss":
        row.update(nlist=index._texts.nlist, nprobe=index.nprobe)
    reset_peak_rss()
    index.shortlist_cache = ShortlistCache(0)
    for b in batches:
        unit_text = F.normalize(text[:b], dim=-1)
        shortlist_s, _ = timed(lambda: index._shortlist(unit_text, index.shortlist, max(RECALL_J)))  # noqa: B023
        search_s, result = timed(lambda: index.search(text[:b], visual[:b], valid[:b], k=max(RECALL_J)))  # noqa: B023
        row[f"stage1_ms_b{b}"] = 1e3 * shortlist_s / b
        row[f"search_ms_b{b}"] = 1e3 * search_s / b
    index.shortlist_cache = ShortlistCache()
    samples = sum(len(q[0]) for q in robot)
    for phase, repeats in (("first_pass", 1), ("warm", 3)):
        seconds, _ = timed(lambda: [index.search(*q, k=max(RECALL_J)) for q in robot], repeats, warmup=False)
        row[f"robot_{phase}_ms"] = 1e3 * seconds / samples
    row["search_peak_rss_mib"] = peak_rss_mib()
    row.update(rss_parts_mib())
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
        stage1_s, _ = timed(lambda: index._shortlist(text, index.shortlist, max(RECALL_J)))  # noqa: B023
        search_s, _ = timed(lambda: index.search(*queries, k=max(RECALL_J)))  # noqa: B023
        point = {"nprobe": value, "stage1_ms": 1e3 * stage1_s / len(text), "search_ms": 1e3 * search_s / len(text)}
        point.update({f"recall@{j}": measure_recall(index, exact, queries, j) for j in RECALL_J})
        points.append(point)
    return points


def run_scale(source: SyntheticCorpus, num_texts: int, num_frames: int, args, workdir: Path) -> dict:
    reset_peak_rss()
    start = time.perf_counter()
    frames_file = workdir / f"frames_{num_frames}.npy" if args.frames_on_disk else None
    inputs = source.corpus(num_texts, num_frames, args.frames_per_episode, frames_file)
    queries = source.queries(max(args.batches), args.window)
    robot = source.robot_batches(args.robot_tasks, args.robot_batches, min(args.batches), args.window)
    scale = {
        "texts": num_texts,
        "frames": num_frames,
        "generate_s": time.perf_counter() - start,
        "inputs_mib": sum(v.nbytes for v in inputs.values()) / 2**20,
        "generate_peak_rss_mib": peak_rss_mib(),
    }
    settings = dict(window=args.window, shortlist=args.shortlist, language_margin=args.language_margin, progress=False)
    # One index at a time beside the reference, so that a row's peak memory holds the corpus, the
    # reference and that index only.
    reference = None
    scale["recall"] = {}
    for name in BACKENDS:
        reset_peak_rss()
        start = time.perf_counter()
        faiss_settings = {"nlist": args.nlist, "nprobe": args.nprobe} if name == "faiss" else {}
        backend = "faiss" if name == "faiss" else "exact"
        index = HumanWindowIndex(**inputs, backend=backend, **settings, **faiss_settings)
        if name == "exact_fp32":
            index._texts = ExactTexts(index.text_embeddings, index.text_unit_offsets.diff() > 0, scan="fp32")
        index.fingerprint  # hashed once here, outside the recall measurement
        build = {"build_s": time.perf_counter() - start, "build_peak_rss_mib": peak_rss_mib()}
        scale[name] = measure_backend(name, index, queries, robot, tuple(args.batches), build, workdir)
        index.shortlist_cache = ShortlistCache(0)
        if reference is None:
            reference = index
            scale["units"] = reference.num_units
        else:
            scale["recall"][name] = {f"@{j}": measure_recall(index, reference, queries, j) for j in RECALL_J}
        if name == "faiss" and num_texts in args.sweep_scales:
            scale["nprobe_sweep"] = sweep(index, reference, queries, NPROBES)
        tqdm.write(f"{num_texts} texts, {name}: " + json.dumps(scale[name]))
        del index
    if num_texts == args.hnsw_scale:
        start = time.perf_counter()
        hnsw = HumanWindowIndex(**inputs, backend="exact", **settings, shortlist_cache=0)
        hnsw._texts = HNSWTexts(hnsw)
        build_s = time.perf_counter() - start
        scale["hnsw"] = {"build_s": build_s, "sweep": sweep(hnsw, reference, queries, EF_SEARCH)}
    return scale


def markdown(report: dict) -> str:
    args = report["args"]
    lines = [
        "# Retrieval: faiss IVF-Flat vs exact search",
        "",
        f"Command: `{report['command']}`",
        "",
        f"Machine: {report['machine']}. Corpus: synthetic, clustered (see the script's docstring); "
        f"D_l={args['dim_text']}, D_v={args['dim_visual']} (float16 frames"
        f"{', memory-mapped from a .npy' if args.get('frames_on_disk') else ', in memory'}), "
        f"T={args['window']}, {args['frames_per_episode']} frames per episode, "
        f"shortlist={args['shortlist']} units, language margin {args.get('language_margin')} "
        "(None: the paper's shortlist, texts in language order until it holds the shortlist's units). "
        "Times are per robot sample, medians of 3 runs after a warm-up.",
        "",
        f"- **Cold**: {max(args['batches'])} robot samples, each with an instruction of its own, searched "
        "without the shortlist cache: stage 1 (the language shortlist) runs for every sample.",
        f"- **Robot batches**: {args.get('robot_batches')} batches of B={min(args['batches'])} drawn from "
        f"{args.get('robot_tasks')} instructions, as a robot dataset's are, through the index's shortlist "
        "cache: the first pass searches each instruction's texts once, later passes (warm) only re-rank.",
        "- **Index MiB**: what an index holds beyond its inputs (its saved arrays; for a bf16 scan also "
        "its bf16 copy of the texts, kept in memory). **Peak RSS**: the process's resident memory at its "
        "highest while building or searching that index (VmHWM, mapped frame pages included), with the "
        "corpus and the fp32 reference index held beside it. **RSS after search**, split: the process's "
        "own (anonymous) pages, and mapped file pages (the frames' page cache, which the kernel can "
        "drop; a page fault maps a page's neighbours too, so this grows faster than the rows read).",
        "",
    ]
    batches = args["batches"]
    head = "| U texts | N frames | backend | build s | index MiB | " + " | ".join(
        f"stage 1 ms (B={b}) | search ms (B={b})" for b in batches
    )
    head += " | robot batches, first pass ms | warm ms | recall@2 | recall@4 | peak RSS MiB build / search |"
    head += " RSS MiB after search, anonymous / file |"
    lines += [head, "|" + "---:|" * (5 + 2 * len(batches) + 6)]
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
            cells += [f"{r['robot_first_pass_ms']:.2f}", f"{r['robot_warm_ms']:.2f}"]
            if backend == "exact_fp32":
                cells += ["1 (reference)"] * 2
            else:
                cells += [f"{s['recall'][backend][f'@{j}']:.3f}" for j in RECALL_J]
            cells.append(f"{r['build_peak_rss_mib']:.0f} / {r['search_peak_rss_mib']:.0f}")
            cells.append(f"{r['rss_anon_mib']:.0f} / {r['rss_file_mib']:.0f}")
            lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| U texts | N frames | generation s | inputs MiB | peak RSS MiB while generating |"]
    lines += ["|---:|---:|---:|---:|---:|"]
    lines += [f"| {s['texts']:,} | {s['frames']:,} | {s['generate_s']:.0f} | {s['inputs_mib']:.0f} | "
              f"{s['generate_peak_rss_mib']:.0f} |" for s in report["scales"]]  # fmt: skip
    sweep_head = ["| nprobe | stage 1 ms | search ms | recall@2 | recall@4 |", "|---:|---:|---:|---:|---:|"]
    sweep_row = "| {nprobe} | {stage1_ms:.2f} | {search_ms:.2f} | {recall@2:.3f} | {recall@4:.3f} |"
    for s in report["scales"]:
        if "nprobe_sweep" in s:
            title = f"## IVF-Flat nprobe at U = {s['texts']:,} (nlist {s['faiss']['nlist']}, B = {max(batches)}, cold)"
            lines += ["", title, ""]
            lines += sweep_head + [sweep_row.format(**p) for p in s["nprobe_sweep"]]
        if "hnsw" in s:
            title = f"## HNSW32 instead of IVF-Flat at U = {s['texts']:,} (build {s['hnsw']['build_s']:.1f} s, cold)"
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
    parser.add_argument("--language-margin", type=float, default=None,
                        help="stage 1's language margin (None: the paper's shortlist; the policy's default is 0.02)")
    parser.add_argument("--nlist", type=int, default=None, help="faiss inverted lists (default: the index's)")
    parser.add_argument("--nprobe", type=int, default=64,
                        help="faiss lists probed (64, as in the committed runs; the index's default is 128)")
    parser.add_argument("--robot-tasks", type=int, default=40, help="instructions the robot batches are drawn from")
    parser.add_argument("--robot-batches", type=int, default=50, help="robot batches (of the smallest --batches)")
    parser.add_argument("--frames-on-disk", action=argparse.BooleanOptionalAction, default=True,
                        help="memory-map the frames from a .npy, as the feature store does")  # fmt: skip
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
        "machine": f"{cpu_name()} ({'with' if cpu_has_bf16() else 'without'} bf16 matmuls), {os.cpu_count()} CPU cores, "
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
