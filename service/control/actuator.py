"""The one path to the BMS: post-check -> write -> last safe values, and relinquish, under one lock
(and the tick's read, with its metrics).

The tick and the API's immediate apply of an override both write through :class:`Actuator`:
nothing reaches the adapter that the guard did not return and :meth:`SafetyGuard.unsafe_mask`
did not pass right before the write, and a write that the BMS confirms becomes the zone's last
safe value (the base of the next rate limit). The lock is the tick's: the daemon holds it for a
whole tick, so an immediate apply never lands between a tick's guard and its write.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from adapters.base import AdapterError, AhuAdapter, AhuCommand, BMSAdapter, SimulationFinished, SiteReading, ZoneCommand
from policies.ahu_guard import SatGuard
from policies.guard import SafetyGuard, Setpoints, SetpointsLike
from service.metrics import Metrics
from service.control.write_log import OutrankLog

log = logging.getLogger(__name__)


def as_command(s: SetpointsLike) -> ZoneCommand:
    """The guard's safe values as the BMS command the adapters take."""
    return ZoneCommand(s.zone_id, float(s.zone_temp_setpoint_c), float(s.deadband_c),
                       float(s.supply_airflow_setpoint_cfm))


@dataclass
class WriteOutcome:
    written: set[str] = field(default_factory=set)
    failed: dict[str, str] = field(default_factory=dict)  # zone -> reason (write_error:..., outranked:...)
    unsafe: list[ZoneCommand] = field(default_factory=list)  # refused by the post-check (a broken guard)


