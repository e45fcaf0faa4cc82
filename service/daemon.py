"""``regula run``: the scheduler driving the control loop, beside the HTTP server.

Wall-clock mode: an APScheduler interval job every tick period, one at a time (max_instances=1),
missed runs coalesced into one. Accelerated mode: ticks back to back in simulated time on a
worker thread (for the simulated building). A failed tick is logged and counted; the next one
runs anyway.

Learning jobs: every night at ``retrain_hour`` (site time) the nightly job runs one of two: a full
retrain when one is due (every ``retrain_every_days``; the first on the first night with enough
data), else a warm-started fine-tune of each promoted policy (:meth:`Daemon.nightly_job`); an
optional extra fine-tune every ``finetune_every_hours``. Their training runs in a child process,
one job at a time (a job due while another runs is skipped). In wall-clock mode they run on their
own thread beside the ticks. In accelerated mode they follow the site's simulated clock
(:class:`SiteClockJobs`) and hold it (``accelerated_jobs_hold_clock``): no tick while a job runs,
as a job of minutes in a real night would not see the building move; an accelerated year then
shows what a real year would.

Commissioning exploration: a site that starts with no learned policy runs its rule with bounded
excitation (:mod:`service.sim.explore`, source ``explore``) for ``explore_days`` of site time
(:meth:`Daemon._exploration`).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from datetime import datetime, timedelta
from datetime import time as time_of_day

import uvicorn
from apscheduler.schedulers.background import BackgroundScheduler

from adapters.base import AdapterError, AhuAdapter, SimulationFinished
from adapters.factory import make_adapter
from service.gc_pause import collector_paused
from service.loop import ControlLoop
from service.control.names import Controller, Mode
from service.metrics import Metrics
from service.control.modes import MODES, ModeStore
from service.learning.registry import ALL_GROUPS, PolicyRegistry
from service.learning.shadow import ShadowBoard
from service.settings import Settings
from service.site import SiteConfig, SiteFileError, load_site
from service.store.persist import SpoolPersister
from service.store.spool import Spool
from service.store.db import Store, StoreError

from service.control.write_log import log_relinquish
from service.run_status import EventWatcher, RunStats

log = logging.getLogger(__name__)
INITIAL_POLICY_ACTOR = "site:initial_policy"  # who registered and promoted a site's initial policy (audit)


class SiteClockJobs:
    """Which learning jobs fall due as the site's clock (tick times) moves: the nightly retrain at
    ``retrain_at`` site time, the fine-tune every ``finetune_every``. A job is due once per
    crossing, however far a tick jumps; the first tick only sets the schedule."""

    def __init__(self, retrain_at: time_of_day | None, finetune_every: timedelta | None):
        self.retrain_at, self.finetune_every = retrain_at, finetune_every
        self.next_retrain: datetime | None = None
        self.next_finetune: datetime | None = None

    def _next_retrain_after(self, now: datetime) -> datetime:
        at = datetime.combine(now.date(), self.retrain_at)
        return at if at > now else at + timedelta(days=1)

    def due(self, now: datetime) -> list[str]:
        out = []
        if self.retrain_at is not None:
            if self.next_retrain is not None and now >= self.next_retrain:
                out.append("retrain")
            if self.next_retrain is None or now >= self.next_retrain:
                self.next_retrain = self._next_retrain_after(now)
        if self.finetune_every is not None:
            if self.next_finetune is not None and now >= self.next_finetune:
                out.append("finetune")
            if self.next_finetune is None or now >= self.next_finetune:
                self.next_finetune = now + self.finetune_every
        return out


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
        self.shadows: ShadowBoard | None = None
        self.scheduler: BackgroundScheduler | None = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._tick_lock = threading.RLock()  # also the actuator's: API writes never land mid-tick
        self._retrain_lock = threading.Lock()  # one learning job (retrain or fine-tune) at a time
        self.last_retrain: dict | None = None
        self.last_finetune: dict | None = None
        self.last_tick_time: datetime | None = None
        # The last stored tick a restart on the simulated building replays up to (None: no replay).
        self.replayed_until: datetime | None = None
        self._site_jobs: SiteClockJobs | None = None
        self.last_full_retrain_at: datetime | None = None  # site time of the last retrain that trained
        self.excitation = None  # the commissioning exploration, while it may run (service.sim.explore)
        self.finished = threading.Event()
        self.ticks_done = 0
        self.last_tick_ok_at: float | None = None
        self.last_error: str | None = None
        self.comfort_fallback_reason: str | None = None
        self.run_stats = RunStats()  # what the status line and GET /api/v1/status show
        self.events = EventWatcher(self.run_stats)

    # ---------------------------------------------------------------- lifecycle
    def start(self, *, upgrade: bool = True, schedule: bool = True) -> None:
        """Start ticking. The store may be down: the daemon starts anyway, spools, and reports
        not-ready until the store answers."""
        import torch

        from service.learning.retrain import allow_training

        torch.set_num_threads(self.settings.torch_threads)
        allow_training()  # a daemon stopped earlier in this process (tests, tools) blocked them
        self._upgrade = upgrade
        self.spool = Spool(self.settings.data_dir / "spool" / "ticks.jsonl", max_bytes=self.settings.spool_max_bytes)
        self.persister = SpoolPersister(self.store, self.spool, self.metrics, self.resolve_site_id)
        self.metrics.spool_max_bytes.set(self.spool.max_bytes)
        try:
            self.resolve_site_id()
        except Exception as exc:  # noqa: BLE001 - keep controlling; readiness says why
            self.last_error = f"store unavailable at start: {exc}"
            log.error("store unavailable at start, spooling locally: %s", exc)
        comfort = self._load_comfort()
        self.adapter = make_adapter(self.site)
        self.excitation = self._exploration()
        self.loop = ControlLoop(self.site, self.adapter, self.store, site_id=self.site_id, comfort=comfort,
                                controller=Controller.AUTO, metrics=self.metrics, modes=self._modes_for_tick,
                                policy_snapshot=self._policy_snapshot, persister=self.persister,
                                shadow_snapshot=self._shadow_snapshot, behaviour=self.excitation,
                                exploration_noise=self.settings.exploration_noise, lock=self._tick_lock)
        if self.site_id is not None:
            self._resume_with_retries()
        if not schedule:
            return  # the caller drives tick_once() (tests, tools)
        self.scheduler = BackgroundScheduler(timezone=self.site.site.timezone)
        if self.settings.accelerated:
            self._worker = threading.Thread(target=self._run_accelerated, name="regula-ticks", daemon=True)
            self._worker.start()
        else:
            self.scheduler.add_job(self.tick_once, "interval", minutes=self.site.site.tick_minutes,
                                   next_run_time=datetime.now(self.scheduler.timezone) + timedelta(seconds=1),
                                   max_instances=1, coalesce=True, id="tick", misfire_grace_time=None)
        if self.settings.retrain_enabled:
            every_h = self.settings.finetune_every_hours
            if self.settings.accelerated:  # simulated time: the jobs follow the site's clock
                self._site_jobs = SiteClockJobs(time_of_day(self.settings.retrain_hour, self.settings.retrain_minute),
                                                timedelta(hours=every_h) if every_h > 0 else None)
            else:  # their own scheduler threads; the training itself runs in a child process
                self.scheduler.add_job(self.nightly_job, "cron", hour=self.settings.retrain_hour,
                                       minute=self.settings.retrain_minute, max_instances=1, coalesce=True, id="retrain")
                if every_h > 0:
                    self.scheduler.add_job(self.fine_tune, "interval", hours=every_h, max_instances=1, coalesce=True,
                                           id="finetune")
        self.scheduler.start()

    def nightly_retrain(self, groups: list[str] | None = None) -> dict:
        """Retrain every zone group; never raises (a failure leaves the incumbents serving)."""
        from service.learning.retrain import RetrainConfig, retrain_site

        s = self.settings
        cfg = RetrainConfig(algorithm=s.retrain_algorithm, steps=s.retrain_steps, time_budget_s=s.retrain_time_budget_s,
                            memory_limit_mb=s.retrain_memory_mb, warm_start=s.retrain_warm_start,
                            ood_warm_start=s.retrain_ood_warm_start,
                            holdout_days=s.retrain_holdout_days, short_history_days=s.retrain_short_history_days,
                            short_holdout_days=s.retrain_short_holdout_days)
        if groups is None and s.retrain_scope == "site":
            groups = [ALL_GROUPS]  # one policy for every zone
        return self._learning_job("retrain", lambda site_id: retrain_site(
            self.store, self.site, site_id, self.registry, cfg, s.model_dir, groups=groups,
            comfort=self.loop.comfort if self.loop else None))

    def fine_tune(self, groups: list[str] | None = None) -> dict:
        """Fine-tune the promoted WISMAQ policies on their live transitions, gated; never raises."""
        from service.learning.retrain import FineTuneConfig, finetune_site

        s = self.settings
        cfg = FineTuneConfig(time_budget_s=s.finetune_time_budget_s, memory_limit_mb=s.retrain_memory_mb,
                             holdout_days=s.finetune_holdout_days, max_window_days=s.finetune_max_window_days,
                             updates_per_transition=s.finetune_updates_per_transition,
                             max_updates=s.finetune_max_updates, steps=s.finetune_steps)
        return self._learning_job("finetune", lambda site_id: finetune_site(
            self.store, self.site, site_id, self.registry, cfg, s.model_dir, groups=groups,
            comfort=self.loop.comfort if self.loop else None))

    def _learning_job(self, kind: str, run) -> dict:
        t0 = time.perf_counter()
        if not self._retrain_lock.acquire(blocking=False):
            return {"outcome": "skipped", "reason": "a retrain or fine-tune is already running"}
        self._learning_started(kind)
        try:
            report = run(self.resolve_site_id())
        except Exception as exc:  # noqa: BLE001
            log.exception("%s failed", kind)
            report = {"outcome": "failed", "error": f"{type(exc).__name__}: {exc}"}
        finally:
            self._retrain_lock.release()
        self.metrics.observe_retrain(report["outcome"], time.perf_counter() - t0, kind)
        log.log(logging.WARNING if report["outcome"] == "failed" else logging.INFO, "%s: %s", kind, report["outcome"])
        if kind == "retrain":
            self.last_retrain = report
        else:
            self.last_finetune = report
        self._learning_finished(kind, report, time.perf_counter() - t0)
        return report

    # ---------------------------------------------------------------- what the operator sees
    def _learning_started(self, kind: str) -> None:
        s = self.settings
        self.run_stats.learning_started(kind, s.retrain_time_budget_s if kind == "retrain" else s.finetune_time_budget_s)

    def _learning_finished(self, kind: str, report: dict, duration_s: float) -> None:
        try:
            self.events.learning_done(kind, report, duration_s)
        except Exception:  # noqa: BLE001 - telling never breaks the job's bookkeeping
            log.exception("learning job event failed")

    def _after_tick(self, report) -> None:
        """The status counters and the events of a tick (degraded zones, spooling, expired overrides)."""
        try:
            self.events.after_tick(report, persister=getattr(self, "persister", None), store=self.store,
                                   site_id=self.site_id)
        except Exception:  # noqa: BLE001 - telling never fails a tick
            log.exception("status update failed")

    def _start_due_jobs(self) -> None:
        """Accelerated mode: run the learning jobs the site's clock made due. Holding the clock
        (``accelerated_jobs_hold_clock``), on the tick thread: the next tick waits for them; else
        off it, beside the ticks."""
        if self._site_jobs is None or self.last_tick_time is None:
            return
        due = self._site_jobs.due(self.last_tick_time)
        if self.replayed_until is not None and self.last_tick_time <= self.replayed_until:
            # A replayed tick: the stored run ran its jobs at this site time (their candidates are in
            # the registry); again now, they would train on the ticks stored after it, and hold the
            # replay for a retrain's time budget.
            return
        for kind in due:
            if self._retrain_lock.locked():
                continue  # one is running; this one is skipped (coalesced), as the scheduler would
            job = self.nightly_job if kind == "retrain" else self.fine_tune
            if self.settings.accelerated_jobs_hold_clock:
                job()
            else:
                threading.Thread(target=job, name=f"regula-{kind}", daemon=True).start()

    # ---------------------------------------------------------------- learning cadence
    def nightly_job(self) -> dict:
        """The nightly slot: a full retrain when due (:meth:`full_retrain_due`), else a warm-started
        fine-tune of each promoted policy. Never raises."""
        now = self.last_tick_time or datetime.now()
        if self.full_retrain_due(now):
            report = self.nightly_retrain()
            if report.get("outcome") != "skipped":  # a night without enough data does not count
                self.last_full_retrain_at = now
            return report
        return self.fine_tune()

    def full_retrain_due(self, now: datetime) -> bool:
        """Every ``retrain_every_days`` of site time since the last retrain that trained (in this
        process; after a restart, the newest full-retrain candidate's ``trained_until``, which is
        earlier than its retrain: a restart retrains early rather than late)."""
        last = self.last_full_retrain_at or self._last_full_retrain_from_registry()
        return last is None or now - last >= timedelta(days=self.settings.retrain_every_days) - timedelta(minutes=1)

    def _last_full_retrain_from_registry(self) -> datetime | None:
        if self.registry is None:
            return None
        out = None
        try:
            models = self.registry.list()
        except Exception as exc:  # noqa: BLE001 - the store blinked: the job itself reports the outage
            log.warning("registry unreachable while scheduling the nightly job: %s", exc)
            return None
        for m in models:
            metrics = m.metrics or {}
            if m.kind == "policy" and metrics.get("trained_until") and "parent_id" not in metrics:
                t = datetime.fromisoformat(metrics["trained_until"])
                out = t if out is None or t > out else out
        return out

    # ---------------------------------------------------------------- commissioning exploration
    def _exploration(self):
        """The commissioning excitation (:class:`service.sim.explore.Excitation`) for a site that
        starts with no learned policy, for ``explore_days`` from its first stored tick (this run's
        first tick on a new site); None when off, when a policy is promoted at a site's first start,
        when the period has passed, or when the store cannot say (never excite blind)."""
        from service.sim.explore import Excitation
        from service.store.queries import first_tick_time

        s = self.settings
        if s.explore_days <= 0 or self.registry is None:
            return None
        try:
            first = first_tick_time(self.store, self.site_id)
            promoted = self.registry.promoted()
        except Exception as exc:  # noqa: BLE001 - the store blinked: no exploration this run
            log.warning("commissioning exploration off: the store did not answer (%s)", exc)
            return None
        if first is None and promoted:
            return None  # started with a learned policy: nothing to commission
        ex = Excitation(seed=s.explore_seed, hold_ticks=s.explore_hold_ticks,
                        setpoint_span_c=s.explore_setpoint_span_c, deadband_span_c=s.explore_deadband_span_c)
        if first is not None:
            ex.until = first + timedelta(days=s.explore_days)
        self._explore_days = s.explore_days
        return ex

    def _explore_period_starts(self, tick_time: datetime) -> None:
        """A new site's first tick sets the end of its commissioning period."""
        if self.excitation is not None and self.excitation.until is None:
            self.excitation.until = tick_time + timedelta(days=self._explore_days)

    def _register_initial_policy(self) -> None:
        """``[site] initial_policy`` on the site's first start: registered and promoted for every
        zone group when the store has never held a policy for this site (a site that later rolled
        back to its rule stays there). A bundle that fails verification is refused with the reason
        and the site runs its rule."""
        from service.learning.registry import RegistryError

        path = self.site.site.initial_policy
        if path is None or any(m.kind == "policy" for m in self.registry.list()):
            return
        try:
            rec = self.registry.register(path, actor=INITIAL_POLICY_ACTOR)
            self.registry.promote(rec.id, actor=INITIAL_POLICY_ACTOR, zone_group=ALL_GROUPS)
        except RegistryError as exc:
            self.last_error = f"initial policy refused: {exc}"
            self._policy_refused(ALL_GROUPS, str(exc))  # counted with the bundles refused at load
            log.error("the site's initial policy %s was refused, running %s: %s", path,
                      self.site.site.fallback_controller, exc)
            return
        log.info("first start: the site's initial policy %s (%s %s) is promoted for every zone", path,
                 rec.algorithm, rec.version)

    def _load_bundle(self, path: str):
        """A verified bundle; a residual one must correct the rule this site falls back to."""
        from policies.rl.bundle import load_bundle

        return load_bundle(path, fallback_rule=self.site.site.fallback_controller)

    def resolve_site_id(self) -> int:
        """The site's row in the store, creating the schema and row on first contact."""
        if self.site_id is None:
            if self._upgrade:
                self.store.upgrade()
            self.store.check_schema()
            self.site_id = self.store.ensure_site(self.site, controller=str(Controller.AUTO))
            self.registry = PolicyRegistry(self.store, self.site_id, on_load_failure=self._policy_refused,
                                           loader=self._load_bundle)
            self._register_initial_policy()
            self.modes = ModeStore(self.store, self.site_id)
            self.shadows = ShadowBoard(self.store, self.site_id)
            if self.loop is not None:
                self.loop.site_id = self.site_id
        return self.site_id

    def _resume_with_retries(self, attempts: int = 12, wait_s: float = 5.0) -> None:
        """Drain a previous process's spool, then resume. The store may blink right at start
        (its connections from the killed process still open): retry for a minute. A simulated
        building cannot continue without its replay (it would diverge from the stored run)."""
        for k in range(attempts):
            try:
                self.persister.drain()  # a previous process's unconfirmed ticks land first
                if self.spool.size_bytes():
                    raise RuntimeError("the spool could not be drained into the store")
                self._resume()
                return
            except Exception as exc:  # noqa: BLE001
                log.warning("resume attempt %d/%d failed: %s", k + 1, attempts, exc)
                self._stop.wait(wait_s)
        if self.site.adapter.kind == "energyplus":
            raise StoreError("cannot resume the simulated run: the store did not answer")
        log.error("resuming without the previous pending step: the store did not answer")

    def _resume(self) -> None:
        """A simulated building restarts from its first day: re-apply the stored decisions
        (deterministic replay). A live BMS goes on in real time: restore (s_t, a_t)."""
        if self.site.adapter.kind == "energyplus":
            from service.sim.replay import resume_by_replay  # the simulated building only

            n = resume_by_replay(self.loop)
            if n:
                self.replayed_until = max(self.loop.decider.stored)
                log.warning("resuming: re-applying %d stored ticks to the simulated building", n)
        else:
            n = self.loop.restore_pending()
            if n:
                log.warning("resuming: restored the pending step of %d zones", n)

    def _shadow_snapshot(self, ts):
        return self.shadows.snapshot(ts) if self.shadows is not None else []

    def _policy_snapshot(self):
        if self.registry is None:
            return lambda group: None
        return self.registry.snapshot()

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
        modes = self.modes.current() if self.modes is not None else {}
        for scope in {"site", *(z.group for z in self.site.zones)}:
            in_force = modes.get(scope) or (Mode.AUTO if scope == "site" else modes.get("site", Mode.AUTO))
            for m in MODES:
                self.metrics.control_mode.labels(scope, m).set(1.0 if m == in_force else 0.0)
        return modes

    def stop(self) -> None:
        from service.learning.retrain import allow_training, stop_training

        self._stop.set()
        if stop_training():  # a learning job must not hold the shutdown up; its incumbent serves on
            log.warning("shutdown: stopped a running retrain / fine-tune")
        if self.scheduler is not None:
            self.scheduler.shutdown(wait=True)
        if self._worker is not None:
            self._worker.join(timeout=60)
        allow_training()  # the jobs have ended; another daemon in this process may train
        with self._tick_lock:
            if self.adapter is not None:
                try:
                    self.adapter.relinquish(None)
                    held = self.loop.actuator.outrank_log.held if self.loop is not None else {}
                    log_relinquish([z.id for z in self.site.zones], getattr(self.adapter, "priority", None),
                                   "shutdown", held)
                    if self.site.ahus and isinstance(self.adapter, AhuAdapter):  # relinquish(None) took them too
                        held_ahus = self.loop.actuator.ahu_outrank_log.held if self.loop is not None else {}
                        log_relinquish([a.id for a in self.site.ahus], getattr(self.adapter, "priority", None),
                                       "shutdown", held_ahus, "AHUs")
                except AdapterError as exc:
                    log.error("relinquish on shutdown failed: %s", exc)
                self.adapter.close()
                self.adapter = None
        self._drain_before_exit()
        self._announce_stop()
        self.store.close()
        if getattr(self, "spool", None) is not None:
            self.spool.close()

    def final_counts(self) -> dict[str, int]:
        """The run's accounting once no tick runs any more (:meth:`stop`): a scrape of /metrics
        while ticking can fall between a tick's store write and its counters, so a bench comparing
        the counters with the store's rows reads these (the ``stop`` event) instead."""
        r = self.metrics.registry

        def value(name: str, **labels) -> int:
            return int(r.get_sample_value(name, labels) or 0)

        return {"ticks": self.ticks_done, "transitions_formed": value("regula_transitions_formed_total"),
                "transitions_written": value("regula_transitions_written_total"),
                "unsafe_writes": value("regula_unsafe_writes_total"),
                "spooled_ticks_left": self.spool.pending_ticks() if getattr(self, "spool", None) is not None else 0}

    def _announce_stop(self) -> None:
        from service.console_out import event

        try:
            counts = self.final_counts()
        except Exception:  # noqa: BLE001 - telling never blocks the shutdown
            log.exception("final counts failed")
            return
        event("stop", "stopped: " + ", ".join(f"{k} {v}" for k, v in counts.items()), **counts)

    def _drain_before_exit(self) -> None:
        """No tick runs any more: the ticks spooled during an outage go to the store now, retried
        for ``shutdown_drain_s`` (else a run that ends inside an outage leaves them to the next
        start, and the store lacks them meanwhile: the soak's end-of-run "lost" ticks)."""
        spool, persister = getattr(self, "spool", None), getattr(self, "persister", None)
        if spool is None or persister is None or not spool.size_bytes():
            return
        deadline = time.monotonic() + self.settings.shutdown_drain_s
        while True:
            persister.drain()
            if not spool.size_bytes():
                log.warning("shutdown: the spooled ticks were written to the store")
                return
            if time.monotonic() >= deadline:
                log.error("shutdown: the store is unreachable; %d spooled tick(s) stay in %s for the next start",
                          spool.pending_ticks(), spool.path)
                return
            time.sleep(0.5)

    # ---------------------------------------------------------------- ticks
    def tick_once(self) -> bool:
        """One tick; never raises (the scheduler must keep going)."""
        if self.finished.is_set() or self.loop is None:
            return False
        with self._tick_lock:
            try:
                with collector_paused():  # no full GC inside a large tick (service/gc_pause.py)
                    report = self.loop.tick()
                self.last_tick_time = report.tick_time
                self._after_tick(report)
                self._explore_period_starts(report.tick_time)
                self._account(report)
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
                if not isinstance(exc, AdapterError):  # the loop counted a failed read already
                    self.metrics.ticks.labels("failed").inc()
                log.exception("tick failed")
                return False

    def _account(self, report) -> None:
        """What an operator (and bench/deployment.py) checks nothing was lost: transitions formed
        (against regula_transitions_written_total) and writes the post-check refused."""
        self.metrics.transitions_formed.inc(report.transitions)
        if report.unsafe_writes:
            self.metrics.unsafe_writes.inc(report.unsafe_writes)

    def _run_accelerated(self) -> None:
        while not self._stop.is_set() and not self.finished.is_set():
            ok = self.tick_once()
            self._start_due_jobs()
            if not ok:
                if self.finished.is_set():
                    break
                self._stop.wait(1.0)  # back off after a failure

    def reload_site(self) -> tuple[bool, str]:
        """Re-read the site file (SIGHUP). A file with an error is refused with the reason and the
        running configuration stays; zones and adapter cannot change without a restart."""
        try:
            new = load_site(self.settings.site_file)
        except SiteFileError as exc:
            log.error("site reload refused: %s", exc)
            return False, str(exc)
        if new.zone_ids != self.site.zone_ids or new.adapter != self.site.adapter:
            msg = "site reload refused: zones or adapter changed; restart the daemon to apply that"
            log.error(msg)
            return False, msg
        with self._tick_lock:
            self.site = new
            if self.loop is not None:
                self.loop.apply_site(new)
        log.warning("site file reloaded")
        return True, "reloaded"

    # ---------------------------------------------------------------- readiness
    def readiness(self) -> dict:
        store_ok = self.store.ping() and self.site_id is not None and self.persister.store_ok
        period_s = self.site.site.tick_minutes * 60
        if self.settings.accelerated:
            ticking = self.last_tick_ok_at is not None or self.finished.is_set()
        else:
            ticking = self.last_tick_ok_at is not None and time.time() - self.last_tick_ok_at < 3 * period_s
        return {
            "store": {"ok": store_ok, "spooled_bytes": self.spool.size_bytes(), "spool_filling": self.spool.filling},
            "ticks": {"ok": bool(ticking), "done": self.ticks_done, "last_error": self.last_error},
            "comfort_model": {"ok": True, "fallback_reason": self.comfort_fallback_reason},
        }


