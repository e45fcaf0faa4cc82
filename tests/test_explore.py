"""Commissioning exploration (service.sim.explore) on the real simulated office (EnergyPlus)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from typer.testing import CliRunner

from adapters.factory import make_adapter
from policies.comfort import IsoPmvComfort
from service.control.names import Source
from service.loop import ControlLoop
from service.sim.explore import AIRFLOW_ABOVE_FRAC, SETPOINT_SPAN_C, Excitation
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
