"""Algorithm 4, written correctly: Saturday and Sunday, and 22:00-06:00, are setback."""

from __future__ import annotations

from datetime import datetime

import numpy as np
import pytest

from policies.features import STATE_DIM, STATE_INDEX, calendar_features
from policies.rbc import RBCConfig, rbc_actions, rbc_actions_normalized


def state(ts: datetime, iat: float, heat=21.0, cool=24.0, airflow=300.0, floor=100.0, maxflow=1000.0):
    s = np.zeros(STATE_DIM)
    hour, wd, month, hs, hc = calendar_features(ts)
    vals = dict(zone_air_temp_c=iat, heating_setpoint_c=heat, cooling_setpoint_c=cool,
                supply_airflow_setpoint_cfm=airflow, hour=hour, weekday=wd, month=month,
                hour_sin=hs, hour_cos=hc, safe_airflow_floor_cfm=floor, supply_airflow_max_cfm=maxflow)
    for k, v in vals.items():
        s[STATE_INDEX[k]] = v
    return s


def pair(action):
    centre, db, _ = action
    return round(centre - db / 2, 4), round(centre + db / 2, 4)


@pytest.mark.parametrize("ts", [datetime(2006, 1, 7, 12), datetime(2006, 1, 8, 12),  # Sat, Sun
                                datetime(2006, 1, 9, 22, 30), datetime(2006, 1, 10, 3), datetime(2006, 1, 10, 5, 59)])
def test_setback_weekend_and_night(ts):
    a = rbc_actions(state(ts, 21.0))[0]
    assert pair(a) == (18.33, 23.33)


def test_weekday_occupied_nudges_from_current_setpoints():
    wed = datetime(2006, 1, 11, 10)  # winter band 20-23.5
    assert pair(rbc_actions(state(wed, 19.0))[0]) == (22.0, 25.0)  # too cold: both +1
    assert pair(rbc_actions(state(wed, 24.0))[0]) == (20.0, 23.0)  # too warm: both -1
    assert pair(rbc_actions(state(wed, 22.0))[0]) == (21.0, 24.0)  # in band: unchanged
    july = datetime(2006, 7, 12, 10)  # summer band 23-26
    assert pair(rbc_actions(state(july, 22.0))[0]) == (22.0, 25.0)
    assert pair(rbc_actions(state(july, 26.0))[0]) == (20.0, 23.0)  # >= max: lower


def test_deadband_never_narrower_than_the_site_minimum():
    wed = datetime(2006, 1, 11, 10)
    a = rbc_actions(state(wed, 22.0, heat=22.0, cool=23.0), RBCConfig(min_deadband_c=3.0))[0]
    assert a[1] == 3.0 and a[0] == 22.5


def test_airflow_rules():
    wed = datetime(2006, 1, 11, 10)
    s = state(wed, 22.0, airflow=300.0, floor=120.0)
    assert rbc_actions(s, RBCConfig(airflow_mode="hold"))[0][2] == 300.0
    assert rbc_actions(s, RBCConfig(airflow_mode="safe_floor"))[0][2] == 120.0
    low = state(wed, 22.0, airflow=50.0, floor=120.0)
    assert rbc_actions(low, RBCConfig(airflow_mode="hold"))[0][2] == 120.0


def test_vectorized_and_normalized():
    rows = np.stack([state(datetime(2006, 1, 11, h), 22.0) for h in range(24)])
    a = rbc_actions(rows)
    assert a.shape == (24, 3)
    u = rbc_actions_normalized(rows)
    assert np.all(np.abs(u) <= 1.0 + 1e-9)
