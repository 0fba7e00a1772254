"""demos: scripted experts, Minari dataset writing, and training windows.

>>> summary = demos.generate_dataset("vfp/Avoiding-v0", n_episodes=200, seed=0)
>>> ds = demos.SequenceDataset("vfp/avoiding/scripted-v0", n_obs_steps=2, horizon=16)
"""

from __future__ import annotations

from demos.ambiguity import AmbiguityReport, ambiguity, plot_ambiguity
from demos.dataset import SequenceDataset, load_minari
from demos.experts import AvoidingExpert, ScriptedExpert, expert_class, make_expert
from demos.rollout import Episode, run_expert_episode
from demos.writer import (
    GenerationSummary,
    dataset_path,
    datasets_root,
    default_dataset_id,
    ensure_dataset,
    generate_dataset,
    write_dataset,
)

__all__ = [
    "AmbiguityReport",
    "AvoidingExpert",
    "Episode",
    "GenerationSummary",
    "ScriptedExpert",
    "SequenceDataset",
    "ambiguity",
    "dataset_path",
    "datasets_root",
    "default_dataset_id",
    "ensure_dataset",
    "expert_class",
    "generate_dataset",
    "load_minari",
    "make_expert",
    "plot_ambiguity",
    "run_expert_episode",
    "write_dataset",
]
