"""One control tick: read -> validate -> comfort -> reward -> decide -> override -> guard ->
write -> persist.

The loop only strings the parts of :mod:`service.control` together, in that order. One bad zone
never blocks the rest (a degraded zone holds its last safe values); every command that reaches
the adapter has passed the guard and the actuator's post-check right before the write; the rows
of a tick go to the persister (spool, then store) before anything reaches the BMS.
"""

from __future__ import annotations

import logging
import time
from datetime import datetime, timedelta
from typing import Callable

from adapters.base import AdapterError, AhuAdapter, BMSAdapter, SiteReading
from policies.comfort import ComfortModel, IsoPmvComfort
from policies.features import StateBuilder, ZoneStatics
from policies.guard import SafetyGuard
from policies.power import PowerModel
from policies.rbc import RBCConfig
from service.control.actuator import Actuator
from service.control.assess import ZoneArrays, assess
from service.control.decide import Decider
from service.control.names import NOT_WRITTEN, Controller
from service.control.ports import Clock, OverrideSource, Policy, ResumeSource, SystemClock
from service.control.readings import ReadingValidator
from service.control.report import Stopwatch, TickReport, build_report, observe_tick
from service.control.resume import restore_pending
from service.control.rows import mark_written, shadow_rows, tick_batch
from service.control.transitions import Transitions
from service.control.g36 import AhuOutcome, G36Rule
from service.learning.exploration import Exploration
from service.metrics import Metrics
from service.site import SiteConfig
from service.store.persist import DirectPersister, Persister
from service.store.ports import StoreOverrides, StoreResume

log = logging.getLogger(__name__)


