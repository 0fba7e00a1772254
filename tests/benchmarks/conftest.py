"""Benchmarks report ratios against a baseline measured in the same run (never asserted).

A ratio prints the quotient of two medians and, in brackets, of two minima. Ratios that must be
stable come from :func:`interleave`, which times the compared calls in alternation, round after
round, so that a change of the machine's load hits both sides alike; for those the ratio is
also taken round by round (the two times of one round) and the median of these paired ratios
is printed with their interquartile range: a load change that lasts longer than a round
cancels in its own round's ratio instead of shifting one side's median.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

_MEDIANS: dict[str, float] = {}
_MINS: dict[str, float] = {}
_ROUNDS: dict[str, list[float]] = {}
_RATIOS: list[tuple[str, str, str, float | None]] = []
_RATES: list[tuple[str, str, float, float | None]] = []


def record(benchmark, key: str) -> None:
    """Remember ``benchmark``'s median and minimum (seconds) under ``key``."""
    stats = getattr(benchmark, "stats", None)
    if stats is not None and getattr(stats, "stats", None) is not None:
        _MEDIANS[key] = stats.stats.median
        _MINS[key] = stats.stats.min


def record_value(key: str, seconds: float, minimum: float | None = None) -> None:
    """Remember a time measured inside the benchmarked call under ``key``."""
    _MEDIANS[key] = seconds
    _MINS[key] = seconds if minimum is None else minimum


def interleave(calls: dict[str, Callable[[], object]], rounds: int, warmup: int = 2) -> None:
    """Time every call of ``calls`` once per round, in an order rotated each round, and record
    each key's median and minimum over the rounds."""
    names = list(calls)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(warmup + rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            start = time.perf_counter()
            calls[name]()
            if r >= warmup:
                times[name].append(time.perf_counter() - start)
    for name, values in times.items():
        record_value(name, float(np.median(values)), float(np.min(values)))
        _ROUNDS[name] = values


def ratio(name: str, numerator: str, denominator: str, target: float | None = None) -> None:
    """Print ``numerator / denominator`` (of recorded medians) at the end of the test run."""
    _RATIOS.append((name, numerator, denominator, target))


def paired_ratios(numerator: str, denominator: str) -> np.ndarray | None:
    """Round-by-round ``numerator / denominator`` of two keys timed in the same
    :func:`interleave` rounds; None when they were not."""
    a, b = _ROUNDS.get(numerator), _ROUNDS.get(denominator)
    if a is None or b is None or len(a) != len(b):
        return None
    return np.asarray(a) / np.asarray(b)


def rate(name: str, key: str, per_call: float, target: float | None = None) -> None:
    """Print ``per_call / median`` of ``key`` (e.g. env steps per second) at the end."""
    _RATES.append((name, key, per_call, target))


def pytest_terminal_summary(terminalreporter):
    lines = []
    for name, key, per_call, target in _RATES:
        if key in _MEDIANS:
            goal = f" (target >= {target:g})" if target is not None else ""
            lines.append(f"  {name}: {per_call / _MEDIANS[key]:.0f}{goal}")
    for name, num, den, target in _RATIOS:
        if num in _MEDIANS and den in _MEDIANS:
            value, low = _MEDIANS[num] / _MEDIANS[den], _MINS[num] / _MINS[den]
            goal = f" (target {target})" if target is not None else ""
            paired = paired_ratios(num, den)
            if paired is not None:
                q1, med, q3 = np.percentile(paired, [25, 50, 75])
                pairs = f"; paired {med:.3f} (IQR {q1:.3f}-{q3:.3f})"
            else:
                pairs = ""
            lines.append(f"  {name}: {value:.3f} [min {low:.3f}]{pairs}{goal}")
    if lines:
        terminalreporter.write_line("benchmark ratios (medians [minima], same run):")
        for line in lines:
            terminalreporter.write_line(line)
