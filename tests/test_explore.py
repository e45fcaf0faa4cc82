"""Commissioning exploration (service.sim.explore) on the real simulated office (EnergyPlus)."""

from __future__ import annotations

from dataclasses import dataclass

import itertools

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from typer.testing import CliRunner

from adapters.factory import make_adapter
from policies.comfort import IsoPmvComfort
from policies.guard import SafetyGuard
from service.control.names import Source
from service.loop import ControlLoop
from service.sim.explore import AIRFLOW_ABOVE_FRAC, DEADBAND_WIDER_C, SETPOINT_SPAN_C, Excitation
from service.site import SAFE_AIRFLOW_CFM_PER_PERSON, GuardConfig, ZoneConfig
from tests.conftest import short_site

TICKS = 8


@dataclass
class _Override:
    zone_temp_setpoint_c: float | None = None
    deadband_c: float | None = None
    supply_airflow_setpoint_cfm: float | None = None


class _Overrides:
    def __init__(self, by_zone):
        self.by_zone = by_zone

    def active(self, ts):
        return dict(self.by_zone)


def _run(site, *, seed=0, hold_ticks=3, ticks=TICKS, modes=None, overrides=None):
    """Ticks of the rule with exploration: per tick, (outcomes, the rule's own actions of the excited zones, G36's actions of every zone or None)."""
    adapter = make_adapter(site)
    try:
        loop = ControlLoop(site, adapter, None, comfort=IsoPmvComfort(), controller="auto",
                           modes=(lambda: dict(modes)) if modes else None, overrides=overrides,
                           behaviour=Excitation(seed=seed, hold_ticks=hold_ticks))
        out = []
        for _ in range(ticks):
            report = loop.tick()
            base = {loop.zone_ids[i]: a.copy() for i, a in loop.decider.rule_base.items()}
            rule = None if loop.decider.rule_actions is None else loop.decider.rule_actions.copy()
            out.append((report.outcomes, base, rule))
        return out, loop
    finally:
        adapter.close()


@pytest.fixture(scope="module")
def july(example_site):
    return short_site(example_site, days=1, start_month=7, start_day=10)


@pytest.fixture(scope="module")
def explored(july):
    return _run(july, seed=7)


def test_excitation_stays_inside_the_box_and_the_guard(july, explored):
    ticks, loop = explored
    zones, cfg = loop.zones, loop.guard.config
    offsets = []
    for outcomes, base, _ in ticks:
        for o in outcomes:
            assert o.source == Source.EXPLORE
            z, b, p, c = loop.zones[o.zone_id], base[o.zone_id], np.array(o.proposed), o.command
            # The documented box around the rule's own action.
            assert abs(p[0] - b[0]) <= SETPOINT_SPAN_C + 1e-9
            assert max(cfg.min_deadband_c, b[1] - 1.0) - 1e-9 <= p[1] <= min(cfg.max_deadband_c, b[1] + 1.0) + 1e-9
            top = max(z.safe_airflow_floor_cfm, min(b[2] + AIRFLOW_ABOVE_FRAC * z.supply_airflow_max_cfm,
                                                    z.supply_airflow_max_cfm))
            assert z.safe_airflow_floor_cfm - 1e-9 <= p[2] <= top + 1e-9
            # What was written passed the guard's bounds.
            assert cfg.min_deadband_c - 1e-9 <= c.deadband_c <= cfg.max_deadband_c + 1e-9
            assert c.zone_temp_setpoint_c - c.deadband_c / 2 >= z.setpoint_min_c - 1e-9
            assert c.zone_temp_setpoint_c + c.deadband_c / 2 <= z.setpoint_max_c + 1e-9
            assert z.safe_airflow_floor_cfm - 1e-9 <= c.supply_airflow_setpoint_cfm <= z.supply_airflow_max_cfm + 1e-9
            # The box lies inside the guard's range: only its rate limits may change a proposal.
            assert set(o.clamps) <= {"temp_rate_limit", "airflow_rate_limit"}, o.clamps
            assert o.written
        offsets.append({o.zone_id: o.proposed[0] - base[o.zone_id][0] for o in outcomes})
    assert len(zones) == len(ticks[0][0])
    zid = next(iter(zones))
    # Held for hold_ticks = 3: ticks 0-2 share a step, 3-5 the next one; the steps are not zero.
    assert offsets[0][zid] == pytest.approx(offsets[1][zid]) == pytest.approx(offsets[2][zid])
    assert offsets[3][zid] == pytest.approx(offsets[4][zid])
    assert offsets[0][zid] != pytest.approx(offsets[3][zid])
    assert max(abs(v) for t in offsets for v in t.values()) > 0.1


