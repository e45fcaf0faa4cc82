"""A run that ends inside a store outage: the daemon's shutdown drains the ticks it spooled into
the store (retried for ``shutdown_drain_s``), and what it cannot drain stays in the spool for the
next start (bench/soak.py's last cut-off fell in a 7-day run's last ticks: 126 ticks were left
only in the spool when the daemon exited)."""

from __future__ import annotations

import logging

from service.settings import Settings
from tests.conftest import short_site

TICKS = 10
DOWN_FROM = 4  # the store stops answering after this many ticks


def _run(tmp_path, site, *, drain_s: float, fails_at_shutdown: int):
    from service.daemon import Daemon

    d = Daemon(Settings(data_dir=tmp_path, accelerated=True, explore_days=0, retrain_enabled=False,
                        shutdown_drain_s=drain_s), site=site, max_ticks=TICKS)
    real_write, left = d.store.write_tick, {"n": fails_at_shutdown}

    def write_tick(batch):
        if d.finished.is_set():  # the shutdown's drain: the store back after a few tries
            if left["n"] > 0:
                left["n"] -= 1
                raise ConnectionError("store down (test)")
        elif d.ticks_done >= DOWN_FROM:
            raise ConnectionError("store down (test)")
        return real_write(batch)

    d.store.write_tick = write_tick
    d.store.begin_tick = lambda batch, formatted_here=False: None  # every tick by write_tick
    d.start()
    try:
        assert d.finished.wait(240)
    finally:
        d.stop()
    from service.store.db import Store

    store = Store(d.settings.database_url)
    try:
        stored = len(store.stored_tick_times(d.site_id))
    finally:
        store.close()
    return d, stored


def test_the_shutdown_drains_the_spooled_ticks_into_the_store(tmp_path, example_site, caplog):
    site = short_site(example_site, days=1)
    with caplog.at_level(logging.WARNING, logger="service.daemon"):
        d, stored = _run(tmp_path, site, drain_s=30.0, fails_at_shutdown=2)
    assert stored == TICKS and d.spool.size_bytes() == 0
    assert "shutdown: the spooled ticks were written to the store" in caplog.text


def test_what_the_shutdown_cannot_drain_stays_in_the_spool(tmp_path, example_site, caplog):
    site = short_site(example_site, days=1)
    with caplog.at_level(logging.ERROR, logger="service.daemon"):
        d, stored = _run(tmp_path, site, drain_s=0.0, fails_at_shutdown=1000)
    assert stored == DOWN_FROM and d.spool.size_bytes() > 0  # kept for the next start
    assert f"{TICKS - DOWN_FROM} spooled tick(s) stay in" in caplog.text
