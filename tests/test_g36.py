"""Guideline 36 logic (policies.g36) against hand-computed sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policies.features import STATE_DIM, STATE_INDEX
from policies.g36 import (
    CoolingRequests,
    G36Config,
    G36Controller,
    Mode,
    OptimalStart,
    TrimRespond,
    cooling_loop_signal,
    group_mode,
    hours_to_occupancy,
    occupied_sat_c,
    sat_setpoint_c,
    trim_respond_step,
    zone_setpoints,
)

CFG = G36Config()


# ---------------------------------------------------------------- trim & respond (§5.1.14)

def test_trim_respond_step_hand_computed():
    # I = 2 ignored, SPres -0.2 per request beyond I, at most -0.6, SPtrim +0.1, in [12.8, 18].
    assert trim_respond_step(18.0, 0, CFG) == 18.0  # trim clamped at SPmax
    assert trim_respond_step(17.0, 2, CFG) == pytest.approx(17.1)  # 2 <= I: trim
    assert trim_respond_step(17.0, 3, CFG) == pytest.approx(16.8)  # 1 beyond I
    assert trim_respond_step(17.0, 5, CFG) == pytest.approx(16.4)  # 3 beyond: -0.6 = SPres_max
    assert trim_respond_step(17.0, 9, CFG) == pytest.approx(16.4)  # 7 beyond: still -0.6
    assert trim_respond_step(13.0, 9, CFG) == pytest.approx(12.8)  # clamped at SPmin


def test_trim_respond_sequence_two_minute_samples():
    tr = TrimRespond(CFG)
    # Td = 600 s after the fan starts: five 2-minute samples hold SP0 = 18 whatever the requests.
    for _ in range(5):
        assert tr.advance(120, True, 9) == 18.0
    seq = [(5, 17.4), (6, 16.8), (3, 16.6), (2, 16.7), (0, 16.8), (4, 16.4), (12, 15.8)]
    for requests, expected in seq:
        assert tr.advance(120, True, requests) == pytest.approx(expected)
    # Fan off: back to SP0, and the delay starts again.
    assert tr.advance(120, False, 12) == 18.0
    assert tr.advance(120, True, 12) == 18.0


def test_trim_respond_nine_minute_ticks_run_whole_periods():
    tr = TrimRespond(CFG)
    assert tr.advance(540, True, 4) == 18.0  # 540 s < Td
    # on 540 -> 1080 s: 480 s after Td = 4 periods of -0.4 (2 requests beyond I)
    assert tr.advance(540, True, 4) == pytest.approx(16.4)
    # +540 s = 4 periods (60 s left over): 3 requests -> -0.2 each
    assert tr.advance(540, True, 3) == pytest.approx(15.6)
    # 60 + 540 = 600 s = 5 periods of trim +0.1
    assert tr.advance(540, True, 0) == pytest.approx(16.1)


# ---------------------------------------------------------------- SAT setpoint (§5.16.2)

def test_occupied_sat_reset_by_outdoor_air():
    assert occupied_sat_c(17.0, 10.0, CFG) == 17.0  # OAT <= OAT_min: T_max
    assert occupied_sat_c(17.0, 15.6, CFG) == 17.0
    assert occupied_sat_c(17.0, 21.1, CFG) == pytest.approx(12.8)  # OAT >= OAT_max: Min_ClgSAT
    assert occupied_sat_c(17.0, 30.0, CFG) == pytest.approx(12.8)
    mid = 0.5 * (15.6 + 21.1)
    assert occupied_sat_c(17.0, mid, CFG) == pytest.approx(0.5 * (17.0 + 12.8))


def test_sat_setpoint_by_mode():
    assert sat_setpoint_c(Mode.OCCUPIED, True, 18.0, 0.0, 22.5, CFG) == 18.0
    assert sat_setpoint_c(Mode.COOLDOWN, True, 18.0, 0.0, 22.5, CFG) == 12.8
    assert sat_setpoint_c(Mode.SETUP, True, 18.0, 0.0, 22.5, CFG) == 12.8
    assert sat_setpoint_c(Mode.WARMUP, True, 18.0, 0.0, 22.5, CFG) == 35.0
    assert sat_setpoint_c(Mode.SETBACK, True, 18.0, 0.0, 22.5, CFG) == 35.0
    # Fan off: the average zone setpoint limited to 21-24 degC.
    assert sat_setpoint_c(Mode.OCCUPIED, False, 18.0, 0.0, 22.5, CFG) == 22.5
    assert sat_setpoint_c(Mode.UNOCCUPIED, False, 18.0, 0.0, 19.0, CFG) == 21.0
    assert sat_setpoint_c(Mode.UNOCCUPIED, False, 18.0, 0.0, 26.0, CFG) == 24.0


# ---------------------------------------------------------------- zone requests (§5.6.8.1)

def test_cooling_requests_hand_computed():
    r = CoolingRequests(CFG)
    t = 0.0
    seq = [
        # (zone temp, cooling setpoint, cooling loop) -> requests
        ((27.5, 24.0, 1.0), 3),  # 3.5 K above > 3 K, held over the 540 s sample >= 120 s
        ((26.5, 24.0, 1.0), 2),  # 2.5 K > 2 K
        ((25.0, 24.0, 0.96), 1),  # loop > 95 %
        ((25.0, 24.0, 0.90), 1),  # hysteresis: stays until below 85 %
        ((24.5, 24.0, 0.84), 0),
        ((24.5, 24.0, 0.90), 0),  # 90 % is not above 95 %: no request on the way up
    ]
    for (temp, csp, loop), expected in seq:
        t += 540
        assert r.requests("z", t, 540, temp, csp, loop) == expected


def test_cooling_requests_short_samples_need_two_minutes():
    r = CoolingRequests(CFG)
    assert r.requests("z", 60, 60, 28.0, 24.0, 0.5) == 0  # 60 s of the condition < 120 s
    assert r.requests("z", 120, 60, 28.0, 24.0, 0.5) == 3  # 120 s


def test_cooling_requests_suppressed_after_setpoint_change():
    r = CoolingRequests(CFG)
    assert r.requests("z", 540, 540, 27.0, 26.7, 0.0) == 0
    # Cooling setpoint 26.7 -> 24.0 at t = 1080: suppressed 2.7 K x 540 s/K = 1458 s (to 2538 s).
    assert r.requests("z", 1080, 540, 27.5, 24.0, 0.0) == 0
    assert r.requests("z", 1620, 540, 27.5, 24.0, 0.0) == 0
    assert r.requests("z", 2160, 540, 27.5, 24.0, 1.0) == 1  # the loop request is not suppressed
    assert r.requests("z", 2700, 540, 27.5, 24.0, 1.0) == 3
    # Suppression is capped at 30 min.
    r2 = CoolingRequests(CFG)
    r2.requests("y", 0, 540, 20.0, 40.0, 0.0)
    assert r2.requests("y", 540, 540, 30.0, 24.0, 0.0) == 0  # 16 K change -> 1800 s
    assert r2.requests("y", 2340, 540, 30.0, 24.0, 0.0) == 3  # 540 + 1800


def test_cooling_loop_signal():
    loop = cooling_loop_signal([25.0, 22.0, 23.0], [21.0, 21.0, 21.0], [24.0, 24.0, 24.0],
                               [900.0, 900.0, 100.0], [100.0, 100.0, 100.0], [1100.0, 1100.0, 1100.0])
    np.testing.assert_allclose(loop, [0.8, 0.0, 0.0])  # the heating half reads 0


# ---------------------------------------------------------------- schedule and optimal start

def test_hours_to_occupancy():
    assert hours_to_occupancy(3.0, 0, CFG) == 3.0  # Monday 03:00
    assert hours_to_occupancy(10.0, 0, CFG) == 0.0
    assert hours_to_occupancy(23.0, 4, CFG) == 7.0  # Friday 23:00 -> Saturday 06:00
    assert hours_to_occupancy(19.0, 5, CFG) == 35.0  # Saturday 19:00 -> Monday 06:00
    assert hours_to_occupancy(5.0, 6, CFG) == 25.0  # Sunday 05:00 -> Monday 06:00


def test_optimal_start_default_then_learned():
    os_ = OptimalStart(CFG)
    assert os_.lead_time_h(20.8, 21.0, 24.0) == (0.0, None)  # within uHigh 0.5 K
    assert os_.lead_time_h(18.0, 21.0, 24.0) == (1.5, "warmup")  # tOptIni before any slope
    # Group mode Monday 04:00: 2 h to occupancy > 1.5 h -> unoccupied; 04:30 -> warm-up.
    assert group_mode(4.0, 0, [(1.5, "warmup")], [18.0], CFG) == Mode.UNOCCUPIED
    assert group_mode(4.5, 0, [(1.5, "warmup")], [18.0], CFG) == Mode.WARMUP
    # Warm-up from 18.0 at 4.5 h to 21.0 at 5.5 h -> 3 K/h.
    os_.observe(4.5, 18.0, Mode.WARMUP, 21.0, 24.0)
    os_.observe(5.0, 19.5, Mode.WARMUP, 21.0, 24.0)
    os_.observe(5.5, 21.0, Mode.WARMUP, 21.0, 24.0)
    assert os_.heating_slopes_k_per_h == [pytest.approx(3.0)]
    os_.observe(5.75, 21.2, Mode.WARMUP, 21.0, 24.0)  # reached: no second run this morning
    os_.observe(6.0, 21.0, Mode.OCCUPIED, 21.0, 24.0)
    assert os_.heating_slopes_k_per_h == [pytest.approx(3.0)]
    assert os_.lead_time_h(18.0, 21.0, 24.0) == (pytest.approx(1.0), "warmup")
    # A morning cut short by occupancy: 1.5 K in 1 h -> 1.5 K/h; mean of (3, 1.5) = 2.25.
    os_.observe(29.0, 17.0, Mode.WARMUP, 21.0, 24.0)
    os_.observe(30.0, 18.5, Mode.OCCUPIED, 21.0, 24.0)
    assert os_.lead_time_h(16.5, 21.0, 24.0) == (pytest.approx(2.0), "warmup")  # 4.5 / 2.25
    assert os_.lead_time_h(10.0, 21.0, 24.0) == (3.0, "warmup")  # capped at tOptMax
    # Only the last nDay = 3 mornings count.
    for day in range(3):
        os_.observe(50.0 + 24 * day, 18.0, Mode.WARMUP, 21.0, 24.0)
        os_.observe(51.0 + 24 * day, 20.0, Mode.OCCUPIED, 21.0, 24.0)
    assert os_.heating_slopes_k_per_h == [pytest.approx(2.0)] * 3


def test_group_mode_latches_and_priorities():
    # Warm-up continues while a zone is still short of its setpoint, though the lead time shrank.
    assert group_mode(5.5, 0, [(0.2, "warmup")], [20.0], CFG, previous=Mode.WARMUP) == Mode.WARMUP
    assert group_mode(5.5, 0, [(0.0, None)], [20.8], CFG, previous=Mode.WARMUP) == Mode.UNOCCUPIED
    # Cool-down wins over warm-up (G36 priority).
    assert group_mode(5.0, 0, [(1.5, "warmup"), (1.5, "cooldown")], [18.0, 26.0], CFG) == Mode.COOLDOWN
    # Setback below the unoccupied heating setpoint, until every zone is 1.1 K above it.
    assert group_mode(1.0, 0, [(1.5, "warmup")], [15.0], CFG) == Mode.SETBACK
    assert group_mode(1.5, 0, [(1.5, "warmup")], [16.2], CFG, previous=Mode.SETBACK) == Mode.SETBACK
    assert group_mode(2.0, 0, [(1.5, "warmup")], [16.8], CFG, previous=Mode.SETBACK) == Mode.UNOCCUPIED
    assert group_mode(12.0, 0, [], [15.0], CFG) == Mode.OCCUPIED


def test_zone_setpoints_by_mode():
    assert zone_setpoints(Mode.OCCUPIED, CFG) == (21.0, 24.0)
    assert zone_setpoints(Mode.WARMUP, CFG) == (21.0, 26.7)
    assert zone_setpoints(Mode.COOLDOWN, CFG) == (15.6, 24.0)
    assert zone_setpoints(Mode.UNOCCUPIED, CFG) == (15.6, 26.7)


def test_config_refuses_inconsistent_parameters():
    with pytest.raises(ValueError, match="sat_min_c"):
        G36Config(sat_min_c=18.0, sat_max_c=13.0)
    with pytest.raises(ValueError, match="trim raises"):
        G36Config(tr_respond_k=0.2)


# ---------------------------------------------------------------- the controller

def _states(temps, cool_sp, flow, hour, weekday=0, oat=25.0):
    n = len(temps)
    s = np.zeros((n, STATE_DIM))
    s[:, STATE_INDEX["zone_air_temp_c"]] = temps
    s[:, STATE_INDEX["heating_setpoint_c"]] = 21.0
    s[:, STATE_INDEX["cooling_setpoint_c"]] = cool_sp
    s[:, STATE_INDEX["supply_airflow_setpoint_cfm"]] = 100.0
    s[:, STATE_INDEX["supply_airflow_max_cfm"]] = 1100.0
    s[:, STATE_INDEX["safe_airflow_floor_cfm"]] = 60.0
    s[:, STATE_INDEX["outdoor_air_temp_c"]] = oat
    s[:, STATE_INDEX["hour"]] = hour
    s[:, STATE_INDEX["weekday"]] = weekday
    return s, np.broadcast_to(np.asarray(flow, dtype=float), (n,))


def _decide(ctl, states_flow, dt_s, **kw):
    states, flow = states_flow
    return ctl.decide(states, dt_s, supply_airflow_cfm=flow, **kw)


def test_controller_occupied_tick_sequence():
    ctl = G36Controller(["a", "b", "c", "d"], {"ahu1": ["a", "b", "c"]})
    # Monday 10:00, OAT 10 degC (SAT = T_max). Zones a, b hot (3 requests each), c at full
    # cooling airflow (1 request): 7 requests - I = 5 beyond -> -0.6 per period.
    hot = _states([27.5, 27.5, 24.5, 22.0], 24.0, [1100.0, 1100.0, 1100.0, 100.0], 10.0, oat=10.0)
    actions, decisions = _decide(ctl, hot, 540.0)
    np.testing.assert_allclose(actions[:, 0], 22.5)
    np.testing.assert_allclose(actions[:, 1], 3.0)
    np.testing.assert_allclose(actions[:, 2], 60.0)  # the ventilation floor
    (d,) = decisions
    assert (d.ahu_id, d.mode, d.requests, d.t_max_c, d.sat_setpoint_c) == ("ahu1", Mode.OCCUPIED, 7, 18.0, 18.0)
    _, (d,) = _decide(ctl, hot, 540.0)  # 480 s past Td: 4 periods x -0.6
    assert d.t_max_c == pytest.approx(15.6)
    assert d.sat_setpoint_c == pytest.approx(15.6)
    # Outdoor air at OAT_max: SAT at Min_ClgSAT whatever T_max.
    _, (d,) = _decide(ctl, _states([24.0] * 4, 24.0, 100.0, 10.5, oat=22.0), 540.0)
    assert d.requests == 0
    assert d.t_max_c == pytest.approx(15.6 + 0.4)  # 4 periods of trim
    assert d.sat_setpoint_c == pytest.approx(12.8)
    # Zone d serves no AHU: its own group, setpoints only.
    assert ctl.modes["zone:d"] == Mode.OCCUPIED


def test_controller_unoccupied_and_warmup():
    ctl = G36Controller(["a"], {"ahu1": ["a"]})
    actions, (d,) = _decide(ctl, _states([19.0], 26.7, 100.0, 2.0, oat=-5.0), 540.0)  # Monday 02:00
    assert d.mode == Mode.UNOCCUPIED
    assert actions[0, 0] == pytest.approx((15.6 + 26.7) / 2)
    assert actions[0, 1] == pytest.approx(26.7 - 15.6)
    assert d.sat_setpoint_c == pytest.approx(21.15)  # fan off: the avg setpoint (within 21-24)
    actions, (d,) = _decide(ctl, _states([19.0], 26.7, 100.0, 4.6, oat=-5.0), 540.0)  # 1.4 h before 06:00
    assert d.mode == Mode.WARMUP
    assert actions[0, 0] - actions[0, 1] / 2 == pytest.approx(21.0)  # occupied heating setpoint
    assert d.sat_setpoint_c == 35.0


def test_controller_refuses_unknown_zones_and_shape():
    with pytest.raises(ValueError, match="unknown zone"):
        G36Controller(["a"], {"ahu1": ["a", "x"]})
    ctl = G36Controller(["a", "b"], {})
    with pytest.raises(ValueError, match="expected 2"):
        ctl.decide(np.zeros((1, STATE_DIM)), 540.0, supply_airflow_cfm=np.zeros(1))
    assert math.isfinite(ctl.config.tr_start_c)


def test_controller_schedule_shift_for_daylight_saving():
    # States stamped 05:30 standard time = 06:30 daylight time: occupied by the building's schedule.
    ctl = G36Controller(["a"], {"ahu1": ["a"]})
    _, (d,) = _decide(ctl, _states([22.0], 24.0, 100.0, 5.5), 540.0, schedule_shift_h=1.0)
    assert d.mode == Mode.OCCUPIED
    # Sunday 23:30 standard = Monday 00:30 daylight: unoccupied, 5.5 h to occupancy.
    ctl = G36Controller(["a"], {"ahu1": ["a"]})
    _, (d,) = _decide(ctl, _states([22.0], 24.0, 100.0, 23.5, weekday=6), 540.0, schedule_shift_h=1.0)
    assert d.mode == Mode.UNOCCUPIED


def test_sat_follows_the_mode_g36_would_run_the_fan_in():
    # Summer night, a zone above the unoccupied cooling setpoint: setup mode. The fan reads off
    # (the model's night cycle starts it only 1 K later): the SAT is Min_ClgSAT already, while
    # trim & respond stays reset at SP0 until the fan runs.
    ctl = G36Controller(["a", "b"], {"ahu1": ["a", "b"]})
    _, (d,) = _decide(ctl, _states([27.0, 25.0], 26.7, 100.0, 1.0, oat=22.0), 540.0, fan_on={"ahu1": False})
    assert d.mode == Mode.SETUP and d.sat_setpoint_c == 12.8 and d.t_max_c == 18.0
    # Unoccupied, fan off: the deadband value; a night-cycle run in unoccupied mode: the occupied law.
    ctl = G36Controller(["a"], {"ahu1": ["a"]})
    _, (d,) = _decide(ctl, _states([22.0], 26.7, 100.0, 1.0, oat=10.0), 540.0, fan_on={"ahu1": False})
    assert d.mode == Mode.UNOCCUPIED and d.sat_setpoint_c == pytest.approx(21.15)
    _, (d,) = _decide(ctl, _states([22.0], 26.7, 100.0, 1.2, oat=10.0), 540.0, fan_on={"ahu1": True})
    assert d.sat_setpoint_c == 18.0
