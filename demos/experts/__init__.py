"""Scripted experts, one per task; a task names its expert in its ``TaskSpec``."""

from __future__ import annotations

import importlib
import inspect

from demos.experts.avoiding import AvoidingExpert
from demos.experts.base import ScriptedExpert
from demos.experts.bimanual import CupsNestingExpert, TubesPlacementExpert
from demos.experts.kitchen import KitchenExpert
from demos.experts.metaworld import MetaWorldExpert
from demos.experts.pushing import PushingExpert, SortingExpert


def expert_class(env_id: str) -> type[ScriptedExpert]:
    """The scripted expert class the task ``env_id`` names in its ``TaskSpec.expert``;
    ``ValueError`` when the task names none."""
    from vfp_envs import task_spec

    entry = task_spec(env_id).expert
    if entry is None:
        raise ValueError(
            f"no scripted expert for env id {env_id!r}: its task declares none "
            "(TaskSpec.expert); every vfp/* task has one"
        )
    module, _, name = entry.partition(":")
    cls = importlib.import_module(module)
    for part in name.split("."):
        cls = getattr(cls, part, None)
    if not (isinstance(cls, type) and issubclass(cls, ScriptedExpert)):
        raise ValueError(
            f"TaskSpec.expert={entry!r} of {env_id} names no demos.ScriptedExpert subclass"
        )
    return cls


def make_expert(env_id: str, env_kwargs: dict | None = None) -> ScriptedExpert:
    """Expert for ``env_id`` (made with ``gym.make(env_id, **env_kwargs)``). The env arguments
    the expert's constructor takes (Sorting's ``num_boxes``, Meta-World's ``env_name``) are
    passed on; ``Meta-World/MT1`` is resolved to ``vfp/MetaWorld-v0`` first."""
    from vfp_envs import resolve_env

    env_id, env_kwargs = resolve_env(env_id, env_kwargs)
    cls = expert_class(env_id)
    accepted = inspect.signature(cls).parameters
    return cls(**{k: v for k, v in env_kwargs.items() if k in accepted})


__all__ = [
    "AvoidingExpert",
    "CupsNestingExpert",
    "KitchenExpert",
    "MetaWorldExpert",
    "PushingExpert",
    "ScriptedExpert",
    "SortingExpert",
    "TubesPlacementExpert",
    "expert_class",
    "make_expert",
]
