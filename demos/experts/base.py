"""Base class of the scripted experts that produce multi-modal demonstrations."""

from __future__ import annotations

import abc

import numpy as np


class ScriptedExpert(abc.ABC):
    """A scripted demonstrator that solves its task in a *chosen* behaviour mode.

    ``reset`` picks the mode (the one asked for, or one drawn uniformly from ``rng``) and plans;
    ``act`` maps the current env observation to an action. Experts see only observations (and
    the task's geometry), never simulator internals, so an expert's success rate is a property
    of the task as an agent experiences it.
    """

    #: Gymnasium id of the task this expert solves.
    env_id: str
    #: Number of behaviour modes (as the env reports them).
    num_modes: int

    def __init__(self) -> None:
        self.mode = -1

    def reset(self, obs: np.ndarray, rng: np.random.Generator, mode: int | None = None) -> int:
        """Start a new episode from ``obs`` in ``mode`` (drawn uniformly when ``None``)."""
        self.mode = int(rng.integers(self.num_modes)) if mode is None else self.check_mode(mode)
        self._plan(np.asarray(obs, dtype=np.float64), rng)
        return self.mode

    def check_mode(self, mode: object) -> int:
        """``mode`` as an int, or ``ValueError`` naming it and listing the valid modes."""
        if isinstance(mode, bool) or not (
            isinstance(mode, int | np.integer) and 0 <= mode < self.num_modes
        ):
            raise ValueError(
                f"mode {mode!r} is not valid for {self.env_id}; valid modes are "
                f"{self.describe_modes()}"
            )
        return int(mode)

    def describe_modes(self) -> str:
        """Readable list of the valid modes, for error messages."""
        return ", ".join(f"{i}={name}" for i, name in enumerate(self.mode_names))

    @property
    @abc.abstractmethod
    def mode_names(self) -> tuple[str, ...]:
        """Readable names of the modes, index = mode id."""

    @abc.abstractmethod
    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        """Plan the episode for ``self.mode`` from the first observation."""

    @abc.abstractmethod
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Action for the current observation (env units, float32)."""
