"""Transitions (s_t, a_t, r_t, s_t+1): the pending step of every zone, completed by the next
tick's reading, and the rows they become."""

from __future__ import annotations

import math
from datetime import datetime, timedelta

import numpy as np

from policies.features import normalize_actions
from service.control.names import BMS_OWN
from service.control.readings import ReadingFrame
from service.control.report import NO_AHU, Pending, ZoneOutcome
from service.store.columns import ColumnRows


class Transitions:
    """The pending (s_t, a_t) per zone; one transition per zone per tick when the chain holds."""

    def __init__(self, zone_ids: list[str], tick_period: timedelta):
        self.zone_ids = zone_ids
        self.tick_period = tick_period
        self.pending: dict[str, Pending] = {}

    def complete(self, frame: ReadingFrame, states: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
                 site_id: int | None) -> ColumnRows | list:
        """The transitions this reading completes (rows of the ``transitions`` table, as columns)."""
        ts, col, valid = frame.ts, frame.col, frame.valid
        finite_state = np.isfinite(states).all(axis=1)
        limit = 1.5 * self.tick_period
        gap: dict[datetime, bool] = {}  # per pending tick time (one for nearly every zone): too old?
        steps: list[tuple[int, Pending]] = []
        pending = self.pending
        for i, zid in enumerate(self.zone_ids):
            p = pending.pop(zid, None)
            if p is None or not valid[i]:
                continue
            too_old = gap.get(p.tick_time)
            if too_old is None:
                too_old = gap[p.tick_time] = ts - p.tick_time > limit
            if not too_old:
                steps.append((i, p))
        if not steps:
            return []
        idx = np.array([i for i, _ in steps], dtype=np.intp)
        nan3 = (math.nan, math.nan, math.nan)
        a_raw_all = np.array([p.action_raw if p.action_raw is not None else nan3 for _, p in steps], dtype=np.float64)
        own = np.fromiter((p.action_raw is None for _, p in steps), dtype=bool, count=len(steps))
        if own.any():  # the BMS's own action: what was in force over the step
            h, c = col["heating_setpoint_c"][idx[own]], col["cooling_setpoint_c"][idx[own]]
            a_raw_all[own] = np.column_stack([(h + c) / 2, c - h, col["supply_airflow_setpoint_cfm"][idx[own]]])
        # e.g. a comfort model that did not converge: no usable transition
        usable = finite_state[idx] & np.isfinite(a_raw_all).all(axis=1)
        if not usable.all():
            steps = [st for st, u in zip(steps, usable.tolist()) if u]
            idx, a_raw_all = idx[usable], a_raw_all[usable]
        if not steps:
            return []
        prev = np.array([p.state for _, p in steps])
        a_unit = normalize_actions(a_raw_all, prev)  # in the safe box of the state decided in
        a_unit_all = a_unit.tolist()
        prev_states = prev.tolist()
        next_arr = states[idx]
        next_states = next_arr.tolist()
        r_list, d_list, a_raw_list = rewards[idx].tolist(), dones[idx].tolist(), a_raw_all.tolist()
        ps = [p for _, p in steps]
        n = len(ps)
        ahu_id, ahu_sat, ahu_measured = zip(*(p.ahu for p in ps))  # serving AHU, its SAT setpoint, its measured SAT
        rows = ColumnRows({
            "site_id": [site_id] * n, "zone_id": [self.zone_ids[i] for i in idx.tolist()],
            "tick_time": [p.tick_time for p in ps], "next_tick_time": [ts] * n, "state": prev_states,
            "action": a_unit_all, "action_raw": a_raw_list, "reward": r_list, "next_state": next_states,
            "done": d_list, "source": [p.source for p in ps], "policy_version": [p.policy_version for p in ps],
            "ahu_id": list(ahu_id), "ahu_sat_setpoint_c": list(ahu_sat), "ahu_supply_air_temp_c": list(ahu_measured)})
        # The arrays those lists came from: the store packs them as they are (service.store.vectors).
        for name, arr in (("state", prev), ("action", a_unit), ("action_raw", a_raw_all), ("next_state", next_arr)):
            rows.keep_array(name, arr)
        return rows

    def remember(self, ts: datetime, outcomes: list[ZoneOutcome], valid: np.ndarray, states: np.ndarray,
                 versions: dict[str, str | None], ahu_context: dict[str, tuple] | None = None) -> None:
        """(s_t, a_t) of this tick, for the next tick to complete; ``ahu_context``: zone -> (serving
        AHU, its SAT setpoint, its measured SAT) as read at t (service.control.ahus)."""
        ahu_context = ahu_context or {}
        finite_state = np.isfinite(states).all(axis=1)
        kept = states.copy()  # one copy; each pending state is a row of it
        nan3 = (math.nan, math.nan, math.nan)
        written = np.array([(o.command.zone_temp_setpoint_c, o.command.deadband_c,
                             o.command.supply_airflow_setpoint_cfm) if o.written else nan3 for o in outcomes],
                           dtype=np.float64).reshape(-1, 3)
        for i in np.flatnonzero(valid & finite_state).tolist():
            o = outcomes[i]
            if o.source in BMS_OWN:
                a_raw = None
            elif o.written:
                a_raw = written[i]
            else:
                continue  # nothing known to be in force: no transition for this step
            self.pending[o.zone_id] = Pending(ts, kept[i], a_raw, str(o.source), versions.get(o.zone_id),
                                              ahu_context.get(o.zone_id, NO_AHU))