def test_the_rule_decides_alone_where_an_operator_stops_exploration(july, example_site):
    ticks, _ = _run(july, ticks=3, modes={"floor-1": "rbc", "floor-2": "hold"})
    floor = {z.id: z.group for z in example_site.zones}
    for outcomes, base, _ in ticks:
        for o in outcomes:
            if floor[o.zone_id] == "floor-1":
                assert o.source == Source.RBC and o.zone_id not in base  # the rule's own action, unexcited
            elif floor[o.zone_id] == "floor-2":
                assert o.source == Source.HOLD and o.command is None
            else:
                assert o.source == Source.EXPLORE


def test_an_override_wins_over_exploration(july):
    zid = july.zones[0].id
    ticks, _ = _run(july, ticks=3, overrides=_Overrides({zid: _Override(zone_temp_setpoint_c=23.0)}))
    for outcomes, base, _ in ticks:
        o = next(o for o in outcomes if o.zone_id == zid)
        assert o.source == Source.OVERRIDE
        # The override's setpoint; the other columns are the rule's own, without excitation.
        assert o.proposed[0] == 23.0
        assert o.proposed[1:] == pytest.approx(tuple(base[zid][1:]))
        assert all(p.source == Source.EXPLORE for p in outcomes if p.zone_id != zid)


def test_same_seed_same_decisions(july, explored):
    again, _ = _run(july, seed=7)
    other, _ = _run(july, seed=8, ticks=2)

    def proposals(ticks):
        return [[o.proposed for o in outcomes] for outcomes, _, _ in ticks]

    assert proposals(again) == proposals(explored[0])
    assert proposals(other) != proposals(explored[0])[:2]


def test_bad_hold_is_refused():
    with pytest.raises(ValueError, match="hold_ticks"):
        Excitation(hold_ticks=0)


def test_cli_explore_prints_each_sources_share_and_logs_explore(tmp_path, monkeypatch):
    import json

    from service.cli import app

    monkeypatch.setenv("REGULA_DATA_DIR", str(tmp_path))
    runner = CliRunner()
    res = runner.invoke(app, ["explore", "--days", "0.05", "--comfort", "iso", "--seed", "2", "--hold-ticks", "2",
                              "--run-name", "commissioning", "--json", str(tmp_path / "k.json")])
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "k.json").read_text())
    assert out["source_share"] == {"explore": 1.0}
    assert out["decisions_by_source"]["explore"] == out["ticks"] * out["zones"]
    assert out["explore_hold_ticks"] == 2 and out["safe_airflow_violations"] == 0
    # The history a retrain exports says who decided: "explore".
    res = runner.invoke(app, ["export", "--out", str(tmp_path / "d.npz"), "--run-name", "commissioning"])
    assert res.exit_code == 0, res.output
    assert set(np.load(tmp_path / "d.npz")["sources"]) == {"explore"}


