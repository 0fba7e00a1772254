"""Benchmarks report ratios against a baseline measured in the same run (never asserted)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

_MEDIANS: dict[str, float] = {}
_RATIOS: list[tuple[str, str, str, float | None]] = []
_RATES: list[tuple[str, str, float, float | None]] = []


def record(benchmark, key: str) -> None:
    """Remember ``benchmark``'s median (seconds) under ``key``."""
    stats = getattr(benchmark, "stats", None)
    if stats is not None and getattr(stats, "stats", None) is not None:
        _MEDIANS[key] = stats.stats.median


def record_value(key: str, seconds: float) -> None:
    """Remember a time measured inside the benchmarked call under ``key``."""
    _MEDIANS[key] = seconds


def ratio(name: str, numerator: str, denominator: str, target: float | None = None) -> None:
    """Print ``numerator / denominator`` (of recorded medians) at the end of the test run."""
    _RATIOS.append((name, numerator, denominator, target))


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
            value = _MEDIANS[num] / _MEDIANS[den]
            goal = f" (target {target})" if target is not None else ""
            lines.append(f"  {name}: {value:.3f}{goal}")
    if lines:
        terminalreporter.write_line("benchmark ratios (medians, same run):")
        for line in lines:
            terminalreporter.write_line(line)
