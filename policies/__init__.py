"""policies: DP, FlowPolicy, flow matching and VFP behind one interface, with one trainer.

>>> policy = policies.make_policy("vfp", obs_dim=4, action_dim=2, stats=ds.stats, preset="d3il")
>>> policy = policies.train(policy, ds, policies.TrainConfig(steps=10_000), out="runs/vfp")
>>> actions = policy.predict_action_chunk(obs)        # [B, n_obs_steps, obs_dim] -> [B, 8, 2]
>>> policy = policies.load_policy("runs/vfp")
"""

from __future__ import annotations

from policies.base import ConfigError, Normalizer, Policy, PolicyConfig, load_policy, policy_class
from policies.controller import ActionChunkController
from policies.dp import DiffusionPolicy, DPConfig
from policies.fm import FlowMatchingPolicy, FMConfig
from policies.fp import FlowPolicy, FPConfig
from policies.protocols import PROTOCOLS, Protocol, dataset_env_id, get_protocol, train_policy
from policies.registry import POLICY_NAMES, PRESETS, make_policy
from policies.trainer import TrainConfig, train
from policies.vfp import VariationalFlowPolicy, VFPConfig

__all__ = [
    "POLICY_NAMES",
    "PRESETS",
    "PROTOCOLS",
    "ActionChunkController",
    "ConfigError",
    "DPConfig",
    "DiffusionPolicy",
    "FMConfig",
    "FPConfig",
    "FlowMatchingPolicy",
    "FlowPolicy",
    "Normalizer",
    "Policy",
    "PolicyConfig",
    "Protocol",
    "TrainConfig",
    "VFPConfig",
    "VariationalFlowPolicy",
    "dataset_env_id",
    "get_protocol",
    "load_policy",
    "make_policy",
    "policy_class",
    "train",
    "train_policy",
]
