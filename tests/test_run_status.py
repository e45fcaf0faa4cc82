"""The daemon while it runs: the live status line (Rich, rendered to a file with force_terminal),
the operational events as JSON lines from a real daemon process (overrides created, cancelled
and expired, a mode change, a learning job's outcome, the store spooling and draining), degraded
zones on change, and ``regula status`` against a served daemon and a closed port."""

from __future__ import annotations

import io
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time

import httpx
import pytest
from rich.console import Console

from service.console_out import configure_logging
from service.run_status import LiveStatus, render_status, status_summary, status_text
from tests.conftest import EXAMPLE_SITE, REPO
from tests.test_api_server import free_port, harness, iso_site

ANSI = re.compile(r"\x1b\[[0-9;]*m")


class _Events:
    """The root log handler as JSON lines on a buffer, for the length of a with-block."""

    def __enter__(self):
        self.buf = io.StringIO()
        root = logging.getLogger()
        self.saved = (list(root.handlers), root.level)
        configure_logging("WARNING", "json", self.buf)
        return self

    def __exit__(self, *exc):
        root = logging.getLogger()
        root.handlers[:] = self.saved[0]
        root.setLevel(self.saved[1])
        configure_logging("WARNING", "text", io.StringIO())
        root.handlers[:] = self.saved[0]

    def events(self, name: str | None = None) -> list[dict]:
        out = [json.loads(x) for x in self.buf.getvalue().splitlines() if x.strip()]
        return [e for e in out if name is None or e["event"] == name]


@pytest.mark.timeout(300)
def test_status_line_and_degraded_zone_events_on_a_stepped_daemon(tmp_path, monkeypatch):
    from adapters.factory import make_adapter
    from service import daemon as daemon_mod
    from service.daemon import Daemon
    from service.settings import Settings
    from service.store.models import Tick
    from tests.test_loop import RecordingFaults

    faults = {2: {"core_bot": {"zone_air_temp_c": float("nan")}}, 3: {"core_bot": {"zone_air_temp_c": float("nan")}}}
    monkeypatch.setattr(daemon_mod, "make_adapter", lambda s: RecordingFaults(make_adapter(s), faults))
    d = Daemon(Settings(data_dir=tmp_path, retrain_enabled=False), site=iso_site(1))
    d.start(schedule=False)
    try:
        with _Events() as ev:
            for _ in range(3):
                assert d.tick_once(), d.last_error
            degraded_status = status_summary(d)["status"]
            for _ in range(3):
                assert d.tick_once(), d.last_error
            s = status_summary(d)
        # Degraded zones: one event when core_bot degrades, one when it recovers; none on the other ticks.
        deg = ev.events("degraded_zones")
        assert [e["zones"] for e in deg] == [["core_bot"], []], deg
        assert deg[0]["reasons"] == {"core_bot": "non_finite:zone_air_temp_c"} and deg[0]["level"] == "WARNING"
        assert deg[1]["recovered"] == ["core_bot"] and deg[1]["level"] == "INFO"
        assert degraded_status["degraded_zones"] == ["core_bot"]

        live = s["status"]
        with d.store.sessions() as sess:
            ticks = sess.query(Tick).filter_by(site_id=d.site_id).all()
        stored_kwh = sum((t.hvac_electricity_kwh or 0) + (t.hvac_gas_kwh or 0) for t in ticks)
        assert live["ticks_done"] == 6 == len(ticks)
        assert live["energy_kwh"]["total"] == pytest.approx(stored_kwh, abs=2e-3) and stored_kwh > 0
        assert sum(live["decisions_by_source"].values()) == 6 * 15
        assert live["decisions_by_source"]["hold"] == 2  # core_bot's two degraded ticks
        assert live["clock"] == max(t.tick_time for t in ticks).isoformat() and live["clock_kind"] == "simulated"
        assert live["last_tick_duration_s"] > 0 and live["degraded_zones"] == []

        # Rendered on a terminal: styled (ANSI), every fact on the one line.
        buf = io.StringIO()
        Console(file=buf, force_terminal=True, width=240, color_system="standard").print(render_status(degraded_status))
        out = buf.getvalue()
        assert ANSI.search(out), out  # a terminal gets styles
        plain = ANSI.sub("", out).strip()
        assert plain == status_text(degraded_status) and "\n" not in plain
        assert plain.startswith(degraded_status["clock"].replace("T", " ")[:16] + " sim | 3 ticks | last ")
        assert "degraded 1 (core_bot)" in plain and f"hold 1 rbc {3 * 15 - 1}" in plain
        assert f"{degraded_status['energy_kwh']['total']:.1f} kWh" in plain
        assert "\x1b[1;33mdegraded 1" in out  # bold yellow while a zone is degraded

        # A learning job in progress shows on the line.
        d.run_stats.learning_started("retrain", 3600.0)
        assert "retrain running 0m00s/1h00m" in status_text(status_summary(d)["status"])
        d.run_stats.learning = None

        # The live display itself, on a file-backed terminal console: it refreshes the line.
        buf = io.StringIO()
        ls = LiveStatus(d, console=Console(file=buf, force_terminal=True, width=240), refresh_per_second=20)
        ls.start()
        try:
            assert d.tick_once()
            time.sleep(0.3)
        finally:
            ls.stop()
        assert "7 ticks" in ANSI.sub("", buf.getvalue())
    finally:
        d.stop()


