"""What the running daemon is doing, for its operator: counters kept tick by tick
(:class:`RunStats`), the operational events they give rise to (:class:`EventWatcher`: degraded
zones on change, store spooling and drain, overrides that expired, learning job outcomes), the
summary ``GET /api/v1/status`` and ``regula status`` show (:func:`status_summary`), and the one
live status line on a terminal (:func:`render_status`, :class:`LiveStatus`, Rich).

Events go through :func:`service.console_out.event`: a JSON line each in ``json`` format, a
classic log line (printed above the live line) in ``text``.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import Counter
from datetime import datetime
from typing import IO, Any

from service.console_out import current_format, event

log = logging.getLogger(__name__)


class RunStats:
    """Counters since this process started (ticks, sources, energy), updated after every tick."""

    def __init__(self) -> None:
        self.started_at = time.time()
        self.ticks = 0
        self.last_tick_time: datetime | None = None
        self.last_tick_duration_s: float | None = None
        self.zones = 0
        self.degraded: dict[str, str] = {}  # zone -> reason, at the last tick
        self.sources: Counter = Counter()
        self.electricity_kwh = 0.0
        self.gas_kwh = 0.0
        self.learning: dict[str, Any] | None = None  # the job running now
        self.last_learning: dict[str, Any] | None = None
        self._lock = threading.Lock()

    def add(self, report) -> None:
        """One tick's report (service.control.report.TickReport)."""
        with self._lock:
            self.ticks += 1
            self.last_tick_time = report.tick_time
            self.last_tick_duration_s = float(report.duration_s)
            self.zones = len(report.zone_ids)
            self.degraded = {o.zone_id: (o.reason or "invalid reading") for o in report.outcomes if not o.valid}
            self.sources.update(str(o.source) for o in report.outcomes)
            self.electricity_kwh += report.hvac_electricity_kwh or 0.0
            self.gas_kwh += report.hvac_gas_kwh or 0.0

    def learning_started(self, kind: str, budget_s: float | None) -> None:
        self.learning = {"kind": kind, "started_at": time.time(), "budget_s": budget_s}

    def learning_finished(self, kind: str, report: dict, duration_s: float) -> None:
        self.learning = None
        self.last_learning = {"kind": kind, "outcome": report.get("outcome"), "duration_s": round(duration_s, 1),
                              "finished_at": datetime.utcnow().isoformat(timespec="seconds")}

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            job = None
            if self.learning is not None:
                job = {"kind": self.learning["kind"], "elapsed_s": round(time.time() - self.learning["started_at"], 1),
                       "time_budget_s": self.learning["budget_s"]}
            return {
                "ticks_done": self.ticks,
                "clock": self.last_tick_time.isoformat() if self.last_tick_time else None,
                "last_tick_duration_s": (round(self.last_tick_duration_s, 4)
                                         if self.last_tick_duration_s is not None else None),
                "zones": self.zones,
                "degraded_zones": sorted(self.degraded),
                "decisions_by_source": dict(sorted(self.sources.items())),
                "energy_kwh": {"electricity": round(self.electricity_kwh, 3), "gas": round(self.gas_kwh, 3),
                               "total": round(self.electricity_kwh + self.gas_kwh, 3)},
                "learning_job": job,
                "last_learning_job": self.last_learning,
                "uptime_s": round(time.time() - self.started_at, 1),
            }


def _group_summary(r: dict) -> dict:
    out = {"group": r.get("group"), "outcome": r.get("outcome")}
    if r.get("candidate"):
        out["candidate"] = r["candidate"].get("version")
    gate = r.get("gate") or {}
    if gate:
        out["failed_checks"] = gate.get("failed_checks", [])
    for k in ("reason", "error", "timings_s", "training"):
        if r.get(k):
            out[k] = r[k]
    return out


