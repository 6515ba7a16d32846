"""The interim table of an experiment that is part-way: the runner's own ``summarize`` over the rows finished at the given seeds.

``arvrm-experiment`` writes its table over the seeds finished for every row, which is none while the
first seeds are still going through the rows. This summarises a copy of the config that holds only
the rows whose cells exist at every one of ``--seeds``, with those seeds, into the config's results
directory (``table.md``, ``table.json``, ``success.png``), and says so in the table's first line.
Every cell is checked as the runner checks it.

    python benchmarks/interim_table.py --config_path=src/lerobot_arvrm/configs/experiment/screen_human_branch.json \\
        --seeds 100,101
"""

import argparse
import dataclasses
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    import draccus

    from lerobot_arvrm.experiment import ExperimentConfig, cell_path, summarize

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config_path", required=True, help="the experiment's config")
    parser.add_argument("--seeds", required=True, help="the seeds to summarise (comma list)")
    args, overrides = parser.parse_known_args()
    cfg = draccus.parse(ExperimentConfig, args=[f"--config_path={args.config_path}", *overrides])
    seeds = [int(s) for s in args.seeds.split(",")]
    done = [r for r in cfg.rows if all(cell_path(cfg.results, r.name, s, *u).is_file() for s in seeds for u in cfg.eval_units(s))]
    if not any(r.name == cfg.baseline for r in done):
        raise SystemExit(f"the baseline {cfg.baseline!r} is not finished at seeds {seeds}: no interim table")
    summarize(dataclasses.replace(cfg, rows=done, seeds=seeds))
    table = cfg.results / "table.md"
    title, blank, rest = table.read_text().split("\n", 2)
    note = (f"Interim: the rows finished at seeds {seeds} ({', '.join(r.name for r in done)}) of the config's "
            f"{len(cfg.rows)} rows x seeds {cfg.seeds}; summarised over those rows and seeds alone "
            "(`summarize` of a copy of the config with them; benchmarks/interim_table.py).")  # fmt: skip
    table.write_text("\n".join([title, blank, note, "", rest]))
    print(table.read_text())


if __name__ == "__main__":
    main()
