"""The g36 controller in the tick on the real EnergyPlus office: SAT written through the guard,
followed by the building, degraded AHUs left alone (one simulated day, ~15 s)."""

from __future__ import annotations

import dataclasses
import math
from datetime import datetime, timedelta
from pathlib import Path

import pytest

pytest.importorskip("pyenergyplus")

from adapters.base import AhuReading, SiteReading, WriteResult  # noqa: E402
from adapters.factory import make_adapter, with_adapter_options  # noqa: E402
from policies.comfort import IsoPmvComfort  # noqa: E402
from service.control.g36 import validate_ahu  # noqa: E402
from service.loop import ControlLoop  # noqa: E402
from service.sim.simulate import Controller  # noqa: E402
from service.site import SiteConfig, load_site  # noqa: E402

SITE_FILE = Path(__file__).resolve().parents[1] / "sites" / "medium-office-chicago.toml"


class AhuFaults:
    """The real building with AHU readings broken at chosen ticks; records SAT writes."""

    def __init__(self, inner, faults):
        self.inner = inner
        self.faults = faults  # tick -> {ahu_id: "drop" | {field: value}}
        self.k = -1
        self.ahu_writes: list[tuple[int, dict[str, float]]] = []
        self.measured: list[dict[str, AhuReading]] = []  # what the building reported, before faults

    def read_zones(self) -> SiteReading:
        r = self.inner.read_zones()
        self.k += 1
        self.measured.append(r.ahus)
        ahus = dict(r.ahus)
        for aid, patch in self.faults.get(self.k, {}).items():
            if patch == "drop":
                ahus.pop(aid)
            else:
                ahus[aid] = dataclasses.replace(ahus[aid], **patch)
        return dataclasses.replace(r, ahus=ahus)

    def write_setpoints(self, commands) -> WriteResult:
        return self.inner.write_setpoints(commands)

    def write_ahus(self, commands) -> WriteResult:
        self.ahu_writes.append((self.k, {c.ahu_id: c.sat_setpoint_c for c in commands}))
        return self.inner.write_ahus(commands)

    def relinquish(self, zone_ids=None) -> None:
        self.inner.relinquish(zone_ids)

    def relinquish_ahus(self, ahu_ids=None) -> None:
        self.inner.relinquish_ahus(ahu_ids)

    def close(self) -> None:
        self.inner.close()


@pytest.fixture(scope="module")
def run():
    # Wednesday Jan 4: fans from 06:00. At 10:03 (tick 67) vav_2's reading is dropped, at 10:12
    # its supply air reads NaN, at 10:21 it is stale, at 10:30 impossible.
    site = with_adapter_options(load_site(SITE_FILE), days=1, start_month=1, start_day=4)
    t0 = datetime(2017, 1, 4)
    faults = {67: {"vav_2": "drop"}, 68: {"vav_2": {"supply_air_temp_c": math.nan}},
              69: {"vav_2": {"sampled_at": t0 + timedelta(minutes=9 * 69 - 30)}},
              70: {"vav_2": {"mixed_air_temp_c": 99.0}}}
    adapter = AhuFaults(make_adapter(site), faults)
    loop = ControlLoop(site, adapter, None, comfort=IsoPmvComfort(), controller="g36")
    reports = []
    try:
        for _ in range(100):
            reports.append(loop.tick())
    finally:
        adapter.close()
    return site, loop, adapter, reports


def test_g36_is_a_controller_everywhere():
    assert Controller.parse("g36").kind == "g36"
    with pytest.raises(ValueError, match="g36"):
        Controller.parse("g37")


def test_every_sat_written_passed_the_guard_and_zones_use_the_rule(run):
    site, loop, adapter, reports = run
    bounds = {a.id: (a.sat_min_c, a.sat_max_c) for a in site.ahus}
    assert adapter.ahu_writes
    for _, cmds in adapter.ahu_writes:
        for aid, v in cmds.items():
            lo, hi = bounds[aid]
            assert lo <= v <= hi and v >= 12.8
    # Rate limit per tick on what was written.
    last: dict[str, float] = {}
    for _, cmds in adapter.ahu_writes:
        for aid, v in cmds.items():
            if aid in last:
                assert abs(v - last[aid]) <= site.guard.max_sat_step_c_per_tick + 1e-9
            last[aid] = v
    r = reports[80]  # 12:00, occupied
    assert {o.source for o in r.outcomes} == {"rbc"}
    for o in r.outcomes:
        assert o.command.heating_setpoint_c == pytest.approx(21.0) and o.command.cooling_setpoint_c == pytest.approx(24.0)
        assert o.command.supply_airflow_setpoint_cfm == pytest.approx(site.zone(o.zone_id).safe_airflow_floor_cfm)
    assert {a.mode for a in r.ahus} == {"occupied"}


def test_the_building_follows_the_written_sat(run):
    site, loop, adapter, reports = run
    # Occupied winter morning, OAT below OAT_min, no requests: T_max = SP0 = 18 degC is written.
    by_tick = dict(adapter.ahu_writes)
    r = reports[80]
    for a in r.ahus:
        assert a.valid and a.written and a.command.sat_setpoint_c == pytest.approx(18.0)
    assert by_tick[80]["vav_1"] == pytest.approx(18.0)
    for aid in ("vav_1", "vav_2", "vav_3"):
        m = adapter.measured[81][aid]
        assert m.sat_setpoint_c == pytest.approx(18.0)
        assert m.supply_air_temp_c == pytest.approx(18.0, abs=0.15)


