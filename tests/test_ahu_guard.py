"""The SAT guard: whatever goes in, nothing unsafe comes out (property-based)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings, strategies as st

from policies.ahu_guard import SAT_DEW_POINT_SAFE_MIN_C, SatBounds, SatGuard

BOUNDS = SatBounds(12.8, 18.0)
STEP = 3.0

anything = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-100, max_value=100),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 12.79, 18.01]),
)
bounds = st.tuples(st.floats(min_value=-50, max_value=60), st.floats(min_value=0.1, max_value=40)).map(
    lambda t: SatBounds(t[0], t[0] + t[1]))


@settings(max_examples=400, deadline=None)
@given(bounds, st.one_of(st.none(), st.floats(min_value=-50, max_value=80)), st.lists(anything, min_size=1, max_size=25))
def test_nothing_unsafe_comes_out(b, seed, sequence):
    guard = SatGuard({"a": b}, STEP)
    if seed is not None:
        guard.seed_last_safe("a", seed)
    prev = guard.last_safe.get("a")
    for proposed in sequence:
        res = guard.check("a", proposed, commit=True)
        v = res.sat_setpoint_c
        assert math.isfinite(v)
        assert guard.is_safe("a", v)
        assert v >= SAT_DEW_POINT_SAFE_MIN_C  # never below the dew-point-safe minimum
        assert max(b.sat_min_c, SAT_DEW_POINT_SAFE_MIN_C) <= v <= max(b.sat_max_c, SAT_DEW_POINT_SAFE_MIN_C)
        if prev is not None and b.low_c <= prev <= b.high_c:  # rate limit unless bounds force a move
            assert abs(v - prev) <= STEP + 1e-9
        # A safe value passes unchanged.
        assert guard.check("a", v, commit=False).clamps == ()
        prev = v


def test_reasons_and_values():
    guard = SatGuard({"a": BOUNDS}, STEP)
    assert guard.check("a", 10.0).clamps == ("sat_bounds",)  # no last value: bounds only
    assert guard.check("a", 10.0).sat_setpoint_c == 12.8
    guard.seed_last_safe("a", 12.8)
    res = guard.check("a", 17.5)
    assert (res.sat_setpoint_c, res.clamps) == (15.8, ("sat_rate_limit",))
    res = guard.check("a", float("nan"))
    assert (res.sat_setpoint_c, res.clamps) == (12.8, ("non_finite_sat",))
    guard.last_safe["a"] = 17.0
    res = guard.check("a", 35.0)  # rate limit to 20, then the bound 18 wins
    assert (res.sat_setpoint_c, res.clamps) == (18.0, ("sat_rate_limit", "sat_bounds"))
    assert guard.check("a", "16") .sat_setpoint_c == 16.0
    assert guard.check("a", object()).clamps[0] == "non_finite_sat"
    assert not guard.is_safe("a", 12.0) and not guard.is_safe("a", math.nan) and guard.is_safe("a", 15.0)
    with pytest.raises(KeyError, match="unknown AHU"):
        guard.check("b", 15.0)


def test_bounds_below_the_dew_point_floor_are_raised_to_it():
    guard = SatGuard({"a": SatBounds(5.0, 10.0)}, STEP)
    assert guard.check("a", 7.0).sat_setpoint_c == SAT_DEW_POINT_SAFE_MIN_C
    with pytest.raises(ValueError):
        SatBounds(18.0, 12.0)
    with pytest.raises(ValueError):
        SatGuard({}, 0.0)
