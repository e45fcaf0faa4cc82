"""The simulator harness of online fine-tuning: the simulated office as the learner's environment.

:class:`SiteEnvironment` runs the service's own control loop on the simulated building (guard,
rate limits, RBC fallback for zones the policy does not decide) and hands each tick's transitions
to the learner (:func:`policies.rl.online.fine_tune_online`, which takes an environment and never
builds one). :func:`fine_tune_online` here is that learner on a site:

    res = fine_tune_online("bundles/wismaq-0", site, days=30, seed=0, algo="wismaq",
                           start_month=7, start_day=10, out_dir="bundles/wismaq-0-ft")
"""

from __future__ import annotations

from datetime import date
from pathlib import Path
from typing import Any, Callable

from adapters.base import SimulationFinished
from adapters.factory import make_adapter, with_adapter_options
from policies.rl import online
from policies.rl.online import Learner, OnlineStart
from service.loop import ControlLoop
from service.site import SiteConfig
from service.sim.kpi import KpiAccumulator
from service.sim.simulate import ticks_per_day


class _Capture:
    """A persister that keeps each tick's transitions (formed by the loop) and stores nothing."""

    def __init__(self):
        self.new: list[dict] = []

    def begin(self, batch) -> None:
        self.new.extend(batch.transitions)

    def confirm(self, tick_time, written, failed, **ahus) -> None:
        pass

    def commit(self, batch) -> None:
        pass


def run_period(site: SiteConfig, policy, *, start: date, days: int, seed: int, comfort=None,
               on_tick: Callable[[Any, list[dict]], None] | None = None) -> dict:
    """``days`` of closed-loop control from ``start`` with ``policy`` deciding every group; KPIs."""
    s = with_adapter_options(site, days=int(days), start_month=start.month, start_day=start.day, seed=seed)
    adapter = make_adapter(s)
    cap = _Capture()
    try:
        loop = ControlLoop(s, adapter, None, persister=cap, comfort=comfort,
                           controller="policy" if policy is not None else "rbc",
                           policies=(lambda group: policy) if policy is not None else None)
        kpi = KpiAccumulator(len(s.zones), {z.id: z.safe_airflow_floor_cfm for z in s.zones}, s.site.summer_months)
        for _ in range(int(days * ticks_per_day(s))):
            try:
                report = loop.tick()
            except SimulationFinished:
                break
            kpi.add(report)
            if on_tick is not None:
                on_tick(report, cap.new)
            cap.new = []
        return kpi.result()
    finally:
        adapter.close()


class SiteEnvironment:
    """The simulated site as a :class:`policies.rl.online.Environment`."""

    def __init__(self, site: SiteConfig, comfort=None):
        self.site = site
        self.comfort = comfort

    def __call__(self, policy, *, start: date, days: int, seed: int,
                 on_tick: Callable[[Any, list[dict]], None] | None = None) -> dict:
        return run_period(self.site, policy, start=start, days=days, seed=seed, comfort=self.comfort, on_tick=on_tick)


def fine_tune_online(bundle_or_agent: "str | Path | OnlineStart | Learner", site: SiteConfig, days: int, seed: int,
                     algo: str = "wismaq", *, comfort=None, **options: Any) -> dict:
    """:func:`policies.rl.online.fine_tune_online` on the simulated ``site`` (same options)."""
    return online.fine_tune_online(bundle_or_agent, SiteEnvironment(site, comfort), days, seed, algo,
                                   ticks_per_day=ticks_per_day(site), **options)
