"""The state/action spec (policies.features): causally clean input, the safe action box, the
stateful builder and its rebuild after a restart, and refusal of data built with another spec."""

from __future__ import annotations

import json
from datetime import datetime, timedelta

import numpy as np
import pytest

from policies.features import (ACTION_DIM, CONTEXT_NAMES, INPUT_NAMES, SPEC_NAME, STATE_DIM, STATE_INDEX, FeatureSpec,
                               SpecError, StateBuilder, ZoneStatics, denormalize_actions, normalize_actions,
                               policy_inputs)
from policies.guard import SETPOINT_BOUNDS, AIRFLOW_MAX, DEADBAND_BOUNDS, SAFE_AIRFLOW_FLOOR, SafetyGuard
from service.site import GuardConfig, ZoneConfig


def test_no_policy_input_echoes_the_command():
    echoes = {"heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm", "supply_airflow_cfm",
              "supply_air_temp_c", "zone_temp_setpoint_c", "deadband_c"}
    assert not echoes & set(INPUT_NAMES)
    assert {"heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm"} <= set(CONTEXT_NAMES)
    s = np.arange(3 * STATE_DIM, dtype=float).reshape(3, STATE_DIM)
    x = policy_inputs(s)
    assert x.shape == (3, len(INPUT_NAMES))
    for k, n in enumerate(INPUT_NAMES):
        assert np.array_equal(x[:, k], s[:, STATE_INDEX[n]])
    assert FeatureSpec().to_dict()["name"] == SPEC_NAME


def _zones(rng, n):
    out = []
    for k in range(n):
        lo = float(rng.uniform(12, 18))
        hi = lo + float(rng.uniform(4, 15))
        mx = float(rng.uniform(500, 8000))
        people = float(rng.uniform(1, 0.9 * mx / 21.19))  # floor below the box maximum
        out.append(ZoneConfig(id=f"z{k}", floor=1, area_m2=100.0, height_m=3.0, design_occupancy_people=people,
                              setpoint_min_c=lo, setpoint_max_c=hi, supply_airflow_max_cfm=mx))
    return out


def _states_for(zones, guard_cfg, rng):
    st = ZoneStatics.from_zones(zones, guard_cfg.min_deadband_c, guard_cfg.max_deadband_c)
    b = StateBuilder(st)
    n = len(zones)
    col = {f: rng.uniform(10, 30, n) for f in ("zone_air_temp_c", "zone_rh_pct", "heating_setpoint_c",
                                                "cooling_setpoint_c", "supply_airflow_setpoint_cfm")}
    col["occupancy_people"] = rng.integers(0, 5, n).astype(float)
    return b.build(col, 20.0, 50.0, rng.uniform(-1, 1, n), datetime(2017, 7, 10, 9, 0))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_action_in_the_unit_box_passes_the_guard_unclamped(seed):
    rng = np.random.default_rng(seed)
    zones = _zones(rng, 40)
    cfg = GuardConfig(min_deadband_c=float(rng.uniform(0.5, 2)), max_deadband_c=float(rng.uniform(6, 14)))
    states = _states_for(zones, cfg, rng)
    guard = SafetyGuard({z.id: z for z in zones}, cfg, 3.0)
    ids = [z.id for z in zones]
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)
    for u in list(corners) + list(rng.uniform(-1, 1, (50, 3))):
        raw = denormalize_actions(np.tile(u, (len(zones), 1)), states)
        _, clamps = guard.check_many(ids, raw, rate_limit=False)
        bad = {DEADBAND_BOUNDS, SETPOINT_BOUNDS, AIRFLOW_MAX, SAFE_AIRFLOW_FLOOR}
        assert not any(bad & set(c) for c in clamps), (u, clamps)
        assert not guard.unsafe_mask([__import__("adapters.base", fromlist=["ZoneCommand"]).ZoneCommand(
            z, *raw[k]) for k, z in enumerate(ids)]).any()
    # and the map is onto the box: the corners reach the bounds
    lo = denormalize_actions(-np.ones((len(zones), ACTION_DIM)), states)
    hi = denormalize_actions(np.ones((len(zones), ACTION_DIM)), states)
    assert np.allclose(lo[:, 2], [z.safe_airflow_floor_cfm for z in zones])
    assert np.allclose(hi[:, 2], [z.supply_airflow_max_cfm for z in zones])
    assert np.allclose(lo[:, 0] - lo[:, 1] / 2, [z.setpoint_min_c for z in zones])
    assert np.allclose(hi[:, 0] + hi[:, 1] / 2, [z.setpoint_max_c for z in zones])
    # round trip
    u = rng.uniform(-1, 1, (len(zones), 3))
    assert np.allclose(normalize_actions(denormalize_actions(u, states), states), u, atol=1e-9)


