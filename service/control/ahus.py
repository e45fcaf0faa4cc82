"""The air handlers in the tick, whatever decides the zones: validate, override, guard, write, rows.

Every tick, for each AHU of the site (``[[ahus]]``), :class:`AhuSupervisor` turns the reading and
the rule's proposal (the ``g36`` rule, :mod:`service.control.g36`; no other rule drives the supply
air) into one :class:`~service.control.g36.AhuOutcome` with its source:

* ``hold``: the AHU's reading is missing, stale, non-finite or impossible; nothing is written and
  the reason is recorded (its zones keep their own control);
* ``override``: an operator's active AHU override (``POST /api/v1/ahus/{id}/overrides``) outranks
  the rule; its SAT passes the same SAT guard (bounds, rate limit) before it is written;
* ``rbc``: the rule's guarded SAT (g36);
* ``native``: no rule drives this AHU: its own logic (its schedule) keeps the SAT, nothing written.

When an override ends and no rule drives the AHU, it is handed back to its own logic (relinquish)
at once; under g36 the rule simply writes again from the override's value (the SAT guard's rate
limit paces the way back). The controller ``native`` observes only: overrides are not applied.

The rows (``ahu_observations``, ``ahu_decisions``) and the AHU context of each zone's transition
(the serving AHU, its SAT setpoint and measured SAT) are made here too; the metrics are fed here.
"""

from __future__ import annotations

import logging
import math
from datetime import datetime, timedelta

from adapters.base import AhuCommand, SiteReading
from policies.ahu_guard import SatBounds, SatGuard
from service.control.g36 import AhuOutcome, G36Rule, validate_ahu
from service.control.names import Controller, Source
from service.control.ports import AhuOverrideSource
from service.metrics import Metrics
from service.site import SiteConfig

log = logging.getLogger(__name__)

OBSERVED = ("sat_setpoint_c", "supply_air_temp_c", "mixed_air_temp_c", "outdoor_air_temp_c", "fan_power_w",
            "supply_airflow_cfm")


def _f(v) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


