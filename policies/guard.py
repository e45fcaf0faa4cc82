"""The safety guard: the last word before anything reaches the BMS.

Every command is clamped to the zone's bounds, rate-limited per tick, kept at or above the
safe airflow floor (max of the box minimum and 10 L/s per design occupant), and any non-finite
input is replaced by the zone's last safe value. The guard returns the safe command together
with the reasons it changed anything; the control loop writes only what it returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from adapters.base import ZoneCommand
from service.site import GuardConfig, ZoneConfig


@dataclass(frozen=True, slots=True)
class GuardResult:
    command: ZoneCommand
    clamps: tuple[str, ...]

    @property
    def changed(self) -> bool:
        return bool(self.clamps)


def _finite(x: float) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def default_command(zone: ZoneConfig, deadband_c: float) -> ZoneCommand:
    """A safe starting point when nothing has been written yet: mid-band, airflow at the floor."""
    centre = _clip(22.5, zone.setpoint_min_c + deadband_c / 2, zone.setpoint_max_c - deadband_c / 2)
    return ZoneCommand(zone.id, centre, deadband_c, zone.safe_airflow_floor_cfm)


class SafetyGuard:
    """Stateful per zone: remembers the last safe command for rate limits and NaN fallback."""

    def __init__(self, zones: dict[str, ZoneConfig], config: GuardConfig, default_deadband_c: float):
        self.zones = zones
        self.config = config
        self.default_deadband_c = default_deadband_c
        self.last_safe: dict[str, ZoneCommand] = {}

    def seed_last_safe(self, command: ZoneCommand) -> None:
        """Start rate limiting from what is in force (e.g. the BMS's current setpoints)."""
        res = self.check(command, rate_limit=False)
        self.last_safe[command.zone_id] = res.command

    def check(self, proposed: ZoneCommand, *, rate_limit: bool = True, commit: bool = False) -> GuardResult:
        zone = self.zones.get(proposed.zone_id)
        if zone is None:
            raise KeyError(f"guard: unknown zone {proposed.zone_id!r}")
        cfg = self.config
        clamps: list[str] = []
        last = self.last_safe.get(zone.id) or default_command(zone, self.default_deadband_c)

        temp, db, flow = proposed.zone_temp_setpoint_c, proposed.deadband_c, proposed.supply_airflow_setpoint_cfm
        if not _finite(temp):
            clamps.append("non_finite_temp")
            temp = last.zone_temp_setpoint_c
        if not _finite(db):
            clamps.append("non_finite_deadband")
            db = last.deadband_c
        if not _finite(flow):
            clamps.append("non_finite_airflow")
            flow = last.supply_airflow_setpoint_cfm
        temp, db, flow = float(temp), float(db), float(flow)

        # Deadband: never a heating setpoint at or above the cooling setpoint.
        max_db = min(cfg.max_deadband_c, zone.setpoint_max_c - zone.setpoint_min_c)
        min_db = min(cfg.min_deadband_c, max_db)
        new_db = _clip(db, min_db, max_db)
        if new_db != db:
            clamps.append("deadband_bounds")
            db = new_db

        if rate_limit:
            step = cfg.max_temp_step_c_per_tick
            new_t = _clip(temp, last.zone_temp_setpoint_c - step, last.zone_temp_setpoint_c + step)
            if new_t != temp:
                clamps.append("temp_rate_limit")
                temp = new_t
            fstep = cfg.max_airflow_step_cfm_per_tick
            new_f = _clip(flow, last.supply_airflow_setpoint_cfm - fstep, last.supply_airflow_setpoint_cfm + fstep)
            if new_f != flow:
                clamps.append("airflow_rate_limit")
                flow = new_f

        # Bounds on the written pair: heating >= min, cooling <= max. Applied after the rate
        # limit so bounds always win.
        lo, hi = zone.setpoint_min_c + db / 2.0, zone.setpoint_max_c - db / 2.0
        new_t = _clip(temp, lo, hi)
        if new_t != temp:
            clamps.append("setpoint_bounds")
            temp = new_t

        new_f = min(flow, zone.supply_airflow_max_cfm)
        if new_f != flow:
            clamps.append("airflow_max")
            flow = new_f
        floor = zone.safe_airflow_floor_cfm
        if flow < floor:
            clamps.append("safe_airflow_floor")
            flow = floor

        cmd = ZoneCommand(zone.id, temp, db, flow)
        if commit:
            self.last_safe[zone.id] = cmd
        return GuardResult(cmd, tuple(clamps))

    def is_safe(self, cmd: ZoneCommand) -> bool:
        """Independent post-check used by tests and the loop's final assertion."""
        zone = self.zones[cmd.zone_id]
        eps = 1e-9
        return (
            _finite(cmd.zone_temp_setpoint_c)
            and _finite(cmd.deadband_c)
            and _finite(cmd.supply_airflow_setpoint_cfm)
            and cmd.deadband_c > 0
            and cmd.heating_setpoint_c >= zone.setpoint_min_c - eps
            and cmd.cooling_setpoint_c <= zone.setpoint_max_c + eps
            and cmd.supply_airflow_setpoint_cfm >= zone.safe_airflow_floor_cfm - eps
            and cmd.supply_airflow_setpoint_cfm <= zone.supply_airflow_max_cfm + eps
        )
