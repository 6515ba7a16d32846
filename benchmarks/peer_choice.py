"""The peer screen's choice (docs/evaluation.md, "Peers at their best"): reads the screen's cells
and writes ``CHOSEN.md`` beside them, by the rule written before any cell of the screen.

1. Families: the ACT rows and the Diffusion rows trained at the config's steps (not a row with
   steps of its own), ACT executing its whole chunk (``n_action_steps`` = ``chunk_size``).
2. In a family the candidates are the rows within ``SUCCESS_BAND`` successes of its best (of all
   its episodes, every task); of them the lowest mean held-out action MSE wins; an equal MSE goes
   to the row listed first in the config.
3. ACT's ``n_action_steps``: the row executing a quarter of chunk 20 (``EXECUTING_PART``) against
   its twin executing all 20 (same training settings). With ``SUCCESS_BAND`` or more successes
   more, the table's ACT executes ceil(chunk / 4) actions of its chosen chunk; otherwise all.
4. Steps at arvrm's wall-clock: those ``benchmarks/bench_peer_wallclock.py`` measures for the
   chosen row against the reference row, all trained in turns in one run (the screen's cells were
   trained at different loads, so their minutes do not give the ratio); ``CHOSEN.md`` gives the command.
5. A family with no success in any of its rows keeps its lowest-MSE row, and ``CHOSEN.md`` says so.

    .venv/bin/python benchmarks/peer_choice.py --config_path=src/lerobot_arvrm/configs/experiment/peer_screen.json

It reads the cells of every finished seed of the config and refuses an unfinished screen.
"""

import math
import sys
from pathlib import Path

import draccus

from lerobot_arvrm.experiment import ExperimentConfig, cell_path, finished_seeds, read_cell

SUCCESS_BAND = 3
EXECUTING_PART = ("ACT, chunk 20 executing 5, 256 wide, lr 1e-4", "ACT, chunk 20, 256 wide, lr 1e-4")
FAMILIES = {"act": "ACT", "diffusion": "Diffusion"}


def flag(row, name: str) -> str | None:
    values = [f.split("=", 1)[1] for f in row.flags if f.startswith(f"--policy.{name}=")]
    return values[-1] if values else None


def measured(cfg: ExperimentConfig, seeds: list[int]) -> dict[str, dict]:
    """{row: successes, episodes, mean held-out MSE, training minutes (mean over seeds), checkpoints}."""
    out = {}
    for row in cfg.rows:
        cells = [read_cell(cell_path(cfg.results, row.name, seed, task)) for seed in seeds for task in cfg.eval_task_list()]
        mse = [m for c in cells for m in c["heldout_mse"]]
        minutes = {c["seed"]: c["minutes"]["training"] for c in cells}
        out[row.name] = {"successes": sum(sum(c["successes"]) for c in cells), "episodes": sum(len(c["successes"]) for c in cells),
                         "mse": sum(mse) / len(mse), "training_minutes": sum(minutes.values()) / len(minutes),
                         "checkpoints": sorted({c["checkpoint"] for c in cells})}  # fmt: skip
    return out


def choose(cfg: ExperimentConfig, results: dict[str, dict]) -> list[str]:
    lines = [f"# The peer screen's choice\n\nBy `benchmarks/peer_choice.py` (its docstring is the rule), from the cells of "
             f"{cfg.results}.\n"]  # fmt: skip
    chosen_rows = []
    for policy, family in FAMILIES.items():
        rows = [r for r in cfg.rows if r.policy == policy and not r.steps and r.name != EXECUTING_PART[0]]
        if not rows:
            continue
        best = max(results[r.name]["successes"] for r in rows)
        candidates = [r for r in rows if results[r.name]["successes"] >= best - SUCCESS_BAND]
        chosen = min(candidates, key=lambda r: results[r.name]["mse"])  # min keeps the first of equals
        lines += [f"## {family}", "", "| row | successes | held-out MSE | training, min (as the cell records) | candidate |", "|---|---:|---:|---:|---|"]
        lines += [f"| {r.name} | {results[r.name]['successes']}/{results[r.name]['episodes']} | {results[r.name]['mse']:.4f} | "
                  f"{results[r.name]['training_minutes']:.1f} | {'yes' if r in candidates else 'no'} |" for r in rows]  # fmt: skip
        lines += ["", f"**Chosen: {chosen.name}** (flags `{' '.join(chosen.flags)}`)."]
        if best == 0:
            lines.append(f"No {family} row succeeded on any episode: the table keeps this row with its held-out MSE and a "
                         "note on what it would need.")  # fmt: skip
        if policy == "act":
            part, whole = (results[name] for name in EXECUTING_PART)
            chunk = int(flag(chosen, "chunk_size"))
            executes = math.ceil(chunk / 4) if part["successes"] >= whole["successes"] + SUCCESS_BAND else chunk
            lines.append(f"Executing 5 of 20: {part['successes']} successes, all 20: {whole['successes']}; so the table's ACT "
                         f"executes {executes} of its {chunk} actions per chunk.")  # fmt: skip
            if part["checkpoints"] != whole["checkpoints"]:
                lines.append("The two were trained into different weights, so that comparison also holds training noise.")
        chosen_rows.append(chosen.name)
        lines.append("")
    quoted = " ".join(f'"{name}"' for name in [cfg.baseline, *chosen_rows])
    lines += [f"At {cfg.baseline}'s wall-clock: the steps `benchmarks/bench_peer_wallclock.py --config_path=<this config> "
              f"--rows {quoted}` measures (rule 4).", ""]  # fmt: skip
    return lines


def main(argv: list[str] | None = None) -> None:
    cfg = draccus.parse(ExperimentConfig, args=sys.argv[1:] if argv is None else argv)
    cfg.validate()
    seeds = finished_seeds(cfg)
    if seeds != cfg.seeds:
        raise SystemExit(f"the screen has finished seeds {seeds} of {cfg.seeds}: run it to the end first (arvrm-experiment)")
    text = "\n".join(choose(cfg, measured(cfg, seeds)))
    Path(cfg.results, "CHOSEN.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
