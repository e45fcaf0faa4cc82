"""The rows one tick persists (service.store.db.TickBatch): the tick, every zone's observation and
decision, the transitions it completed, and what shadow candidates would have decided."""

from __future__ import annotations

import logging
import math
from datetime import datetime
from typing import Callable

import numpy as np

from policies.guard import SafetyGuard
from service.control.assess import Assessment
from service.control.readings import REQUIRED_FIELDS, ReadingFrame
from service.control.report import ZoneOutcome, tick_outcome
from service.store.columns import ColumnRows
from service.store.db import TickBatch, mark_decisions_written

log = logging.getLogger(__name__)


def _f(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _column(values: np.ndarray) -> list:
    """Floats of a column, None where not finite (NULL in the store)."""
    a = np.asarray(values, dtype=float)
    out = a.tolist()
    for k in np.flatnonzero(~np.isfinite(a)).tolist():
        out[k] = None
    return out


def _observations(frame: ReadingFrame, a: Assessment, zone_ids: list[str], site_id) -> ColumnRows:
    r = frame.reading
    n = len(zone_ids)
    columns = dict(site_id=[site_id] * n, tick_time=[r.timestamp] * n,
                   outdoor_air_temp_c=[_f(r.outdoor_air_temp_c)] * n, outdoor_rh_pct=[_f(r.outdoor_rh_pct)] * n,
                   zone_id=list(zone_ids), valid=frame.valid.tolist(), degraded_reason=list(frame.reasons))
    columns.update({k: _column(frame.col[k]) for k in REQUIRED_FIELDS})
    columns.update(comfort_index=_column(a.comfort_index), iso_pmv=_column(a.iso_pmv),
                   power_estimate_w=_column(a.power_w))
    return ColumnRows(columns)


def _decisions(ts: datetime, outcomes: list[ZoneOutcome], versions: dict, site_id) -> ColumnRows:
    nan3 = (math.nan, math.nan, math.nan)
    n = len(outcomes)
    proposed = np.array([o.proposed if o.proposed is not None else nan3 for o in outcomes], dtype=float).reshape(n, 3)
    final = np.array([(o.command.zone_temp_setpoint_c, o.command.deadband_c, o.command.supply_airflow_setpoint_cfm)
                      if o.command is not None else nan3 for o in outcomes], dtype=float).reshape(n, 3)
    zone_ids = [o.zone_id for o in outcomes]
    return ColumnRows({
        "site_id": [site_id] * n, "zone_id": zone_ids, "tick_time": [ts] * n,
        "source": [str(o.source) for o in outcomes], "policy_version": list(map(versions.get, zone_ids)),
        "clamps": [list(o.clamps) for o in outcomes], "fallback_reason": [o.reason for o in outcomes],
        "written": [False] * n, "write_error": [None] * n,
        "proposed_temp_setpoint_c": _column(proposed[:, 0]), "proposed_deadband_c": _column(proposed[:, 1]),
        "proposed_airflow_setpoint_cfm": _column(proposed[:, 2]), "temp_setpoint_c": _column(final[:, 0]),
        "deadband_c": _column(final[:, 1]), "airflow_setpoint_cfm": _column(final[:, 2]),
        "ood_score": _column(np.array([o.ood_score for o in outcomes], dtype=float)),
    })


def observation_rows(frame: ReadingFrame, a: Assessment, zone_ids: list[str], site_id) -> ColumnRows:
    """Every zone's observation row of the tick (final once the readings are assessed)."""
    return _observations(frame, a, zone_ids, site_id)


def tick_batch(frame: ReadingFrame, a: Assessment, outcomes: list[ZoneOutcome], versions: dict,
               transitions: list[dict], zone_ids: list[str], site_id, seq: int, started_at: datetime,
               observations: ColumnRows | None = None) -> TickBatch:
    """The tick's rows (``observations``: made already by :func:`observation_rows`)."""
    r = frame.reading
    n_valid = int(frame.valid.sum())
    tick = dict(
        site_id=site_id, tick_time=r.timestamp, seq=seq, started_at=started_at, duration_s=0.0,
        outcome=tick_outcome(n_valid, len(frame.valid)), zones_ok=n_valid, zones_degraded=len(frame.valid) - n_valid,
        outdoor_air_temp_c=_f(r.outdoor_air_temp_c),
        hvac_electricity_kwh=_f(r.hvac_electricity_kwh) if r.hvac_electricity_kwh is not None else None,
        hvac_gas_kwh=_f(r.hvac_gas_kwh) if r.hvac_gas_kwh is not None else None,
    )
    if observations is None:
        observations = _observations(frame, a, zone_ids, site_id)
    return TickBatch(tick=tick, observations=observations,
                     decisions=_decisions(r.timestamp, outcomes, versions, site_id), transitions=transitions)


def mark_written(batch: TickBatch, written: set[str], failed: dict[str, str]) -> None:
    mark_decisions_written(batch.decisions, written, failed)


def shadow_rows(snapshot: Callable[[datetime], list] | None, ts: datetime, states: np.ndarray, valid: np.ndarray,
                outcomes: list[ZoneOutcome], zones, zone_ids: list[str], guard: SafetyGuard, site_id, *,
                base: Callable[[list[int]], np.ndarray] | None = None, rule_name: str | None = None) -> list[dict]:
    """What each shadow candidate would decide for the valid zones of its group: through the
    guard's bounds (no state change), logged only - this never reaches the adapter. ``base(idx)``:
    the site's rule at those rows (a residual candidate's base; one of another base rule is skipped)."""
    from service.control.decide import policy_commands

    if snapshot is None:
        return []
    rows: list[dict] = []
    for model_id, group, policy in snapshot(ts):
        idx = [i for i in np.flatnonzero(valid) if group is None or zones[zone_ids[i]].group == group]
        if not idx:
            continue
        if getattr(policy, "action_mode", "absolute") == "residual" and (
                base is None or (rule_name is not None and getattr(policy, "base_rule", None) != rule_name)):
            continue  # its corrections are to another rule than this site's
        try:
            a_unit, score = policy.act(states[idx])
            raw = policy_commands(policy, a_unit, states[idx], lambda idx=idx: base(idx))
        except Exception:  # noqa: BLE001 - a broken shadow never disturbs control
            log.exception("shadow model %s failed", model_id)
            continue
        ids = [zone_ids[i] for i in idx]
        safe, clamps = guard.check_many(ids, raw, rate_limit=False, commit=False)
        for k, i in enumerate(idx):
            live = outcomes[i].command
            rows.append(dict(
                site_id=site_id, zone_id=ids[k], tick_time=ts, model_id=model_id,
                temp_setpoint_c=float(safe[k, 0]), deadband_c=float(safe[k, 1]), airflow_setpoint_cfm=float(safe[k, 2]),
                ood_score=float(score[k]) if np.isfinite(score[k]) else None,
                would_fall_back=bool(not np.isfinite(score[k]) or score[k] > policy.ood_threshold),
                clamps=list(clamps[k]), live_source=str(outcomes[i].source),
                live_temp_setpoint_c=live.zone_temp_setpoint_c if live else None,
                live_deadband_c=live.deadband_c if live else None,
                live_airflow_setpoint_cfm=live.supply_airflow_setpoint_cfm if live else None,
            ))
    return rows
