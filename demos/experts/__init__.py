"""Scripted experts, one per task, looked up by env id."""

from __future__ import annotations

from demos.experts.avoiding import AvoidingExpert
from demos.experts.base import ScriptedExpert

#: env id -> expert class
EXPERTS: dict[str, type[ScriptedExpert]] = {AvoidingExpert.env_id: AvoidingExpert}


def make_expert(env_id: str) -> ScriptedExpert:
    """Expert for ``env_id``; ``ValueError`` listing the ids that have one otherwise."""
    try:
        return EXPERTS[env_id]()
    except KeyError:
        raise ValueError(
            f"no scripted expert for env id {env_id!r}; experts exist for {sorted(EXPERTS)}"
        ) from None


__all__ = ["AvoidingExpert", "EXPERTS", "ScriptedExpert", "make_expert"]
