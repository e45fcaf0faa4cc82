"""Commissioning exploration (issue #15, item 3): bounded excitation on top of the site's rule, so
that the history a site logs holds actions the rule alone never takes.

:class:`Excitation` wraps the deciding part of the tick (:meth:`Excitation.around` ->
:class:`ExploringDecider`, as ``service.sim.behaviour`` does); the production tick has no flag for
it. Every ``hold_ticks`` ticks (default 4: 36 min of 9-minute ticks, long enough for a zone to
respond, short enough to cover many levels a day) each zone draws a new seeded step ``u`` in
[-1, 1]^3 and holds it; each tick the rule's own action ``(centre, deadband, airflow)`` becomes

* centre   = rule centre   + 1 K * u0                    (within +/- 1 K of the rule's)
* deadband = rule deadband + 1 K * u1, within the guard's [min, max] deadband and never wider than
  the rule's + 1 K
* airflow  = between the zone's safe floor and min(rule airflow + 20 % of the zone's max, max):
  u2 in [-1, 0] moves it down towards the floor, in [0, 1] up towards the top

That is the comfort-safe box (:meth:`Excitation.box`). The result goes to the guard like any rule
action (rate limits and bounds still act): nothing unsafe is ever written. Excited decisions carry
the source ``explore``.

Only zones whose mode is ``auto`` (under the controller ``auto``) and that the rule decides are
excited; an operator stops exploration as any mode: ``rbc`` or ``hold`` for the site or a zone
group (the rule alone / nothing written), and an override wins for its zone (the rule's action
without excitation, then the override's values).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

from service.control.decide import Decider, _Work
from service.control.names import Mode, Source
from service.control.ports import OverrideLike

SETPOINT_SPAN_C = 1.0  # the excited centre stays within this of the rule's
DEADBAND_WIDER_C = 1.0  # the excited deadband is at most this wider (and narrower) than the rule's
AIRFLOW_ABOVE_FRAC = 0.2  # the excited airflow is at most this fraction of the zone's max above the rule's


@dataclass
class Excitation:
    seed: int = 0
    hold_ticks: int = 4  # ticks each step is held (4 x 9 min = 36 min)
    # Site time from which nothing is excited any more (the daemon's commissioning period,
    # REGULA_EXPLORE_DAYS); None = for as long as it wraps the tick (``regula explore``).
    until: datetime | None = None
    _steps: dict[int, np.ndarray] = field(default_factory=dict)  # zone row -> held step u in [-1, 1]^3
    _ticks: int = 0

    def __post_init__(self) -> None:
        if self.hold_ticks < 1:
            raise ValueError("explore: hold_ticks must be >= 1")
        self.rng = np.random.default_rng(self.seed)

    def around(self, decider: Decider) -> "ExploringDecider":
        """``decider`` with exploration: the same state, the rule hook excited."""
        wrapped = ExploringDecider.__new__(ExploringDecider)
        wrapped.__dict__.update(decider.__dict__)
        wrapped.excitation = self
        wrapped._explore_rows, wrapped.rule_base = set(), {}
        return wrapped

    @staticmethod
    def box(base: np.ndarray, floor_cfm: np.ndarray, max_cfm: np.ndarray, min_db_c: float,
            max_db_c: float) -> tuple[np.ndarray, np.ndarray]:
        """The comfort-safe box (lo, hi), (N, 3) each, around the rule's actions ``base`` (N, 3)."""
        lo, hi = np.empty_like(base), np.empty_like(base)
        lo[:, 0], hi[:, 0] = base[:, 0] - SETPOINT_SPAN_C, base[:, 0] + SETPOINT_SPAN_C
        lo[:, 1] = np.clip(base[:, 1] - DEADBAND_WIDER_C, min_db_c, max_db_c)
        hi[:, 1] = np.clip(base[:, 1] + DEADBAND_WIDER_C, min_db_c, max_db_c)
        lo[:, 2] = floor_cfm
        hi[:, 2] = np.maximum(floor_cfm, np.minimum(base[:, 2] + AIRFLOW_ABOVE_FRAC * max_cfm, max_cfm))
        return lo, hi

    def active(self, ts: datetime) -> bool:
        return self.until is None or ts < self.until

    def next_tick(self) -> None:
        """A tick begins: every ``hold_ticks`` ticks the held steps end (new ones are drawn)."""
        if self._ticks % self.hold_ticks == 0:
            self._steps.clear()
        self._ticks += 1

    def steps(self, rows: list[int]) -> np.ndarray:
        """The held step of each row (one seeded stream, drawn in row order)."""
        for i in rows:
            if i not in self._steps:
                self._steps[i] = self.rng.uniform(-1.0, 1.0, 3)
        return np.array([self._steps[i] for i in rows]).reshape(len(rows), 3)

    def excite(self, base: np.ndarray, u: np.ndarray, floor_cfm: np.ndarray, max_cfm: np.ndarray,
               min_db_c: float, max_db_c: float) -> np.ndarray:
        lo, hi = self.box(base, floor_cfm, max_cfm, min_db_c, max_db_c)
        out = np.empty_like(base)
        out[:, 0] = base[:, 0] + SETPOINT_SPAN_C * u[:, 0]
        out[:, 1] = np.clip(base[:, 1] + DEADBAND_WIDER_C * u[:, 1], lo[:, 1], hi[:, 1])
        # Airflow: u2 < 0 towards the floor, u2 > 0 towards the top of the box, 0 = the rule's own.
        rule_af = np.clip(base[:, 2], lo[:, 2], hi[:, 2])
        out[:, 2] = np.where(u[:, 2] < 0, rule_af + u[:, 2] * (rule_af - lo[:, 2]),
                             rule_af + u[:, 2] * (hi[:, 2] - rule_af))
        return out


