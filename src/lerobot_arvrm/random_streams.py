"""Random streams of their own, so that one training seed pairs the rows of an experiment.

A module built, or a random choice made, from the global stream would change with everything drawn
before it: a row that builds one more module, or draws dropout masks for its human windows, would
start its state head elsewhere and draw every later mask differently. Each of these draws from a
stream seeded from (the process's seed, a name) instead (docs/design.md, "Seeds that pair").
"""

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager

import torch


def stream_seed(name: str) -> int:
    """A seed derived from the process's seed (``torch.initial_seed()``: lerobot-train's ``--seed``)
    and ``name``."""
    digest = hashlib.sha256(f"{torch.initial_seed()}/{name}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@contextmanager
def own_random_stream(name: str) -> Iterator[None]:
    """Build the modules inside from a random stream of their own (``stream_seed(name)``) and leave
    the global stream where it was.

    So one training seed gives a module the same initial weights in every row that has it, whatever
    that row builds before it (no pretraining lacks the keypoint modules, full AR-VRM adds the
    analogical map), and building the core draws nothing from the global stream, which draws the
    robot windows' dropout masks and random shifts in training.
    """
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(stream_seed(name))
        yield


@contextmanager
def drawing_from(generator: torch.Generator, device: torch.device) -> Iterator[None]:
    """Random draws inside (dropout masks, on CPU or ``device``) come from a stream seeded by
    ``generator``'s next draw, and the global stream is left where it was."""
    seed = int(torch.randint(2**62, (), generator=generator))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        yield
