"""Closed-loop runs on the simulated building, as fast as possible, with KPIs.

A run is identified in the store by its name; running the same name again resumes it: the
stored decisions are re-applied to the (deterministic) simulator up to the last stored tick,
then control continues - no gap, no duplicate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from adapters.base import SimulationFinished
from adapters.factory import make_adapter, with_adapter_options
from service.sim.kpi import KpiAccumulator
from service.sim.replay import resume_by_replay
from service.control.report import TickReport
from service.control.names import Controller as ControllerKind
from service.loop import ControlLoop
from service.metrics import Metrics
from service.site import SiteConfig
from service.store.db import Store
from service.store.persist import BackgroundPersister
from service.gc_pause import collector_paused

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Controller:
    """``native`` | ``rbc`` | ``rbc_min_airflow`` | ``g36`` | ``policy:PATH``."""

    kind: str
    bundle_path: Path | None = None

    @classmethod
    @classmethod
    def explore(cls) -> "Controller":
        """The site's rule deciding every zone in mode auto, as the daemon without a policy (for
        :class:`service.sim.explore.Excitation`, passed as ``behaviour``)."""
        return cls(ControllerKind.AUTO)

    @classmethod
    def parse(cls, spec: str) -> "Controller":
        if spec in (ControllerKind.NATIVE, ControllerKind.RBC, ControllerKind.RBC_MIN_AIRFLOW,
                    ControllerKind.G36):
            return cls(ControllerKind(spec))
        if spec.startswith("policy:") and len(spec) > len("policy:"):
            return cls(ControllerKind.POLICY, Path(spec.split(":", 1)[1]))
        raise ValueError(f"unknown controller {spec!r}: use native, rbc, rbc_min_airflow, g36 or policy:PATH")

    def __str__(self) -> str:
        return f"policy:{self.bundle_path}" if self.kind == ControllerKind.POLICY else str(self.kind)


def ticks_per_day(site: SiteConfig) -> int:
    return int(round(24 * 60 / site.site.tick_minutes))


def run_simulation(
    site: SiteConfig,
    controller: Controller,
    *,
    days: float,
    store: Store | None,
    run_name: str | None = None,
    weather: str | None = None,
    start_month: int | None = None,
    start_day: int | None = None,
    seed: int | None = None,
    comfort=None,
    on_tick: Callable[[TickReport], None] | None = None,
    stop_after_ticks: int | None = None,
    behaviour=None,
    step_ahead: bool | None = None,
) -> dict:
    """Run ``days`` of closed-loop control; returns the KPI dict. ``step_ahead`` (the EnergyPlus
    adapter's option): the building computes the next tick while this one is stored and counted;
    the same run either way. None: on with a store only. Both threads then run Python at once and
    pay for it in GIL hand-offs, which only the store's write is long enough to repay (quiet
    host, 3 days: SQLite 516-616 -> 428-483 s a year; no store 252-292 -> 306-312 s)."""
    import math

    n_days = max(1, math.ceil(days))
    # step_ahead: EnergyPlus computes the next tick while the loop stores this one (nothing here
    # writes between ticks: no API applies an override at once)
    step_ahead = store is not None if step_ahead is None else step_ahead
    site = with_adapter_options(site, days=n_days, weather=weather, start_month=start_month,
                                start_day=start_day, seed=seed, step_ahead=step_ahead)
    policies = None
    if controller.kind == ControllerKind.POLICY:
        from policies.rl.bundle import load_bundle

        # a residual bundle must correct the rule this run falls back to (service.control.g36.fallback_rule)
        bundle = load_bundle(controller.bundle_path, fallback_rule=site.site.fallback_controller)
        policies = lambda group: bundle  # noqa: E731 - one bundle serves every group
    site_id = None
    if store is not None:
        site_id = store.ensure_site(site, controller=str(controller), name=run_name)
    adapter = make_adapter(site)
    metrics = Metrics()
    persister = BackgroundPersister(store, metrics) if store is not None else None
    try:
        loop = ControlLoop(site, adapter, store, site_id=site_id, comfort=comfort,
                           controller=controller.kind, persister=persister, metrics=metrics,
                           policies=policies, behaviour=behaviour)
        resumed = resume_by_replay(loop)
        if resumed:
            log.info("resuming run %r: re-applying %d stored ticks", run_name or site.site.name, resumed)
        kpi = KpiAccumulator(len(site.zones), {z.id: z.safe_airflow_floor_cfm for z in site.zones}, site.site.summer_months)
        total = int(round(days * ticks_per_day(site)))
        for k in range(total):
            if stop_after_ticks is not None and k >= stop_after_ticks:
                break
            try:
                with collector_paused():  # as the daemon ticks (service/gc_pause.py)
                    report = loop.tick()
            except SimulationFinished:
                break
            kpi.add(report)
            if on_tick:
                on_tick(report)
        result = kpi.result()
        result.update({"controller": str(controller), "days": days, "resumed_ticks": resumed, "step_ahead": step_ahead,
                       "comfort_model": loop.comfort.name})
        if persister is not None:
            persister.close()  # the last tick's write: its error is the run's
            persister = None
        return result
    finally:
        if persister is not None:  # the run failed already: that error, not a write's
            try:
                persister.close()
            except Exception:  # noqa: BLE001
                log.exception("the simulated run's last store write failed too")
        adapter.close()
