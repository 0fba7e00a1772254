"""Metrics of the evaluator: Wilson interval, behaviour entropy (D3IL), latency summaries."""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Hashable, Sequence

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n <= 0:
        raise ValueError(f"need at least one trial for a Wilson interval, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes={successes} must lie in 0..n={n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def behaviour_entropy(modes: Sequence[int], num_modes: int) -> float:
    """D3IL's behaviour entropy: H(p) / log(num_modes) over the modes of successful rollouts.

    ``modes`` are the mode ids of successful rollouts (undetermined ones, -1, are ignored).
    0 = one mode only, 1 = all modes equally often. No successful rollout gives 0.
    """
    if num_modes < 2:
        raise ValueError(f"behaviour entropy needs num_modes >= 2, got {num_modes}")
    counts = np.array([c for m, c in Counter(modes).items() if m >= 0], dtype=float)
    if counts.sum() == 0:
        return 0.0
    p = counts / counts.sum()
    return float(-(p * np.log(p)).sum() / math.log(num_modes))


def conditional_behaviour_entropy(
    modes: Sequence[int], contexts: Sequence[Hashable], num_modes: int
) -> float:
    """Mean behaviour entropy over start contexts (D3IL's conditional variant): the entropy of
    the rollouts that started from the same context, averaged over contexts with a success."""
    groups: dict[Hashable, list[int]] = defaultdict(list)
    for mode, context in zip(modes, contexts, strict=True):
        groups[context].append(mode)
    values = [behaviour_entropy(g, num_modes) for g in groups.values() if any(m >= 0 for m in g)]
    return float(np.mean(values)) if values else 0.0


def mutual_information(x: Sequence[int], y: Sequence[int]) -> float:
    """Mutual information (nats) between two discrete label sequences."""
    x, y = np.asarray(x), np.asarray(y)
    if len(x) != len(y) or len(x) == 0:
        raise ValueError(
            f"need two equally long, non-empty label sequences, got {len(x)}, {len(y)}"
        )
    xs, xi = np.unique(x, return_inverse=True)
    ys, yi = np.unique(y, return_inverse=True)
    joint = np.zeros((len(xs), len(ys)))
    np.add.at(joint, (xi, yi), 1.0)
    joint /= joint.sum()
    px, py = joint.sum(1, keepdims=True), joint.sum(0, keepdims=True)
    nz = joint > 0
    return float((joint[nz] * np.log(joint[nz] / (px @ py)[nz])).sum())


def entropy_of(labels: Sequence[int]) -> float:
    """Shannon entropy (nats) of a discrete label sequence."""
    _, counts = np.unique(np.asarray(labels), return_counts=True)
    p = counts / counts.sum()
    return float(-(p * np.log(p)).sum())


def normalised_mutual_information(x: Sequence[int], y: Sequence[int]) -> float:
    """MI / sqrt(H(x) H(y)) in [0, 1]; 0 when either sequence is constant."""
    hx, hy = entropy_of(x), entropy_of(y)
    if hx <= 0 or hy <= 0:
        return 0.0
    return mutual_information(x, y) / math.sqrt(hx * hy)
