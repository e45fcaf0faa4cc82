"""The ``g36`` rule in the control tick: zones and air handlers under policies.g36.

:class:`G36Rule` wraps the pure :class:`policies.g36.G36Controller` for one site: once per tick it
validates each AHU's reading, runs the controller over every zone's state, and hands the loop the
zones' rule actions (used wherever the loop falls back to its rule) and one :class:`AhuOutcome`
per AHU with the SAT setpoint the :class:`policies.ahu_guard.SatGuard` passed.

An AHU whose reading is missing, non-finite, stale or physically impossible is *degraded*: its
SAT is not written and the reason is recorded in its outcome; its zones keep their own control.
The SAT guard's rate limit starts from the setpoint the AHU has in force at its first valid
reading, and moves on only with what was really written (like the zones' guard).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta
from zoneinfo import ZoneInfo

import numpy as np

from adapters.base import AhuCommand, AhuReading, SiteReading
from policies.ahu_guard import SatBounds, SatGuard
from policies.g36 import G36Config, G36Controller, Mode
from service.control.names import Controller, Source
from service.site import SiteConfig

# Physically possible AHU readings; outside them the sensor is broken, not the air.
AHU_PLAUSIBLE = {
    "sat_setpoint_c": (-10.0, 60.0),
    "supply_air_temp_c": (-30.0, 80.0),
    "mixed_air_temp_c": (-40.0, 60.0),
    "outdoor_air_temp_c": (-60.0, 60.0),
}
AHU_REQUIRED = ("sat_setpoint_c", "supply_air_temp_c")


@dataclass
class AhuOutcome:
    ahu_id: str
    valid: bool
    reason: str | None
    command: AhuCommand | None
    clamps: tuple[str, ...] = ()
    proposed_c: float | None = None
    mode: str | None = None
    requests: int = 0
    t_max_c: float | None = None
    written: bool = False
    write_error: str | None = None
    # Who decided the SAT: the rule (g36), an operator override, hold (degraded), or the AHU's own
    # logic (native); set by service.control.ahus, which also applies the overrides.
    source: str = Source.RBC
    override_id: int | None = None


def validate_ahu(r: AhuReading | None, ts: datetime, tick: timedelta, error: str | None = None) -> str | None:
    """Why this AHU reading cannot be used (None: usable)."""
    if r is None:
        return f"missing:{error}" if error else "missing"
    for f in AHU_REQUIRED:
        v = getattr(r, f)
        if v is None:
            return f"missing:{f}"
    for f, (lo, hi) in AHU_PLAUSIBLE.items():
        v = getattr(r, f)
        if v is None:
            continue
        if not math.isfinite(v):
            return f"non_finite:{f}"
        if not lo <= v <= hi:
            return f"impossible:{f}"
    for f in ("fan_power_w", "supply_airflow_cfm"):
        v = getattr(r, f)
        if v is not None and (not math.isfinite(v) or v < 0):
            return f"impossible:{f}"
    if r.sampled_at is not None and ts - r.sampled_at > 2 * tick:
        return "stale"
    return None


class G36Rule:
    def __init__(self, site: SiteConfig, config: G36Config | None = None) -> None:
        self.site = site
        self.config = config or G36Config()
        self.zone_ids = list(site.zone_ids)
        self.controller = G36Controller(self.zone_ids, {a.id: list(a.zones) for a in site.ahus}, self.config)
        self.guard = SatGuard({a.id: SatBounds(a.sat_min_c, a.sat_max_c) for a in site.ahus},
                              site.guard.max_sat_step_c_per_tick)
        self.tick = timedelta(minutes=site.site.tick_minutes)

    def decide(self, states: np.ndarray, reading: SiteReading) -> tuple[np.ndarray, list[AhuOutcome]]:
        """Rule actions (N, 3) for every zone and the guarded SAT outcome of every AHU."""
        ts = reading.timestamp
        reasons: dict[str, str | None] = {}
        fan_on: dict[str, bool] = {}
        for a in self.site.ahus:
            r = reading.ahus.get(a.id)
            reason = validate_ahu(r, ts, self.tick, reading.ahu_errors.get(a.id))
            reasons[a.id] = reason
            if reason is None:
                if a.id not in self.guard.last_safe:
                    self.guard.seed_last_safe(a.id, r.sat_setpoint_c)  # rate limit from what is in force
                if r.fan_power_w is not None:
                    fan_on[a.id] = r.fan_power_w > 1.0
        flow = np.array([_flow(reading.zones.get(z)) for z in self.zone_ids])
        actions, decisions = self.controller.decide(states, self.tick.total_seconds(), fan_on, self._schedule_shift_h(ts),
                                                    supply_airflow_cfm=flow)
        outcomes: list[AhuOutcome] = []
        for d in decisions:
            reason = reasons[d.ahu_id]
            base = dict(mode=Mode(d.mode).name.lower(), requests=d.requests, t_max_c=d.t_max_c,
                        proposed_c=d.sat_setpoint_c)
            if reason is not None:
                outcomes.append(AhuOutcome(d.ahu_id, False, reason, None, **base))
                continue
            res = self.guard.check(d.ahu_id, d.sat_setpoint_c)
            outcomes.append(AhuOutcome(d.ahu_id, True, None, AhuCommand(d.ahu_id, res.sat_setpoint_c), res.clamps,
                                       **base))
        return actions, outcomes

    def zone_actions(self, states: np.ndarray, ts: datetime, dt_s: float | None = None) -> np.ndarray:
        """The zones' rule actions (N, 3) at ``ts`` from stored states alone, without AHU readings:
        the replay of a logged history (service.learning.export) for a residual policy's base. The
        zone setpoints follow the group modes (schedule, optimal start, setback/setup), which need no
        AHU point; the fan is taken as G36 commands it and the measured airflow as unknown (both only
        move the SAT's trim & respond). Call once per logged tick, in time order."""
        n = len(self.zone_ids)
        with np.errstate(invalid="ignore"):
            actions, _ = self.controller.decide(states, self.tick.total_seconds() if dt_s is None else dt_s, None,
                                                self._schedule_shift_h(ts), supply_airflow_cfm=np.full(n, np.nan))
        return actions

    def _schedule_shift_h(self, ts: datetime) -> float:
        """EnergyPlus stamps ticks in local standard time while the model's schedules follow
        daylight saving (RunPeriodControl:DaylightSavingTime, the US rule of the site's time
        zone): the G36 schedule is shifted to match. A real BMS stamps wall-clock time: no shift."""
        opts = self.site.adapter.options
        if self.site.adapter.kind != "energyplus" or not opts.get("daylight_saving", True):
            return 0.0
        dst = ZoneInfo(self.site.site.timezone).dst(ts)
        return dst.total_seconds() / 3600.0 if dst else 0.0

    def write(self, actuator, outcomes: list[AhuOutcome]) -> None:
        """The valid AHUs' guarded SAT setpoints through the actuator (service.control.actuator); the
        written ones become the rate limit's base."""
        failed = actuator.write_ahus([o.command for o in outcomes if o.valid and o.command is not None], self.guard)
        for o in outcomes:
            if o.valid and o.command is not None:
                o.written, o.write_error = o.ahu_id not in failed, failed.get(o.ahu_id)
        self.confirm(outcomes)

    def reseated(self, site: SiteConfig) -> "G36Rule":
        """The same controller state and last safe SATs under a reloaded site file (same zones): new
        SAT bounds and rate limit."""
        new = G36Rule(site, self.config)
        if [a.id for a in site.ahus] == self.controller.ahu_ids and all(
                list(a.zones) == [self.zone_ids[i] for i in self.controller.groups[a.id]] for a in site.ahus):
            new.controller = self.controller
        new.guard.last_safe.update({k: v for k, v in self.guard.last_safe.items() if k in new.guard.bounds})
        return new

    def confirm(self, outcomes: list[AhuOutcome]) -> None:
        """Only what was written moves the guard's rate limit on."""
        for o in outcomes:
            if o.written and o.command is not None:
                self.guard.last_safe[o.ahu_id] = o.command.sat_setpoint_c


def _flow(r) -> float:
    """A zone's measured supply airflow (NaN when unread: its zone is degraded this tick anyway)."""
    v = getattr(r, "supply_airflow_cfm", None) if r is not None else None
    return float(v) if v is not None else float("nan")


def fallback_rule(controller, site: SiteConfig) -> tuple:
    """(the rule that decides where no policy does, its G36 state or None): the controller itself when it is
    a rule, else the site's fallback (a daemon or policy run). Its decisions carry the source "rbc"; G36 also
    drives the AHUs' supply air (never under ``native``)."""
    rules = (Controller.RBC, Controller.RBC_MIN_AIRFLOW, Controller.G36)
    rule = controller if controller in rules else Controller(site.site.fallback_controller)
    return rule, (G36Rule(site) if rule == Controller.G36 and controller != Controller.NATIVE else None)
