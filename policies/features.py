"""The observation and action spec shared by the tick, the replay store, export and the RL code.

A state is one zone at one tick, as raw physical values (units in the names); the RL code
normalizes it with statistics saved in the policy bundle. The RBC of algorithm 4 reads the
raw calendar and temperature features directly, which is why they stay un-normalized here.

An action is a zone temperature setpoint with its heating/cooling deadband, and the VAV
minimum (supply-airflow setpoint). Policies work in [-1, 1]; :func:`normalize_actions` and
:func:`denormalize_actions` map between that and physical units with fixed, documented ranges
(airflow is a fraction of the zone's maximum, so one policy serves zones of different sizes).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import numpy as np

STATE_FEATURES: tuple[tuple[str, str], ...] = (
    ("zone_air_temp_c", "degC"),
    ("zone_rh_pct", "%"),
    ("supply_airflow_cfm", "cfm"),
    ("supply_air_temp_c", "degC"),
    ("outdoor_air_temp_c", "degC"),
    ("outdoor_rh_pct", "%"),
    ("heating_setpoint_c", "degC"),
    ("cooling_setpoint_c", "degC"),
    ("supply_airflow_setpoint_cfm", "cfm"),
    ("occupancy_people", "people"),
    ("comfort_index", "PMV"),
    ("hour", "h"),  # 0..24, fractional
    ("weekday", "0=Mon..6=Sun"),
    ("month", "1..12"),
    ("hour_sin", "1"),
    ("hour_cos", "1"),
    ("safe_airflow_floor_cfm", "cfm"),
    ("supply_airflow_max_cfm", "cfm"),
)
STATE_NAMES: tuple[str, ...] = tuple(n for n, _ in STATE_FEATURES)
STATE_INDEX: dict[str, int] = {n: i for i, n in enumerate(STATE_NAMES)}
STATE_DIM = len(STATE_NAMES)

ACTION_FEATURES: tuple[tuple[str, str], ...] = (
    ("zone_temp_setpoint_c", "degC"),
    ("deadband_c", "degC"),
    ("supply_airflow_setpoint_cfm", "cfm"),
)
ACTION_NAMES: tuple[str, ...] = tuple(n for n, _ in ACTION_FEATURES)
ACTION_DIM = len(ACTION_NAMES)

# Fixed normalization ranges: [-1, 1] <-> physical. Airflow is relative to the zone maximum.
TEMP_SETPOINT_RANGE_C = (15.0, 30.0)
DEADBAND_RANGE_C = (1.0, 12.0)
AIRFLOW_FRACTION_RANGE = (0.0, 1.0)


@dataclass(frozen=True, slots=True)
class FeatureSpec:
    """What a dataset or bundle was built with; compared on load."""

    state_names: tuple[str, ...] = STATE_NAMES
    action_names: tuple[str, ...] = ACTION_NAMES
    temp_setpoint_range_c: tuple[float, float] = TEMP_SETPOINT_RANGE_C
    deadband_range_c: tuple[float, float] = DEADBAND_RANGE_C
    airflow_fraction_range: tuple[float, float] = AIRFLOW_FRACTION_RANGE

    def to_dict(self) -> dict:
        return {
            "state_features": [{"name": n, "unit": u} for n, u in STATE_FEATURES],
            "action_features": [{"name": n, "unit": u} for n, u in ACTION_FEATURES],
            "action_normalization": {
                "zone_temp_setpoint_c": list(self.temp_setpoint_range_c),
                "deadband_c": list(self.deadband_range_c),
                "supply_airflow_setpoint_cfm": "fraction of supply_airflow_max_cfm in "
                + str(list(self.airflow_fraction_range)),
            },
        }


def calendar_features(ts: datetime) -> tuple[float, float, float, float, float]:
    """(hour, weekday, month, hour_sin, hour_cos) of a site-local timestamp."""
    hour = ts.hour + ts.minute / 60.0 + ts.second / 3600.0
    ang = 2.0 * np.pi * hour / 24.0
    return hour, float(ts.weekday()), float(ts.month), float(np.sin(ang)), float(np.cos(ang))


def _to_unit(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return 2.0 * (x - lo) / (hi - lo) - 1.0


def _from_unit(u: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return lo + (np.clip(u, -1.0, 1.0) + 1.0) * 0.5 * (hi - lo)


def normalize_actions(actions_raw: np.ndarray, supply_airflow_max_cfm: np.ndarray) -> np.ndarray:
    """Physical (N, 3) actions -> [-1, 1]. Values outside the ranges map outside [-1, 1]."""
    a = np.asarray(actions_raw, dtype=np.float64)
    out = np.empty_like(a)
    out[:, 0] = _to_unit(a[:, 0], *TEMP_SETPOINT_RANGE_C)
    out[:, 1] = _to_unit(a[:, 1], *DEADBAND_RANGE_C)
    frac = a[:, 2] / np.maximum(np.asarray(supply_airflow_max_cfm, dtype=np.float64), 1e-9)
    out[:, 2] = _to_unit(frac, *AIRFLOW_FRACTION_RANGE)
    return out


def denormalize_actions(actions_unit: np.ndarray, supply_airflow_max_cfm: np.ndarray) -> np.ndarray:
    """[-1, 1] (N, 3) actions -> physical units (clipped to the ranges; the guard does the rest)."""
    u = np.asarray(actions_unit, dtype=np.float64)
    out = np.empty_like(u)
    out[:, 0] = _from_unit(u[:, 0], *TEMP_SETPOINT_RANGE_C)
    out[:, 1] = _from_unit(u[:, 1], *DEADBAND_RANGE_C)
    out[:, 2] = _from_unit(u[:, 2], *AIRFLOW_FRACTION_RANGE) * np.asarray(supply_airflow_max_cfm, dtype=np.float64)
    return out


# The zone readings that go into a state as they are (the rest comes from the site and the clock).
READING_FIELDS: tuple[str, ...] = (
    "zone_air_temp_c", "zone_rh_pct", "supply_airflow_cfm", "supply_air_temp_c", "occupancy_people",
    "heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm",
)


def build_states(col: dict[str, np.ndarray], outdoor_air_temp_c: float, outdoor_rh_pct: float,
                 comfort_index: np.ndarray, ts: datetime, safe_floor_cfm: np.ndarray,
                 supply_airflow_max_cfm: np.ndarray) -> np.ndarray:
    """Raw state vectors (policies.features.STATE_NAMES) of every zone at one tick."""
    n = len(comfort_index)
    hour, weekday, month, hsin, hcos = calendar_features(ts)
    states = np.full((n, STATE_DIM), np.nan)
    for f in READING_FIELDS:
        states[:, STATE_INDEX[f]] = col[f]
    states[:, STATE_INDEX["outdoor_air_temp_c"]] = outdoor_air_temp_c
    states[:, STATE_INDEX["outdoor_rh_pct"]] = outdoor_rh_pct
    states[:, STATE_INDEX["comfort_index"]] = comfort_index
    states[:, STATE_INDEX["hour"]] = hour
    states[:, STATE_INDEX["weekday"]] = weekday
    states[:, STATE_INDEX["month"]] = month
    states[:, STATE_INDEX["hour_sin"]] = hsin
    states[:, STATE_INDEX["hour_cos"]] = hcos
    states[:, STATE_INDEX["safe_airflow_floor_cfm"]] = safe_floor_cfm
    states[:, STATE_INDEX["supply_airflow_max_cfm"]] = supply_airflow_max_cfm
    return states
