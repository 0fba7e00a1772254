"""Scripted experts, one per task, looked up by env id."""

from __future__ import annotations

import inspect

from demos.experts.avoiding import AvoidingExpert
from demos.experts.base import ScriptedExpert
from demos.experts.bimanual import CupsNestingExpert, TubesPlacementExpert
from demos.experts.kitchen import KitchenExpert
from demos.experts.metaworld import MetaWorldExpert
from demos.experts.pushing import PushingExpert, SortingExpert

#: env id -> expert class
EXPERTS: dict[str, type[ScriptedExpert]] = {
    cls.env_id: cls
    for cls in (
        AvoidingExpert,
        PushingExpert,
        SortingExpert,
        KitchenExpert,
        MetaWorldExpert,
        CupsNestingExpert,
        TubesPlacementExpert,
    )
}


def make_expert(env_id: str, env_kwargs: dict | None = None) -> ScriptedExpert:
    """Expert for ``env_id`` (made with ``gym.make(env_id, **env_kwargs)``); ``ValueError``
    listing the ids that have one otherwise. The env arguments the expert's constructor takes
    (Sorting's ``num_boxes``, Meta-World's ``env_name``) are passed on; ``Meta-World/MT1`` is
    resolved to ``vfp/MetaWorld-v0`` first."""
    from vfp_envs import resolve_env

    env_id, env_kwargs = resolve_env(env_id, env_kwargs)
    try:
        cls = EXPERTS[env_id]
    except KeyError:
        raise ValueError(
            f"no scripted expert for env id {env_id!r}; experts exist for {sorted(EXPERTS)}"
        ) from None
    accepted = inspect.signature(cls).parameters
    return cls(**{k: v for k, v in env_kwargs.items() if k in accepted})


__all__ = [
    "AvoidingExpert",
    "CupsNestingExpert",
    "EXPERTS",
    "KitchenExpert",
    "MetaWorldExpert",
    "PushingExpert",
    "ScriptedExpert",
    "SortingExpert",
    "TubesPlacementExpert",
    "make_expert",
]