class EventWatcher:
    """Turns what each tick saw into operational events, once per change."""

    def __init__(self, stats: RunStats):
        self.stats = stats
        self._degraded: dict[str, str] = {}
        self._store_ok = True
        self._overrides: dict[int, str] = {}  # active override id -> zone
        self._first = True

    def after_tick(self, report, *, persister=None, store=None, site_id: int | None = None) -> None:
        self.stats.add(report)
        self._degraded_zones(report)
        if persister is not None:
            self._spooling(persister)
        # Only while overrides are in play (a zone decided by one now or at the last look): no
        # store read on the usual tick. (One that expires before any tick applied it goes unannounced.)
        in_play = any(o.source == "override" for o in report.outcomes)
        if store is not None and site_id is not None and (in_play or self._overrides):
            self._expired_overrides(store, site_id, report.tick_time)
        self._first = False

    def _degraded_zones(self, report) -> None:
        now = dict(self.stats.degraded)
        if now == self._degraded or (self._first and not now):
            self._degraded = now
            return
        if now:
            msg = f"{len(now)} of {self.stats.zones} zone(s) degraded: " + ", ".join(f"{z} ({r})" for z, r in sorted(now.items()))
        else:
            msg = "every zone is controlled again"
        event("degraded_zones", msg, logging.WARNING if now else logging.INFO, zones=sorted(now), reasons=now,
              recovered=sorted(set(self._degraded) - set(now)), tick_time=report.tick_time.isoformat())
        self._degraded = now

    def _spooling(self, persister) -> None:
        ok = bool(persister.store_ok)
        if ok == self._store_ok:
            return
        spooled = persister.spool.size_bytes()
        if not ok:
            event("store_spooling", f"the store is unreachable: ticks are spooled locally ({spooled} bytes)",
                  logging.WARNING, spooled_bytes=spooled)
        else:
            event("store_drained", "the store answers again: the spooled ticks were written", spooled_bytes=spooled)
        self._store_ok = ok

    def _expired_overrides(self, store, site_id: int, tick_time: datetime) -> None:
        """Overrides that left the active set since the last tick without being cancelled
        (created and cancelled ones are announced by the API when they happen)."""
        try:
            active = {o.id: o.zone_id for o in store.active_overrides(site_id, tick_time).values()}
        except Exception:  # noqa: BLE001 - the store is down: the spooling event says so
            return
        ended = set(self._overrides) - set(active)
        if ended:
            from service.store.queries import get_override

            for oid in sorted(ended):
                try:
                    o = get_override(store, oid)
                except Exception:  # noqa: BLE001
                    continue
                if o is not None and o.cancelled_at is None and o.expires_at <= tick_time:
                    event("override_expired", f"override #{oid} on {o.zone_id} expired at {o.expires_at.isoformat()}",
                          override_id=oid, zone=o.zone_id, expires_at=o.expires_at.isoformat())
        self._overrides = active

    def learning_done(self, kind: str, report: dict, duration_s: float) -> None:
        self.stats.learning_finished(kind, report, duration_s)
        groups = [_group_summary(r) for r in report.get("groups", [])]
        outcome = report.get("outcome")
        detail = "; ".join(f"{g['group']}: {g['outcome']}" + (f" ({', '.join(g['failed_checks'])} failed)"
                                                               if g.get("failed_checks") else "") for g in groups)
        event("learning_job", f"{kind}: {outcome}" + (f" - {detail}" if detail else ""),
              logging.WARNING if outcome == "failed" else logging.INFO, kind=kind, outcome=outcome,
              duration_s=round(duration_s, 1), groups=groups, error=report.get("error"), reason=report.get("reason"))


def status_summary(daemon) -> dict[str, Any]:
    """The summary of ``GET /api/v1/status``: the start-up facts and the running counters."""
    from service.console_out import startup_summary

    stats: RunStats | None = getattr(daemon, "run_stats", None)
    live = stats.snapshot() if stats is not None else RunStats().snapshot()
    live["clock_kind"] = "simulated" if daemon.site.adapter.kind == "energyplus" else "wall"
    live["store_ok"] = bool(getattr(getattr(daemon, "persister", None), "store_ok", False)) and daemon.site_id is not None
    spool = getattr(daemon, "spool", None)
    live["spooled_bytes"] = spool.size_bytes() if spool is not None else 0
    live["last_error"] = daemon.last_error
    live["zones"] = live["zones"] or len(daemon.site.zones)
    return {"start": startup_summary(daemon, load_policies=False), "status": live}


