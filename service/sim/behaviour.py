"""Behaviour variability for generated datasets: a logged BMS is not perfectly deterministic.

A real building's history mixes the BMS's own schedules with operator interventions: a
setpoint nudged for an afternoon, a deadband widened, a VAV minimum lowered during
commissioning. :class:`BehaviourNoise` reproduces that on the simulated office, seeded:

* under ``native`` control, each zone starts an *operator episode* with a small probability per
  tick; for its duration (1-8 h) the zone holds a perturbed version of the setpoints in force
  when it began (temperature offset, another deadband, another VAV minimum), then is given back
  to the schedules. ``random`` keeps every zone in back-to-back episodes; ``mixed`` is between.
* under ``rbc`` control, Gaussian noise is added to the rule's actions.

It wraps the deciding part of the tick (:meth:`BehaviourNoise.around` -> :class:`BehaviourDecider`);
the production tick has no such flag. Everything still passes the guard: the data never holds
an unsafe action.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from policies.features import STATE_INDEX
from service.control.decide import Decider

PROFILES = {
    # episode probability per zone-tick, temp offset span (degC), deadband range, airflow fraction range
    "native": dict(p_start=0.004, temp_span_c=2.0, deadband_c=(1.5, 8.0), airflow_frac=(0.0, 0.5)),
    "mixed": dict(p_start=0.03, temp_span_c=3.0, deadband_c=(1.0, 10.0), airflow_frac=(0.0, 0.8)),
    "random": dict(p_start=1.0, temp_span_c=5.0, deadband_c=(1.0, 12.0), airflow_frac=(0.0, 1.0)),
}


@dataclass
class BehaviourNoise:
    seed: int = 0
    profile: str = "native"
    scale: float = 1.0  # 0 = deterministic; scales the episode probability and the RBC noise
    duration_ticks: tuple[int, int] = (7, 53)  # about 1 h to 8 h of 9-minute ticks
    rbc_sigma: tuple[float, float, float] = (0.5, 0.5, 0.05)  # degC, degC, fraction of max airflow
    _episodes: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)  # zone row -> (ticks left, action)

    def around(self, decider: Decider) -> "BehaviourDecider":
        """``decider`` with this variability: the same state, the RBC and native hooks replaced."""
        wrapped = BehaviourDecider.__new__(BehaviourDecider)
        wrapped.__dict__.update(decider.__dict__)
        wrapped.behaviour = self
        return wrapped

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown behaviour profile {self.profile!r}; one of {sorted(PROFILES)}")
        if self.scale < 0:
            raise ValueError("behaviour noise scale must be >= 0")
        self.rng = np.random.default_rng(self.seed)
        self.params = PROFILES[self.profile]

    def native_episodes(self, states: np.ndarray, idx: list[int], maxflow: np.ndarray):
        """Zone rows in an operator episode this tick -> their action; and rows whose episode ended."""
        p = min(1.0, self.params["p_start"] * self.scale)
        active: dict[int, np.ndarray] = {}
        ended: list[int] = []
        for i in idx:
            ep = self._episodes.get(i)
            if ep is not None:
                left, action = ep
                if left > 0:
                    self._episodes[i] = (left - 1, action)
                    active[i] = action
                    continue
                del self._episodes[i]
                ended.append(i)
            if p > 0 and self.rng.random() < p:
                s = states[i]
                heat, cool = s[STATE_INDEX["heating_setpoint_c"]], s[STATE_INDEX["cooling_setpoint_c"]]
                span = self.params["temp_span_c"]
                centre = (heat + cool) / 2 + self.rng.uniform(-span, span)
                deadband = self.rng.uniform(*self.params["deadband_c"])
                floor = s[STATE_INDEX["safe_airflow_floor_cfm"]]
                lo, hi = self.params["airflow_frac"]
                airflow = max(floor, self.rng.uniform(lo, hi) * maxflow[i])
                action = np.array([centre, deadband, airflow])
                self._episodes[i] = (int(self.rng.integers(*self.duration_ticks)), action)
                active[i] = action
                if i in ended:
                    ended.remove(i)
        return active, ended

    def perturb(self, actions: np.ndarray, maxflow: np.ndarray) -> np.ndarray:
        if self.scale == 0:
            return actions
        st, sd, sf = self.rbc_sigma
        noise = self.rng.normal(0.0, 1.0, actions.shape) * np.array([st, sd, 0.0]) * self.scale
        noise[:, 2] = self.rng.normal(0.0, sf * self.scale, len(actions)) * maxflow
        return actions + noise


class BehaviourDecider(Decider):
    """The tick's decision with a logged building's behaviour variability (:class:`BehaviourNoise`)."""

    behaviour: BehaviourNoise

    def rbc(self, states: np.ndarray, idx: list[int], maxflow_cfm: np.ndarray) -> np.ndarray:
        return self.behaviour.perturb(super().rbc(states, idx, maxflow_cfm), maxflow_cfm[idx])

    def native_episodes(self, states: np.ndarray, native_idx: list[int], maxflow_cfm: np.ndarray):
        return self.behaviour.native_episodes(states, native_idx, maxflow_cfm)
