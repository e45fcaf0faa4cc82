"""What the daemon tells its operator: the start-up block, and log lines as text or JSON.

``REGULA_LOG_FORMAT`` (``--log-format``) chooses: ``text`` (a readable block and classic log lines), ``json``
(one JSON object per line: ``ts``, ``level``, ``logger``, ``event``, ``message`` and the event's fields; for
containers and log shippers) or ``auto`` (the default: text on a terminal, JSON otherwise).

Operational events (``event(...)``: start, ...) go to the ``regula.events`` logger at INFO, which is shown
whatever ``REGULA_LOG_LEVEL`` says (that level filters the libraries' and modules' own messages).
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import datetime, timezone
from typing import IO, Any

LOG_FORMATS = ("auto", "text", "json")
EVENTS = "regula.events"
_TEXT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_state = {"format": "text"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line; an event's fields are top-level keys."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname, "logger": record.name, "event": getattr(record, "event", "log"),
            "message": record.getMessage(),
        }
        for k, v in (getattr(record, "fields", None) or {}).items():
            out.setdefault(k, v)
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, ensure_ascii=False)


def resolve_format(value: str | None, stream: IO[str] | None = None) -> str:
    """``text`` or ``json`` for ``value`` (``auto``/None: text on a terminal); ValueError on anything else."""
    v = (value or "auto").strip().lower()
    if v not in LOG_FORMATS:
        raise ValueError(f"REGULA_LOG_FORMAT={value!r}: one of {', '.join(LOG_FORMATS)}")
    if v == "auto":
        s = stream or sys.stderr
        return "text" if hasattr(s, "isatty") and s.isatty() else "json"
    return v


def configure_logging(level: str, log_format: str | None = None, stream: IO[str] | None = None) -> str:
    """The root handler on stderr in the chosen format; returns the format in force."""
    stream = stream or sys.stderr
    fmt = resolve_format(log_format, stream)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(_TEXT))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level.upper())
    logging.getLogger(EVENTS).setLevel(logging.INFO)
    _state["format"] = fmt
    return fmt


def current_format() -> str:
    return _state["format"]


def event(name: str, message: str, level: int = logging.INFO, **fields: Any) -> None:
    """An operational event: one log line, with ``fields`` as JSON keys in json format."""
    logging.getLogger(EVENTS).log(level, message, extra={"event": name, "fields": fields})


def mask_url(url: str) -> str:
    """A database URL with its password replaced by ``***``."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - not a URL SQLAlchemy parses: show no credentials at all
        return url.split("@")[-1]


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("regula")
    except Exception:  # noqa: BLE001 - not installed (a source tree)
        from service import __version__

        return __version__


def _adapter(site) -> str:
    kind = site.adapter.kind
    opts = site.adapter.options or {}
    if kind == "bacnet":
        devs = opts.get("devices") or {}
        where = ", ".join(f"{k} {d.get('address')}" for k, d in list(devs.items())[:3])
        more = f" (+{len(devs) - 3})" if len(devs) > 3 else ""
        return f"bacnet: {len(devs)} device(s) {where}{more}, priority {opts.get('priority', 13)}"
    if kind == "energyplus":
        return f"energyplus: simulated building, weather {opts.get('weather', 'default')}"
    return kind


def _policies(daemon, load: bool = True) -> dict[str, str]:
    """Per zone group: the promoted policy serving it, or ``rules only`` and why. ``load=False``
    (a running daemon, asked through the API): what the last tick's snapshot served, without
    loading a bundle off the tick thread."""
    groups = sorted({z.group for z in daemon.site.zones})
    if daemon.registry is None:
        return {g: "rules only (RBC): the store is not reachable yet, no registry" for g in groups}
    try:
        promoted = daemon.registry.promoted()
    except Exception as exc:  # noqa: BLE001
        return {g: f"rules only (RBC): registry unreadable ({type(exc).__name__})" for g in groups}
    if load:
        policy_for = daemon.registry.snapshot()
    else:
        served = dict(getattr(daemon.registry, "_last", {}) or {})
        policy_for = lambda g: served.get(g) or served.get("*")  # noqa: E731 - as snapshot() does
    out = {}
    for g in groups:
        p = policy_for(g)
        rec = promoted.get(g) or promoted.get("*")
        if p is not None:
            out[g] = f"{p.algorithm} {p.version}" + (" (site-wide)" if g not in promoted else "")
        elif rec is not None and not load and (rec.id, rec.sha256) not in getattr(daemon.registry, "_failed", {}):
            out[g] = f"rules only (RBC) until the next tick: {rec.version} was promoted since"
        elif rec is not None:
            out[g] = f"rules only (RBC): promoted {rec.version} was refused (see the log)"
        else:
            out[g] = "rules only (RBC): no policy promoted for this group"
    return out


def startup_summary(daemon, *, load_policies: bool = True) -> dict[str, Any]:
    """The facts of the start-up block (also the JSON ``start`` event's fields)."""
    s, site = daemon.settings, daemon.site
    base = f"http://{s.api_host}:{s.api_port}"
    comfort = daemon.loop.comfort.name if daemon.loop is not None else "?"
    if daemon.comfort_fallback_reason:
        comfort += f" (fallback: {daemon.comfort_fallback_reason})"
    mode = ("accelerated: ticks back to back in simulated time" if s.accelerated
            else f"wall clock: a tick every {site.site.tick_minutes:g} min")
    return {"version": _version(), "site": site.site.name, "zones": len(site.zones),
            "adapter": _adapter(site), "store": mask_url(s.database_url),
            "store_ready": daemon.site_id is not None, "api": f"{base}/api/v1", "console": f"{base}/console",
            "metrics": f"{base}/metrics", "comfort_model": comfort, "policies": _policies(daemon, load_policies),
            "mode": mode}


def render_block(summary: dict[str, Any]) -> str:
    """The start-up block as plain lines (what a terminal shows)."""
    rows = [("site", f"{summary['site']} ({summary['zones']} zones)"), ("adapter", summary["adapter"]),
            ("store", summary["store"] + ("" if summary["store_ready"] else "  (unreachable: spooling locally)")),
            ("api", summary["api"]), ("console", summary["console"]), ("metrics", summary["metrics"]),
            ("comfort", summary["comfort_model"])]
    rows += [(f"policy {g}", p) for g, p in summary["policies"].items()]
    rows.append(("mode", summary["mode"]))
    width = max(len(k) for k, _ in rows)
    return "\n".join([f"Regula {summary['version']}", *(f"  {k:<{width}}  {v}" for k, v in rows)])


def announce_start(daemon, stream: IO[str] | None = None) -> dict[str, Any]:
    """Print the start-up block (text) or log the ``start`` event (json); returns the summary."""
    summary = startup_summary(daemon)
    if current_format() == "json":
        event("start", f"Regula {summary['version']} controlling {summary['site']}", **summary)
    else:
        print(render_block(summary), file=stream or sys.stderr, flush=True)
    return summary
