"""Faults on a real PostgreSQL and the simulated office: the database goes away (mid-run and at
start), the process is killed with SIGKILL mid-tick, the site file is broken on reload. The
invariants: every tick's transitions stored exactly once, nothing unguarded written, back to
normal after the fault clears."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from datetime import timedelta

import pytest
from sqlalchemy import create_engine, func, select

from service.daemon import Daemon
from service.settings import Settings
from service.store.spool import UNCONFIRMED, Spool
from service.store.db import TickBatch
from service.store.models import Decision, Tick, Transition
from tests.conftest import EXAMPLE_SITE, REPO, short_site
from tests.faults import TcpProxy


def iso_site(example_site, days=1):
    site = short_site(example_site, days=days)
    return site.model_copy(update={"site": site.site.model_copy(update={"comfort_model": "iso"})})


def proxied(pg_url: str):
    proxy = TcpProxy("127.0.0.1", 5432)
    url = pg_url.replace("127.0.0.1:5432", f"127.0.0.1:{proxy.port}")
    return proxy, url


def audit_store(url: str, site_name: str):
    """(ticks, transitions, distinct transitions, contiguous?) for one site."""
    from service.store.models import Site

    eng = create_engine(url)
    with eng.connect() as c:
        sid = c.scalar(select(Site.id).where(Site.name == site_name))
        times = list(c.scalars(select(Tick.tick_time).where(Tick.site_id == sid).order_by(Tick.tick_time)))
        n = c.scalar(select(func.count()).select_from(Transition).where(Transition.site_id == sid))
        distinct = c.scalar(select(func.count()).select_from(
            select(Transition.zone_id, Transition.tick_time).where(Transition.site_id == sid).distinct().subquery()))
        unconfirmed = c.scalar(select(func.count()).select_from(Decision).where(
            Decision.site_id == sid, Decision.write_error == UNCONFIRMED))
    eng.dispose()
    contiguous = all(b - a == timedelta(minutes=9) for a, b in zip(times, times[1:]))
    return len(times), n, distinct, contiguous, unconfirmed


class RecordingAdapter:
    def __init__(self, inner, guard_of):
        self.inner, self.guard_of, self.unsafe = inner, guard_of, 0
        self.writes = 0

    def read_zones(self):
        return self.inner.read_zones()

    def write_setpoints(self, commands):
        guard = self.guard_of()
        self.unsafe += sum(not guard.is_safe(c) for c in commands)
        self.writes += len(commands)
        return self.inner.write_setpoints(commands)

    def relinquish(self, zone_ids=None):
        return self.inner.relinquish(zone_ids)

    # The AHU points pass through (the site's rule, G36, writes the supply air).
    def write_ahus(self, commands):
        return self.inner.write_ahus(commands)

    def relinquish_ahus(self, ahu_ids=None):
        return self.inner.relinquish_ahus(ahu_ids)

    def close(self):
        self.inner.close()


def start_daemon(tmp_path, site, url, monkeypatch):
    from adapters import factory
    from service import daemon as daemon_mod
    import service.store.db as db

    # The store's fail-fast back-off after a connection failure, short for the tests.
    monkeypatch.setattr(db, "UNAVAILABLE_BACKOFF_S", 0.3)

    holder = {}
    real = factory.make_adapter
    monkeypatch.setattr(daemon_mod, "make_adapter",
                        lambda s: holder.setdefault("a", RecordingAdapter(real(s), lambda: holder["d"].loop.guard)))
    d = Daemon(Settings(data_dir=tmp_path, database_url=url), site=site)
    holder["d"] = d
    d.start(schedule=False)
    return d, holder


def test_database_outage_mid_run_spools_and_replays_exactly_once(pg_url, tmp_path, example_site, monkeypatch):
    proxy, url = proxied(pg_url)
    proxy.start()
    site = iso_site(example_site)
    d, holder = start_daemon(tmp_path, site, url, monkeypatch)
    try:
        assert all(d.tick_once() for _ in range(10))
        assert d.readiness()["store"]["ok"]
        proxy.cut()
        for _ in range(12):  # control goes on while the store is away
            assert d.tick_once()
        r = d.readiness()
        assert not r["store"]["ok"] and r["store"]["spooled_bytes"] > 0
        assert d.metrics.spool_pending_ticks._value.get() == 12
        writes_during_outage = holder["a"].writes
        assert writes_during_outage >= 22 * 15 - 15  # every tick wrote its zones
        proxy.restore()
        time.sleep(0.4)  # past the store's fail-fast back-off
        assert d.tick_once()  # the backlog lands, in order, with this tick
        assert d.readiness()["store"]["ok"] and d.spool.size_bytes() == 0
        assert d.tick_once()
    finally:
        d.stop()
        proxy.close()
    ticks, n, distinct, contiguous, unconfirmed = audit_store(pg_url, site.site.name)
    assert ticks == 24 and contiguous
    assert n == distinct == 23 * 15
    assert unconfirmed == 0
    assert holder["a"].unsafe == 0


def test_daemon_starts_with_the_database_down(pg_url, tmp_path, example_site, monkeypatch):
    proxy, url = proxied(pg_url)  # not started: every connection closed at once
    site = iso_site(example_site)
    d, holder = start_daemon(tmp_path, site, url, monkeypatch)
    try:
        assert d.site_id is None
        for _ in range(5):
            assert d.tick_once()
        assert not d.readiness()["store"]["ok"]
        proxy.start()
        time.sleep(0.4)  # past the store's fail-fast back-off
        assert d.tick_once()
        assert d.site_id is not None and d.readiness()["store"]["ok"]
    finally:
        d.stop()
        proxy.close()
    ticks, n, distinct, contiguous, _ = audit_store(pg_url, site.site.name)
    assert ticks == 6 and contiguous and n == distinct == 5 * 15
    assert holder["a"].unsafe == 0


def test_sigkill_mid_tick_then_restart_loses_and_duplicates_nothing(pg_url, tmp_path, example_site):
    site_file = tmp_path / "site.toml"
    site_file.write_text(EXAMPLE_SITE.read_text().replace('[site]\n', '[site]\ncomfort_model = "iso"\n', 1)
                         .replace("days = 365", "days = 2"))
    env = {**os.environ, "REGULA_DATABASE_URL": pg_url, "REGULA_DATA_DIR": str(tmp_path),
           "REGULA_SITE_FILE": str(site_file), "REGULA_API_PORT": "0"}
    from service.site import load_site

    name = load_site(site_file).site.name
    eng = create_engine(pg_url)
    rng = random.Random(7)
    total = 150
    kills = 0
    for target in (30, 70, 110):
        p = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--accelerated", "--max-ticks", str(total),
                              "--exit-when-done"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                with eng.connect() as c:
                    n = c.scalar(select(func.count()).select_from(Tick))
            except Exception:  # noqa: BLE001 - schema not there yet
                n = 0
            if n >= target:
                break
            time.sleep(0.01)
        time.sleep(rng.uniform(0, 0.03))  # somewhere inside a tick
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        kills += 1
    eng.dispose()
    p = subprocess.run([sys.executable, "-m", "service.cli", "run", "--accelerated", "--max-ticks", str(total),
                        "--exit-when-done"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    ticks, n, distinct, contiguous, _ = audit_store(pg_url, name)
    assert kills == 3
    assert ticks == total and contiguous
    assert n == distinct == (total - 1) * 15


def test_spool_round_trip_torn_line_and_unconfirmed(tmp_path):
    from datetime import datetime

    sp = Spool(tmp_path / "s.jsonl")
    t0 = datetime(2017, 1, 2, 8, 0)
    for k in range(3):
        t = t0 + timedelta(minutes=9 * k)
        sp.append_batch(TickBatch(
            tick={"site_id": None, "tick_time": t},
            decisions=[{"zone_id": "a", "source": "rbc", "written": False, "write_error": None}]))
        if k < 2:
            sp.confirm(t, ["a"], {})
    with open(tmp_path / "s.jsonl", "ab") as fh:
        fh.write(b'{"k": "batch", "t": {"__dt__": "2017-')  # a torn write at power loss
    got = sp.entries()
    assert [b.tick["tick_time"] for b in got] == [t0 + timedelta(minutes=9 * k) for k in range(3)]
    assert [b.decisions[0]["written"] for b in got] == [True, True, False]
    assert got[2].decisions[0]["write_error"] == UNCONFIRMED
    stored = []
    assert sp.drain(stored.append) == 3 and sp.size_bytes() == 0
    with pytest.raises(RuntimeError):
        sp2 = Spool(tmp_path / "s2.jsonl", max_bytes=2048)
        while True:
            sp2.append_batch(TickBatch(tick={"tick_time": t0}, observations=[{"x": "y" * 100}]))


def test_broken_site_file_on_reload_is_refused_and_the_running_config_stays(tmp_path, example_site):
    site_file = tmp_path / "site.toml"
    text = EXAMPLE_SITE.read_text().replace('[site]\n', '[site]\ncomfort_model = "iso"\n', 1)
    site_file.write_text(text)
    d = Daemon(Settings(data_dir=tmp_path, site_file=site_file))
    d.start(schedule=False)
    try:
        assert d.tick_once()
        site_file.write_text(text.replace("setpoint_max_c = 28.0", "setpoint_max_c = 99.0", 1))
        ok, msg = d.reload_site()
        assert not ok and "setpoint_max_c" in msg and "site.toml" in msg
        assert d.loop.site.zones[0].setpoint_max_c == 28.0
        site_file.write_text(text.replace("setpoint_max_c = 28.0", "setpoint_max_c = 27.0", 1))
        ok, _ = d.reload_site()
        assert ok and d.loop.guard.zones[d.site.zones[0].id].setpoint_max_c == 27.0
        assert d.tick_once()
    finally:
        d.stop()


def test_a_silent_database_never_hangs_a_tick(pg_url, tmp_path, example_site, monkeypatch):
    """The server accepts TCP but stops answering mid-run: each call is cut off client-side."""
    import service.store.db as db

    monkeypatch.setattr(db, "STATEMENT_DEADLINE_S", 2.0)
    proxy, url = proxied(pg_url)
    proxy.start()
    site = iso_site(example_site)
    d, holder = start_daemon(tmp_path, site, url, monkeypatch)
    try:
        assert all(d.tick_once() for _ in range(3))
        proxy.freeze()
        t0 = time.time()
        for _ in range(3):
            assert d.tick_once()  # controlled, spooled, not hung
        assert time.time() - t0 < 60
        assert d.spool.size_bytes() > 0
        proxy.start()  # thawed
        time.sleep(0.4)  # past the back-off
        for _ in range(2):
            assert d.tick_once()
        assert d.spool.size_bytes() == 0
    finally:
        d.stop()
        proxy.close()
    ticks, n, distinct, contiguous, _ = audit_store(pg_url, site.site.name)
    assert ticks == 8 and contiguous and n == distinct == 7 * 15
