"""What the benchmarks share: a controller wrapper for recording closed loops, and the
reduction of timed rounds to one figure per instance."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from formula_mpc.controllers.base import Observation, StepInfo


@dataclass
class Wrapper:
    """A controller that hands every call to ``inner``; a recorder overrides ``act`` to keep
    what it is called with before passing it on."""

    inner: Any

    @property
    def name(self) -> str:
        return self.inner.name

    def init(self, spec: Any) -> Any:
        return self.inner.init(spec)

    def act(self, obs: Observation, state: Any) -> tuple[np.ndarray, Any, StepInfo]:
        return self.inner.act(obs, state)

    def parameters(self) -> dict[str, Any]:
        return self.inner.parameters()


def fastest(rounds: Sequence[Sequence[float]]) -> np.ndarray:
    """Each instance's fastest round (the unloaded machine's estimate), seconds in, ms out."""
    return np.array([min(times) for times in rounds]) * 1e3


def typical(rounds: Sequence[Sequence[float]]) -> np.ndarray:
    """Each instance's median round (what the run saw), seconds in, ms out."""
    return np.array([np.median(times) for times in rounds]) * 1e3
