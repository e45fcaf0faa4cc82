"""The guard: whatever goes in, nothing unsafe comes out (property-based)."""

from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st

from adapters.base import ZoneCommand
from policies.guard import SafetyGuard
from service.site import GuardConfig, ZoneConfig

ZONE = ZoneConfig(id="z1", floor=1, area_m2=100, height_m=3, design_occupancy_people=5,
                  setpoint_min_c=16, setpoint_max_c=28, supply_airflow_max_cfm=1200, box_min_airflow_cfm=50)
GUARD_CFG = GuardConfig(max_temp_step_c_per_tick=1.5, max_airflow_step_cfm_per_tick=200)

anything = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1e6, max_value=1e6),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308]),
)


def make_guard() -> SafetyGuard:
    return SafetyGuard({ZONE.id: ZONE}, GUARD_CFG, default_deadband_c=3.0)


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(anything, anything, anything), min_size=1, max_size=20))
def test_nothing_unsafe_comes_out(sequence):
    guard = make_guard()
    prev = None
    for temp, db, flow in sequence:
        res = guard.check(ZoneCommand("z1", temp, db, flow), commit=True)
        c = res.command
        assert guard.is_safe(c), (temp, db, flow, c)
        assert c.heating_setpoint_c < c.cooling_setpoint_c
        assert c.supply_airflow_setpoint_cfm >= ZONE.safe_airflow_floor_cfm
        if prev is not None:  # rate limit holds except where bounds force a larger move
            lo, hi = ZONE.setpoint_min_c + c.deadband_c / 2, ZONE.setpoint_max_c - c.deadband_c / 2
            if lo <= prev.zone_temp_setpoint_c <= hi:
                assert abs(c.zone_temp_setpoint_c - prev.zone_temp_setpoint_c) <= GUARD_CFG.max_temp_step_c_per_tick + 1e-9
        prev = c


def test_safe_floor_is_max_of_box_minimum_and_10_l_s_per_person():
    assert ZONE.safe_airflow_floor_cfm == max(50, 21.19 * 5)
    big = ZONE.model_copy(update={"box_min_airflow_cfm": 300})
    assert big.safe_airflow_floor_cfm == 300


def test_reasons_are_reported():
    guard = make_guard()
    guard.seed_last_safe(ZoneCommand("z1", 22.0, 3.0, 400))
    res = guard.check(ZoneCommand("z1", float("nan"), 3.0, 10.0))
    assert "non_finite_temp" in res.clamps
    assert "safe_airflow_floor" in res.clamps or "airflow_rate_limit" in res.clamps
    assert res.command.zone_temp_setpoint_c == 22.0
    res = guard.check(ZoneCommand("z1", 40.0, 3.0, 400))
    assert "temp_rate_limit" in res.clamps and res.command.zone_temp_setpoint_c == 23.5
    res = guard.check(ZoneCommand("z1", 22.0, 0.1, 400))
    assert "deadband_bounds" in res.clamps and res.command.deadband_c == GUARD_CFG.min_deadband_c
    res = guard.check(ZoneCommand("z1", 22.0, 3.0, 400), rate_limit=False)
    assert res.clamps == ()


def test_unknown_zone_is_an_error():
    import pytest

    with pytest.raises(KeyError, match="unknown zone"):
        make_guard().check(ZoneCommand("nope", 22, 3, 100))
