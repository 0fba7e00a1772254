"""Training windows over Minari datasets: ``(obs[n_obs_steps], action[horizon])``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from demos.writer import dataset_path, datasets_root


def load_minari(dataset_id: str):
    """``minari.load_dataset`` with an error that says where we looked."""
    import minari

    if not dataset_path(dataset_id).exists():
        raise FileNotFoundError(
            f"Minari dataset {dataset_id!r} not found under {datasets_root()} (set "
            f"MINARI_DATASETS_PATH to the folder that holds it, or create it with "
            f"`vfp demos generate <env id> --dataset-id {dataset_id}`)"
        )
    return minari.load_dataset(dataset_id)


def min_max_scale(
    lo: np.ndarray, hi: np.ndarray, range_eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """``(scale, offset)`` mapping ``[lo, hi]`` to [-1, 1] per dimension: ``x_n = scale * x +
    offset``, float32. A range below 1e-6 is constant (scale 1, mapped to 0); one below
    ``range_eps`` is scaled by ``2 / range_eps`` about its midpoint. ``policies.Normalizer`` and
    the ambiguity analysis both scale this way."""
    lo, hi = np.asarray(lo, dtype=np.float32), np.asarray(hi, dtype=np.float32)
    span = hi - lo
    constant = span < 1e-6
    narrow = ~constant & (span < range_eps)
    scale = np.where(constant, np.float32(1.0), np.float32(2.0) / np.maximum(span, 1e-6))
    scale = np.where(narrow, np.float32(2.0 / range_eps), scale).astype(np.float32)
    offset = np.where(constant, -lo, np.float32(-1.0) - scale * lo)
    offset = np.where(narrow, -scale * (lo + hi) / 2, offset).astype(np.float32)
    return scale, offset


class SequenceDataset:
    """Fixed-length training windows over demonstrations, padded at episode edges.

    Window ``i`` is a sequence of ``horizon`` steps starting at step ``start`` of one episode;
    its first ``n_obs_steps`` observations condition the policy, and all ``horizon`` actions
    are the target chunk (Diffusion Policy's convention: the executed actions are
    ``action[n_obs_steps - 1 : n_obs_steps - 1 + n_action_steps]``). Starts range from
    ``-(n_obs_steps - 1)`` to ``T - horizon + n_action_steps - 1``; indices outside the episode
    repeat its first / last step (padding), as DP's sequence sampler does.

    All episodes are loaded once into contiguous arrays; a window is a gather, and
    :meth:`get_batch` gathers many at once (the trainer uses it instead of a DataLoader).

    Args:
        dataset_id: Minari dataset id (any dataset with flat Box observation/action spaces, or
            a goal-env Dict observation space such as D4RL/kitchen/*: its ``observation``
            entry is used, see :func:`_flat_observation_key`).
        n_obs_steps: observations per window.
        horizon: actions per window.
        n_action_steps: actions executed per replan; sets the padding after episode ends.

    Attributes:
        stats: per-dimension ``{"obs": {"min", "max"}, "action": {"min", "max"}}`` over the data.
        obs_dim, action_dim: sizes of the flat spaces.
        window_mode: demonstrated mode of each window's episode (``-1`` when unlabelled).
        window_episode, window_start: episode index and start step of each window.
    """

    def __init__(
        self,
        dataset_id: str | None = None,
        n_obs_steps: int = 2,
        horizon: int = 16,
        n_action_steps: int = 8,
        *,
        episodes: Sequence[Mapping[str, Any]] | None = None,
    ) -> None:
        if n_obs_steps < 1 or horizon < n_obs_steps or n_action_steps < 1:
            raise ValueError(
                f"need 1 <= n_obs_steps <= horizon and n_action_steps >= 1; got "
                f"n_obs_steps={n_obs_steps}, horizon={horizon}, n_action_steps={n_action_steps}"
            )
        if n_obs_steps - 1 + n_action_steps > horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {n_obs_steps - 1 + n_action_steps} exceeds "
                f"horizon={horizon}: the executed actions must lie inside the chunk"
            )
        self.dataset_id = dataset_id
        self.n_obs_steps, self.horizon, self.n_action_steps = n_obs_steps, horizon, n_action_steps
        if episodes is None:
            if dataset_id is None:
                raise ValueError("give a Minari dataset_id or episodes=[...]")
            episodes = list(_minari_episodes(dataset_id))
        if not episodes:
            raise ValueError(f"dataset {dataset_id!r} has no episodes")
        self._build(episodes)

    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[Mapping[str, Any]],
        n_obs_steps: int = 2,
        horizon: int = 16,
        n_action_steps: int = 8,
    ) -> SequenceDataset:
        """Windows over in-memory episodes: dicts with ``observations`` ([T+1] or [T] x obs_dim),
        ``actions`` [T x action_dim] and optionally ``mode`` (int) or ``modes`` ([T])."""
        return cls(None, n_obs_steps, horizon, n_action_steps, episodes=episodes)

    def _build(self, episodes: Sequence[Mapping[str, Any]]) -> None:
        obs_list, act_list, modes, lengths = [], [], [], []
        for k, ep in enumerate(episodes):
            act = np.asarray(ep["actions"], dtype=np.float32)
            obs = np.asarray(ep["observations"], dtype=np.float32)
            if act.ndim != 2 or obs.ndim != 2:
                raise ValueError(
                    f"episode {k}: expected flat Box data (observations [T, obs_dim], actions "
                    f"[T, action_dim]); got shapes {obs.shape} and {act.shape}"
                )
            t = len(act)
            if len(obs) not in (t, t + 1) or t == 0:
                raise ValueError(
                    f"episode {k}: {len(obs)} observations for {t} actions; expected T or T+1"
                )
            obs_list.append(obs[:t])
            act_list.append(act)
            lengths.append(t)
            modes.append(int(ep.get("mode", -1)))
        dims = {(o.shape[1], a.shape[1]) for o, a in zip(obs_list, act_list, strict=True)}
        if len(dims) != 1:
            raise ValueError(f"episodes disagree on (obs_dim, action_dim): {sorted(dims)}")
        self.obs = np.ascontiguousarray(np.concatenate(obs_list))
        self.actions = np.ascontiguousarray(np.concatenate(act_list))
        self.obs_dim, self.action_dim = dims.pop()
        self.episode_lengths = np.asarray(lengths, dtype=np.int64)
        self.episode_starts = np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]])
        self.episode_modes = np.asarray(modes, dtype=np.int64)

        pad_before, pad_after = self.n_obs_steps - 1, self.n_action_steps - 1
        ep_idx, starts = [], []
        for k, t in enumerate(lengths):
            s = np.arange(-pad_before, max(t - self.horizon + pad_after, -pad_before) + 1)
            ep_idx.append(np.full(len(s), k))
            starts.append(s)
        self.window_episode = np.concatenate(ep_idx)
        self.window_start = np.concatenate(starts)
        self.window_mode = self.episode_modes[self.window_episode]
        self.stats = {
            "obs": {"min": self.obs.min(0), "max": self.obs.max(0)},
            "action": {"min": self.actions.min(0), "max": self.actions.max(0)},
        }

    def __len__(self) -> int:
        return len(self.window_start)

    def _rows(self, indices: np.ndarray, length: int) -> np.ndarray:
        """Flat row indices [B, length] of each window, clamped into its own episode."""
        ep = self.window_episode[indices]
        steps = self.window_start[indices, None] + np.arange(length)
        steps = np.clip(steps, 0, self.episode_lengths[ep, None] - 1)
        return self.episode_starts[ep, None] + steps

    def get_batch(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Windows ``indices`` stacked: obs [B, n_obs_steps, obs_dim], action [B, horizon, A],
        and the index of each window's episode, ``episode`` [B]."""
        indices = np.asarray(indices, dtype=np.int64)
        return {
            "obs": self.obs[self._rows(indices, self.n_obs_steps)],
            "action": self.actions[self._rows(indices, self.horizon)],
            "episode": self.window_episode[indices],
        }

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        batch = self.get_batch(np.array([i % len(self)]))
        return {key: value[0] for key, value in batch.items()}

    def __repr__(self) -> str:
        return (
            f"SequenceDataset({self.dataset_id!r}, episodes={len(self.episode_lengths)}, "
            f"windows={len(self)}, obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
            f"n_obs_steps={self.n_obs_steps}, horizon={self.horizon})"
        )


def _flat_observation_key(space) -> str | None:
    """``None`` for a flat Box observation space; ``"observation"`` for a goal-env Dict space
    (the D4RL kitchen layout: ``observation`` (59-D Box), ``achieved_goal``, ``desired_goal``).

    Goal-env datasets are read through their ``observation`` entry alone: in the D4RL kitchen
    datasets the goals are a fixed desired configuration and object joint positions that
    ``observation`` already holds, so the flat vector is the same 59-D state that
    ``vfp/Kitchen-v0`` observes, and a policy trained on either plays in either.
    """
    from gymnasium import spaces

    if isinstance(space, spaces.Dict) and "observation" in space.spaces:
        return "observation"
    return None


def _minari_episodes(dataset_id: str):
    from gymnasium import spaces

    data = load_minari(dataset_id)
    obs_key = _flat_observation_key(data.observation_space)
    obs_space = data.observation_space[obs_key] if obs_key else data.observation_space
    for name, space in (("observation", obs_space), ("action", data.action_space)):
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(
                f"dataset {dataset_id!r} has {name} space {space}; SequenceDataset needs a flat "
                "Box (1-D) space, or a Dict space with a 1-D Box 'observation' entry"
            )
    for ep in data.iterate_episodes():
        infos = ep.infos or {}
        mode = -1
        if "demo_mode" in infos:
            mode = int(np.asarray(infos["demo_mode"])[0])
        elif "mode" in infos:
            mode = int(np.asarray(infos["mode"])[-1])
        obs = ep.observations[obs_key] if obs_key else ep.observations
        yield {"observations": obs, "actions": ep.actions, "mode": mode}
