"""The tick end to end on the EnergyPlus office: degraded zones, guarded writes, transitions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from adapters.base import SiteReading, WriteResult
from adapters.factory import make_adapter
from policies.comfort import IsoPmvComfort
from policies.features import STATE_DIM
from service.loop import ControlLoop
from service.store.db import Store
from service.store.models import Decision, Observation, Transition
from tests.conftest import short_site


class RecordingFaults:
    """Wraps the real simulated building: injects bad readings, records every write."""

    def __init__(self, inner, faults=None):
        self.inner = inner
        self.faults = faults or {}  # tick index -> {zone_id: {field: value}} or "drop"
        self.k = -1
        self.writes = []

    def read_zones(self) -> SiteReading:
        r = self.inner.read_zones()
        self.k += 1
        zones = dict(r.zones)
        for zid, patch in self.faults.get(self.k, {}).items():
            if patch == "drop":
                zones.pop(zid)
            else:
                zones[zid] = dataclasses.replace(zones[zid], **patch)
        return dataclasses.replace(r, zones=zones)

    def write_setpoints(self, commands) -> WriteResult:
        self.writes.append((self.k, list(commands)))
        return self.inner.write_setpoints(commands)

    def relinquish(self, zone_ids=None):
        return self.inner.relinquish(zone_ids)

    def close(self):
        self.inner.close()


@pytest.fixture
def sqlite_store(tmp_path):
    s = Store(f"sqlite:///{tmp_path / 'loop.db'}")
    s.upgrade()
    yield s
    s.close()


def test_nan_missing_and_impossible_readings_degrade_only_that_zone(example_site, sqlite_store):
    site = short_site(example_site, days=1)
    faults = {
        3: {"core_bot": {"zone_air_temp_c": math.nan}},
        4: {"perim_bot_1": "drop"},
        5: {"core_mid": {"zone_rh_pct": 140.0}},
        6: {"core_top": {"supply_airflow_cfm": None}},
    }
    adapter = RecordingFaults(make_adapter(site), faults)
    sid = sqlite_store.ensure_site(site, controller="rbc")
    loop = ControlLoop(site, adapter, sqlite_store, site_id=sid, comfort=IsoPmvComfort(), controller="rbc")
    try:
        reports = [loop.tick() for _ in range(10)]
    finally:
        adapter.close()
    expected = {3: ("core_bot", "non_finite:zone_air_temp_c"), 4: ("perim_bot_1", "missing"),
                5: ("core_mid", "impossible:zone_rh_pct"), 6: ("core_top", "missing:supply_airflow_cfm")}
    for k, (zid, reason) in expected.items():
        out = {o.zone_id: o for o in reports[k].outcomes}
        assert out[zid].source == "hold" and not out[zid].valid and out[zid].reason == reason
        assert not out[zid].written
        assert sum(o.written for o in reports[k].outcomes) == 14  # the other zones go on
        written_now = [c.zone_id for kk, cmds in adapter.writes if kk == k for c in cmds]
        assert zid not in written_now
    # Every command that reached the adapter passed the guard.
    assert all(loop.guard.is_safe(c) for _, cmds in adapter.writes for c in cmds)
    assert sqlite_store.count(Observation, sid) == 150
    assert sqlite_store.count(Decision, sid) == 150
    # 9 steps x 15 zones, less the steps touching a degraded reading (one per fault as s', one as s).
    assert sqlite_store.count(Transition, sid) == 9 * 15 - 2 * 4
    with sqlite_store.sessions() as s:
        degraded = s.query(Observation).filter_by(valid=False).all()
        assert {(o.zone_id, o.degraded_reason) for o in degraded} == set(expected.values())


def test_transitions_carry_state_action_reward(example_site, sqlite_store):
    site = short_site(example_site, days=1)
    adapter = make_adapter(site)
    sid = sqlite_store.ensure_site(site, controller="rbc")
    loop = ControlLoop(site, adapter, sqlite_store, site_id=sid, comfort=IsoPmvComfort(), controller="rbc")
    try:
        for _ in range(5):
            loop.tick()
    finally:
        adapter.close()
    rows = list(sqlite_store.transitions(site_id=sid))
    assert len(rows) == 4 * 15
    r = rows[0]
    assert len(r.state) == len(r.next_state) == STATE_DIM and len(r.action) == 3
    assert all(-1.0 <= a <= 1.0 for a in r.action)
    assert (r.next_tick_time - r.tick_time).total_seconds() == 9 * 60
    assert np.isfinite(r.reward) and r.reward <= 0
    assert r.source == "rbc"


def test_unknown_zone_in_point_map_is_a_clear_error(example_site):
    bad_zone = example_site.zones[0].model_copy(update={"points": {"zone": "No_Such_Zone"}})
    site = example_site.model_copy(update={"zones": (bad_zone, *example_site.zones[1:])})
    with pytest.raises(ValueError, match="No_Such_Zone"):
        make_adapter(short_site(site, days=1))


def test_restart_rebuilds_the_state_history_exactly(example_site, sqlite_store):
    """After a restart the state builder's trends and occupied hours come back from the stored
    observations: the restored (s_t, a_t) equals what the uninterrupted loop held."""
    site = short_site(example_site, days=1, start_month=7, start_day=10)
    adapter = make_adapter(site)
    sid = sqlite_store.ensure_site(site, controller="rbc")
    loop = ControlLoop(site, adapter, sqlite_store, site_id=sid, comfort=IsoPmvComfort(), controller="rbc")
    try:
        for _ in range(45):  # to 06:45: the zones are occupied and warming, the trends are not 0
            loop.tick()
    finally:
        adapter.close()
    fresh = ControlLoop(site, make_adapter(site), sqlite_store, site_id=sid, comfort=IsoPmvComfort(), controller="rbc")
    try:
        assert fresh.restore_pending() == 15
        for zid, p in loop.transitions.pending.items():
            np.testing.assert_array_equal(fresh.transitions.pending[zid].state, p.state)
        from policies.features import STATE_INDEX
        states = np.array([p.state for p in loop.transitions.pending.values()])
        assert (states[:, STATE_INDEX["occupied_hours"]] > 0).any()
        assert (states[:, STATE_INDEX["zone_air_temp_trend_c_per_h"]] != 0).all()
    finally:
        fresh.adapter.close()


def test_groups_one_policy_serves_are_decided_in_one_batch_with_the_same_commands(tmp_path):
    """Three floors (zone groups) served by one bundle: one ``act`` call a tick on all their rows,
    and the same sources and guarded commands as when each group has a policy object of its own
    (one call each)."""
    from bench.synthetic import SyntheticBuilding, synthetic_site
    from bench.tick_scale import tiny_bundle
    from policies.rl.bundle import load_bundle

    bundle = load_bundle(tiny_bundle(tmp_path / "bundle"))

    class Counting:  # the bundle, counting its calls and rows; never out of distribution here
        def __init__(self):
            self.algorithm, self.version, self.ood_threshold = bundle.algorithm, bundle.version, float("inf")
            self.calls: list[int] = []

        def act(self, states):
            self.calls.append(len(states))
            return bundle.act(states)

    site = synthetic_site(300)  # floors 1-3: 100 zones each
    assert len({z.group for z in site.zones}) == 3

    def run(policy_for) -> list[tuple]:
        loop = ControlLoop(site, SyntheticBuilding(site, seed=3), None, comfort=IsoPmvComfort(), controller="auto",
                           policies=policy_for)
        out = []
        for _ in range(4):
            out += [(o.zone_id, o.source, o.command) for o in loop.tick().outcomes]
        return out

    shared = Counting()
    own = {g: Counting() for g in ("floor-1", "floor-2", "floor-3")}
    batched, by_group = run(lambda g: shared), run(lambda g: own[g])
    assert shared.calls == [300] * 4
    assert all(p.calls == [100] * 4 for p in own.values())
    assert batched == by_group
    assert sum(1 for _, source, _ in batched if source == "policy") == 1200


def test_a_reloaded_site_that_moves_zones_to_another_floor_regroups_them(tmp_path):
    """The decider keeps each zone's group between ticks; a reload (apply_site) that puts a zone
    on another floor moves it to that group's policy from the next tick."""
    from bench.synthetic import SyntheticBuilding, synthetic_site
    from service.site import parse_site

    site = synthetic_site(6, zones_per_floor=3)
    asked: list[str] = []

    def policy_for(group):
        asked.append(group)
        return None  # no policy: the rule decides; what matters is which groups are asked for

    loop = ControlLoop(site, SyntheticBuilding(site, seed=1), None, comfort=IsoPmvComfort(), controller="auto",
                       policies=policy_for)
    loop.tick()
    assert set(asked) == {"floor-1", "floor-2"}
    data = site.model_dump(mode="python")
    for z in data["zones"]:
        z["floor"] = 7
    loop.apply_site(parse_site(data))
    asked.clear()
    loop.tick()
    assert set(asked) == {"floor-7"}