class _Fixed:
    """The overrides read once this tick (the tick asks its source once)."""

    def __init__(self, active: dict[str, OverrideLike]):
        self._active = active

    def active(self, ts) -> dict[str, OverrideLike]:
        return self._active


class ExploringDecider(Decider):
    """The tick's decision with :class:`Excitation` on the rule's actions in ``auto`` zones."""

    excitation: Excitation

    def decide(self, ts, states, valid, reasons, maxflow_cfm):
        self._tick_ts = ts  # the commissioning period ends at a site time (Excitation.until)
        return super().decide(ts, states, valid, reasons, maxflow_cfm)

    def _by_mode(self, w: _Work, modes: dict[str, str]):
        live, native_idx, to_release = super()._by_mode(w, modes)
        if not self.excitation.active(self._tick_ts):
            self._explore_rows, self.rule_base = set(), {}
            return live, native_idx, to_release
        # Only zones in mode auto explore: an operator's rbc / hold / relinquish stops it.
        self._explore_rows = {i for i in live if self.mode(self.zones[self.zone_ids[i]], modes) == Mode.AUTO}
        self.rule_base = {}
        self.excitation.next_tick()
        return live, native_idx, to_release

    def rbc(self, states: np.ndarray, idx: list[int], maxflow_cfm: np.ndarray) -> np.ndarray:
        actions = np.array(super().rbc(states, idx, maxflow_cfm), dtype=np.float64, copy=True)
        rows = [k for k, i in enumerate(idx) if i in self._explore_rows]
        if not rows:
            return actions
        ids = [idx[k] for k in rows]
        zones = [self.zones[self.zone_ids[i]] for i in ids]
        floor = np.array([z.safe_airflow_floor_cfm for z in zones])
        cfg = self.actuator.guard.config
        base = actions[rows]
        excited = self.excitation.excite(base, self.excitation.steps(ids), floor, maxflow_cfm[ids],
                                         cfg.min_deadband_c, cfg.max_deadband_c)
        for k, i in enumerate(ids):
            self.rule_base[i] = base[k].copy()
        actions[rows] = excited
        return actions

    def _overrides(self, w: _Work, ts) -> None:
        active = self.overrides.active(ts)
        for i, base in self.rule_base.items():
            if self.zone_ids[i] in active:
                w.proposed[i] = base  # an override wins: no excitation under it
            elif w.source[i] == Source.RBC:
                w.source[i] = Source.EXPLORE
        real, self.overrides = self.overrides, _Fixed(active)
        try:
            super()._overrides(w, ts)
        finally:
            self.overrides = real
