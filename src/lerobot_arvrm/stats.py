"""Confidence intervals and sample-size statements for the experiment runner (``experiment.py``).

* A cell (one row, training seed and task) is ``n`` Bernoulli episodes: Wilson's 95% score
  interval of its success rate.
* A row's mean over seeds and tasks: a two-level bootstrap, resampling the training seeds with
  replacement and, within each chosen (seed, task) cell, its episodes with replacement; the 95%
  interval is the 2.5/97.5 percentiles of the resampled means.
* The paired difference of two rows: the same resampling applied to both rows at once (the same
  seeds and the same episode positions, i.e. the same eval seeds), so what the rows share cancels.
* The smallest detectable difference: the two-sided two-proportion z-test at alpha 0.05 and 80%
  power with ``n`` episodes per row, around the baseline's success rate. It counts episodes as
  independent, so it ignores the variation between training seeds: a lower bound.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["Z95", "bootstrap_mean", "bootstrap_paired_difference", "detectable_difference", "wilson"]

Z95 = 1.959963984540054  # the standard normal's 97.5th percentile
Z80 = 0.8416212335729143  # its 80th percentile (80% power)

# cells[seed][task] = per-episode values (success 0/1 or held-out MSE) of one row.
Cells = Sequence[Sequence[Sequence[float]]]


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval of a binomial proportion ``successes / n``."""
    if n <= 0:
        raise ValueError("a Wilson interval needs at least one episode")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _resampled_means(rows: Sequence[Cells], draws: int, seed: int) -> np.ndarray:
    """(draws, len(rows)) row means over resampled seeds and episodes, the same draw for every row."""
    rng = np.random.default_rng(seed)
    arrays = [[[np.asarray(ep, dtype=float) for ep in per_seed] for per_seed in row] for row in rows]
    n_seeds = len(arrays[0])
    out = np.empty((draws, len(rows)))
    for d in range(draws):
        seeds = rng.integers(0, n_seeds, n_seeds)
        # One episode draw per (seed slot, task), applied to every row: paired by eval seed.
        picks = [[rng.integers(0, len(cell), len(cell)) for cell in arrays[0][s]] for s in seeds]
        for r, row in enumerate(arrays):
            out[d, r] = np.mean([row[s][t][pick].mean() for s, slot in zip(seeds, picks) for t, pick in enumerate(slot)])
    return out


def bootstrap_mean(cells: Cells, draws: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high): the row mean over seeds and tasks and its 95% bootstrap interval."""
    means = _resampled_means([cells], draws, seed)[:, 0]
    point = float(np.mean([np.mean(ep) for per_seed in cells for ep in per_seed]))
    low, high = np.percentile(means, [2.5, 97.5])
    return point, float(low), float(high)


def bootstrap_paired_difference(row: Cells, base: Cells, draws: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """(mean(row) - mean(base), low, high), resampling both rows' seeds and episodes together."""
    for a, b in ((row, base), *zip(row, base)):
        if len(a) != len(b):
            raise ValueError("paired rows need the same seeds, tasks and episodes per cell")
    means = _resampled_means([row, base], draws, seed)
    diffs = means[:, 0] - means[:, 1]
    point = float(np.mean([np.mean(ep) for s in row for ep in s]) - np.mean([np.mean(ep) for s in base for ep in s]))
    low, high = np.percentile(diffs, [2.5, 97.5])
    return point, float(low), float(high)


def detectable_difference(p0: float, n: int) -> float:
    """Smallest |p1 - p0| that a two-sided two-proportion z-test (alpha 0.05) finds with 80% power,
    ``n`` independent episodes per row. Of the upward and the downward solution, the larger (a
    difference of that size is detectable in either direction); a direction with no solution
    (too close to 0 or 1) is left out, and nan when neither has one."""
    if n <= 0:
        raise ValueError("n must be positive")

    def margin(p1: float) -> float:  # > 0: detectable with 80% power
        pbar = (p0 + p1) / 2
        need = Z95 * math.sqrt(2 * pbar * (1 - pbar) / n) + Z80 * math.sqrt((p0 * (1 - p0) + p1 * (1 - p1)) / n)
        return abs(p1 - p0) - need

    found = []
    for end in (1.0, 0.0):
        if margin(end) < 0:
            continue
        near, far = p0, end  # the margin grows monotonically away from p0: bisect for its zero
        for _ in range(60):
            mid = (near + far) / 2
            near, far = (mid, far) if margin(mid) < 0 else (near, mid)
        found.append(abs(far - p0))
    return max(found) if found else float("nan")
