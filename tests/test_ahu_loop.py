"""The air handlers in the tick on the real EnergyPlus office, persisted: every AHU's observation
and decision every tick, a degraded AHU recorded with its reason and not written, an operator's
AHU override outranking the rule through the SAT guard until it expires (then the rule, or the
AHU's own schedule, takes the SAT back), and each transition carrying the AHU context the policy
saw. Two short runs (rbc and g36, ~70 ticks each)."""

from __future__ import annotations

import math
from datetime import datetime, timedelta

import pytest

pytest.importorskip("pyenergyplus")

from adapters.factory import make_adapter, with_adapter_options  # noqa: E402
from policies.comfort import IsoPmvComfort  # noqa: E402
from service.loop import ControlLoop  # noqa: E402
from service.site import load_site  # noqa: E402
from service.store.db import Store  # noqa: E402
from service.store.models import AhuDecision, AhuObservation, AhuOverride, Transition  # noqa: E402
from tests.test_g36_loop import SITE_FILE, AhuFaults  # noqa: E402

T0 = datetime(2017, 1, 4)  # a Wednesday: fans from 06:00
TICKS = 72  # to 10:48
OVERRIDE = dict(ahu_id="vav_1", sat_setpoint_c=18.0, reason="test: warmer supply on floor 1", created_by="test",
                created_at=datetime(2026, 1, 1), starts_at=T0 + timedelta(hours=9), expires_at=T0 + timedelta(hours=10))
# vav_2's reading is dropped at 09:09 (tick 61) and reads NaN supply air at 09:18 (tick 62).
FAULTS = {61: {"vav_2": "drop"}, 62: {"vav_2": {"supply_air_temp_c": math.nan}}}
DEGRADED = {61: "missing", 62: "non_finite:supply_air_temp_c"}


class Recording(AhuFaults):
    def __init__(self, inner, faults):
        super().__init__(inner, faults)
        self.ahu_relinquished: list[tuple[int, list[str]]] = []

    def relinquish_ahus(self, ahu_ids=None) -> None:
        self.ahu_relinquished.append((self.k, list(ahu_ids)))
        super().relinquish_ahus(ahu_ids)


def _run(tmp_path, controller: str):
    site = with_adapter_options(load_site(SITE_FILE), days=1, start_month=1, start_day=4)
    store = Store(f"sqlite:///{tmp_path / f'{controller}.db'}")
    store.upgrade()
    sid = store.ensure_site(site, controller=controller, name=controller, now=T0)
    with store.sessions.begin() as s:
        s.add(AhuOverride(site_id=sid, **OVERRIDE))
    adapter = Recording(make_adapter(site), FAULTS)
    loop = ControlLoop(site, adapter, store, site_id=sid, comfort=IsoPmvComfort(), controller=controller)
    try:
        for _ in range(TICKS):
            loop.tick()
    finally:
        adapter.close()
    with store.sessions() as s:
        obs = {(o.tick_time, o.ahu_id): o for o in s.query(AhuObservation).filter_by(site_id=sid)}
        dec = {(d.tick_time, d.ahu_id): d for d in s.query(AhuDecision).filter_by(site_id=sid)}
        trs = s.query(Transition).filter_by(site_id=sid).all()
    store.close()
    loop.store_url = store.url  # for the restart test
    return site, loop, adapter, obs, dec, trs


@pytest.fixture(scope="module")
def rbc(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("ahu-rbc"), "rbc")


@pytest.fixture(scope="module")
def g36(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("ahu-g36"), "g36")


def at(k: int) -> datetime:
    return T0 + timedelta(minutes=9 * k)


@pytest.mark.parametrize("run", ["rbc", "g36"])
def test_every_ahu_is_observed_and_decided_every_tick(run, request):
    site, loop, adapter, obs, dec, _ = request.getfixturevalue(run)
    ids = [a.id for a in site.ahus]
    assert len(obs) == len(dec) == TICKS * len(ids)
    for k in range(TICKS):
        for aid in ids:
            assert (at(k), aid) in obs and dec[at(k), aid].controller == run
    o = obs[at(40), "vav_3"]  # 06:00, fans on: every point the model has
    assert o.valid and o.degraded_reason is None
    for f in ("sat_setpoint_c", "supply_air_temp_c", "mixed_air_temp_c", "outdoor_air_temp_c", "fan_power_w",
              "supply_airflow_cfm"):
        assert getattr(o, f) is not None and math.isfinite(getattr(o, f)), f


