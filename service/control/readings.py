"""Validation of one tick's readings: which zones are usable, and why the others are not.

A zone whose reading is missing, NaN, stale, physically impossible or jumps impossibly is
*degraded*: it holds its last safe values this tick (nothing is written to it). One bad zone
never blocks the rest; an unusable outdoor reading degrades every zone.
"""

from __future__ import annotations

import math
from operator import attrgetter
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Mapping

import numpy as np

from adapters.base import ZONE_READING_PLAUSIBLE, SiteReading, ZoneReading
from policies.features import READING_FIELDS
from service.metrics import Metrics
from service.site import ZoneConfig

# The zone readings a tick needs (each one is also a state feature).
REQUIRED_FIELDS = READING_FIELDS
# Physically possible ranges of each reading (adapters.base, with the reading type).
PLAUSIBLE = ZONE_READING_PLAUSIBLE
MAX_TEMP_JUMP_C_PER_TICK = 8.0


@dataclass
class ReadingFrame:
    """One tick's readings as per-zone columns, with each zone's verdict."""

    reading: SiteReading
    valid: np.ndarray  # (n,) bool
    reasons: list[str | None]  # why a zone is degraded (None: valid)
    col: dict[str, np.ndarray]  # REQUIRED_FIELDS -> (n,) values, NaN where missing
    reheat_w: np.ndarray
    outdoor_ok: bool

    @property
    def ts(self) -> datetime:
        return self.reading.timestamp

    @property
    def outdoor_air_temp_c(self) -> float:
        return self.reading.outdoor_air_temp_c if self.outdoor_ok else np.nan

    @property
    def outdoor_rh_pct(self) -> float:
        return self.reading.outdoor_rh_pct if self.outdoor_ok else np.nan


class ReadingValidator:
    """Stateful per zone: remembers the last valid temperature for the jump check."""

    def __init__(self, zones: Mapping[str, ZoneConfig], zone_ids: list[str], tick_period: timedelta, metrics: Metrics):
        self.zones = zones
        self.zone_ids = zone_ids
        self.tick_period = tick_period
        self.metrics = metrics
        self.last_temp: dict[str, float] = {}

    def check_zone(self, zid: str, r: ZoneReading | None, ts: datetime, error: str | None) -> str | None:
        """Why this zone's reading cannot be used (None: it can)."""
        if r is None:
            return f"missing:{error}" if error else "missing"
        for f in REQUIRED_FIELDS:
            v = getattr(r, f)
            if v is None:
                return f"missing:{f}"
            if not math.isfinite(v):
                return f"non_finite:{f}"
        for f, (lo, hi) in PLAUSIBLE.items():
            if not lo <= getattr(r, f) <= hi:
                return f"impossible:{f}"
        zone = self.zones[zid]
        if r.supply_airflow_cfm < 0 or r.supply_airflow_cfm > 3 * zone.supply_airflow_max_cfm:
            return "impossible:supply_airflow_cfm"
        if r.supply_airflow_setpoint_cfm < 0:
            return "impossible:supply_airflow_setpoint_cfm"
        if r.sampled_at is not None and ts - r.sampled_at > 2 * self.tick_period:
            return "stale"
        prev = self.last_temp.get(zid)
        if prev is not None and abs(r.zone_air_temp_c - prev) > MAX_TEMP_JUMP_C_PER_TICK:
            return "jump:zone_air_temp_c"
        return None

    def frame(self, reading: SiteReading) -> ReadingFrame:
        ts = reading.timestamp
        n = len(self.zone_ids)
        outdoor_ok = all(v is not None and math.isfinite(v) for v in (reading.outdoor_air_temp_c, reading.outdoor_rh_pct))
        got = [reading.zones.get(zid) for zid in self.zone_ids]
        present = np.fromiter((r is not None for r in got), dtype=bool, count=n)
        raw = np.full((n, len(REQUIRED_FIELDS)), np.nan)
        reheat = np.full(n, np.nan)
        if present.any():  # None -> NaN (numpy's float conversion), column by column over the zones
            vals = np.array([_VALUES(r) for r in got if r is not None], dtype=np.float64).reshape(-1, len(_VALUES_OF))
            raw[present], reheat[present] = vals[:, :-1], vals[:, -1]
        # Every zone these array checks pass is one check_zone passes (the same comparisons, on the
        # same floats); the rest - rare - get their exact reason from check_zone, in its order.
        ok = present & np.isfinite(raw).all(axis=1) if outdoor_ok else np.zeros(n, dtype=bool)
        if ok.any():
            c = {f: raw[:, j] for j, f in enumerate(REQUIRED_FIELDS)}
            with np.errstate(invalid="ignore"):
                for f, (lo, hi) in PLAUSIBLE.items():
                    ok &= (lo <= c[f]) & (c[f] <= hi)
                flow = c["supply_airflow_cfm"]
                ok &= (flow >= 0) & (flow <= 3 * self._maxflow_cfm()) & (c["supply_airflow_setpoint_cfm"] >= 0)
                prev = np.array([self.last_temp.get(zid, np.nan) for zid in self.zone_ids], dtype=np.float64)
                ok &= ~(np.abs(c["zone_air_temp_c"] - prev) > MAX_TEMP_JUMP_C_PER_TICK)
            for i in np.flatnonzero(ok):
                sampled = got[i].sampled_at
                if sampled is not None and ts - sampled > 2 * self.tick_period:
                    ok[i] = False
        reasons: list[str | None] = [None] * n
        for i in np.flatnonzero(~ok):
            zid = self.zone_ids[i]
            reason = ("outdoor_invalid" if not outdoor_ok
                      else self.check_zone(zid, got[i], ts, reading.zone_errors.get(zid)))
            reasons[i] = reason
            if reason is not None:
                self.metrics.degraded.labels(reason.split(":")[0]).inc()
        valid = np.fromiter((r is None for r in reasons), dtype=bool, count=n)
        temps = raw[:, 0].tolist()
        self.last_temp.update((self.zone_ids[i], temps[i]) for i in np.flatnonzero(valid).tolist())
        col = {f: raw[:, j] for j, f in enumerate(REQUIRED_FIELDS)}
        return ReadingFrame(reading, valid, reasons, col, reheat, outdoor_ok)

    def _maxflow_cfm(self) -> np.ndarray:
        """The zones' box maxima in zone order (the mapping is the loop's: a reloaded site updates it)."""
        return np.array([self.zones[zid].supply_airflow_max_cfm for zid in self.zone_ids], dtype=np.float64)


# The float points of a reading, in the frame's column order, then the reheat power.
_VALUES_OF = (*REQUIRED_FIELDS, "reheat_power_w")
_VALUES = attrgetter(*_VALUES_OF)