def test_degraded_ahu_is_not_written_and_the_reason_is_recorded(run):
    site, loop, adapter, reports = run
    by_tick = dict(adapter.ahu_writes)
    expected = {67: "missing", 68: "non_finite:supply_air_temp_c", 69: "stale", 70: "impossible:mixed_air_temp_c"}
    for k, reason in expected.items():
        out = {a.ahu_id: a for a in reports[k].ahus}
        assert not out["vav_2"].valid and out["vav_2"].reason == reason and not out["vav_2"].written
        assert "vav_2" not in by_tick[k] and "vav_1" in by_tick[k] and "vav_3" in by_tick[k]
        # its zones keep their own control
        assert all(o.valid for o in reports[k].outcomes)
    assert {a.ahu_id for a in reports[71].ahus if a.written} == {"vav_1", "vav_2", "vav_3"}


def test_validate_ahu_reasons():
    ts = datetime(2017, 1, 4, 12)
    tick = timedelta(minutes=9)
    ok = AhuReading("a", 13.0, 13.1, 12.0, 5.0, 1000.0, 4000.0)
    assert validate_ahu(ok, ts, tick) is None
    assert validate_ahu(None, ts, tick, "timeout") == "missing:timeout"
    assert validate_ahu(dataclasses.replace(ok, sat_setpoint_c=None), ts, tick) == "missing:sat_setpoint_c"
    assert validate_ahu(dataclasses.replace(ok, outdoor_air_temp_c=math.inf), ts, tick) == "non_finite:outdoor_air_temp_c"
    assert validate_ahu(dataclasses.replace(ok, fan_power_w=-5.0), ts, tick) == "impossible:fan_power_w"
    assert validate_ahu(dataclasses.replace(ok, sampled_at=ts - 3 * tick), ts, tick) == "stale"
    assert validate_ahu(dataclasses.replace(ok, mixed_air_temp_c=None), ts, tick) is None  # optional point


def test_an_adapter_without_ahu_points_is_never_written(run):
    site, *_ = run

    class ZonesOnly:
        def __init__(self, inner):
            self.inner = inner

        def read_zones(self):
            return self.inner.read_zones()

        def write_setpoints(self, commands):
            return self.inner.write_setpoints(commands)

        def relinquish(self, zone_ids=None):
            self.inner.relinquish(zone_ids)

        def close(self):
            self.inner.close()

    adapter = ZonesOnly(make_adapter(site))
    try:
        loop = ControlLoop(site, adapter, None, comfort=IsoPmvComfort(), controller="g36")
        r = None
        for _ in range(70):
            r = loop.tick()
        assert all(a.valid and not a.written and a.write_error == "adapter_has_no_ahu_points" for a in r.ahus)
        assert any(o.written for o in r.outcomes)  # the zones are controlled as usual
    finally:
        adapter.close()


def test_site_fallback_controller_picks_the_rule_of_a_daemon():
    site = load_site(SITE_FILE)
    assert site.site.fallback_controller == "g36"  # unset in the file: the site declares AHUs (issue 15, item 4)
    r = site.model_copy(update={"site": site.site.model_copy(update={"fallback_controller": "rbc"})})
    loop = ControlLoop(r, None, None, comfort=IsoPmvComfort(), controller="auto")
    assert loop.rule == "rbc" and loop.g36 is None and loop._core.rbc_config.airflow_mode == "hold"
    g = site
    loop = ControlLoop(g, None, None, comfort=IsoPmvComfort(), controller="auto")
    assert loop.rule == "g36" and loop.g36 is not None
    assert ControlLoop(g, None, None, comfort=IsoPmvComfort(), controller="native").g36 is None
    m = site.model_copy(update={"site": site.site.model_copy(update={"fallback_controller": "rbc_min_airflow"})})
    assert ControlLoop(m, None, None, comfort=IsoPmvComfort(), controller="policy")._core.rbc_config.airflow_mode == "safe_floor"
    # Without AHUs the default is algorithm 4 with the VAV minimum at the ventilation floor.
    bare = SiteConfig.model_validate({**site.model_dump(exclude={"ahus"}), "site": site.site.model_dump(exclude={"fallback_controller"})})
    assert bare.site.fallback_controller == "rbc_min_airflow"


def test_apply_site_keeps_the_g36_state_and_takes_new_sat_bounds():
    site = with_adapter_options(load_site(SITE_FILE), days=1)
    loop = ControlLoop(site, None, None, comfort=IsoPmvComfort(), controller="g36")
    ctl = loop.g36.controller
    loop.g36.guard.last_safe["vav_1"] = 14.0
    ahus = tuple(a.model_copy(update={"sat_max_c": 20.0}) for a in site.ahus)
    loop.apply_site(site.model_copy(update={"ahus": ahus}))
    assert loop.g36.controller is ctl  # optimal-start slopes and T_max carry on
    assert loop.g36.guard.bounds["vav_1"].sat_max_c == 20.0 and loop.g36.guard.last_safe["vav_1"] == 14.0