def test_metered_share_charges_the_ticks_meter_instead_of_the_estimate(example_site):
    """RewardConfig.energy_charge = "metered_share": on the same run (the rule's actions do not
    depend on the reward), each tick's rewards differ from eq. 2.1's by beta x (metered HVAC power
    - the summed estimates), and the meter is what EnergyPlus read for that tick."""
    base = short_site(example_site, days=1)
    metered = base.model_copy(update={"reward": base.reward.model_copy(update={"energy_charge": "metered_share"})})
    runs = []
    for site in (base, metered):
        adapter = make_adapter(site)
        loop = ControlLoop(site, adapter, None, comfort=IsoPmvComfort(), controller="rbc")
        try:
            runs.append([loop.tick() for _ in range(6)])
        finally:
            adapter.close()
    beta, tick_h = base.reward.beta_per_kw, base.site.tick_minutes / 60.0
    checked = 0
    for est, met in zip(*runs):
        assert est.tick_time == met.tick_time and est.hvac_electricity_kwh == met.hvac_electricity_kwh
        if not est.rewards:  # the first tick completes no transition
            continue
        assert len(est.rewards) == len(met.rewards) == 15
        meter_kw = ((est.hvac_electricity_kwh or 0.0) + (est.hvac_gas_kwh or 0.0)) / tick_h
        estimate_kw = float(np.nansum(est.power_estimate_w)) / 1000.0
        assert sum(est.rewards) - sum(met.rewards) == pytest.approx(beta * (meter_kw - estimate_kw), rel=1e-6, abs=1e-9)
        checked += 1
    assert checked == 5
    assert any(abs(sum(e.rewards) - sum(m.rewards)) > 1e-3 for e, m in zip(*runs))  # the charge did change


