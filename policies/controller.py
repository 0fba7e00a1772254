"""Receding-horizon execution of a chunked policy over one or many environments."""

from __future__ import annotations

import numpy as np
import torch

from policies.base import Policy

__all__ = ["ActionChunkController"]


class ActionChunkController:
    """Observation history + action queue around any :class:`Policy`, batched over envs.

    Each env keeps the last ``n_obs_steps`` observations (after a reset, the first observation
    is repeated to fill the history, as DP's runner does) and a queue of planned actions. ``act``
    executes ``n_action_steps`` actions of a chunk, then replans; the envs whose queues are empty
    at the same step are planned together in one ``predict_action_chunk`` call.

    With a Gymnasium vector env, call ``reset(mask)`` for the envs whose NEXT observation starts a
    new episode (``autoreset_mode=SAME_STEP``: the envs done in this step; the default
    ``NEXT_STEP``: the envs done in the previous step, whose obs is now the reset obs).

    Args:
        policy: the policy to run (put into eval mode by the caller or the trainer).
        num_envs: number of parallel environments.
        seed: seeds a private ``torch.Generator`` for the sampling noise (reproducible rollouts);
            None uses the global torch RNG.

    Attributes:
        last_info: ``{"expert": int array [num_envs]}``: the expert that planned each env's
            current chunk (VFP), -1 for other policies or before the first plan.
    """

    def __init__(self, policy: Policy, num_envs: int = 1, seed: int | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        cfg = policy.config
        self.policy, self.num_envs = policy, num_envs
        self.n_obs_steps, self.n_action_steps = cfg.n_obs_steps, cfg.n_action_steps
        self.obs_dim, self.action_dim = cfg.obs_dim, cfg.action_dim
        self.generator: torch.Generator | None = None
        if seed is not None:
            self.generator = torch.Generator(device=policy.device).manual_seed(seed)
        self._history = np.zeros((num_envs, self.n_obs_steps, self.obs_dim), dtype=np.float32)
        self._queue = np.zeros((num_envs, self.n_action_steps, self.action_dim), dtype=np.float32)
        self._next = np.full(num_envs, self.n_action_steps)  # queue position; == len: empty
        self._fresh = np.ones(num_envs, dtype=bool)  # history must be refilled
        self.last_info = {"expert": np.full(num_envs, -1, dtype=np.int64)}

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Forget the history and queued actions of the envs in ``mask`` (all when None)."""
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
            self.policy.reset()
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"mask has shape {mask.shape}; expected ({self.num_envs},)")
        self._fresh[mask] = True
        self._next[mask] = self.n_action_steps
        self.last_info["expert"][mask] = -1

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Next action per env, ``[num_envs, action_dim]``, for observations ``[num_envs, obs_dim]``
        (a single env may also pass ``[obs_dim]`` and gets ``[action_dim]`` back)."""
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1 and self.num_envs == 1
        if single:
            obs = obs[None]
        if obs.shape != (self.num_envs, self.obs_dim):
            raise ValueError(
                f"obs has shape {obs.shape}; expected [num_envs, obs_dim] = "
                f"[{self.num_envs}, {self.obs_dim}]"
            )
        fresh = self._fresh
        self._history[~fresh] = np.roll(self._history[~fresh], -1, axis=1)
        self._history[~fresh, -1] = obs[~fresh]
        self._history[fresh] = obs[fresh, None]
        self._fresh[:] = False

        plan = np.flatnonzero(self._next >= self.n_action_steps)
        if len(plan):
            actions, info = self.policy.predict_action_chunk(
                self._history[plan], generator=self.generator, return_info=True
            )
            self._queue[plan] = actions.cpu().numpy()
            self._next[plan] = 0
            if "expert" in info:
                self.last_info["expert"][plan] = info["expert"].cpu().numpy()
        action = self._queue[np.arange(self.num_envs), self._next].copy()
        self._next += 1
        return action[0] if single else action