class AhuSupervisor:
    def __init__(self, site: SiteConfig, controller: Controller, rule: Controller, g36: G36Rule | None,
                 overrides: AhuOverrideSource | None, metrics: Metrics):
        self.site, self.g36, self.metrics = site, g36, metrics
        self.native = controller == Controller.NATIVE
        self.rule = Controller.NATIVE if self.native else rule  # the ahu_decisions' controller column
        self.overrides = overrides
        self.tick = timedelta(minutes=site.site.tick_minutes)
        self._own_guard = SatGuard({a.id: SatBounds(a.sat_min_c, a.sat_max_c) for a in site.ahus},
                                   site.guard.max_sat_step_c_per_tick)
        self.serving = {z: a.id for a in site.ahus for z in a.zones}
        self.overridden: set[str] = set()  # AHUs an override wrote last tick
        self._reading: SiteReading | None = None  # this tick's (the metrics' measured SAT)

    @property
    def guard(self) -> SatGuard:
        """The SAT guard in use: the g36 rule's (one rate limit whoever writes), else our own."""
        return self.g36.guard if self.g36 is not None else self._own_guard

    def reseat(self, site: SiteConfig, g36: G36Rule | None) -> None:
        """A reloaded site file (same zones): new SAT bounds and rate limit, the last safe SATs kept."""
        guard = SatGuard({a.id: SatBounds(a.sat_min_c, a.sat_max_c) for a in site.ahus},
                         site.guard.max_sat_step_c_per_tick)
        guard.last_safe.update({k: v for k, v in self._own_guard.last_safe.items() if k in guard.bounds})
        self.site, self.g36, self._own_guard = site, g36, guard
        self.serving = {z: a.id for a in site.ahus for z in a.zones}

    # ---------------------------------------------------------------- the decision
    def decide(self, ts: datetime, reading: SiteReading, proposals: list[AhuOutcome] | None) -> list[AhuOutcome]:
        """One outcome per AHU of the site (``proposals``: the g36 rule's, None where no rule drives them)."""
        if not self.site.ahus:
            return []
        self._reading = reading
        by_id = {o.ahu_id: o for o in proposals or ()}
        active = {}
        if self.overrides is not None and not self.native:
            active = self.overrides.active(ts)
        guard = self.guard
        out = []
        for a in self.site.ahus:
            r = reading.ahus.get(a.id)
            o = by_id.get(a.id)
            if o is None:
                reason = validate_ahu(r, ts, self.tick, reading.ahu_errors.get(a.id))
                o = AhuOutcome(a.id, reason is None, reason, None, source=Source.NATIVE)
                if reason is None and self.g36 is None:
                    # The AHU's own logic moves its SAT: an override's rate limit starts from what is in force.
                    guard.seed_last_safe(a.id, r.sat_setpoint_c)
            if not o.valid:
                o.source, o.command = Source.HOLD, None
                out.append(o)
                continue
            ov = active.get(a.id)
            if ov is not None:
                if a.id not in guard.last_safe:
                    guard.seed_last_safe(a.id, r.sat_setpoint_c)
                res = guard.check(a.id, ov.sat_setpoint_c)
                o.proposed_c, o.command, o.clamps = float(ov.sat_setpoint_c), AhuCommand(a.id, res.sat_setpoint_c), res.clamps
                o.source, o.override_id = Source.OVERRIDE, int(ov.id)
            out.append(o)
        return out

    def replayed(self, outcomes: list[AhuOutcome], stored: dict) -> list[AhuOutcome]:
        """A replayed tick (service.sim.replay): the stored decisions in place of this tick's, each
        AHU's stored SAT written again where it was written (an AHU with no stored decision, or one
        not written then, gets nothing). Validity, mode and requests stay this tick's reading's (the
        same reading, the building replaying)."""
        out = []
        for o in outcomes:
            d = stored.get(o.ahu_id)
            o.command, o.override_id = None, None
            if d is None:
                o.source = Source.HOLD
            else:
                o.source, o.proposed_c, o.clamps, o.override_id = Source(d.source), d.proposed_sat_setpoint_c, \
                    tuple(d.clamps), d.override_id
                if d.written and d.sat_setpoint_c is not None:
                    o.command = AhuCommand(o.ahu_id, d.sat_setpoint_c)
            out.append(o)
        return out

    # ---------------------------------------------------------------- the write
    def write(self, actuator, outcomes: list[AhuOutcome]) -> tuple[list[str], dict[str, str]]:
        """The guarded SAT setpoints through the actuator; what was written becomes the rate limit's
        base; an AHU whose override ended goes back to its own logic. Returns (written, failed)."""
        todo = [o for o in outcomes if o.valid and o.command is not None]
        failed = actuator.write_ahus([o.command for o in todo], self.guard) if todo else {}
        for o in todo:
            o.written, o.write_error = o.ahu_id not in failed, failed.get(o.ahu_id)
            if o.written:
                self.guard.last_safe[o.ahu_id] = o.command.sat_setpoint_c
        ended = sorted(o.ahu_id for o in outcomes if o.ahu_id in self.overridden and o.source == Source.NATIVE)
        if ended:
            actuator.relinquish_ahus(ended)
        self.overridden = {o.ahu_id for o in outcomes if o.source == Source.OVERRIDE and o.written}
        self.metrics.observe_ahus(outcomes, self._reading)
        return sorted(o.ahu_id for o in todo if o.written), failed

    # ---------------------------------------------------------------- rows and context
    def observation_rows(self, reading: SiteReading, outcomes: list[AhuOutcome], site_id) -> list[dict]:
        ts = reading.timestamp
        rows = []
        for o in outcomes:
            r = reading.ahus.get(o.ahu_id)
            values = {f: (_f(getattr(r, f)) if r is not None else None) for f in OBSERVED}
            rows.append(dict(site_id=site_id, ahu_id=o.ahu_id, tick_time=ts, valid=bool(o.valid),
                             degraded_reason=o.reason if not o.valid else None, **values))
        return rows

    def decision_rows(self, ts: datetime, outcomes: list[AhuOutcome], site_id) -> list[dict]:
        return [dict(site_id=site_id, ahu_id=o.ahu_id, tick_time=ts, controller=str(self.rule), source=str(o.source),
                     proposed_sat_setpoint_c=_f(o.proposed_c) if o.source in (Source.RBC, Source.OVERRIDE) else None,
                     sat_setpoint_c=o.command.sat_setpoint_c if o.command is not None else None,
                     clamps=list(o.clamps), reason=o.reason, override_id=o.override_id, written=False,
                     write_error=None, outranked=False)
                for o in outcomes]

    def context(self, reading: SiteReading, outcomes: list[AhuOutcome]) -> dict[str, tuple]:
        """zone id -> (serving AHU, its SAT setpoint, its measured SAT) as read this tick; the values
        None where the AHU was degraded (a policy learns nothing from a broken sensor)."""
        valid = {o.ahu_id for o in outcomes if o.valid}
        out = {}
        for zid, aid in self.serving.items():
            r = reading.ahus.get(aid)
            ok = aid in valid and r is not None
            out[zid] = (aid, _f(r.sat_setpoint_c) if ok else None, _f(r.supply_air_temp_c) if ok else None)
        return out

