"""The safety guard: the last word before anything reaches the BMS.

Every command is clamped to the zone's bounds, rate-limited per tick, kept at or above the
safe airflow floor (max of the box minimum and 10 L/s per design occupant), and any non-finite
input is replaced by the zone's last safe value. The guard returns the safe command together
with the reasons it changed anything; the control loop writes only what it returns.

One vectorized implementation (:meth:`SafetyGuard.check_many`) serves a whole site per tick;
:meth:`SafetyGuard.check` is the same code for one command.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import compress
from operator import attrgetter
from typing import Mapping, Protocol, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# Clamp reasons, in the order they are applied.
NON_FINITE_TEMP = "non_finite_temp"
NON_FINITE_DEADBAND = "non_finite_deadband"
NON_FINITE_AIRFLOW = "non_finite_airflow"
DEADBAND_BOUNDS = "deadband_bounds"
TEMP_RATE_LIMIT = "temp_rate_limit"
AIRFLOW_RATE_LIMIT = "airflow_rate_limit"
SETPOINT_BOUNDS = "setpoint_bounds"
AIRFLOW_MAX = "airflow_max"
SAFE_AIRFLOW_FLOOR = "safe_airflow_floor"


class GuardConfig(BaseModel):
    """The ``[guard]`` table of the site file."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    max_temp_step_c_per_tick: float = Field(default=2.0, gt=0, le=20)
    # AHU supply-air temperature: at most this change per tick (G36 trim & respond moves at most
    # 0.6 K per 2 min = 2.7 K per 9-min tick, so 3 K never slows it; a mode change takes ticks).
    max_sat_step_c_per_tick: float = Field(default=3.0, gt=0, le=30)
    max_airflow_step_cfm_per_tick: float = Field(default=500.0, gt=0, le=1_000_000)
    min_deadband_c: float = Field(default=1.0, ge=0.5, le=10)
    max_deadband_c: float = Field(default=12.0, ge=1, le=20)
    # A zone whose readings fail this many ticks in a row is handed back to the BMS (and alerted).
    relinquish_after_failed_ticks: int = Field(default=5, ge=1, le=1000)


class ZoneLimits(Protocol):
    """What the guard needs of a zone (the site file's zone satisfies it)."""

    id: str
    setpoint_min_c: float
    setpoint_max_c: float
    supply_airflow_max_cfm: float

    @property
    def safe_airflow_floor_cfm(self) -> float: ...


class SetpointsLike(Protocol):
    """Anything carrying one zone's three setpoints (a proposal, a BMS command, :class:`Setpoints`)."""

    zone_id: str
    zone_temp_setpoint_c: float
    deadband_c: float
    supply_airflow_setpoint_cfm: float


@dataclass(frozen=True, slots=True)
class Setpoints:
    """One zone's guarded setpoints, in the guard's own terms. The thermostat pair is
    ``zone_temp_setpoint_c -/+ deadband_c / 2``."""

    zone_id: str
    zone_temp_setpoint_c: float
    deadband_c: float
    supply_airflow_setpoint_cfm: float

    @property
    def heating_setpoint_c(self) -> float:
        return self.zone_temp_setpoint_c - self.deadband_c / 2.0

    @property
    def cooling_setpoint_c(self) -> float:
        return self.zone_temp_setpoint_c + self.deadband_c / 2.0


@dataclass(frozen=True, slots=True)
class GuardResult:
    command: Setpoints
    clamps: tuple[str, ...]

    @property
    def changed(self) -> bool:
        return bool(self.clamps)


def deadband_bounds(config: GuardConfig, setpoint_min_c, setpoint_max_c) -> tuple[np.ndarray, np.ndarray]:
    """The deadbands the guard accepts for zones with these setpoint bounds: the config's, never
    wider than the zone's span (a heating setpoint never at or above the cooling one)."""
    max_db = np.minimum(config.max_deadband_c, np.asarray(setpoint_max_c) - np.asarray(setpoint_min_c))
    return np.minimum(config.min_deadband_c, max_db), max_db


