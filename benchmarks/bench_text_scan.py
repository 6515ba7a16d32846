"""Stage 1's exact text scan alone: the fp32 scan (the reference) against the int8 scan
(``retrieval.text_index.ExactTexts``), side by side in one process, at the paper's scale.

U unit texts of D_l dimensions (random), B queries; each row is ``ExactTexts.candidates`` (the scan, its ceiling and top-k
proposals), interleaved over ``--repeats`` rounds, medians. Also fbgemm's int8 matmul alone per
number of input rows (the grid row included), which is why the int8 scan calls it with at most
``INT8_QUERIES`` queries at a time.

    python benchmarks/bench_text_scan.py [--texts 505000] [--dim 384] [--batches 8 64] [--out benchmarks/results]

Writes ``text_scan.md`` and ``text_scan.json``.
"""

import argparse
import json
import os
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from provenance import cpu_name

from lerobot_arvrm.retrieval.text_index import INT8_QUERIES, ExactTexts


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--texts", type=int, default=505_000, help="searchable texts (505k of 800k hold frames in retrieval_8m)")
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--batches", type=int, nargs="+", default=[8, 64])
    parser.add_argument("--k", type=int, default=126, help="texts asked for (the margin's first request at 8M frames)")
    parser.add_argument("--rows", type=int, nargs="+", default=[5, 9, 17, 33, 65])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args()
    load_before = os.getloadavg()
    g = torch.Generator().manual_seed(0)
    texts = F.normalize(torch.randn(args.texts, args.dim, generator=g), dim=1)
    searchable = torch.ones(args.texts, dtype=torch.bool)
    scans = {name: ExactTexts(texts, searchable, scan=name) for name in ("fp32", "int8")}
    rows = []
    for batch in args.batches:
        queries = F.normalize(torch.randn(batch, args.dim, generator=g), dim=1)
        times = {name: [] for name in scans}
        for name, scan in scans.items():
            scan.candidates(queries, args.k, 0)  # warm-up (builds the int8 copy)
        for _ in range(args.repeats):
            for name, scan in scans.items():
                times[name].append(timed(lambda: scan.candidates(queries, args.k, 0)) / batch)
        bound = float(scans["int8"]._int8_scores(queries)[1].mean())
        for name in scans:
            rows.append({"batch": batch, "scan": name, "ms_per_query": statistics.median(times[name]),
                         "error_bound": bound if name == "int8" else 0.0})  # fmt: skip
    packed = scans["int8"]._int8.packed
    per_row = []
    for n in args.rows:
        x = torch.randn(n, args.dim, generator=g).clamp(-1, 63 / 64)
        torch.ops.quantized.linear_dynamic(x, packed, True)
        ms = statistics.median(timed(lambda: torch.ops.quantized.linear_dynamic(x, packed, True)) for _ in range(args.repeats))
        per_row.append({"rows": n, "ms": ms, "ms_per_row": ms / n})
    result = {
        "command": shlex.join(["python", "benchmarks/bench_text_scan.py", *sys.argv[1:]]),
        "machine": f"{cpu_name()}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads)",
        "load_before": load_before, "load_after": os.getloadavg(), "int8_queries_per_call": INT8_QUERIES,
        "scans": rows, "int8_matmul_rows": per_row,
    }  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "text_scan.json").write_text(json.dumps(result, indent=2))
    lines = [
        f"# Stage 1's exact text scan: fp32 against int8, {args.texts:,} texts x {args.dim}",
        "",
        f"`{result['command']}`. {result['machine']}. Load average before {[round(x, 2) for x in load_before]}, "
        f"after {[round(x, 2) for x in result['load_after']]}. Medians of {args.repeats} interleaved rounds.",
        "",
        "| batch | scan | ms per query | x fp32 | mean error bound of the ceiling |",
        "|---:|---|---:|---:|---:|",
        *[f"| {r['batch']} | {r['scan']} | {r['ms_per_query']:.2f} | "
          f"{next(q['ms_per_query'] for q in rows if q['batch'] == r['batch'] and q['scan'] == 'fp32') / r['ms_per_query']:.2f} | "
          f"{r['error_bound']:.4f} |" for r in rows],  # fmt: skip
        "",
        f"fbgemm's int8 matmul alone, per number of input rows (the int8 scan sends {INT8_QUERIES} queries and its grid row):",
        "",
        "| rows | ms | ms per row |",
        "|---:|---:|---:|",
        *[f"| {r['rows']} | {r['ms']:.1f} | {r['ms_per_row']:.2f} |" for r in per_row],
        "",
    ]
    (args.out / "text_scan.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