def _wait_for(pred, timeout_s: float, what: str, proc=None):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        got = pred()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the daemon exited ({proc.returncode}) while waiting for {what}")
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.timeout(420)
def test_json_events_from_a_real_daemon_process(pg_url, tmp_path):
    """A daemon process (accelerated, JSON logs, PostgreSQL through a proxy we can cut) and a client
    that creates, cancels and lets expire overrides and changes a mode: each is one JSON line."""
    from service.api.auth import create_token
    from service.store.db import Store
    from tests.test_fault_tolerance import proxied

    proxy, url = proxied(pg_url)
    proxy.start()
    store = Store(pg_url)
    store.upgrade()
    token = create_token(store, "events-admin", "admin")[0]
    store.close()
    site_file = tmp_path / "site.toml"
    # The example site, its run period shortened to two days.
    text = EXAMPLE_SITE.read_text()
    assert "\ndays = 365\n" in text
    site_file.write_text(text.replace("\ndays = 365\n", "\ndays = 2\n", 1))
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO), "REGULA_DATA_DIR": str(tmp_path), "REGULA_API_PORT": str(port),
           "REGULA_DATABASE_URL": url, "REGULA_LOG_FORMAT": "json", "REGULA_SITE_FILE": str(site_file),
           "REGULA_RETRAIN_HOUR": "0", "REGULA_RETRAIN_MINUTE": "30", "REGULA_FINETUNE_EVERY_HOURS": "0",
           # The second night trains (enough data by then); it runs beside the ticks, not holding the clock.
           "REGULA_ACCELERATED_JOBS_HOLD_CLOCK": "false", "REGULA_RETRAIN_STEPS": "50"}
    log_path = tmp_path / "daemon.log"
    with open(log_path, "w") as log_file:
        p = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--accelerated"], cwd=REPO, env=env,
                             stdout=log_file, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}"

    def lines() -> list[dict]:
        return [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]

    def events(name: str) -> list[dict]:
        return [e for e in lines() if e["event"] == name]

    try:
        _wait_for(lambda: events("start"), 240, "the start event", p)
        c = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        _wait_for(lambda: c.get("/readyz").status_code == 200, 120, "readiness", p)
        # The nightly retrain at 00:30 site time: too little data yet, so it is skipped, and says so.
        job = _wait_for(lambda: events("learning_job"), 120, "the learning job's outcome", p)[0]
        assert job["kind"] == "retrain" and job["outcome"] == "skipped" and job["level"] == "INFO"
        assert {g["group"] for g in job["groups"]} == {"*"}  # retrain_scope = site: one policy for every zone
        assert all("training transitions" in g["reason"] for g in job["groups"])

        r = c.post("/api/v1/overrides", json={"zone_id": "core_mid", "zone_temp_setpoint_c": 22.0, "reason": "expire",
                                              "duration_minutes": 20})
        assert r.status_code == 201, r.text
        short = r.json()
        r = c.post("/api/v1/overrides", json={"zone_id": "core_top", "zone_temp_setpoint_c": 22.5, "reason": "cancel",
                                              "duration_minutes": 600})
        assert r.status_code == 201, r.text
        long = r.json()
        assert c.post(f"/api/v1/overrides/{long['id']}/cancel").status_code == 200
        assert c.put("/api/v1/modes/floor-2", json={"mode": "rbc"}).status_code == 200
        expired = _wait_for(lambda: events("override_expired"), 120, "the override's expiry", p)
        st = c.get("/api/v1/status").json()["status"]
        assert st["ticks_done"] > 0 and st["decisions_by_source"]["override"] >= 1

        proxy.cut()  # the store goes away: the daemon spools, then drains when it is back
        spool = _wait_for(lambda: events("store_spooling"), 120, "spooling", p)
        proxy.restore()
        drained = _wait_for(lambda: events("store_drained"), 120, "the drain", p)
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=90)
        finally:
            if p.poll() is None:
                p.kill()
            proxy.close()
    assert p.returncode == 0, log_path.read_text()[-3000:]
    all_lines = lines()  # every line of the process's output is one JSON object
    assert all(isinstance(x, dict) and {"ts", "level", "event", "message"} <= set(x) for x in all_lines)
    created = events("override_created")
    assert [e["override_id"] for e in created] == [short["id"], long["id"]]
    assert created[0]["zone"] == "core_mid" and created[0]["actor"] == "token:events-admin"
    assert created[0]["expires_at"] == short["expires_at"]
    cancelled = events("override_cancelled")
    assert [(e["override_id"], e["zone"]) for e in cancelled] == [(long["id"], "core_top")]
    assert [(e["override_id"], e["zone"]) for e in expired] == [(short["id"], "core_mid")]
    assert long["id"] not in {e["override_id"] for e in events("override_expired")}  # cancelled, not expired
    mode = events("mode_change")
    assert [(e["scope"], e["before"], e["after"]) for e in mode] == [("floor-2", None, "rbc")]
    assert spool[0]["level"] == "WARNING" and len(spool) == 1 and len(drained) >= 1
    assert lines().index(spool[0]) < lines().index(drained[0])


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    with harness(tmp_path_factory.mktemp("status-cli"), ticks=3) as h:
        yield h


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k != "REGULA_TOKEN"}
    e.update({"PYTHONPATH": str(REPO), **(env or {})})
    return subprocess.run([sys.executable, "-m", "service.cli", "status", *args], cwd=REPO, env=e,
                          capture_output=True, text=True, timeout=120)


