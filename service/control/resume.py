"""After a restart on a live BMS: the pending step (s_t, a_t) of the last stored tick, so the first
tick after the restart completes its transition (when it comes within one tick period)."""

from __future__ import annotations

from datetime import timedelta

import numpy as np

from adapters.base import ZoneCommand
from policies.features import READING_FIELDS, REBUILD_HOURS, StateBuilder
from service.control.names import BMS_OWN
from service.control.ports import ResumeSource, StoredObservation, StoredTick
from service.control.readings import ReadingValidator
from service.control.report import Pending
from service.control.transitions import Transitions


def _nan(v) -> float:
    return np.nan if v is None else v


def _tick_inputs(ts, obs: dict[str, StoredObservation], zone_ids: list[str]):
    """One stored tick as the state builder's inputs ``(ts, col, outdoor_t, outdoor_rh, comfort)``."""
    col = {f: np.array([_nan(obs[z].values[f]) if z in obs else np.nan for z in zone_ids]) for f in READING_FIELDS}
    comfort = np.array([_nan(obs[z].comfort_index) if z in obs else np.nan for z in zone_ids])
    any_obs = next(iter(obs.values()), None)
    out_t = _nan(any_obs.outdoor_air_temp_c) if any_obs else np.nan
    out_rh = _nan(any_obs.outdoor_rh_pct) if any_obs else np.nan
    return ts, col, out_t, out_rh, comfort


def restore_pending(last: StoredTick, resume: ResumeSource, zone_ids: list[str], builder: StateBuilder,
                    transitions: Transitions, validator: ReadingValidator, last_safe: dict,
                    serving: dict[str, str] | None = None) -> int:
    """Rebuild the state builder's history from the stored observations of the last
    REBUILD_HOURS, then fill ``transitions.pending``, the last safe values and the jump check's last
    temperatures from ``last`` (with the AHU context of each zone's serving AHU, ``serving``: zone ->
    AHU); the number of zones restored."""
    history = resume.observations_since(last.tick_time - timedelta(hours=REBUILD_HOURS), last.tick_time)
    history.setdefault(last.tick_time, last.observations)
    states = builder.rebuild(_tick_inputs(t, history[t], zone_ids) for t in sorted(history))
    obs, decs = last.observations, last.decisions
    if states is None:
        return 0
    restored = 0
    for i, zid in enumerate(zone_ids):
        o, d = obs.get(zid), decs.get(zid)
        if o is None or d is None or not o.valid:
            continue
        if d.source in BMS_OWN:
            a_raw = None
        elif d.written and d.temp_setpoint_c is not None:
            a_raw = np.array([d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm])
            last_safe[zid] = ZoneCommand(zid, d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm)
        else:
            continue
        aid = (serving or {}).get(zid)
        ahu = (aid, *last.ahus.get(aid, (None, None))) if aid is not None else (None, None, None)
        transitions.pending[zid] = Pending(last.tick_time, states[i], a_raw, d.source, d.policy_version, ahu)
        validator.last_temp[zid] = o.zone_air_temp_c
        restored += 1
    return restored