def _duration(s: float) -> str:
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def status_text(status: dict[str, Any]) -> str:
    """The status line's words (the ``status`` half of :func:`status_summary`), plain."""
    clock = (status.get("clock") or "no tick yet").replace("T", " ")[:16]
    kind = "sim" if status.get("clock_kind") == "simulated" else "wall"
    last = status.get("last_tick_duration_s")
    parts = [f"{clock} {kind}", f"{status['ticks_done']} ticks",
             f"last {last:.2f} s" if last is not None else "last -"]
    deg = status.get("degraded_zones") or []
    parts.append(f"degraded {len(deg)}" + (f" ({', '.join(deg[:3])}{', ...' if len(deg) > 3 else ''})" if deg else ""))
    src = status.get("decisions_by_source") or {}
    parts.append(" ".join(f"{k} {v}" for k, v in src.items()) or "no decisions yet")
    e = status.get("energy_kwh") or {}
    parts.append(f"{e.get('total', 0.0):.1f} kWh (elec {e.get('electricity', 0.0):.1f}, gas {e.get('gas', 0.0):.1f})")
    job = status.get("learning_job")
    if job:
        budget = f"/{_duration(job['time_budget_s'])}" if job.get("time_budget_s") else ""
        parts.append(f"{job['kind']} running {_duration(job['elapsed_s'])}{budget}")
    if status.get("store_ok") is False:
        parts.append(f"store down, spooled {status.get('spooled_bytes', 0)} B")
    return " | ".join(parts)


def render_status(status: dict[str, Any]):
    """The live status line as Rich text (styled: degraded zones, a running job, a store down)."""
    from rich.text import Text

    line = Text()
    for i, part in enumerate(status_text(status).split(" | ")):
        if i:
            line.append(" | ", style="dim")
        style = None
        if part.startswith("degraded ") and not part.startswith("degraded 0"):
            style = "bold yellow"
        elif part.startswith("store down"):
            style = "bold red"
        elif " running " in part:
            style = "cyan"
        elif i == 0:
            style = "bold"
        line.append(part, style=style)
    return line


class LiveStatus:
    """The status line at the bottom of the terminal while the daemon runs (text format on a
    terminal only). Log lines are routed through Rich's console so they print above it."""

    def __init__(self, daemon, stream: IO[str] | None = None, refresh_per_second: float = 2.0, console=None):
        self.daemon = daemon
        self.stream = stream or (console.file if console is not None else sys.stderr)
        self.console = console  # a rich Console (tests: one on a file, force_terminal)
        self.refresh_per_second = refresh_per_second
        self.live = None
        self._handlers: list[tuple[logging.StreamHandler, IO[str]]] = []

    @staticmethod
    def wanted(stream: IO[str] | None = None) -> bool:
        s = stream or sys.stderr
        return current_format() == "text" and hasattr(s, "isatty") and s.isatty()

    def _renderable(self):
        try:
            return render_status(status_summary(self.daemon)["status"])
        except Exception as exc:  # noqa: BLE001 - the line must never take the daemon down
            from rich.text import Text

            return Text(f"status unavailable: {type(exc).__name__}", style="dim")

    def start(self) -> None:
        from rich.console import Console
        from rich.live import Live

        console = self.console or Console(file=self.stream, stderr=self.stream is sys.stderr)
        self.live = Live(console=console, refresh_per_second=self.refresh_per_second, transient=False,
                         get_renderable=self._renderable, redirect_stdout=True, redirect_stderr=True)
        self.live.start()
        # Log handlers hold the stream they were made with: point them at Rich's proxy.
        proxy = sys.stderr  # Rich's, while the line is live
        if proxy is self.stream:
            return
        for h in logging.getLogger().handlers:
            if isinstance(h, logging.StreamHandler) and h.stream is self.stream:
                self._handlers.append((h, h.stream))
                h.setStream(proxy)

    def stop(self) -> None:
        if self.live is None:
            return
        try:
            self.live.stop()
        finally:
            for h, s in self._handlers:
                h.setStream(s)
            self._handlers.clear()
            self.live = None
