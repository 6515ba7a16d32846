"""``arvrm-config``: the path of a ``--config_path`` file that ships inside the package.

The JSON configs live in the package (``lerobot_arvrm/configs/policy/*.json`` for
``lerobot-train``, ``lerobot_arvrm/configs/env/*.json`` for ``lerobot-eval``,
``lerobot_arvrm/configs/experiment/*.json`` for ``arvrm-experiment``), so a wheel install has
them too; a source checkout links them at its root as ``configs/``. LeRobot's ``--config_path``
takes a file path, so::

    lerobot-train --config_path="$(arvrm-config arvrm_small_cpu)" --dataset.repo_id=...
    arvrm-config --list    # every config with its path
"""

from __future__ import annotations

import argparse
import importlib.resources
import sys
from pathlib import Path

__all__ = ["config_names", "config_path", "main"]

KINDS = ("policy", "env", "experiment")


def _configs_dir() -> Path:
    # Installed packages (wheel or editable) are directories on disk, so the resource is a real
    # path that LeRobot's parser can open.
    return Path(str(importlib.resources.files("lerobot_arvrm") / "configs"))


def config_names() -> dict[str, Path]:
    """Every shipped config: name (file stem, unique across kinds) -> path."""
    return {p.stem: p for kind in KINDS for p in sorted((_configs_dir() / kind).glob("*.json"))}


def config_path(name: str) -> Path:
    """The path of a shipped config: ``arvrm_small_cpu``, ``arvrm_small_cpu.json`` or ``policy/arvrm_small_cpu.json``."""
    stem = Path(name).stem
    configs = config_names()
    if stem not in configs:
        raise KeyError(f"no shipped config {name!r}; the configs are {', '.join(configs)} (arvrm-config --list)")
    return configs[stem]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="arvrm-config", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("name", nargs="?", help="a config name, e.g. arvrm_small_cpu or metaworld_mt10")
    parser.add_argument("--list", action="store_true", help="list every shipped config with its path")
    args = parser.parse_args(argv)
    if args.list or args.name is None:
        for name, path in config_names().items():
            print(f"{name}\t{path}")
        return 0
    try:
        print(config_path(args.name))
    except KeyError as e:
        print(f"arvrm-config: {e.args[0]}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