def _feed(builder, t0, temps, outdoor, occ):
    out = []
    for k, (t, o, p) in enumerate(zip(temps, outdoor, occ)):
        col = {"zone_air_temp_c": np.array([t, t + 1]), "zone_rh_pct": np.array([40.0, 40.0]),
               "occupancy_people": np.array([p, 0.0]), "heating_setpoint_c": np.array([21.0, 21.0]),
               "cooling_setpoint_c": np.array([24.0, 24.0]), "supply_airflow_setpoint_cfm": np.array([300.0, 300.0])}
        out.append((t0 + timedelta(minutes=9 * k), col, o, 50.0, np.zeros(2)))
    return out


def test_builder_trends_occupied_hours_and_rebuild_match_an_uninterrupted_run():
    zones = _zones(np.random.default_rng(0), 2)
    st = ZoneStatics.from_zones(zones, 1.0, 12.0)
    t0 = datetime(2017, 7, 10, 4, 30)
    temps = [20.0, 20.3, 20.6, 20.9, 21.2, 21.5, 21.8, 22.1, 22.4, 22.7]
    outdoor = [15.0 + 0.5 * k for k in range(10)]
    occ = [0, 0, 0, 2, 4, 6, 6, 6, 0, 3]
    rows = _feed(None, t0, temps, outdoor, occ)
    live = StateBuilder(st)
    states = [live.build(c, o, rh, cf, ts) for ts, c, o, rh, cf in rows]
    first = states[0]
    assert np.isfinite(first).all() or np.isfinite(policy_inputs(first)).all()
    assert first[0, STATE_INDEX["zone_air_temp_trend_c_per_h"]] == 0.0  # no history: 0, never NaN
    s5 = states[5]
    # 0.3 degC per 9 min over three ticks = 2 degC/h; outdoor 0.5 per tick over 6 ticks = 3.33 degC/h
    assert s5[0, STATE_INDEX["zone_air_temp_trend_c_per_h"]] == pytest.approx(2.0)
    assert s5[0, STATE_INDEX["outdoor_air_temp_trend_c_per_h"]] == pytest.approx(0.5 / 0.15)
    assert s5[0, STATE_INDEX["occupied_hours"]] == pytest.approx(2 * 0.15)  # occupied since tick 3
    assert s5[1, STATE_INDEX["occupied_hours"]] == 0.0
    assert states[8][0, STATE_INDEX["occupied_hours"]] == 0.0 and states[9][0, STATE_INDEX["occupied_hours"]] == 0.0
    # a restart after tick 6: the rebuilt builder gives exactly the states of the uninterrupted run
    fresh = StateBuilder(st)
    last = fresh.rebuild(rows[:7])
    assert np.array_equal(last, states[6])
    for k in (7, 8, 9):
        ts, c, o, rh, cf = rows[k]
        assert np.array_equal(fresh.build(c, o, rh, cf, ts), states[k])


def test_data_and_bundles_of_another_spec_are_refused(tmp_path):
    from policies.rl.common import DatasetError, load_dataset

    old_spec = {"state_features": [{"name": "zone_air_temp_c", "unit": "degC"}], "action_features": []}
    n = 4
    d = dict(observations=np.zeros((n, 18), np.float32), actions=np.zeros((n, 3), np.float32),
             rewards=np.zeros(n, np.float32), next_observations=np.zeros((n, 18), np.float32),
             terminals=np.zeros(n, np.float32), spec=np.asarray(json.dumps(old_spec)))
    with pytest.raises(DatasetError, match=r"regula-state/1.*regula-state/3"):
        load_dataset(d)
    assert issubclass(DatasetError, SpecError)
    # The spec before the seasonal band joined the policy input is named in the refusal.
    v2 = {**FeatureSpec().to_dict(), "name": "regula-state/2"}
    d["spec"] = np.asarray(json.dumps(v2))
    with pytest.raises(DatasetError, match=r"'regula-state/2'.*'regula-state/3'"):
        load_dataset(d)
