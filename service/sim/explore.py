"""Commissioning exploration (issue #15, item 3): bounded excitation on top of the site's rule, so
that the history a site logs holds actions the rule alone never takes.

:class:`Excitation` wraps the deciding part of the tick (:meth:`Excitation.around` ->
:class:`ExploringDecider`, as ``service.sim.behaviour`` does); the production tick has no flag for
it. Every ``hold_ticks`` ticks (default 4: 36 min of 9-minute ticks, long enough for a zone to
respond, short enough to cover many levels a day) each zone draws a new seeded step ``u`` in
[-1, 1]^3 and holds it; each tick the rule's own action ``(centre, deadband, airflow)`` becomes

* deadband = rule deadband + 1 K * u1, within the guard's deadband bounds for the zone
  (``policies.guard.deadband_bounds``)
* centre   = rule centre   + 1 K * u0, within the guard's centre bounds for the widest deadband of
  the box (``policies.guard.centre_bounds``: heating = centre - deadband / 2 at or above the zone's
  minimum, cooling = centre + deadband / 2 at or below its maximum), so for every deadband in it
* airflow  = between the zone's safe floor and min(rule airflow + 20 % of the zone's max, max)

(1 K is the default of both spans, ``setpoint_span_c`` and ``deadband_span_c``, at most 3 K each:
``regula explore --setpoint-span-c/--deadband-span-c``, the daemon's ``REGULA_EXPLORE_SETPOINT_SPAN_C``
/ ``REGULA_EXPLORE_DEADBAND_SPAN_C``.) That is the comfort-safe box (:meth:`Excitation.box`), built from the guard's own config and
zones (the ones the loop's guard checks) and its own bound functions: every point of it passes
the guard's range checks unchanged. Within it, u in [-1, 0] moves from the rule's own value
(brought into the box where the rule's is outside the guard's range) down towards the box's
bottom, u in [0, 1] up towards its top; where the box is not cut by the guard's range that is the
rule's + 1 K * u (deadband, centre). Excited decisions carry the source ``explore``.

Rate limits still act, and are left to the guard: a new held step may jump further than one
tick's rate limit (an airflow step to the top of the box, mostly) and the guard ramps it there. A
ramp in here would be the guard's own (clip to last command +/- step each tick, the same
trajectory), with the guard's state read from here and the logged proposal no longer the held
level; and the held level is reached within the default hold (bench/explore_clamps.py, a day in
each season of the example site: no decision still ramped on the hold's last tick around G36, 18
of 9,600 around ``rbc_min_airflow``, 244 around ``rbc``, whose airflow steps are the largest).
The guard does not rate-limit the deadband: where it widens by more than twice the centre's step
in one tick (the rule's own jump plus the excitation's), the rate-limited centre can be outside
the new deadband's range and the guard's bounds win (1 of 9,600 around G36, together with
``temp_rate_limit``): the proposal itself was in range.

Only zones whose mode is ``auto`` (under the controller ``auto``) and that the rule decides are
excited; an operator stops exploration as any mode: ``rbc`` or ``hold`` for the site or a zone
group (the rule alone / nothing written), and an override wins for its zone (the rule's action
without excitation, then the override's values).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Sequence

import numpy as np

from policies.guard import GuardConfig, ZoneLimits, centre_bounds, deadband_bounds
from service.control.decide import Decider, _Work
from service.control.names import Mode, Source
from service.control.ports import OverrideLike

SETPOINT_SPAN_C = 1.0  # default: the excited centre stays within this of the rule's
DEADBAND_WIDER_C = 1.0  # default: the excited deadband is at most this wider (and narrower) than the rule's
# Largest spans a site may ask for: beyond them a commissioning week is discomfort, not information
# (the seasonal comfort bands of algorithm 4 are 3-3.5 K wide).
MAX_SETPOINT_SPAN_C = 3.0
MAX_DEADBAND_SPAN_C = 3.0
AIRFLOW_ABOVE_FRAC = 0.2  # the excited airflow is at most this fraction of the zone's max above the rule's


@dataclass
class Excitation:
    seed: int = 0
    hold_ticks: int = 4  # ticks each step is held (4 x 9 min = 36 min)
    # Site time from which nothing is excited any more (the daemon's commissioning period,
    # REGULA_EXPLORE_DAYS); None = for as long as it wraps the tick (``regula explore``).
    until: datetime | None = None
    # How far the excited centre and deadband may move from the rule's (K): the default 1 K keeps a
    # commissioning week close to the rule; wider spans log actions the rule is far from (a
    # cooling setpoint near the summer band's top), at more discomfort while it runs.
    setpoint_span_c: float = SETPOINT_SPAN_C
    deadband_span_c: float = DEADBAND_WIDER_C
    _steps: dict[int, np.ndarray] = field(default_factory=dict)  # zone row -> held step u in [-1, 1]^3
    _ticks: int = 0

    def __post_init__(self) -> None:
        if self.hold_ticks < 1:
            raise ValueError("explore: hold_ticks must be >= 1")
        for name, v, top in (("setpoint_span_c", self.setpoint_span_c, MAX_SETPOINT_SPAN_C),
                             ("deadband_span_c", self.deadband_span_c, MAX_DEADBAND_SPAN_C)):
            if not (np.isfinite(v) and 0.0 < v <= top):
                raise ValueError(f"explore: {name} must be in (0, {top:g}] K, got {v!r}")
        self.rng = np.random.default_rng(self.seed)

    def around(self, decider: Decider) -> "ExploringDecider":
        """``decider`` with exploration: the same state, the rule hook excited."""
        wrapped = ExploringDecider.__new__(ExploringDecider)
        wrapped.__dict__.update(decider.__dict__)
        wrapped.excitation = self
        wrapped._explore_rows, wrapped.rule_base = set(), {}
        return wrapped

    @staticmethod
    def box(base: np.ndarray, zones: Sequence[ZoneLimits], guard: GuardConfig, *,
            setpoint_span_c: float = SETPOINT_SPAN_C,
            deadband_span_c: float = DEADBAND_WIDER_C) -> tuple[np.ndarray, np.ndarray]:
        """The comfort-safe box (lo, hi), (N, 3) each, around the rule's actions ``base`` (N, 3) of
        ``zones``: every point of it passes ``guard``'s range checks unchanged (only its rate limits
        may act), the deadband's and centre's bounds being the guard's own functions."""
        sp_min = np.array([z.setpoint_min_c for z in zones], dtype=np.float64)
        sp_max = np.array([z.setpoint_max_c for z in zones], dtype=np.float64)
        floor = np.array([z.safe_airflow_floor_cfm for z in zones], dtype=np.float64)
        top = np.array([z.supply_airflow_max_cfm for z in zones], dtype=np.float64)
        lo, hi = np.empty_like(base, dtype=np.float64), np.empty_like(base, dtype=np.float64)
        min_db, max_db = deadband_bounds(guard, sp_min, sp_max)
        lo[:, 1] = np.clip(base[:, 1] - deadband_span_c, min_db, max_db)
        hi[:, 1] = np.clip(base[:, 1] + deadband_span_c, min_db, max_db)
        # The centre's range with the widest deadband of the box holds for every deadband in it.
        c_lo, c_hi = centre_bounds(sp_min, sp_max, hi[:, 1])
        lo[:, 0] = np.clip(base[:, 0] - setpoint_span_c, c_lo, c_hi)
        hi[:, 0] = np.clip(base[:, 0] + setpoint_span_c, c_lo, c_hi)
        lo[:, 2] = floor
        hi[:, 2] = np.clip(base[:, 2] + AIRFLOW_ABOVE_FRAC * top, floor, np.maximum(floor, top))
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

    def excite(self, base: np.ndarray, u: np.ndarray, zones: Sequence[ZoneLimits],
               guard: GuardConfig) -> np.ndarray:
        """The rule's actions ``base`` (N, 3) moved by the steps ``u`` (N, 3) within :meth:`box`:
        from the rule's own value (brought into the box), ``u`` in [-1, 0] moves towards the box's
        bottom, in [0, 1] towards its top; 0 = the rule's."""
        lo, hi = self.box(base, zones, guard, setpoint_span_c=self.setpoint_span_c,
                          deadband_span_c=self.deadband_span_c)
        own = np.clip(base, lo, hi)
        out = np.where(u < 0, own + u * (own - lo), own + u * (hi - own))
        return np.clip(out, lo, hi)  # the last rounding never leaves the box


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
        guard = self.actuator.guard  # the box lies inside what this guard accepts
        base = actions[rows]
        zones = [guard.zones[self.zone_ids[i]] for i in ids]
        excited = self.excitation.excite(base, self.excitation.steps(ids), zones, guard.config)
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
