"""vfp_envs: multi-modal MuJoCo tasks for imitation learning, registered under ``vfp/``.

``import vfp_envs`` registers every id; ``gym.make("vfp_envs:vfp/Avoiding-v0")`` works without
the import. Entry points are strings so async vector envs and Minari can rebuild the envs.
``vfp/MetaWorld-v0`` (``env_name=<task>``) wraps a Meta-World task; :func:`resolve_env` maps
Meta-World's own ``Meta-World/MT1`` id to it.
"""

from __future__ import annotations

import gymnasium as gym

from vfp_envs.avoiding import AvoidingEnv
from vfp_envs.cups import CupsNestingEnv
from vfp_envs.kitchen import KitchenEnv
from vfp_envs.metaworld import TASK_GROUPS, MetaWorldEnv, resolve_env
from vfp_envs.pushing import PushingEnv
from vfp_envs.sorting import SortingEnv
from vfp_envs.tubes import TubesPlacementEnv

__all__ = [
    "AvoidingEnv",
    "CupsNestingEnv",
    "ENV_IDS",
    "KitchenEnv",
    "METAWORLD_ENV_ID",
    "MetaWorldEnv",
    "PushingEnv",
    "SortingEnv",
    "TASK_GROUPS",
    "TubesPlacementEnv",
    "resolve_env",
]

#: id -> (entry point, max_episode_steps); Sorting truncates itself (its limit depends on
#: ``num_boxes``).
_REGISTRY = {
    "vfp/Avoiding-v0": ("vfp_envs.avoiding:AvoidingEnv", 200),
    "vfp/Pushing-v0": ("vfp_envs.pushing:PushingEnv", 420),
    "vfp/Sorting-v0": ("vfp_envs.sorting:SortingEnv", None),
    "vfp/Kitchen-v0": ("vfp_envs.kitchen:KitchenEnv", 650),
    "vfp/CupsNesting-v0": ("vfp_envs.cups:CupsNestingEnv", 500),
    "vfp/TubesPlacement-v0": ("vfp_envs.tubes:TubesPlacementEnv", 900),
}
#: Meta-World tasks (one id, the task is ``env_name``); not one of the multi-modal ``ENV_IDS``.
METAWORLD_ENV_ID = "vfp/MetaWorld-v0"
_OTHER = {METAWORLD_ENV_ID: ("vfp_envs.metaworld:MetaWorldEnv", 200)}

for _env_id, (_entry_point, _max_steps) in {**_REGISTRY, **_OTHER}.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point=_entry_point, max_episode_steps=_max_steps)

#: Every multi-modal environment id this package registers (the suite-wide env tests run on
#: these; ``vfp/MetaWorld-v0`` has its own tests).
ENV_IDS = tuple(_REGISTRY)
