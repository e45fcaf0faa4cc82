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

from adapters.base import BMSAdapter, SiteReading
from policies.comfort import ComfortModel, IsoPmvComfort
from policies.features import StateBuilder
from policies.guard import SafetyGuard
from policies.power import PowerModel
from policies.rbc import RBCConfig
from service.control.actuator import Actuator
from service.control.assess import ZoneArrays, assess, zone_statics
from service.control.decide import Decider, rbc_config_for
from service.control.names import NOT_WRITTEN, Controller, Source
from service.control.ports import AhuOverrideSource, Clock, OverrideSource, Policy, ResumeSource, SystemClock
from service.control.readings import ReadingValidator
from service.control.report import Stopwatch, TickReport, build_report, observe_tick
from service.control.resume import restore_pending
from service.control.rows import mark_written, observation_rows, shadow_rows, tick_batch
from service.control.transitions import Transitions
from service.control.ahus import AhuSupervisor
from service.control.g36 import AhuOutcome, fallback_rule
from service.learning.exploration import Exploration
from service.metrics import Metrics
from service.site import SiteConfig
from service.store.db import mark_ahus_written
from service.store.persist import DirectPersister, Persister
from service.store.ports import StoreAhuOverrides, StoreOverrides, StoreResume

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
                 overrides: OverrideSource | None = None, resume: ResumeSource | None = None,
                 ahu_overrides: AhuOverrideSource | None = None):
        if controller not in {c.value for c in Controller}:
            raise ValueError(f"unknown controller {controller!r}")
        self.controller = Controller(controller)
        self.rule, self.g36 = fallback_rule(self.controller, site)  # the rule where no policy decides; G36's AHUs
        self.site, self.adapter, self.site_id = site, adapter, site_id
        self.comfort, self.iso = comfort or IsoPmvComfort(), iso_comfort or IsoPmvComfort()
        self.power, self.metrics, self.clock = power_model or PowerModel(), metrics or Metrics(), clock or SystemClock()
        self.shadow_snapshot = shadow_snapshot  # candidates deciding in shadow: logged, never written
        self.persister = persister or (DirectPersister(store, self.metrics) if store is not None else None)
        self.zones = {z.id: z for z in site.zones}
        self.zone_ids = list(self.zones)
        self.tick_period, self.seq = timedelta(minutes=site.site.tick_minutes), 0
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
            rbc_config or rbc_config_for(site, "safe_floor" if self.rule == Controller.RBC_MIN_AIRFLOW else "hold"),
            policy_source=policy_source, modes=modes or (lambda: {}), comfort=self.comfort,
            overrides=overrides or (StoreOverrides(store, site_id, self.metrics) if on_store else None),
            rule_name=self.rule, tick_s=self.tick_period.total_seconds(), policy_months=site.site.policy_months)
        self.decider = behaviour.around(self._core) if behaviour is not None else self._core
        self.arrays = ZoneArrays.of(self.zones, self.zone_ids)
        self.states = StateBuilder(zone_statics(site), site.site.summer_months)  # policies.features: the state and its history
        self._ahu_outcomes: list[AhuOutcome] = []
        # Every AHU of the site, whatever decides the zones: rows, operator overrides, the SAT guard.
        self.ahus = AhuSupervisor(site, self.controller, self.rule, self.g36, ahu_overrides or (
            StoreAhuOverrides(store, site_id, self.metrics) if on_store and site.ahus else None), self.metrics)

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
        # The deciding part in use (a simulation wrapper holds its own copy of the core's attributes).
        self._core.rbc_config = self.decider.rbc_config = rbc_config_for(site, self._core.rbc_config.airflow_mode)
        self._core.policy_months = self.decider.policy_months = site.site.policy_months
        if self.g36 is not None:  # new SAT bounds and rate limit; the controller's state carries on
            self.g36 = self.g36.reseated(site)
        self.ahus.reseat(site, self.g36)
        self.arrays = ZoneArrays.of(self.zones, self.zone_ids)
        self.states.set_statics(zone_statics(site))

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
                   self.site.reward, self.tick_period.total_seconds() / 3600.0)
        watch.lap("comfort")
        if self.seq == 0:
            self.actuator.seed_from_readings(self.zone_ids, frame.valid, frame.col)  # rate limits start from the BMS's
        transitions = self.transitions.complete(frame, a.states, a.rewards, a.dones, self.site_id)
        watch.lap("transitions")
        observations = None
        write_ahead = getattr(self.persister, "write_ahead", None)
        if write_ahead is not None:  # rows no decision changes: the store may start on them now
            observations = observation_rows(frame, a, self.zone_ids, self.site_id)
            write_ahead(frame.ts, self.site_id, observations, transitions)
            watch.lap("spool")  # the spool phase: the rows and their way to the store
        if self.g36 is not None:
            self.decider.rule_actions, self._ahu_outcomes = self.g36.decide(a.states, reading)  # a wrapper's too
        decision = self.decider.decide(frame.ts, a.states, frame.valid, frame.reasons, self.arrays.maxflow_cfm)
        outcomes = decision.outcomes
        ahus = self.ahus.decide(frame.ts, reading, self._ahu_outcomes if self.g36 is not None else None)
        if decision.replayed_ahus is not None:  # a replayed tick: the stored SATs, not the rule's
            ahus = self.ahus.replayed(ahus, decision.replayed_ahus)
        watch.lap("decide_guard")
        batch = None
        if self.persister is not None and decision.persist:  # spooled (fsync'd) before the BMS write
            batch = tick_batch(frame, a, outcomes, decision.versions, transitions, self.zone_ids, self.site_id,
                               self.seq, started_at, observations)
            batch.shadow_decisions = shadow_rows(self.shadow_snapshot, frame.ts, a.states, frame.valid, outcomes,
                                                 self.zones, self.zone_ids, self.guard, self.site_id,
                                                 base=lambda idx: self._core.rule(a.states, idx),
                                                 rule_name=str(self.rule))
            batch.ahu_observations = self.ahus.observation_rows(reading, ahus, self.site_id)
            batch.ahu_decisions = self.ahus.decision_rows(frame.ts, ahus, self.site_id)
            self.persister.begin(batch)
        watch.lap("spool")
        w = self.actuator.write([o.command for o in outcomes if o.command is not None and o.source not in NOT_WRITTEN])
        for o in outcomes:
            o.written = o.zone_id in w.written
        ahu_written = self.ahus.write(self.actuator, ahus)  # a replayed tick writes the stored SATs again
        self.actuator.advance()  # a simulated building may run the next tick while this one is stored
        if batch is not None:
            mark_written(batch, w.written, w.failed)
            ahu_kw = {}
            if batch.ahu_decisions:
                mark_ahus_written(batch.ahu_decisions, *ahu_written)
                ahu_kw = dict(ahu_written=ahu_written[0], ahu_failed=ahu_written[1])
            self.persister.confirm(frame.ts, sorted(w.written), w.failed, **ahu_kw)
        watch.lap("write")
        self.transitions.remember(frame.ts, outcomes, frame.valid, a.states, decision.versions,
                                  self.ahus.context(reading, ahus))
        if batch is not None:  # drained into the store in order (one transaction per tick)
            batch.tick["duration_s"] = watch.elapsed()
            self.persister.commit(batch)
        watch.lap("persist")
        report = build_report(frame, a, outcomes, transitions, len(w.unsafe), watch, self.tick_period)
        report.ahus = ahus if self.g36 is not None else [o for o in ahus if o.source == Source.OVERRIDE]
        self._ahu_outcomes = []
        self.seq += 1
        observe_tick(self.metrics, report, frame.col, self.arrays.floor_cfm)
        return report

    def restore_pending(self) -> int:
        """After a restart on a live BMS: the pending step of the last stored tick."""
        last = self.resume.last_tick() if self.resume is not None else None
        if last is None:
            return 0
        restored = restore_pending(last, self.resume, self.zone_ids, self.states, self.transitions, self.validator,
                                   self.guard.last_safe, self.ahus.serving)
        self.seq = last.seq + 1
        return restored

