"""The resume of a stored run on the simulated building (service.sim.replay): a restarted loop that
replays the stored ticks to a fresh EnergyPlus run must put the building through the stored run's
trajectory exactly - the zones' commands and the AHUs' SAT setpoints written again - so that what
it reads is what the stored run read, tick for tick (the soak's restart after a SIGKILL relies on
it, bench/soak_audit.replay_agrees). On the real office under g36, through the morning warm-up,
when the rule's SATs differ most from the air loops' own schedule."""

from __future__ import annotations

import dataclasses
from datetime import datetime

import pytest

pytest.importorskip("pyenergyplus")

from adapters.factory import make_adapter, with_adapter_options  # noqa: E402
from policies.comfort import IsoPmvComfort  # noqa: E402
from service.loop import ControlLoop  # noqa: E402
from service.sim.replay import resume_by_replay  # noqa: E402
from service.site import load_site  # noqa: E402
from service.store.db import Store  # noqa: E402
from service.store.models import AhuDecision, Tick  # noqa: E402
from tests.test_g36_loop import SITE_FILE  # noqa: E402

T0 = datetime(2017, 1, 4)  # a Wednesday: fans from 06:00, the g36 warm-up
TICKS = 48  # to 07:03


class Recording:
    """The real building; records every raw reading and every SAT write (the wrapper is transparent)."""

    def __init__(self, inner):
        self.inner = inner
        self.readings: list = []
        self.sat_writes: list[tuple[datetime, dict[str, float]]] = []

    def read_zones(self):
        r = self.inner.read_zones()
        self.readings.append(r)
        return r

    def write_ahus(self, commands):
        self.sat_writes.append((self.readings[-1].timestamp, {c.ahu_id: c.sat_setpoint_c for c in commands}))
        return self.inner.write_ahus(commands)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


def _as_values(r) -> tuple:
    """A reading as plain values (zones and AHUs), for an exact comparison."""
    return (r.timestamp, r.outdoor_air_temp_c, r.outdoor_rh_pct,
            tuple(sorted((z, dataclasses.astuple(v)) for z, v in r.zones.items())),
            tuple(sorted((a, dataclasses.astuple(v)) for a, v in r.ahus.items())))


def _run(site, store, sid, *, replay: bool) -> tuple[Recording, int]:
    adapter = Recording(make_adapter(site))
    loop = ControlLoop(site, adapter, store, site_id=sid, comfort=IsoPmvComfort(), controller="g36")
    n = resume_by_replay(loop) if replay else 0
    try:
        for _ in range(TICKS):
            loop.tick()
    finally:
        adapter.close()
    return adapter, n


def test_a_replay_reproduces_the_stored_runs_building_exactly(tmp_path):
    site = with_adapter_options(load_site(SITE_FILE), days=1, start_month=1, start_day=4)
    store = Store(f"sqlite:///{tmp_path / 'replay.db'}")
    store.upgrade()
    sid = store.ensure_site(site, controller="g36", name="replay", now=T0)
    try:
        first, _ = _run(site, store, sid, replay=False)
        with store.sessions() as s:
            ticks_before = s.query(Tick).filter_by(site_id=sid).count()
            stored_sats = {(d.tick_time, d.ahu_id): d.sat_setpoint_c
                           for d in s.query(AhuDecision).filter_by(site_id=sid, written=True)}
        again, n = _run(site, store, sid, replay=True)
        with store.sessions() as s:
            ticks_after = s.query(Tick).filter_by(site_id=sid).count()
    finally:
        store.close()
    assert n == ticks_before == TICKS and ticks_after == ticks_before  # replayed, nothing stored twice
    # The rule moved the SATs off the air loops' own schedule (else this would test nothing) ...
    assert len({v for w in first.sat_writes for v in w[1].values()}) > 3
    # ... and the replay wrote the stored ones again, tick for tick ...
    assert again.sat_writes == first.sat_writes
    assert {(t, a): v for t, w in again.sat_writes for a, v in w.items()} == stored_sats
    # ... so the building read the same, every point of every tick.
    assert [_as_values(r) for r in again.readings] == [_as_values(r) for r in first.readings]
