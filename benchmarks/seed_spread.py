"""How far apart are the training seeds of one row? Across-seed spread of cell success, against binomial noise.

For every (row, task) of one or more experiment results directories (``<results>/cells/<row>/seed<N>/<task>.json``,
the runner's cells, older ones included: only ``row``, ``seed``, ``task`` and ``successes`` are read), over the
seeds that have the cell: the mean success rate p, the standard deviation of the seeds' rates (ddof 1), and the
standard deviation that the episodes alone would give if every seed trained the same policy,
sqrt(p (1 - p) / n) for n episodes per cell. Their ratio is the training-seed noise in units of
episode noise: 1 means seeds agree as well as a coin can, and the larger it is, the more seeds a
comparison of two rows needs (it is why the issue asks that seeds pair).

    python benchmarks/seed_spread.py --results benchmarks/results/ladder --name seed_spread_ladder
    python benchmarks/seed_spread.py --results benchmarks/results/screen_human_branch --name seed_spread_screen

Writes ``benchmarks/results/<name>.{md,json}``.
"""

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def read_cells(results: list[Path]) -> dict[tuple[str, str], dict[int, list[bool]]]:
    """(row, task) -> {seed: successes}; a (row, seed, task) found in two directories is an error."""
    cells: dict[tuple[str, str], dict[int, list[bool]]] = {}
    for root in results:
        for path in sorted(root.glob("cells/*/seed*/*.json")):
            cell = json.loads(path.read_text())
            seeds = cells.setdefault((cell["row"], cell["task"]), {})
            if cell["seed"] in seeds:
                raise SystemExit(f"{path}: {cell['row']}/seed{cell['seed']}/{cell['task']} is in two results directories")
            seeds[cell["seed"]] = [bool(x) for x in cell["successes"]]
    return cells


def spread(cells: dict[tuple[str, str], dict[int, list[bool]]]) -> list[dict]:
    rows = []
    for (row, task), by_seed in cells.items():
        rates = [sum(s) / len(s) for s in by_seed.values()]
        n = statistics.mean(len(s) for s in by_seed.values())
        p = statistics.mean(rates)
        seed_sd = statistics.stdev(rates) if len(rates) > 1 else None
        binomial_sd = math.sqrt(p * (1 - p) / n)
        rows.append({"row": row, "task": task, "seeds": sorted(by_seed), "episodes": int(n), "success": p,
                     "successes_by_seed": [sum(by_seed[s]) for s in sorted(by_seed)], "seed_sd": seed_sd,
                     "binomial_sd": binomial_sd,
                     "ratio": seed_sd / binomial_sd if seed_sd is not None and binomial_sd > 0 else None})  # fmt: skip
    return rows


def markdown(rows: list[dict], command: str) -> str:
    lines = [
        "# Across-seed spread of cell success",
        "",
        f"Command: `{command}`. Per (row, task): the seeds' success rates, their standard deviation (ddof 1) and "
        "the binomial standard deviation sqrt(p(1-p)/n) that the episodes alone would give; ratio = seed SD / "
        "binomial SD, and its square, the variance ratio ('-': one seed, or every episode alike).",
        "",
        "| row | task | seeds | successes by seed | mean success | seed SD | binomial SD | ratio | variance ratio |",
        "|---|---|---|---|---:|---:|---:|---:|---:|",
    ]
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    for r in rows:
        n = r["episodes"]
        lines.append(
            f"| {r['row']} | {r['task']} | {', '.join(map(str, r['seeds']))} | "
            f"{', '.join(f'{k}/{n}' for k in r['successes_by_seed'])} | {r['success']:.2f} | "
            f"{fmt(r['seed_sd'], '.3f')} | {r['binomial_sd']:.3f} | {fmt(r['ratio'], '.1f')} | "
            f"{fmt(None if r['ratio'] is None else r['ratio'] ** 2, '.1f')} |"
        )
    ratios = [r["ratio"] for r in rows if r["ratio"] is not None]
    if ratios:
        lines += ["", f"Median ratio over the {len(ratios)} (row, task) pairs with two or more seeds: "
                  f"{statistics.median(ratios):.1f} (range {min(ratios):.1f}-{max(ratios):.1f})."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, action="append", required=True, help="a results directory (repeatable)")
    parser.add_argument("--name", required=True, help="the report's file names under benchmarks/results/")
    args = parser.parse_args()
    rows = spread(read_cells(args.results))
    command = "python " + " ".join(sys.argv)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps({"command": command, "rows": rows}, indent=1))
    (RESULTS / f"{args.name}.md").write_text(markdown(rows, command))


if __name__ == "__main__":
    main()