class _Server(uvicorn.Server):
    """uvicorn's server, except that a SIGTERM/SIGINT it handled is not raised again afterwards:
    uvicorn re-raises it once shut down, which with the default handler kills the process before
    ``serve`` can stop the daemon and relinquish the BMS points."""

    @contextlib.contextmanager
    def capture_signals(self):
        with super().capture_signals():
            yield
            self._captured_signals.clear()


def freeze_startup_heap() -> int:
    """Move everything alive after start-up (torch, the models, the site, the app: millions of
    objects that live as long as the process) out of the garbage collector's reach. Otherwise each
    full (generation 2) collection walks all of them, holding the GIL for hundreds of milliseconds:
    measured as the tail of POST /api/v1/overrides (bench/api_tail.py). Later cycles are still
    collected. Returns the number of objects frozen."""
    import gc

    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def serve(settings: Settings, *, max_ticks: int | None = None, upgrade: bool = True, exit_when_done: bool = False) -> None:
    from service.api.app import create_app

    daemon = Daemon(settings, max_ticks=max_ticks)
    try:
        daemon.start(upgrade=upgrade)
    except (AdapterError, StoreError) as exc:
        daemon.store.close()
        raise SystemExit(f"regula: cannot start: {exc}") from None
    import signal

    signal.signal(signal.SIGHUP, lambda *_: daemon.reload_site())
    app = create_app(daemon)
    app.openapi()  # built now, so it is frozen with the rest (the first request would build it)
    frozen = freeze_startup_heap()
    log.info("froze %d start-up objects out of the garbage collector's reach", frozen)
    from service.api.http import http_protocol

    config = uvicorn.Config(app, host=settings.api_host, port=settings.api_port, log_level="warning", access_log=False,
                            http=http_protocol())
    from service.console_out import announce_start

    announce_start(daemon)  # the start-up block (text) or the "start" event (json)
    from service.run_status import LiveStatus

    status_line = LiveStatus(daemon) if LiveStatus.wanted() else None  # on a terminal, text format
    server = _Server(config)
    if exit_when_done:
        def _watch() -> None:
            daemon.finished.wait()
            server.should_exit = True

        threading.Thread(target=_watch, daemon=True).start()
    try:
        if status_line is not None:
            status_line.start()
        server.run()  # handles SIGINT/SIGTERM: sets should_exit, then returns
    finally:
        if status_line is not None:
            status_line.stop()
        daemon.stop()