@pytest.mark.parametrize("run", ["rbc", "g36"])
def test_a_degraded_ahu_is_recorded_with_its_reason_and_not_written(run, request):
    site, loop, adapter, obs, dec, trs = request.getfixturevalue(run)
    writes = dict(adapter.ahu_writes)
    for k, reason in DEGRADED.items():
        o, d = obs[at(k), "vav_2"], dec[at(k), "vav_2"]
        assert not o.valid and o.degraded_reason == reason
        assert d.source == "hold" and d.reason == reason and not d.written and d.sat_setpoint_c is None
        assert "vav_2" not in writes.get(k, {})
        # The policy saw no usable AHU point there: the zones' transitions carry the AHU, no values.
        for tr in (t for t in trs if t.tick_time == at(k) and t.ahu_id == "vav_2"):
            assert tr.ahu_sat_setpoint_c is None and tr.ahu_supply_air_temp_c is None
    assert obs[at(63), "vav_2"].valid


@pytest.mark.parametrize("run", ["rbc", "g36"])
def test_an_ahu_override_outranks_the_rule_through_the_guard_until_it_expires(run, request):
    site, loop, adapter, obs, dec, _ = request.getfixturevalue(run)
    step = site.guard.max_sat_step_c_per_tick
    active = range(60, 67)  # 09:00 .. 09:54; expired at 10:00
    for k in active:
        d = dec[at(k), "vav_1"]
        assert d.source == "override" and d.override_id is not None and d.written
        assert d.proposed_sat_setpoint_c == 18.0
    first = dec[at(60), "vav_1"]
    before = obs[at(60), "vav_1"].sat_setpoint_c if run == "rbc" else dec[at(59), "vav_1"].sat_setpoint_c
    assert first.sat_setpoint_c == pytest.approx(min(18.0, before + step))  # the rate limit paces it
    if first.sat_setpoint_c < 18.0:
        assert "sat_rate_limit" in first.clamps
    assert dec[at(62), "vav_1"].sat_setpoint_c == 18.0
    # The building follows: the next tick's setpoint in force and measured SAT are the written ones.
    assert obs[at(63), "vav_1"].sat_setpoint_c == pytest.approx(18.0)
    assert obs[at(63), "vav_1"].supply_air_temp_c == pytest.approx(18.0, abs=0.3)
    # Other AHUs never see it.
    assert all(dec[at(k), "vav_3"].source != "override" for k in range(TICKS))
    after = dec[at(67), "vav_1"]
    if run == "g36":  # the rule takes the SAT back from the override's value, paced by the guard
        assert after.source == "rbc" and after.written
        assert abs(after.sat_setpoint_c - 18.0) <= step + 1e-9
        assert adapter.ahu_relinquished == []
    else:  # no rule drives it: handed back to its own schedule (12.8 degC) at once
        assert after.source == "native" and not after.written and after.sat_setpoint_c is None
        assert adapter.ahu_relinquished == [(67, ["vav_1"])]
        assert obs[at(68), "vav_1"].sat_setpoint_c == pytest.approx(12.8)
        assert {aid for _, w in adapter.ahu_writes for aid in w} == {"vav_1"}  # only the override wrote
        assert all(dec[at(k), "vav_1"].source == "native" for k in range(60) if k not in DEGRADED)


@pytest.mark.parametrize("run", ["rbc", "g36"])
def test_transitions_carry_the_ahu_context_the_policy_saw(run, request):
    site, loop, adapter, obs, dec, trs = request.getfixturevalue(run)
    serving = {z: a.id for a in site.ahus for z in a.zones}
    assert trs and {t.zone_id for t in trs} == set(serving)
    for t in trs:
        assert t.ahu_id == serving[t.zone_id]
        o = obs[t.tick_time, t.ahu_id]
        if o.valid:
            assert (t.ahu_sat_setpoint_c, t.ahu_supply_air_temp_c) == (o.sat_setpoint_c, o.supply_air_temp_c)


def test_ahu_metrics(rbc):
    site, loop, *_ = rbc
    m = loop.metrics
    assert m.ahu_decisions.labels("override")._value.get() == 7
    assert m.ahu_decisions.labels("hold")._value.get() == 2
    assert m.ahu_degraded.labels("vav_2")._value.get() == 0  # well again at the last tick
    assert m.ahu_sat_sp.labels("vav_1")._value.get() == pytest.approx(12.8)
    assert math.isfinite(m.ahu_sat.labels("vav_3")._value.get())


def test_a_restart_restores_the_ahu_context_of_the_pending_step(rbc):
    site, loop, adapter, obs, dec, trs = rbc
    store = Store(loop.store_url)
    try:
        fresh = ControlLoop(site, None, store, site_id=loop.site_id, comfort=IsoPmvComfort(), controller="rbc")
        assert fresh.restore_pending() == len(site.zones)
    finally:
        store.close()
    last = at(TICKS - 1)
    for zid, p in fresh.transitions.pending.items():
        aid = p.ahu[0]
        assert p.tick_time == last and aid == loop.ahus.serving[zid]
        assert p.ahu[1:] == (obs[last, aid].sat_setpoint_c, obs[last, aid].supply_air_temp_c)
        assert p.ahu == loop.transitions.pending[zid].ahu  # what the running loop held
