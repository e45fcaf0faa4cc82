"""The promotion gate judges what matters: the safety check counts only actions the guard pulls
back from an unsafe value (a rate-limit clamp is not unsafe, and is reported apart), and the
closed-loop check cannot pass a candidate on a replay it did not control (its decision share)."""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np
import pytest

from policies.comfort import IsoPmvComfort
from policies.features import STATE_DIM, STATE_INDEX, ZoneStatics, denormalize_actions
from service.learning.gate import GateConfig, decision_share, safety_check, simulation_check
from service.sim.simulate import Controller, run_simulation
from tests.conftest import short_site

TICKS = 40


def _holdout(site, rng) -> dict:
    """Held-out rows for every zone over ``TICKS`` consecutive ticks: full states whose safe-box
    columns are the site's own (what the state builder writes), and the data's actions in [-1, 1]."""
    st = ZoneStatics.from_zones(site.zones, site.guard.min_deadband_c, site.guard.max_deadband_c)
    n_z = len(site.zones)
    states = np.zeros((TICKS * n_z, STATE_DIM))
    for name in ("safe_airflow_floor_cfm", "supply_airflow_max_cfm", "setpoint_min_c", "setpoint_max_c"):
        states[:, STATE_INDEX[name]] = np.tile(getattr(st, name), TICKS)
    states[:, STATE_INDEX["deadband_min_c"]] = np.tile(st.deadband_min_c, TICKS)
    states[:, STATE_INDEX["deadband_max_c"]] = np.tile(st.deadband_max_c, TICKS)
    t0 = datetime(2026, 1, 5, 8, 0)
    times = np.repeat([(t0 + timedelta(minutes=9 * k)).isoformat() for k in range(TICKS)], n_z)
    # A calm behaviour: the data's setpoint sits mid-box, the deadband and airflow barely move.
    actions = np.clip(rng.normal(0.0, 0.02, (len(states), 3)), -1, 1)
    return {"observations": states, "actions": actions, "zone_ids": np.tile([z.id for z in site.zones], TICKS),
            "tick_times": times}


def test_a_candidate_the_guard_only_rate_limits_passes_safety(example_site):
    hold = _holdout(example_site, np.random.default_rng(0))
    # Setpoint jumps between the box's ends every other tick: always inside the safe box, so never
    # unsafe, but more than the guard's per-tick step from the data's previous command.
    flip = np.where(np.arange(len(hold["actions"])) // len(example_site.zones) % 2 == 0, 1.0, -1.0)
    cand = lambda s: np.column_stack([flip[: len(s)], hold["actions"][:, 1], hold["actions"][:, 2]])  # noqa: E731
    raw = denormalize_actions(cand(hold["observations"]), hold["observations"])
    assert np.ptp(raw[:, 0]) > example_site.guard.max_temp_step_c_per_tick  # the jump is real
    out = safety_check(hold, cand, example_site, hold["zone_ids"], GateConfig())
    assert out["unsafe_share"] == 0.0
    assert out["rate_limit_share"] > 0.3  # reported, for information
    assert out["action_divergence"] <= GateConfig().max_action_divergence
    assert out["passed"], out


def test_a_candidate_the_guard_must_pull_back_fails_safety(example_site):
    hold = _holdout(example_site, np.random.default_rng(1))
    bad = hold["actions"].copy()
    bad[::2, 2] = np.nan  # a non-finite airflow on half the rows: the guard holds the last safe value
    out = safety_check(hold, lambda s: bad[: len(s)], example_site, hold["zone_ids"], GateConfig())
    assert out["unsafe_share"] == pytest.approx(0.5)
    assert not out["passed"]


@pytest.fixture(scope="module")
def rbc_replay(example_site):
    """A real one-day closed-loop replay decided by the rule everywhere."""
    site = short_site(example_site, days=1)
    return run_simulation(site, Controller.parse("rbc"), days=1, store=None, start_month=1, start_day=9,
                          comfort=IsoPmvComfort())


def test_a_candidate_that_fell_back_everywhere_fails_the_replay_check(rbc_replay):
    # The case: the candidate never acted, so its KPIs equal the RBC's to the last digit.
    kpis = {"candidate": dict(rbc_replay), "incumbent": rbc_replay, "rbc": rbc_replay}
    out = simulation_check(kpis, GateConfig())
    assert all(v["energy_ok"] and v["tdis_ok"] for v in out["versus"].values())  # KPIs alone would pass
    assert out["decision_share"] == 0.0
    assert not out["passed"]
    assert "decided 0.0%" in out["reason"] and "fell back" in out["reason"]


def test_the_same_kpis_pass_when_the_candidate_decided_the_replay(rbc_replay):
    decided = sum(rbc_replay["decisions_by_source"].values())
    assert decided > 0
    for policy_ticks, passed in ((decided, True), (int(decided * 0.6), True), (int(decided * 0.4), False)):
        cand = dict(rbc_replay, decisions_by_source={"policy": policy_ticks, "rbc": decided - policy_ticks})
        out = simulation_check({"candidate": cand, "rbc": rbc_replay}, GateConfig())
        assert decision_share(cand) == pytest.approx(policy_ticks / decided)
        assert out["passed"] is passed, out
