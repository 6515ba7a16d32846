"""Processes below a process, from /proc (Linux): what a killed job leaves running."""

import contextlib
from pathlib import Path


def _stat_fields(pid: int) -> list[str]:
    # after the ")" closing the command name, which may itself hold spaces and parentheses
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def parent(pid: int) -> int | None:
    try:
        return int(_stat_fields(pid)[1])
    except OSError:
        return None


def alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped, is not)."""
    try:
        return _stat_fields(pid)[0] != "Z"
    except OSError:
        return False


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid``: children, grandchildren, ..."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            parents[int(stat.parent.name)] = int(_stat_fields(int(stat.parent.name))[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, p in parents.items() if p in frontier} - found
        found |= frontier
    return found


def children(pid: int) -> set[int]:
    return {p for p in descendants(pid) if parent(p) == pid}