class Actuator:
    def __init__(self, adapter: BMSAdapter, guard: SafetyGuard, metrics: Metrics, lock: "threading.RLock | None" = None):
        self.adapter = adapter
        self.guard = guard
        self.metrics = metrics
        self.lock = lock if lock is not None else threading.RLock()
        self.relinquished: set[str] = set()  # zones handed back to the BMS's own control
        self.fail_streak: dict[str, int] = {}
        self.outrank_log = OutrankLog()  # outranked / released zones, once per change, in the process log
        self.ahu_outrank_log = OutrankLog("ahu")  # the same for the AHUs' SAT setpoints

    def read(self) -> SiteReading:
        """One read of every zone; a failed read is counted and raised (nothing is written then)."""
        try:
            with self.metrics.bms_latency.labels("read").time():
                return self.adapter.read_zones()
        except SimulationFinished:
            raise
        except AdapterError as exc:
            self.metrics.bms_errors.labels("read").inc()
            log.error("BMS read failed, nothing written this tick: %s", exc)
            self.metrics.ticks.labels("read_failed").inc()
            raise

    def seed_from_readings(self, zone_ids: list[str], valid: np.ndarray, col: dict[str, np.ndarray]) -> None:
        """Rate limits start from what the BMS has in force now (the first tick): every valid zone's
        pair and VAV minimum through the guard's bounds (no rate limit), in one pass."""
        idx = np.flatnonzero(valid)
        if not len(idx):
            return
        h, c = col["heating_setpoint_c"][idx], col["cooling_setpoint_c"][idx]
        ids = [zone_ids[i] for i in idx.tolist()]
        in_force = np.column_stack([(h + c) / 2, c - h, col["supply_airflow_setpoint_cfm"][idx]])
        safe, _ = self.guard.check_many(ids, in_force, rate_limit=False)
        for zid, (t, db, flow) in zip(ids, safe.tolist()):
            self.guard.last_safe[zid] = Setpoints(zid, t, db, flow)

    def write(self, commands: Sequence[ZoneCommand]) -> WriteOutcome:
        """Post-check, write, remember what was written as the last safe values."""
        with self.lock:
            commands = list(commands)
            out = WriteOutcome()
            unsafe_mask = self.guard.unsafe_mask(commands)
            out.unsafe = [c for c, bad in zip(commands, unsafe_mask) if bad]
            if out.unsafe:  # cannot happen unless the guard is broken; refuse the whole write then
                log.critical("guard post-check failed for %s; nothing written", [c.zone_id for c in out.unsafe])
                commands = []
            if commands:
                try:
                    with self.metrics.bms_latency.labels("write").time():
                        result = self.adapter.write_setpoints(commands)
                    out.failed = {**result.failed, **{k: f"outranked:{v}" for k, v in result.outranked.items()}}
                    self.outrank_log.update(result.written, result.outranked, getattr(self.adapter, "priority", None))
                except AdapterError as exc:
                    out.failed = {c.zone_id: f"write_error:{exc}" for c in commands}
                if out.failed:
                    self.metrics.bms_errors.labels("write").inc(len(out.failed))
            out.written = {c.zone_id for c in commands} - set(out.failed)
            for c in commands:
                if c.zone_id in out.written:
                    self.guard.last_safe[c.zone_id] = c
            return out

    def write_ahus(self, commands: Sequence[AhuCommand], sat_guard: SatGuard) -> dict[str, str]:
        """Post-check and write guarded SAT setpoints; the failed ones with their reason (none: all written)."""
        with self.lock:
            commands = list(commands)
            if not commands:
                return {}
            unsafe = [c.ahu_id for c in commands if not sat_guard.is_safe(c.ahu_id, c.sat_setpoint_c)]
            if unsafe:  # cannot happen unless the guard is broken
                log.critical("SAT guard post-check failed for %s; no SAT written", unsafe)
                return {c.ahu_id: "guard_post_check" for c in commands}
            if not isinstance(self.adapter, AhuAdapter):
                return {c.ahu_id: "adapter_has_no_ahu_points" for c in commands}
            try:
                with self.metrics.bms_latency.labels("write").time():
                    result = self.adapter.write_ahus(commands)
                failed = {**result.failed, **{k: f"outranked:{v}" for k, v in result.outranked.items()}}
                self.ahu_outrank_log.update(result.written, result.outranked, getattr(self.adapter, "priority", None))
            except AdapterError as exc:
                failed = {c.ahu_id: f"write_error:{exc}" for c in commands}
            if failed:
                self.metrics.bms_errors.labels("write").inc(len(failed))
            return failed

    def relinquish_ahus(self, ahu_ids: list[str]) -> None:
        """Hand AHUs back to their own logic (their SAT schedule); a failure is counted and logged."""
        if not ahu_ids or not isinstance(self.adapter, AhuAdapter):
            return
        with self.lock:
            try:
                self.adapter.relinquish_ahus(list(ahu_ids))
            except AdapterError as exc:
                self.metrics.bms_errors.labels("relinquish").inc()
                log.error("relinquish of AHUs %s failed: %s", ahu_ids, exc)

    def advance(self) -> None:
        """The tick's writes are done: an adapter that can (a simulated building with
        ``step_ahead``) starts computing the next tick now. A failure here is only logged: the
        next read meets it again, where a failed read is handled (nothing of this tick is lost)."""
        advance = getattr(self.adapter, "advance", None)
        if advance is None:
            return
        try:
            advance()
        except AdapterError as exc:  # SimulationFinished included: the read says so next
            log.debug("the adapter could not start the next tick early: %s", exc)

    def relinquish(self, zone_ids: list[str], *, failing: bool = False) -> None:
        """Hand zones back to the BMS's own control (once); a failure is counted and logged."""
        if not zone_ids:
            return
        with self.lock:
            try:
                self.adapter.relinquish(zone_ids)
                self.relinquished.update(zone_ids)
                if failing:
                    self.metrics.zones_relinquished.inc(len(zone_ids))
                    log.error("zones %s failed %d ticks in a row: relinquished to the BMS", zone_ids,
                              self.guard.config.relinquish_after_failed_ticks)
            except AdapterError as exc:
                self.metrics.bms_errors.labels("relinquish").inc()
                log.error("relinquish of failing zones failed: %s" if failing else "relinquish failed: %s", exc)

    def relinquish_failing(self, zone_ids: list[str], valid: np.ndarray, *, native: bool) -> None:
        """After N failed ticks in a row a zone goes back to the BMS's own control."""
        limit = self.guard.config.relinquish_after_failed_ticks
        give_back = []
        for i, zid in enumerate(zone_ids):
            if valid[i]:
                self.fail_streak[zid] = 0
                continue
            self.fail_streak[zid] = self.fail_streak.get(zid, 0) + 1
            if self.fail_streak[zid] >= limit and zid not in self.relinquished and not native:
                give_back.append(zid)
        self.relinquish(give_back, failing=True)

    def apply_one(self, proposed: SetpointsLike) -> dict:
        """Between ticks (an override applied now): guard with the per-tick rate limit, then the
        same write path. Returns {written, command, clamps, error} (the API's AppliedOut)."""
        with self.lock:
            res = self.guard.check(proposed)
            cmd = as_command(res.command)
            out = dict(written=False, clamps=list(res.clamps), error=None,
                       command=dict(zone_temp_setpoint_c=cmd.zone_temp_setpoint_c, deadband_c=cmd.deadband_c,
                                    supply_airflow_setpoint_cfm=cmd.supply_airflow_setpoint_cfm,
                                    heating_setpoint_c=cmd.heating_setpoint_c, cooling_setpoint_c=cmd.cooling_setpoint_c))
            w = self.write([cmd])
            if w.unsafe:  # only a broken guard gets here; nothing was written
                out["error"] = "guard post-check failed: nothing written"
            elif cmd.zone_id in w.failed:
                out["error"] = w.failed[cmd.zone_id][:300]
            else:
                out["written"] = True
                self.relinquished.discard(cmd.zone_id)
            return out
