"""Scripted experts, one per task, looked up by env id."""

from __future__ import annotations

from demos.experts.avoiding import AvoidingExpert
from demos.experts.base import ScriptedExpert
from demos.experts.kitchen import KitchenExpert
from demos.experts.pushing import PushingExpert, SortingExpert

#: env id -> expert class
EXPERTS: dict[str, type[ScriptedExpert]] = {
    cls.env_id: cls for cls in (AvoidingExpert, PushingExpert, SortingExpert, KitchenExpert)
}


def make_expert(env_id: str, env_kwargs: dict | None = None) -> ScriptedExpert:
    """Expert for ``env_id`` (made with ``gym.make(env_id, **env_kwargs)``); ``ValueError``
    listing the ids that have one otherwise. Env arguments the expert depends on (Sorting's
    ``num_boxes``) are passed on."""
    kwargs = {k: v for k, v in (env_kwargs or {}).items() if k == "num_boxes"}
    try:
        return EXPERTS[env_id](**kwargs)
    except KeyError:
        raise ValueError(
            f"no scripted expert for env id {env_id!r}; experts exist for {sorted(EXPERTS)}"
        ) from None


__all__ = [
    "AvoidingExpert",
    "EXPERTS",
    "KitchenExpert",
    "PushingExpert",
    "ScriptedExpert",
    "SortingExpert",
    "make_expert",
]