def test_regula_status_against_a_served_daemon(served):
    p = _cli("--url", served.base, "--token", served.tokens["viewer"])
    assert p.returncode == 0, p.stderr
    out = p.stdout.splitlines()
    assert out[0].startswith("Regula ") and any(re.match(r"^  site +DOE medium office .*\(15 zones\)$", x) for x in out)
    assert any(re.match(r"^  policy floor-1 +rules only", x) for x in out)
    with served.client("viewer") as c:
        live = c.get("/api/v1/status").json()["status"]
    assert out[-1] == "  " + status_text(live) and f"{served.daemon.ticks_done} ticks" in out[-1]
    assert f"rbc {served.daemon.ticks_done * 15}" in out[-1]
    p = _cli("--url", served.base, "--json", env={"REGULA_TOKEN": served.tokens["viewer"]})  # token from env
    assert p.returncode == 0, p.stderr
    body = json.loads(p.stdout)
    assert body["start"]["zones"] == 15 and body["status"]["ticks_done"] == served.daemon.ticks_done
    # No token: the daemon answers 401 and the command says what it needs.
    p = _cli("--url", served.base)
    assert p.returncode == 1 and "wants a valid API token" in p.stderr


def test_regula_status_against_a_closed_port():
    port = free_port()  # bound, then closed: nothing listens there
    p = _cli("--url", f"http://127.0.0.1:{port}", "--token", "rgl_x", "--timeout", "3")
    assert p.returncode == 1
    assert f"no daemon answers at http://127.0.0.1:{port}/api/v1/status" in p.stderr.replace("\n", "")
    assert "ConnectError" in p.stderr


def test_status_endpoint_needs_a_token(served):
    with served.client() as c:
        assert c.get("/api/v1/status").status_code == 401