def test_explores_around_the_g36_rule_where_it_is_the_sites(july):
    site = july.model_copy(update={"site": july.site.model_copy(update={"fallback_controller": "g36"})})
    ticks, loop = _run(site, ticks=3)
    assert loop.g36 is not None  # G36 decides the zones' base actions and the AHUs' supply air
    for outcomes, base, rule in ticks:
        assert {o.source for o in outcomes} == {Source.EXPLORE}
        for i, o in enumerate(outcomes):
            assert base[o.zone_id] == pytest.approx(rule[i])  # excited around G36's own action
            assert abs(o.proposed[0] - base[o.zone_id][0]) <= SETPOINT_SPAN_C + 1e-9


@st.composite
def _zone(draw, k: int) -> ZoneConfig:
    """Any valid zone: setpoint span from 0.1 K (narrower than any deadband bound) to 30 K, a safe
    floor from nothing to the zone's max (box minimum or occupants)."""
    sp_min = draw(st.floats(5.0, 34.9))
    max_cfm = draw(st.floats(10.0, 100_000.0))
    floor_frac = draw(st.floats(0.0, 1.0))
    by_people = draw(st.booleans())  # the floor from occupants (10 L/s each) or the box minimum
    people = floor_frac * max_cfm / SAFE_AIRFLOW_CFM_PER_PERSON * 0.999 if by_people else 0.0
    return ZoneConfig(id=f"z{k}", floor=1, area_m2=100.0, height_m=3.0, design_occupancy_people=people,
                      setpoint_min_c=sp_min, setpoint_max_c=draw(st.floats(min(sp_min + 0.1, 35.0), 35.0)),
                      supply_airflow_max_cfm=max_cfm,
                      box_min_airflow_cfm=0.0 if by_people else floor_frac * max_cfm)


@st.composite
def _case(draw):
    n = draw(st.integers(1, 4))
    zones = [draw(_zone(k)) for k in range(n)]
    cfg = GuardConfig(max_temp_step_c_per_tick=draw(st.floats(0.05, 20.0)),
                      max_airflow_step_cfm_per_tick=draw(st.floats(1.0, 1_000_000.0)),
                      min_deadband_c=draw(st.floats(0.5, 10.0)), max_deadband_c=draw(st.floats(1.0, 20.0)))
    # The rule's actions, in range or not (a rule may propose what the guard would clamp).
    base = np.array([[draw(st.floats(0.0, 40.0)), draw(st.floats(0.0, 15.0)),
                      draw(st.floats(-0.5, 1.5)) * z.supply_airflow_max_cfm] for z in zones])
    u = np.array(draw(st.lists(st.tuples(*[st.floats(-1.0, 1.0)] * 3), min_size=n, max_size=n)))
    return zones, cfg, base, u


@settings(max_examples=500, deadline=None)
@given(_case())
def test_every_excited_action_passes_the_guards_range_checks_unchanged(case):
    zones, cfg, base, u = case
    guard = SafetyGuard({z.id: z for z in zones}, cfg, default_deadband_c=3.0)
    ids = [z.id for z in zones]
    excited = Excitation().excite(base, u, zones, cfg)
    # Range checks alone (rate limits off): nothing clamped, nothing changed.
    safe, clamps = guard.check_many(ids, excited, rate_limit=False)
    assert clamps == [()] * len(zones), (excited, clamps)
    assert np.array_equal(safe, excited)
    # Every corner of the box too: the guard's accepted set is convex, so the whole box is in it.
    lo, hi = Excitation.box(base, zones, cfg)
    assert np.all(lo <= hi)
    assert np.all((lo <= excited) & (excited <= hi))
    for corner in itertools.product((0, 1), repeat=3):
        point = np.where(np.array(corner, dtype=bool), hi, lo)
        assert guard.check_many(ids, point, rate_limit=False)[1] == [()] * len(zones), (corner, point)
    # The box around the rule's own action: within 1 K (centre, deadband) and at most 20 % of the
    # max above (airflow) of the rule's value brought into the guard's range.
    own = np.clip(base, lo, hi)
    assert np.all(hi[:, 0] - lo[:, 0] <= 2 * SETPOINT_SPAN_C + 1e-9)
    assert np.all(np.abs(excited[:, 0] - own[:, 0]) <= SETPOINT_SPAN_C + 1e-9)
    assert np.all(np.abs(excited[:, 1] - own[:, 1]) <= DEADBAND_WIDER_C + 1e-9)
    top = np.array([z.supply_airflow_max_cfm for z in zones])
    assert np.all(hi[:, 2] <= np.maximum(lo[:, 2], base[:, 2] + AIRFLOW_ABOVE_FRAC * top) + 1e-9)
    # With rate limits on (from the guard's default command) only they act, or the bounds where
    # a rate-limited centre is outside a deadband wider than the one it comes from.
    for k, c in enumerate(guard.check_many(ids, excited)[1]):
        assert set(c) <= {"temp_rate_limit", "airflow_rate_limit", "setpoint_bounds"}, c
        assert "setpoint_bounds" not in c or "temp_rate_limit" in c, c


