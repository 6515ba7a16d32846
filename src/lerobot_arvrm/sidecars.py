"""``arvrm-carry-sidecars``: the ``meta/arvrm_*.json`` files of a dataset, re-derived for an edited copy.

``arvrm-convert-human`` writes ``meta/arvrm_human.json`` and ``arvrm-collect-metaworld``
``meta/arvrm_collect.json``: how the data was made (source clips or seeds, settings, skips). Nothing
needs them to train, retrieve or view, but LeRobot's dataset tools (``lerobot-edit-dataset``:
``delete_episodes``, ``split``, ...) write only LeRobot's own ``meta/`` files, so an edited copy has
none. This re-derives them from the two datasets:

* each episode of the edited dataset is matched to the source episode with the same frame values
  (every feature except images, videos and LeRobot's index columns), so per-episode entries follow
  their episodes however the edit renumbered them (``source_episode_index`` says from where);
* an entry's ``task`` is re-read from the edited dataset (``modify_tasks`` changes it in place: pass
  the same directory as source and edited dataset);
* the source's ``fingerprint`` moves into ``edited_from`` (a list, oldest edit first): an edited
  dataset is not the output of the recorded arguments, so a rerun of the command that made the
  source refuses it instead of taking it as complete.

A merged dataset (episodes of several sources) is refused: its episodes match no single source.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections import defaultdict, deque
from pathlib import Path

import numpy as np

from .resumable import SIDECAR_GLOB, atomic_write_json

__all__ = ["SidecarError", "carry_sidecars", "episode_digests", "main"]

# LeRobot's bookkeeping columns: renumbered by edits, so they cannot identify an episode.
_INDEX_COLUMNS = ("index", "episode_index", "frame_index", "task_index")


class SidecarError(ValueError):
    """A user-facing error: no sidecars to carry, or episodes without a source episode."""


def _parquet_files(root: Path, part: str) -> list[Path]:
    files = sorted((root / part).rglob("*.parquet"))
    if not files:
        raise SidecarError(f"{root / part}: no parquet files; pass a LeRobotDataset v3 directory")
    return files


def episode_digests(root: Path) -> list[str]:
    """Per episode (in episode order): a digest of its frame values, the same after any edit."""
    import pandas as pd

    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    columns = sorted(
        k for k, f in features.items() if f["dtype"] not in ("image", "video", "string") and k not in _INDEX_COLUMNS
    )
    frames = pd.concat(pd.read_parquet(p, columns=["index", "episode_index", *columns]) for p in _parquet_files(root, "data"))
    digests = []
    for _, rows in frames.sort_values("index").groupby("episode_index", sort=True):
        digest = hashlib.sha1()
        for column in columns:
            values = np.ascontiguousarray(np.stack(rows[column].to_numpy()))
            digest.update(f"{column}{values.dtype}{values.shape}".encode())
            digest.update(values.tobytes())
        digests.append(digest.hexdigest())
    return digests


def _episode_tasks(root: Path) -> list[str]:
    import pandas as pd

    episodes = pd.concat(pd.read_parquet(p, columns=["episode_index", "tasks"]) for p in _parquet_files(root, "meta/episodes"))
    return [tasks[0] for tasks in episodes.sort_values("episode_index")["tasks"]]


def carry_sidecars(source: Path, edited: Path) -> list[Path]:
    """Write ``edited/meta/arvrm_*.json`` from ``source``'s (see the module doc); returns the files."""
    source, edited = Path(source).resolve(), Path(edited).resolve()
    sidecars = sorted((source / "meta").glob(SIDECAR_GLOB))
    if not sidecars:
        raise SidecarError(f"{source / 'meta'} has no {SIDECAR_GLOB}: pass the dataset the edit started from")
    by_digest: dict[str, deque[int]] = defaultdict(deque)
    for index, digest in enumerate(episode_digests(source)):
        by_digest[digest].append(index)  # identical episodes: matched in order
    mapping = []
    for index, digest in enumerate(episode_digests(edited)):
        if not by_digest[digest]:
            raise SidecarError(
                f"episode {index} of {edited} matches no episode of {source}: pass the dataset it was "
                "edited from (a merge of several datasets has no single source)"
            )
        mapping.append(by_digest[digest].popleft())
    tasks = _episode_tasks(edited)
    written = []
    for path in sidecars:
        info = json.loads(path.read_text())
        carried = {k: v for k, v in info.items() if k not in ("fingerprint", "episodes", "edited_from")}
        step = {"root": str(source)} | ({"fingerprint": info["fingerprint"]} if "fingerprint" in info else {})
        carried["edited_from"] = [*info.get("edited_from", []), step]
        carried["episodes"] = []
        for new, old in enumerate(mapping):
            entry = {**info["episodes"][old], "episode_index": new, "source_episode_index": old}
            if "task" in entry:
                entry["task"] = tasks[new]
            carried["episodes"].append(entry)
        atomic_write_json(edited / "meta" / path.name, carried)
        written.append(edited / "meta" / path.name)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="arvrm-carry-sidecars", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--source", type=Path, required=True, help="the dataset directory the edit started from")
    parser.add_argument("edited", type=Path, nargs="+", help="edited dataset directories (e.g. each split)")
    args = parser.parse_args(argv)
    try:
        for edited in args.edited:
            for path in carry_sidecars(args.source, edited):
                print(path)
    except (SidecarError, OSError) as e:
        print(f"arvrm-carry-sidecars: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