class ControlLoop:
    def __init__(self, site: SiteConfig, adapter: BMSAdapter, store, *, persister: Persister | None = None,
                 site_id: int | None = None, comfort: ComfortModel | None = None, controller: str = "auto",
                 policies: Callable[[str], Policy | None] | None = None,
                 policy_snapshot: Callable[[], Callable[[str], Policy | None]] | None = None,
                 modes: Callable[[], dict[str, str]] | None = None, rbc_config: RBCConfig | None = None,
                 power_model: PowerModel | None = None, metrics: Metrics | None = None,
                 iso_comfort: ComfortModel | None = None, behaviour=None,
                 shadow_snapshot: Callable[[datetime], list] | None = None, exploration_noise: float = 0.0,
                 exploration_seed: int = 0, clock: Clock | None = None, lock=None,
                 overrides: OverrideSource | None = None, resume: ResumeSource | None = None):
        if controller not in {c.value for c in Controller}:
            raise ValueError(f"unknown controller {controller!r}")
        self.controller = Controller(controller)
        # The rule that decides where no policy does: the controller itself, or the site's
        # fallback for a daemon / policy run. Its decisions carry the source "rbc".
        rules = (Controller.RBC, Controller.RBC_MIN_AIRFLOW, Controller.G36)
        self.rule = self.controller if self.controller in rules else Controller(site.site.fallback_controller)
        # Guideline 36 (zones and AHU supply air); None for algorithm 4 and for ``native``.
        self.g36 = G36Rule(site) if self.rule == Controller.G36 and self.controller != Controller.NATIVE else None
        self.site, self.adapter, self.site_id = site, adapter, site_id
        self.comfort, self.iso = comfort or IsoPmvComfort(), iso_comfort or IsoPmvComfort()
        self.power, self.metrics, self.clock = power_model or PowerModel(), metrics or Metrics(), clock or SystemClock()
        self.shadow_snapshot = shadow_snapshot  # candidates deciding in shadow: logged, never written
        self.persister = persister or (DirectPersister(store, self.metrics) if store is not None else None)
        self.zones = {z.id: z for z in site.zones}
        self.zone_ids = list(self.zones)
        self.tick_period = timedelta(minutes=site.site.tick_minutes)
        self.seq = 0
        on_store = store is not None and site_id is not None  # the store behind the protocols by default
        self.resume = resume or (StoreResume(store, site_id) if on_store else None)
        self.actuator = Actuator(adapter, SafetyGuard(self.zones, site.guard, site.site.deadband_c), self.metrics, lock)
        self.validator = ReadingValidator(self.zones, self.zone_ids, self.tick_period, self.metrics)
        self.transitions = Transitions(self.zone_ids, self.tick_period)
        policy_source = policy_snapshot or (lambda: policies or (lambda group: None))
        if exploration_noise != 0.0:  # online fine-tuning explores (service.learning.exploration)
            policy_source = Exploration(exploration_noise, exploration_seed).around(policy_source)
        self._core = Decider(
            self.zones, self.zone_ids, self.controller, self.actuator, self.metrics,
            rbc_config or self._rbc_config(site, "safe_floor" if self.rule == Controller.RBC_MIN_AIRFLOW else "hold"),
            policy_source=policy_source, modes=modes or (lambda: {}), comfort=self.comfort,
            overrides=overrides or (StoreOverrides(store, site_id, self.metrics) if on_store else None))
        self.decider = behaviour.around(self._core) if behaviour is not None else self._core
        self.arrays = ZoneArrays.of(self.zones, self.zone_ids)
        self.states = StateBuilder(self._statics())  # policies.features: the state and its history
        self._ahu_outcomes: list[AhuOutcome] = []

    def _statics(self) -> ZoneStatics:
        return ZoneStatics.from_zones([self.zones[z] for z in self.zone_ids], self.site.guard.min_deadband_c,
                                      self.site.guard.max_deadband_c)

    @staticmethod
    def _rbc_config(site: SiteConfig, airflow_mode: str) -> RBCConfig:
        return RBCConfig(min_deadband_c=site.site.deadband_c, airflow_mode=airflow_mode,
                         summer_months=site.site.summer_months)

    @property
    def guard(self) -> SafetyGuard:
        return self.actuator.guard

    def apply_site(self, site: SiteConfig) -> None:
        """A reloaded site file with the same zones: new bounds, guard, reward, RBC settings."""
        if site.zone_ids != self.site.zone_ids:
            raise ValueError("apply_site: the zones differ; a restart is needed")
        self.site = site
        self.zones.clear()
        self.zones.update({z.id: z for z in site.zones})  # the parts share this mapping
        guard = SafetyGuard(self.zones, site.guard, site.site.deadband_c)
        guard.last_safe = self.guard.last_safe
        self.actuator.guard = guard
        self._core.rbc_config = self._rbc_config(site, self._core.rbc_config.airflow_mode)
        if self.g36 is not None:  # new SAT bounds and rate limit; the controller's state carries on
            last_sat = self.g36.guard.last_safe
            self.g36 = _reseated(self.g36, site)
            self.g36.guard.last_safe.update({k: v for k, v in last_sat.items() if k in self.g36.guard.bounds})
        self.arrays = ZoneArrays.of(self.zones, self.zone_ids)
        self.states.set_statics(self._statics())

    def tick(self) -> TickReport:
        watch = Stopwatch(time.perf_counter())
        started_at = self.clock.utcnow()
        reading = self.actuator.read()  # AdapterError: nothing written this tick; SimulationFinished: the end
        watch.lap("read")
        return self._process(reading, watch, started_at)

    def _process(self, reading: SiteReading, watch: Stopwatch, started_at: datetime) -> TickReport:
        frame = self.validator.frame(reading)
        watch.lap("validate")
        a = assess(frame, self.arrays, self.states, self.comfort, self.iso, self.power, self.site.site.summer_months,
                   self.site.reward)
        watch.lap("comfort")
        if self.seq == 0:
            self.actuator.seed_from_readings(self.zone_ids, frame.valid, frame.col)  # rate limits start from the BMS's
        transitions = self.transitions.complete(frame, a.states, a.rewards, a.dones, self.site_id)
        watch.lap("transitions")
        if self.g36 is not None:
            self._core.rule_actions, self._ahu_outcomes = self.g36.decide(a.states, reading)
        decision = self.decider.decide(frame.ts, a.states, frame.valid, frame.reasons, self.arrays.maxflow_cfm)
        outcomes = decision.outcomes
        watch.lap("decide_guard")
        batch = None
        if self.persister is not None and decision.persist:  # spooled (fsync'd) before the BMS write
            batch = tick_batch(frame, a, outcomes, decision.versions, transitions, self.zone_ids, self.site_id,
                               self.seq, started_at)
            batch.shadow_decisions = shadow_rows(self.shadow_snapshot, frame.ts, a.states, frame.valid, outcomes,
                                                 self.zones, self.zone_ids, self.guard, self.site_id)
            self.persister.begin(batch)
        watch.lap("spool")
        w = self.actuator.write([o.command for o in outcomes if o.command is not None and o.source not in NOT_WRITTEN])
        for o in outcomes:
            o.written = o.zone_id in w.written
        if batch is not None:
            mark_written(batch, w.written, w.failed)
            self.persister.confirm(frame.ts, sorted(w.written), w.failed)
        if self.g36 is not None and decision.persist:  # not on a replayed (resumed) tick
            self._write_ahus()
        watch.lap("write")
        self.transitions.remember(frame.ts, outcomes, frame.valid, a.states, decision.versions)
        if batch is not None:  # drained into the store in order (one transaction per tick)
            batch.tick["duration_s"] = watch.elapsed()
            self.persister.commit(batch)
        watch.lap("persist")
        report = build_report(frame, a, outcomes, transitions, len(w.unsafe), watch, self.tick_period)
        report.ahus, self._ahu_outcomes = self._ahu_outcomes, []
        self.seq += 1
        observe_tick(self.metrics, report, frame.col, self.arrays.floor_cfm)
        return report

    def _write_ahus(self) -> None:
        """Write the guarded SAT setpoints of the valid AHUs (post-checked once more here)."""
        cmds = [o.command for o in self._ahu_outcomes if o.valid and o.command is not None]
        if not cmds:
            return
        unsafe = [c.ahu_id for c in cmds if not self.g36.guard.is_safe(c.ahu_id, c.sat_setpoint_c)]
        failed: dict[str, str] = {}
        if unsafe:  # cannot happen unless the guard is broken
            log.critical("SAT guard post-check failed for %s; no SAT written", unsafe)
            failed = {c.ahu_id: "guard_post_check" for c in cmds}
        elif not isinstance(self.adapter, AhuAdapter):
            failed = {c.ahu_id: "adapter_has_no_ahu_points" for c in cmds}
        else:
            try:
                with self.metrics.bms_latency.labels("write").time():
                    result = self.adapter.write_ahus(cmds)
                failed = {**result.failed, **{k: f"outranked:{v}" for k, v in result.outranked.items()}}
            except AdapterError as exc:
                failed = {c.ahu_id: f"write_error:{exc}" for c in cmds}
            if failed:
                self.metrics.bms_errors.labels("write").inc(len(failed))
        for o in self._ahu_outcomes:
            if o.valid and o.command is not None:
                o.written = o.ahu_id not in failed
                o.write_error = failed.get(o.ahu_id)
        self.g36.confirm(self._ahu_outcomes)

    def restore_pending(self) -> int:
        """After a restart on a live BMS: the pending step of the last stored tick."""
        last = self.resume.last_tick() if self.resume is not None else None
        if last is None:
            return 0
        restored = restore_pending(last, self.resume, self.zone_ids, self.states, self.transitions, self.validator,
                                   self.guard.last_safe)
        self.seq = last.seq + 1
        return restored


def _reseated(rule: G36Rule, site: SiteConfig) -> G36Rule:
    """The same G36 controller state under a reloaded site file (same zones)."""
    new = G36Rule(site, rule.config)
    if [a.id for a in site.ahus] == rule.controller.ahu_ids and all(
            list(a.zones) == [rule.zone_ids[i] for i in rule.controller.groups[a.id]] for a in site.ahus):
        new.controller = rule.controller
    return new
