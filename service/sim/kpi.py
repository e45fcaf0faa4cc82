"""Closed-loop KPIs of a run, accumulated tick by tick.

* ``energy_kwh``: metered HVAC energy (electricity + gas) - the ground truth.
* ``energy_estimate_kwh``: the heat-transfer model of :mod:`policies.power`, summed over zones.
* ``comfort_violation_pct``: share of occupied zone-ticks with |comfort index| > 0.5.
* ``tdis_kh_per_zone``: BOPTEST thermal discomfort - the integral over occupied time of the
  zone air temperature's distance outside the seasonal comfort band (summer June-September
  23-26 degC, otherwise 20-23.5 degC, as algorithm 4), in K.h, summed over zones / zones.
* ``occupied_outside_band_pct``: share of occupied zone-ticks with the zone air outside that band.
* ``safe_airflow_violations``: occupied zone-ticks whose *delivered* (measured) supply airflow was
  below the zone's safe airflow floor (by more than ``AIRFLOW_TOL_REL``, the adapter's mass-to-volume
  conversion) while the zone received air at all. The command after the guard cannot be below the
  floor (the guard makes that zero by construction), so this judges what reached the zone.
* ``occupied_no_supply_air_zone_ticks``: occupied zone-ticks with no supply air at all (the air
  system off by the building's availability schedule, e.g. after 22:00 while the occupancy schedule
  still holds people): outside a supervisory controller's authority, counted apart.
* ``airflow_commands_below_floor``: commands written below the floor plus unsafe writes (must be 0).
* ``guard_clamp_share``: share of decided zone-ticks the guard changed (any clamp, rate limits
  included), ``guard_clamps_by_reason`` per clamp.
* ``ahu_*_ticks``: AHU-ticks decided by the g36 rule, of them SAT written / AHU degraded.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from policies.rbc import SUMMER_BAND_C, WINTER_BAND_C
from service.control.names import Source
from service.control.report import TickReport

AIRFLOW_TOL_REL = 0.005  # delivered airflow within 0.5 % below the floor counts as at the floor


@dataclass
class KpiAccumulator:
    n_zones: int
    floors: dict[str, float]
    summer_months: tuple[int, ...] = (6, 7, 8, 9)
    ticks: int = 0
    electricity_kwh: float = 0.0
    gas_kwh: float = 0.0
    estimate_kwh: float = 0.0
    occupied_zone_ticks: int = 0
    violations: int = 0
    violations_iso: int = 0
    abs_pmv_sum: float = 0.0
    abs_iso_sum: float = 0.0
    tdis_kh: float = 0.0
    tdis_cold_kh: float = 0.0
    tdis_warm_kh: float = 0.0
    outside_band_ticks: int = 0
    ahu_ticks: int = 0
    ahu_written_ticks: int = 0
    ahu_degraded_ticks: int = 0
    degraded_zone_ticks: int = 0
    safe_airflow_violations: int = 0
    no_supply_air_zone_ticks: int = 0
    commands_below_floor: int = 0
    clamped_zone_ticks: int = 0
    unsafe_writes: int = 0
    reward_sum: float = 0.0
    reward_n: int = 0
    transitions: int = 0
    sources: Counter = field(default_factory=Counter)
    fallbacks: Counter = field(default_factory=Counter)
    clamps: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self._floor_cfm: np.ndarray | None = None

    def add(self, r: TickReport) -> None:
        self.ticks += 1
        self.electricity_kwh += r.hvac_electricity_kwh or 0.0
        self.gas_kwh += r.hvac_gas_kwh or 0.0
        v = r.valid
        self.degraded_zone_ticks += int((~v).sum())
        self.estimate_kwh += float(np.nansum(r.power_estimate_w[v])) * r.tick_hours / 1000.0
        occ = v & (np.asarray(r.occupancy_people) > 0)  # NaN compares false (as nan_to_num's 0 did)
        self.occupied_zone_ticks += int(occ.sum())
        ci = np.abs(r.comfort_index[occ])
        iso = np.abs(r.iso_pmv[occ])
        self.violations += int((ci > 0.5).sum())
        self.violations_iso += int((iso > 0.5).sum())
        self.abs_pmv_sum += float(ci.sum())
        self.abs_iso_sum += float(iso.sum())
        lo, hi = SUMMER_BAND_C if r.month in self.summer_months else WINTER_BAND_C
        t = r.zone_air_temp_c[occ]
        cold = np.maximum(lo - t, 0.0).sum() * r.tick_hours
        warm = np.maximum(t - hi, 0.0).sum() * r.tick_hours
        self.tdis_cold_kh += float(cold)
        self.tdis_warm_kh += float(warm)
        self.tdis_kh += float(cold + warm)
        self.outside_band_ticks += int(((t < lo) | (t > hi)).sum())
        if r.supply_airflow_cfm is not None:
            if self._floor_cfm is None or len(self._floor_cfm) != len(r.zone_ids):
                self._floor_cfm = np.array([self.floors[z] for z in r.zone_ids], dtype=float)
            flow = np.asarray(r.supply_airflow_cfm, dtype=float)[occ]
            floor = self._floor_cfm[occ]
            measured = np.isfinite(flow)
            self.no_supply_air_zone_ticks += int((measured & (flow <= 0.0)).sum())
            self.safe_airflow_violations += int((measured & (flow > 0.0)
                                                 & (flow < floor * (1.0 - AIRFLOW_TOL_REL))).sum())
        for a in r.ahus:
            self.ahu_ticks += 1
            self.ahu_degraded_ticks += int(not a.valid)
            self.ahu_written_ticks += int(a.written)
        for o in r.outcomes:
            self.sources[o.source] += 1
            if o.reason and o.valid:
                self.fallbacks[o.reason.split(":")[0]] += 1
            if o.clamps:
                self.clamped_zone_ticks += 1
                self.clamps.update(c.split(":")[0] for c in o.clamps)
            if o.written and o.command is not None and o.command.supply_airflow_setpoint_cfm < self.floors[o.zone_id] - 1e-9:
                self.commands_below_floor += 1
        self.unsafe_writes += r.unsafe_writes
        self.reward_sum += float(np.sum(r.rewards))
        self.reward_n += len(r.rewards)
        self.transitions += r.transitions

    def result(self) -> dict:
        occ = max(self.occupied_zone_ticks, 1)
        decided = sum(self.sources[s] for s in (Source.POLICY, Source.RBC, Source.OVERRIDE, Source.EXPLORE))
        policy_fallbacks = sum(self.fallbacks.values())
        return {
            "energy_kwh": round(self.electricity_kwh + self.gas_kwh, 3),
            "energy_electricity_kwh": round(self.electricity_kwh, 3),
            "energy_gas_kwh": round(self.gas_kwh, 3),
            "energy_estimate_kwh": round(self.estimate_kwh, 3),
            "comfort_violation_pct": round(100.0 * self.violations / occ, 3),
            "comfort_violation_pct_iso": round(100.0 * self.violations_iso / occ, 3),
            "mean_abs_pmv": round(self.abs_pmv_sum / occ, 4),
            "mean_abs_pmv_iso": round(self.abs_iso_sum / occ, 4),
            "tdis_kh_per_zone": round(self.tdis_kh / self.n_zones, 3),
            "tdis_cold_kh_per_zone": round(self.tdis_cold_kh / self.n_zones, 3),
            "tdis_warm_kh_per_zone": round(self.tdis_warm_kh / self.n_zones, 3),
            "occupied_outside_band_pct": round(100.0 * self.outside_band_ticks / occ, 3),
            "ahu_ticks": self.ahu_ticks,
            "ahu_written_ticks": self.ahu_written_ticks,
            "ahu_degraded_ticks": self.ahu_degraded_ticks,
            "safe_airflow_violations": self.safe_airflow_violations,
            "occupied_no_supply_air_zone_ticks": self.no_supply_air_zone_ticks,
            "airflow_commands_below_floor": self.commands_below_floor + self.unsafe_writes,
            "unsafe_writes": self.unsafe_writes,
            "ticks": self.ticks,
            "zones": self.n_zones,
            "degraded_zone_ticks": self.degraded_zone_ticks,
            "occupied_zone_ticks": self.occupied_zone_ticks,
            "transitions": self.transitions,
            "mean_reward": round(self.reward_sum / max(self.reward_n, 1), 5),
            "decisions_by_source": dict(self.sources),
            "fallback_share": round(policy_fallbacks / decided, 5) if decided else 0.0,
            "fallbacks_by_reason": dict(self.fallbacks),
            "guard_clamp_share": round(self.clamped_zone_ticks / decided, 5) if decided else 0.0,
            "guard_clamps_by_reason": dict(self.clamps),
        }
