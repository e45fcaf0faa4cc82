"""What one tick hands back: per-zone outcomes and the tick report (plus the pending step and the
phase stopwatch the loop keeps)."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

from adapters.base import ZoneCommand
from service.store.columns import column


@dataclass
class Pending:
    """(s_t, a_t) waiting for s_{t+1}."""

    tick_time: datetime
    state: np.ndarray
    action_raw: np.ndarray | None  # None for native: taken from the next reading
    source: str
    policy_version: str | None
    ahu: tuple = (None, None, None)  # (serving AHU, SAT setpoint, measured SAT) at tick_time


NO_AHU = (None, None, None)


@dataclass
class ZoneOutcome:
    zone_id: str
    valid: bool
    reason: str | None
    source: str
    command: ZoneCommand | None
    clamps: tuple[str, ...] = ()
    written: bool = False
    proposed: tuple[float, float, float] | None = None  # before the guard
    ood_score: float = float("nan")


@dataclass
class TickReport:
    tick_time: datetime
    outcome: str
    duration_s: float
    zone_ids: list[str]
    valid: np.ndarray
    comfort_index: np.ndarray
    iso_pmv: np.ndarray
    occupancy_people: np.ndarray
    zone_air_temp_c: np.ndarray
    power_estimate_w: np.ndarray
    month: int
    tick_hours: float
    hvac_electricity_kwh: float | None
    hvac_gas_kwh: float | None
    outcomes: list[ZoneOutcome] = field(default_factory=list)
    transitions: int = 0
    rewards: list[float] = field(default_factory=list)
    unsafe_writes: int = 0
    timings: dict[str, float] = field(default_factory=dict)  # seconds per phase
    # AHU outcomes (service.control.g36.AhuOutcome): every AHU's under g36; else only those an
    # operator override drove (the KPI counts AHU-ticks a rule or an operator decided).
    ahus: list = field(default_factory=list)
    # The supply airflow each zone's terminal delivered (measured, as read this tick; NaN where unread):
    # the safe-airflow KPI judges what reached the zone, not the command after the guard.
    supply_airflow_cfm: np.ndarray | None = None


def build_report(frame, a, outcomes: list[ZoneOutcome], transitions: list[dict], unsafe_writes: int,
                 watch: Stopwatch, tick_period) -> TickReport:
    """The report of a tick (frame: service.control.readings.ReadingFrame, a: its Assessment)."""
    r = frame.reading
    return TickReport(
        tick_time=frame.ts, outcome=tick_outcome(int(frame.valid.sum()), len(frame.valid)),
        duration_s=watch.elapsed(), zone_ids=[o.zone_id for o in outcomes], valid=frame.valid,
        comfort_index=a.comfort_index, iso_pmv=a.iso_pmv, occupancy_people=frame.col["occupancy_people"],
        zone_air_temp_c=frame.col["zone_air_temp_c"], power_estimate_w=a.power_w, month=int(frame.ts.month),
        tick_hours=tick_period.total_seconds() / 3600.0, hvac_electricity_kwh=r.hvac_electricity_kwh,
        hvac_gas_kwh=r.hvac_gas_kwh, outcomes=outcomes, transitions=len(transitions),
        rewards=list(column(transitions, "reward")), unsafe_writes=unsafe_writes, timings=dict(watch.timings),
        supply_airflow_cfm=frame.col["supply_airflow_cfm"])


def tick_outcome(n_valid: int, n: int) -> str:
    return "ok" if n_valid == n else ("degraded" if n_valid else "all_degraded")


class Stopwatch:
    """Seconds per phase of one tick (``TickReport.timings``)."""

    def __init__(self, t0: float):
        self.t0 = t0
        self.timings: dict[str, float] = {}
        self._lap_t = t0

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.timings[phase] = self.timings.get(phase, 0.0) + now - self._lap_t
        self._lap_t = now

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


def observe_tick(m, report: TickReport, col: dict[str, np.ndarray], floor_cfm: np.ndarray) -> None:
    """The tick's metrics (service.metrics.Metrics)."""
    m.tick_duration.labels(report.outcome).observe(report.duration_s)
    m.ticks.labels(report.outcome).inc()
    m.last_success.set(time.time())
    m.zones_controlled.set(int(report.valid.sum()))
    m.zones_degraded.set(int((~report.valid).sum()))
    m.observe_report(report)  # occupancy, comfort violations, per-zone decisions, tick period
    for source, count in Counter(o.source for o in report.outcomes).items():
        m.decisions.labels(source).inc(count)
    if report.hvac_electricity_kwh:
        m.hvac_energy.labels("electricity").inc(report.hvac_electricity_kwh)
    if report.hvac_gas_kwh:
        m.hvac_energy.labels("natural_gas").inc(report.hvac_gas_kwh)
    if len(report.zone_ids) > 1000:  # per-zone series only where the cardinality is sane
        return
    m.zones.update(report.zone_ids, report.valid.tolist(), (
        col["zone_air_temp_c"].tolist(), col["heating_setpoint_c"].tolist(), col["cooling_setpoint_c"].tolist(),
        col["supply_airflow_cfm"].tolist(), col["supply_airflow_setpoint_cfm"].tolist(), floor_cfm.tolist(),
        report.comfort_index.tolist(), report.power_estimate_w.tolist(),
        np.nan_to_num(np.asarray(report.occupancy_people, dtype=float)).tolist()))