def test_inside_an_unclipped_box_a_step_is_the_rule_s_plus_1_k_times_u():
    zone = ZoneConfig(id="z", floor=1, area_m2=100, height_m=3, design_occupancy_people=5,
                      supply_airflow_max_cfm=2000)
    base = np.array([[22.0, 3.0, 800.0]])
    u = np.array([[0.5, -0.25, -1.0]])
    out = Excitation().excite(base, u, [zone], GuardConfig())
    assert out[0, :2] == pytest.approx([22.5, 2.75])
    assert out[0, 2] == pytest.approx(zone.safe_airflow_floor_cfm)  # u2 = -1: the safe floor
    assert Excitation().excite(base, np.zeros((1, 3)), [zone], GuardConfig()) == pytest.approx(base)


def test_wider_spans_scale_the_step_and_stay_inside_the_guards_range():
    zone = ZoneConfig(id="z", floor=1, area_m2=100, height_m=3, design_occupancy_people=5,
                      supply_airflow_max_cfm=2000)
    guard = SafetyGuard({"z": zone}, GuardConfig(), default_deadband_c=3.0)
    base = np.array([[22.0, 3.0, 800.0]])
    wide = Excitation(setpoint_span_c=2.5, deadband_span_c=2.0)
    out = wide.excite(base, np.array([[0.5, 0.5, 0.0]]), [zone], GuardConfig())
    assert out[0, :2] == pytest.approx([23.25, 4.0])  # 2.5 K * 0.5 and 2 K * 0.5 from the rule's
    lo, hi = Excitation.box(base, [zone], GuardConfig(), setpoint_span_c=2.5, deadband_span_c=2.0)
    for corner in itertools.product((0, 1), repeat=3):
        point = np.where(np.array(corner, dtype=bool), hi, lo)
        assert guard.check_many(["z"], point, rate_limit=False)[1] == [()], (corner, point)
    for bad in (0.0, -1.0, 3.5, float("nan")):
        with pytest.raises(ValueError, match="span_c"):
            Excitation(setpoint_span_c=bad)
        with pytest.raises(ValueError, match="span_c"):
            Excitation(deadband_span_c=bad)


def test_a_rule_action_outside_the_guards_range_is_excited_from_its_nearest_accepted_point():
    zone = ZoneConfig(id="z", floor=1, area_m2=100, height_m=3, design_occupancy_people=5,
                      setpoint_min_c=15.5, setpoint_max_c=28.0, supply_airflow_max_cfm=2000)
    # Heating at 14 degC (the rule's setback below the zone's minimum): the box starts at 15.5 + db / 2.
    base = np.array([[16.0, 4.0, 900.0]])
    lo, hi = Excitation.box(base, [zone], GuardConfig())
    assert lo[0, 0] == pytest.approx(15.5 + hi[0, 1] / 2) and hi[0, 0] == lo[0, 0]
    out = Excitation().excite(base, np.array([[-1.0, 1.0, 0.0]]), [zone], GuardConfig())
    assert out[0, 0] - out[0, 1] / 2 >= 15.5