def test_policy_months_hand_the_other_months_to_the_rule(example_site, tmp_path):
    """[site] policy_months: outside them a zone with a policy runs the fallback rule, with the
    reason "outside_policy_months"; inside them the policy decides. A bad month list is refused."""
    from policies.rl.bundle import load_bundle
    from service.site import SiteSection
    from tests.test_api import make_bundle

    bundle = load_bundle(make_bundle(tmp_path / "b"))
    sources = {}
    for months in ((6, 7, 8, 9), (1,)):  # the run starts on January 1
        base = short_site(example_site, days=1)
        site = base.model_copy(update={"site": base.site.model_copy(update={"policy_months": months})})
        adapter = make_adapter(site)
        loop = ControlLoop(site, adapter, None, comfort=IsoPmvComfort(), controller="policy", policies=lambda g: bundle)
        try:
            outcomes = [o for _ in range(3) for o in loop.tick().outcomes]
        finally:
            adapter.close()
        sources[months] = {(str(o.source), o.reason) for o in outcomes}
    assert sources[(6, 7, 8, 9)] == {("rbc", "outside_policy_months")}
    assert sources[(1,)] == {("policy", None)}
    for bad in ((0,), (13,), (6, 6), ()):
        with pytest.raises(ValueError, match="policy_months"):
            SiteSection(name="x", policy_months=bad)
