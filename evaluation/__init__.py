"""evaluation: rollouts, metrics, comparison tables, plots, and the ``vfp`` CLI.

>>> result = evaluation.evaluate("runs/vfp", "vfp/Avoiding-v0", n_episodes=100, seed=0)
>>> report = evaluation.compare(evaluation.CompareConfig(env_id="vfp/Avoiding-v0"))
"""

from __future__ import annotations

from evaluation.compare import CompareConfig, CompareReport, compare
from evaluation.evaluate import EvalResult, ExpertAgent, evaluate
from evaluation.quickstart import quickstart

__all__ = [
    "CompareConfig",
    "CompareReport",
    "EvalResult",
    "ExpertAgent",
    "compare",
    "evaluate",
    "quickstart",
]
