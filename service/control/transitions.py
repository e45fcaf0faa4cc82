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


class Transitions:
    """The pending (s_t, a_t) per zone; one transition per zone per tick when the chain holds."""

    def __init__(self, zone_ids: list[str], tick_period: timedelta):
        self.zone_ids = zone_ids
        self.tick_period = tick_period
        self.pending: dict[str, Pending] = {}

    def complete(self, frame: ReadingFrame, states: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
                 site_id: int | None) -> list[dict]:
        """The transitions this reading completes (rows of the ``transitions`` table)."""
        ts, col, valid = frame.ts, frame.col, frame.valid
        finite_state = np.isfinite(states).all(axis=1)
        steps: list[tuple[int, Pending, np.ndarray]] = []
        for i, zid in enumerate(self.zone_ids):
            p = self.pending.pop(zid, None)
            if p is None or not valid[i] or ts - p.tick_time > 1.5 * self.tick_period:
                continue
            a_raw = p.action_raw
            if a_raw is None:  # the BMS's own action: what was in force over the step
                h, c = col["heating_setpoint_c"][i], col["cooling_setpoint_c"][i]
                a_raw = np.array([(h + c) / 2, c - h, col["supply_airflow_setpoint_cfm"][i]])
            if not finite_state[i] or not all(math.isfinite(x) for x in a_raw):
                continue  # e.g. a comfort model that did not converge: no usable transition
            steps.append((i, p, a_raw))
        if not steps:
            return []
        idx = np.array([i for i, _, _ in steps])
        a_raw_all = np.array([a for _, _, a in steps])
        prev = np.array([p.state for _, p, _ in steps])
        a_unit_all = normalize_actions(a_raw_all, prev).tolist()  # in the safe box of the state decided in
        prev_states = prev.tolist()
        next_states = states[idx].tolist()
        r_list, d_list, a_raw_list = rewards[idx].tolist(), dones[idx].tolist(), a_raw_all.tolist()
        return [dict(site_id=site_id, zone_id=self.zone_ids[i], tick_time=p.tick_time, next_tick_time=ts,
                     state=prev_states[k], action=a_unit_all[k], action_raw=a_raw_list[k], reward=r_list[k],
                     next_state=next_states[k], done=d_list[k], source=p.source, policy_version=p.policy_version,
                     ahu_id=p.ahu[0], ahu_sat_setpoint_c=p.ahu[1], ahu_supply_air_temp_c=p.ahu[2])
                for k, (i, p, _) in enumerate(steps)]

    def remember(self, ts: datetime, outcomes: list[ZoneOutcome], valid: np.ndarray, states: np.ndarray,
                 versions: dict[str, str | None], ahu_context: dict[str, tuple] | None = None) -> None:
        """(s_t, a_t) of this tick, for the next tick to complete; ``ahu_context``: zone -> (serving
        AHU, its SAT setpoint, its measured SAT) as read at t (service.control.ahus)."""
        ahu_context = ahu_context or {}
        finite_state = np.isfinite(states).all(axis=1)
        for i, o in enumerate(outcomes):
            if not valid[i]:
                continue
            if o.source in BMS_OWN:
                a_raw = None
            elif o.written:
                c = o.command
                a_raw = np.array([c.zone_temp_setpoint_c, c.deadband_c, c.supply_airflow_setpoint_cfm])
            else:
                continue  # nothing known to be in force: no transition for this step
            if finite_state[i]:
                self.pending[o.zone_id] = Pending(ts, states[i].copy(), a_raw, str(o.source), versions.get(o.zone_id),
                                                  ahu_context.get(o.zone_id, NO_AHU))
