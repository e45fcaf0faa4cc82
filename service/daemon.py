"""``regula run``: the scheduler driving the control loop, beside the HTTP server.

Wall-clock mode: an APScheduler interval job every tick period, one at a time (max_instances=1),
missed runs coalesced into one. Accelerated mode: ticks back to back in simulated time on a
worker thread (for the simulated building). A failed tick is logged and counted; the next one
runs anyway.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime, timedelta

from apscheduler.schedulers.background import BackgroundScheduler

from adapters.base import AdapterError, SimulationFinished
from adapters.factory import make_adapter
from service.loop import ControlLoop
from service.metrics import Metrics
from service.modes import MODES, ModeStore
from service.registry import PolicyRegistry
from service.settings import Settings
from service.site import SiteConfig, load_site
from service.store.db import Store, StoreError

log = logging.getLogger(__name__)


class Daemon:
    def __init__(self, settings: Settings, site: SiteConfig | None = None, *, max_ticks: int | None = None):
        self.settings = settings
        self.site = site or load_site(settings.site_file)
        self.metrics = Metrics()
        self.max_ticks = max_ticks
        self.store = Store(settings.database_url)
        self.site_id: int | None = None
        self.loop: ControlLoop | None = None
        self.adapter = None
        self.registry: PolicyRegistry | None = None
        self.modes: ModeStore | None = None
        self.scheduler: BackgroundScheduler | None = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._tick_lock = threading.Lock()
        self.finished = threading.Event()
        self.ticks_done = 0
        self.last_tick_ok_at: float | None = None
        self.last_error: str | None = None
        self.comfort_fallback_reason: str | None = None

    # ---------------------------------------------------------------- lifecycle
    def start(self, *, upgrade: bool = True) -> None:
        import torch

        torch.set_num_threads(self.settings.torch_threads)
        if upgrade:
            self.store.upgrade()
        self.store.check_schema()
        self.site_id = self.store.ensure_site(self.site, controller="auto")
        comfort = self._load_comfort()
        self.registry = PolicyRegistry(self.store, self.site_id, on_load_failure=self._policy_refused)
        self.modes = ModeStore(self.store, self.site_id)
        self.adapter = make_adapter(self.site)
        self.loop = ControlLoop(self.site, self.adapter, self.store, site_id=self.site_id, comfort=comfort,
                                controller="auto", metrics=self.metrics, modes=self._modes_for_tick,
                                policy_snapshot=self.registry.snapshot)
        if self.settings.accelerated:
            self._worker = threading.Thread(target=self._run_accelerated, name="regula-ticks", daemon=True)
            self._worker.start()
        else:
            self.scheduler = BackgroundScheduler(timezone=self.site.site.timezone)
            self.scheduler.add_job(self.tick_once, "interval", minutes=self.site.site.tick_minutes,
                                   next_run_time=datetime.now(self.scheduler.timezone) + timedelta(seconds=1),
                                   max_instances=1, coalesce=True, id="tick", misfire_grace_time=None)
            self.scheduler.start()

    def _load_comfort(self):
        from policies.comfort_gbdt import load_default_comfort

        model, reason = load_default_comfort(self.settings.model_dir, self.site.site.comfort_model)
        if reason:
            self.comfort_fallback_reason = reason
            self.metrics.comfort_fallback.inc()
            log.error("comfort model fell back to ISO PMV: %s", reason)
        return model

    def _policy_refused(self, group: str, reason: str) -> None:
        self.metrics.policy_load_failures.inc()

    def _modes_for_tick(self) -> dict[str, str]:
        modes = self.modes.current()
        for scope in {"site", *(z.group for z in self.site.zones)}:
            in_force = modes.get(scope) or ("auto" if scope == "site" else modes.get("site", "auto"))
            for m in MODES:
                self.metrics.control_mode.labels(scope, m).set(1.0 if m == in_force else 0.0)
        return modes

    def stop(self) -> None:
        self._stop.set()
        if self.scheduler is not None:
            self.scheduler.shutdown(wait=True)
        if self._worker is not None:
            self._worker.join(timeout=60)
        with self._tick_lock:
            if self.adapter is not None:
                try:
                    self.adapter.relinquish(None)
                except AdapterError as exc:
                    log.error("relinquish on shutdown failed: %s", exc)
                self.adapter.close()
                self.adapter = None
        self.store.close()

    # ---------------------------------------------------------------- ticks
    def tick_once(self) -> bool:
        """One tick; never raises (the scheduler must keep going)."""
        if self.finished.is_set() or self.loop is None:
            return False
        with self._tick_lock:
            try:
                self.loop.tick()
                self.ticks_done += 1
                self.last_tick_ok_at = time.time()
                self.last_error = None
                if self.max_ticks is not None and self.ticks_done >= self.max_ticks:
                    self.finished.set()
                return True
            except SimulationFinished:
                log.info("the simulated run period ended after %d ticks", self.ticks_done)
                self.finished.set()
                return False
            except Exception as exc:  # noqa: BLE001 - one failed tick never stops the scheduler
                self.last_error = f"{type(exc).__name__}: {exc}"
                self.metrics.ticks.labels("failed").inc()
                log.exception("tick failed")
                return False

    def _run_accelerated(self) -> None:
        while not self._stop.is_set() and not self.finished.is_set():
            if not self.tick_once():
                if self.finished.is_set():
                    break
                self._stop.wait(1.0)  # back off after a failure

    # ---------------------------------------------------------------- readiness
    def readiness(self) -> dict:
        store_ok = self.store.ping()
        period_s = self.site.site.tick_minutes * 60
        if self.settings.accelerated:
            ticking = self.last_tick_ok_at is not None or self.finished.is_set()
        else:
            ticking = self.last_tick_ok_at is not None and time.time() - self.last_tick_ok_at < 3 * period_s
        return {
            "store": {"ok": store_ok},
            "ticks": {"ok": bool(ticking), "done": self.ticks_done, "last_error": self.last_error},
            "comfort_model": {"ok": True, "fallback_reason": self.comfort_fallback_reason},
        }


def serve(settings: Settings, *, max_ticks: int | None = None, upgrade: bool = True, exit_when_done: bool = False) -> None:
    import uvicorn

    from service.app import create_app

    daemon = Daemon(settings, max_ticks=max_ticks)
    try:
        daemon.start(upgrade=upgrade)
    except (StoreError, AdapterError) as exc:
        daemon.store.close()
        raise SystemExit(f"regula: cannot start: {exc}") from None
    app = create_app(daemon)
    config = uvicorn.Config(app, host=settings.api_host, port=settings.api_port, log_level="info")
    server = uvicorn.Server(config)
    if exit_when_done:
        def _watch() -> None:
            daemon.finished.wait()
            server.should_exit = True

        threading.Thread(target=_watch, daemon=True).start()
    try:
        server.run()  # handles SIGINT/SIGTERM: sets should_exit, then returns
    finally:
        daemon.stop()
