"""Online exploration for fine-tuning (algorithm 5: a = pi(s) + eps, eps ~ N(0, sigma) in the
policy's [-1, 1] action space), as a wrapper around the policies the tick asks: the OOD check
stays on pi(s), and the guard clamps a. The daemon uses it with ``REGULA_EXPLORATION_NOISE``;
sigma = 0 means no wrapper at all."""

from __future__ import annotations

from typing import Callable

import numpy as np


class ExploringPolicy:
    """A policy whose actions carry Gaussian noise (its name, version and OOD threshold are the
    wrapped policy's)."""

    def __init__(self, inner, sigma: float, rng: np.random.Generator):
        self.inner, self.sigma, self.rng = inner, sigma, rng

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def act(self, states_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a_unit, score = self.inner.act(states_raw)
        noise = self.rng.normal(0.0, self.sigma, np.shape(a_unit))
        return np.clip(a_unit + noise, -1.0, 1.0), score


class Exploration:
    """Wraps the tick's policy source: every policy it returns explores (one seeded stream)."""

    def __init__(self, sigma: float, seed: int = 0):
        if not (0.0 <= sigma <= 1.0):
            raise ValueError(f"exploration_noise must be in [0, 1], got {sigma}")
        self.sigma = float(sigma)
        self.rng = np.random.default_rng(seed)

    def around(self, policy_source: Callable[[], Callable]) -> Callable[[], Callable]:
        def source():
            policy_for = policy_source()

            def explore(group: str):
                p = policy_for(group)
                return None if p is None else ExploringPolicy(p, self.sigma, self.rng)

            return explore

        return source
