"""vfp_envs: multi-modal MuJoCo tasks for imitation learning, registered under ``vfp/``.

``import vfp_envs`` registers every id; ``gym.make("vfp_envs:vfp/Avoiding-v0")`` works without
the import. Entry points are strings so async vector envs and Minari can rebuild the envs.
``vfp/MetaWorld-v0`` (``env_name=<task>``) wraps a Meta-World task; :func:`resolve_env` maps
Meta-World's own ``Meta-World/MT1`` id to it, and ``"mypkg:mypkg/Line-v0"`` (a task of a user's
package) to ``mypkg/Line-v0`` after importing ``mypkg``. What each task declares to the rest of
the suite (modes, hooks, its defaults) is in :mod:`vfp_envs.task`.
"""

from __future__ import annotations

from vfp_envs.avoiding import AvoidingEnv
from vfp_envs.cups import CupsNestingEnv
from vfp_envs.kitchen import KitchenEnv
from vfp_envs.metaworld import ENV_ID as METAWORLD_ENV_ID
from vfp_envs.metaworld import TASK_GROUPS, MetaWorldEnv
from vfp_envs.pushing import PushingEnv
from vfp_envs.sorting import SortingEnv
from vfp_envs.task import (
    MultiModalTask,
    TaskSpec,
    register_task,
    resolve_env,
    task_class,
    task_of,
    task_spec,
)
from vfp_envs.tubes import TubesPlacementEnv

__all__ = [
    "AvoidingEnv",
    "CupsNestingEnv",
    "ENV_IDS",
    "KitchenEnv",
    "METAWORLD_ENV_ID",
    "MetaWorldEnv",
    "MultiModalTask",
    "PushingEnv",
    "SortingEnv",
    "TASK_GROUPS",
    "TaskSpec",
    "TubesPlacementEnv",
    "register_task",
    "resolve_env",
    "task_class",
    "task_of",
    "task_spec",
]

# Sorting truncates itself (its step limit depends on ``num_boxes``).
register_task("vfp/Avoiding-v0", "vfp_envs.avoiding:AvoidingEnv", max_episode_steps=200)
register_task("vfp/Pushing-v0", "vfp_envs.pushing:PushingEnv", max_episode_steps=420)
register_task("vfp/Sorting-v0", "vfp_envs.sorting:SortingEnv")
register_task("vfp/Kitchen-v0", "vfp_envs.kitchen:KitchenEnv", max_episode_steps=650)
register_task("vfp/Kitchen-v1", "vfp_envs.kitchen:KitchenV1Env", max_episode_steps=650)
register_task("vfp/Kitchen-v2", "vfp_envs.kitchen:KitchenV2Env", max_episode_steps=650)
register_task("vfp/CupsNesting-v0", "vfp_envs.cups:CupsNestingEnv", max_episode_steps=500)
register_task("vfp/TubesPlacement-v0", "vfp_envs.tubes:TubesPlacementEnv", max_episode_steps=900)
# Meta-World tasks (one id, the task is ``env_name``); not one of the multi-modal ``ENV_IDS``.
register_task(METAWORLD_ENV_ID, "vfp_envs.metaworld:MetaWorldEnv", max_episode_steps=200)

#: Every multi-modal environment id this package registers (the suite-wide env tests run on
#: these; ``vfp/MetaWorld-v0`` has its own tests).
ENV_IDS = (
    "vfp/Avoiding-v0",
    "vfp/Pushing-v0",
    "vfp/Sorting-v0",
    "vfp/Kitchen-v0",
    "vfp/Kitchen-v1",
    "vfp/Kitchen-v2",
    "vfp/CupsNesting-v0",
    "vfp/TubesPlacement-v0",
)
