"""`regula run` as a real process: HTTP health/readiness/metrics while it ticks; the scheduler
survives failed ticks."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import httpx
import pytest

from service.daemon import Daemon
from service.settings import Settings
from tests.conftest import EXAMPLE_SITE, REPO, short_site


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_run_accelerated_serves_health_and_metrics(tmp_path):
    port = free_port()
    env = {**os.environ, "REGULA_DATA_DIR": str(tmp_path), "REGULA_SITE_FILE": str(EXAMPLE_SITE),
           "REGULA_API_PORT": str(port)}
    # ISO comfort keeps this test from training the GBDT; the GBDT path has its own tests.
    site = tmp_path / "site.toml"
    site.write_text(EXAMPLE_SITE.read_text().replace('[site]\n', '[site]\ncomfort_model = "iso"\n', 1))
    env["REGULA_SITE_FILE"] = str(site)
    p = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--accelerated", "--max-ticks", "60",
                          "--exit-when-done"], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            pytest.fail("daemon never answered /healthz")
        assert httpx.get(f"{base}/healthz").json()["status"] == "ok"
        ready = None
        while time.time() < deadline:
            ready = httpx.get(f"{base}/readyz")
            if ready.status_code == 200:
                break
            time.sleep(0.2)
        assert ready.status_code == 200 and ready.json()["checks"]["store"]["ok"]
        text = httpx.get(f"{base}/metrics").text
        assert "regula_ticks_total" in text and "regula_zone_air_temperature_celsius" in text
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0, out
    finally:
        if p.poll() is None:
            p.kill()
    import sqlite3

    con = sqlite3.connect(tmp_path / "regula.db")
    assert con.execute("select count(*) from ticks").fetchone()[0] == 60
    assert con.execute("select count(*) from transitions").fetchone()[0] == 59 * 15


class FlakyAdapter:
    """The real building, but every third read fails like a BMS timeout."""

    def __init__(self, inner):
        self.inner, self.n = inner, 0

    def read_zones(self):
        from adapters.base import AdapterError

        self.n += 1
        if self.n % 3 == 0:
            raise AdapterError("simulated BMS timeout")
        return self.inner.read_zones()

    def write_setpoints(self, commands):
        return self.inner.write_setpoints(commands)

    def relinquish(self, zone_ids=None):
        return self.inner.relinquish(zone_ids)

    def close(self):
        self.inner.close()


def test_failed_ticks_do_not_stop_the_scheduler(tmp_path, example_site, monkeypatch):
    from adapters import factory
    from service import daemon as daemon_mod

    real = factory.make_adapter
    monkeypatch.setattr(daemon_mod, "make_adapter", lambda site: FlakyAdapter(real(site)))
    site = short_site(example_site, days=1).model_copy(
        update={"site": example_site.site.model_copy(update={"comfort_model": "iso"})})
    d = Daemon(Settings(data_dir=tmp_path), site=site, max_ticks=10)
    d.settings.accelerated = True
    d.start()
    assert d.finished.wait(60)
    d.stop()
    assert d.ticks_done == 10
    assert d.metrics.ticks.labels("read_failed")._value.get() >= 4


def test_wall_clock_scheduler_runs_one_tick_at_a_time(tmp_path, example_site):
    site = short_site(example_site, days=1).model_copy(
        update={"site": example_site.site.model_copy(update={"comfort_model": "iso"})})
    d = Daemon(Settings(data_dir=tmp_path), site=site)
    d.start()
    try:
        job = d.scheduler.get_job("tick")
        assert job.max_instances == 1 and job.coalesce
        deadline = time.time() + 30
        while d.ticks_done < 1 and time.time() < deadline:
            time.sleep(0.1)
        assert d.ticks_done == 1  # the first tick runs at once, the next one 9 minutes later
        assert d.readiness()["ticks"]["ok"]
    finally:
        d.stop()


def test_the_stop_event_counts_what_the_store_holds(tmp_path, caplog):
    """At shutdown the daemon logs its counters once no tick runs any more (``stop`` event): the
    transitions it formed equal the rows stored, which a /metrics scrape while it ticks cannot
    promise (bench/deployment.py's lost transitions)."""
    import logging

    from sqlalchemy import func, select

    from service.console_out import EVENTS
    from service.site import load_site
    from service.store.db import Store
    from service.store.models import Transition

    site = short_site(load_site(EXAMPLE_SITE), days=1)
    site = site.model_copy(update={"site": site.site.model_copy(update={"comfort_model": "iso"})})
    d = Daemon(Settings(data_dir=tmp_path, accelerated=True, retrain_enabled=False, explore_days=0), site=site,
               max_ticks=12)
    caplog.set_level(logging.INFO, logger=EVENTS)
    d.start()
    try:
        assert d.finished.wait(180)
    finally:
        d.stop()
    stops = [r for r in caplog.records if getattr(r, "event", None) == "stop"]
    assert len(stops) == 1
    counts = stops[0].fields
    assert counts == d.final_counts()
    store = Store(d.settings.database_url)  # the daemon's closed at stop
    try:
        with store.sessions() as s:
            stored = s.scalar(select(func.count()).select_from(Transition))
    finally:
        store.close()
    assert counts["ticks"] == 12
    # the first tick forms nothing (no previous state); each later one a transition per zone
    assert counts["transitions_formed"] == counts["transitions_written"] == stored == 11 * len(site.zones)
    assert counts["unsafe_writes"] == 0 and counts["spooled_ticks_left"] == 0