def centre_bounds(setpoint_min_c, setpoint_max_c, deadband_c) -> tuple[np.ndarray, np.ndarray]:
    """The centres the guard accepts with this deadband: heating (centre - deadband / 2) at or
    above the zone's minimum, cooling (centre + deadband / 2) at or below its maximum."""
    half = np.asarray(deadband_c) / 2.0
    return np.asarray(setpoint_min_c) + half, np.asarray(setpoint_max_c) - half


def default_command(zone: ZoneLimits, deadband_c: float) -> Setpoints:
    """A safe starting point when nothing has been written yet: mid-band, airflow at the floor."""
    centre = min(max(22.5, zone.setpoint_min_c + deadband_c / 2), zone.setpoint_max_c - deadband_c / 2)
    return Setpoints(zone.id, centre, deadband_c, zone.safe_airflow_floor_cfm)


class SafetyGuard:
    """Stateful per zone: remembers the last safe command for rate limits and NaN fallback."""

    def __init__(self, zones: Mapping[str, ZoneLimits], config: GuardConfig, default_deadband_c: float):
        self.zones = zones
        self.config = config
        self.default_deadband_c = default_deadband_c
        self.last_safe: dict[str, SetpointsLike] = {}
        ids = list(zones)
        self._row = {z: i for i, z in enumerate(ids)}
        self._sp_min = np.array([zones[z].setpoint_min_c for z in ids])
        self._sp_max = np.array([zones[z].setpoint_max_c for z in ids])
        self._flow_max = np.array([zones[z].supply_airflow_max_cfm for z in ids])
        self._floor = np.array([zones[z].safe_airflow_floor_cfm for z in ids])

    def seed_last_safe(self, command: SetpointsLike) -> None:
        """Start rate limiting from what is in force (e.g. the BMS's current setpoints)."""
        res = self.check(command, rate_limit=False)
        self.last_safe[command.zone_id] = res.command

    def _last(self, zone_ids: Sequence[str]) -> np.ndarray:
        get = self.last_safe.get
        rows = []
        for z in zone_ids:
            c = get(z) or default_command(self.zones[z], self.default_deadband_c)
            rows.append(_SETPOINTS(c))
        return np.array(rows, dtype=np.float64).reshape(len(zone_ids), 3)

    def check_many(self, zone_ids: Sequence[str], proposed: np.ndarray, *, rate_limit: bool = True,
                   commit: bool = False) -> tuple[np.ndarray, list[tuple[str, ...]]]:
        """Proposed (N, 3) [temp setpoint, deadband, airflow] -> safe (N, 3) and clamp reasons."""
        try:
            rows = np.array([self._row[z] for z in zone_ids], dtype=np.intp)
        except KeyError as exc:
            raise KeyError(f"guard: unknown zone {exc.args[0]!r}") from None
        cfg = self.config
        with np.errstate(invalid="ignore"):
            p = np.array(proposed, dtype=np.float64, copy=True).reshape(len(rows), 3)
        last = self._last(zone_ids)
        sp_min, sp_max = self._sp_min[rows], self._sp_max[rows]
        flow_max, floor = self._flow_max[rows], self._floor[rows]
        masks: list[tuple[str, np.ndarray]] = []

        for col, reason in ((0, NON_FINITE_TEMP), (1, NON_FINITE_DEADBAND), (2, NON_FINITE_AIRFLOW)):
            bad = ~np.isfinite(p[:, col])
            p[bad, col] = last[bad, col]
            masks.append((reason, bad))

        min_db, max_db = deadband_bounds(cfg, sp_min, sp_max)
        db = np.clip(p[:, 1], min_db, max_db)
        masks.append((DEADBAND_BOUNDS, db != p[:, 1]))
        p[:, 1] = db

        if rate_limit:
            step = cfg.max_temp_step_c_per_tick
            t = np.clip(p[:, 0], last[:, 0] - step, last[:, 0] + step)
            masks.append((TEMP_RATE_LIMIT, t != p[:, 0]))
            p[:, 0] = t
            fstep = cfg.max_airflow_step_cfm_per_tick
            f = np.clip(p[:, 2], last[:, 2] - fstep, last[:, 2] + fstep)
            masks.append((AIRFLOW_RATE_LIMIT, f != p[:, 2]))
            p[:, 2] = f

        # Bounds on the written pair (heating >= min, cooling <= max), after the rate limit so
        # bounds always win.
        t = np.clip(p[:, 0], *centre_bounds(sp_min, sp_max, p[:, 1]))
        masks.append((SETPOINT_BOUNDS, t != p[:, 0]))
        p[:, 0] = t
        f = np.minimum(p[:, 2], flow_max)
        masks.append((AIRFLOW_MAX, f != p[:, 2]))
        p[:, 2] = f
        f = np.maximum(p[:, 2], floor)
        masks.append((SAFE_AIRFLOW_FLOOR, f != p[:, 2]))
        p[:, 2] = f

        clamps: list[tuple[str, ...]] = [()] * len(rows)
        hit = np.column_stack([m for _, m in masks])  # (N, reasons) in the order they were applied
        any_clamp = hit.any(axis=1)
        reasons = [reason for reason, _ in masks]
        for k, row in zip(np.flatnonzero(any_clamp).tolist(), hit[any_clamp].tolist()):
            clamps[k] = tuple(compress(reasons, row))
        if commit:
            for k, z in enumerate(zone_ids):
                self.last_safe[z] = Setpoints(z, float(p[k, 0]), float(p[k, 1]), float(p[k, 2]))
        return p, clamps

    def check(self, proposed: SetpointsLike, *, rate_limit: bool = True, commit: bool = False) -> GuardResult:
        safe, clamps = self.check_many([proposed.zone_id], _as_row(proposed), rate_limit=rate_limit, commit=commit)
        return GuardResult(Setpoints(proposed.zone_id, float(safe[0, 0]), float(safe[0, 1]), float(safe[0, 2])),
                           clamps[0])

    def unsafe_mask(self, commands: Sequence[SetpointsLike]) -> np.ndarray:
        """The same post-check as :meth:`is_safe`, vectorized over many commands."""
        if not commands:
            return np.zeros(0, dtype=bool)
        rows = np.array([self._row[c.zone_id] for c in commands], dtype=np.intp)
        try:  # numbers (None -> NaN): numpy's conversion in one pass
            v = np.array([_SETPOINTS(c) for c in commands], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):  # something that is not a number: NaN where float() fails
            v = np.array([[_num(c.zone_temp_setpoint_c), _num(c.deadband_c), _num(c.supply_airflow_setpoint_cfm)]
                          for c in commands])
        eps = 1e-9
        with np.errstate(invalid="ignore"):
            ok = (np.isfinite(v).all(axis=1) & (v[:, 1] > 0)
                  & (v[:, 0] - v[:, 1] / 2 >= self._sp_min[rows] - eps)
                  & (v[:, 0] + v[:, 1] / 2 <= self._sp_max[rows] + eps)
                  & (v[:, 2] >= self._floor[rows] - eps) & (v[:, 2] <= self._flow_max[rows] + eps))
        return ~ok

    def is_safe(self, cmd: SetpointsLike) -> bool:
        """Independent post-check used by tests and the loop's final assertion."""
        zone = self.zones[cmd.zone_id]
        eps = 1e-9
        vals = _as_row(cmd)[0]
        return bool(
            np.all(np.isfinite(vals))
            and cmd.deadband_c > 0
            and cmd.zone_temp_setpoint_c - cmd.deadband_c / 2.0 >= zone.setpoint_min_c - eps
            and cmd.zone_temp_setpoint_c + cmd.deadband_c / 2.0 <= zone.setpoint_max_c + eps
            and cmd.supply_airflow_setpoint_cfm >= zone.safe_airflow_floor_cfm - eps
            and cmd.supply_airflow_setpoint_cfm <= zone.supply_airflow_max_cfm + eps
        )


_SETPOINTS = attrgetter("zone_temp_setpoint_c", "deadband_c", "supply_airflow_setpoint_cfm")


def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError, OverflowError):
        return float("nan")


def _as_row(cmd: SetpointsLike) -> np.ndarray:
    """A command's three values as floats; anything that is not a number becomes NaN."""
    return np.array([[_num(cmd.zone_temp_setpoint_c), _num(cmd.deadband_c), _num(cmd.supply_airflow_setpoint_cfm)]])
