"""The rule-based controller of algorithm 4 (dissertation ch. 4), vectorized over zones.

Per zone, starting from the setpoints currently in force:
  * seasonal comfort band: summer (June 1 - September 30) 23-26 degC, otherwise 20-23.5 degC;
  * zone air temperature >= band max: heating and cooling setpoints both 1 degC lower;
    zone air temperature < band min: both 1 degC higher;
  * Saturday, Sunday, and 22:00-06:00 every day: setback pair (18.33, 23.33) degC.
The public reference code treats only Sunday as weekend and writes ``range(22, 6)`` (empty),
skipping the night setback; both are done correctly here.

The pair keeps at least the site's deadband (a narrow pair in summer makes the reheat coils
fight cold supply air). Airflow rule: ``"hold"`` keeps the box's current VAV minimum (raised to
the safe floor if it is below); ``"safe_floor"`` sets it to the safe floor (10 L/s per design
occupant, the reduced-minimum practice of ASHRAE Guideline 36).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from policies.features import (DEFAULT_SUMMER_MONTHS, STATE_INDEX, SUMMER_BAND_C, WINTER_BAND_C,  # noqa: F401
                               normalize_actions, seasonal_band_c)

SETBACK_PAIR_C = (18.33, 23.33)
NUDGE_C = 1.0


@dataclass(frozen=True)
class RBCConfig:
    min_deadband_c: float = 3.0  # the model's own 21/24 degC split
    airflow_mode: Literal["hold", "safe_floor"] = "hold"
    summer_months: tuple[int, ...] = DEFAULT_SUMMER_MONTHS


def is_setback_time(hour: np.ndarray, weekday: np.ndarray) -> np.ndarray:
    """Saturday/Sunday (weekday 5, 6) or 22:00-06:00."""
    return (weekday >= 5) | (hour >= 22.0) | (hour < 6.0)


def rbc_actions(states_raw: np.ndarray, config: RBCConfig = RBCConfig()) -> np.ndarray:
    """Algorithm 4 on raw (un-normalized) states (N, STATE_DIM) -> physical actions (N, 3).

    Columns of the result: zone_temp_setpoint_c, deadband_c, supply_airflow_setpoint_cfm.
    """
    s = np.atleast_2d(np.asarray(states_raw, dtype=np.float64))
    iat = s[:, STATE_INDEX["zone_air_temp_c"]]
    heat = s[:, STATE_INDEX["heating_setpoint_c"]].copy()
    cool = s[:, STATE_INDEX["cooling_setpoint_c"]].copy()
    hour = s[:, STATE_INDEX["hour"]]
    weekday = s[:, STATE_INDEX["weekday"]]
    month = s[:, STATE_INDEX["month"]]

    band_lo, band_hi = seasonal_band_c(month, config.summer_months)

    too_warm = iat >= band_hi
    too_cold = iat < band_lo
    heat = heat - NUDGE_C * too_warm + NUDGE_C * too_cold
    cool = cool - NUDGE_C * too_warm + NUDGE_C * too_cold

    setback = is_setback_time(hour, weekday)
    heat = np.where(setback, SETBACK_PAIR_C[0], heat)
    cool = np.where(setback, SETBACK_PAIR_C[1], cool)

    centre = 0.5 * (heat + cool)
    deadband = np.maximum(cool - heat, config.min_deadband_c)

    floor = s[:, STATE_INDEX["safe_airflow_floor_cfm"]]
    if config.airflow_mode == "safe_floor":
        airflow = floor.copy()
    else:
        airflow = np.maximum(s[:, STATE_INDEX["supply_airflow_setpoint_cfm"]], floor)
    return np.stack([centre, deadband, airflow], axis=1)


def rbc_actions_normalized(states_raw: np.ndarray, config: RBCConfig = RBCConfig()) -> np.ndarray:
    """Algorithm 4 in the policies' [-1, 1] action space (what RUBICON regularizes toward)."""
    s = np.atleast_2d(np.asarray(states_raw, dtype=np.float64))
    return normalize_actions(rbc_actions(s, config), s)


# The rules a site can fall back to, by the controller name the service and the bench use. A
# learned policy that needs a base rule (RUBICON's regularization target) records the name in its
# bundle; adding a rule (e.g. g36) is one entry here.
BASE_RULES: dict[str, RBCConfig] = {
    "rbc": RBCConfig(airflow_mode="hold"),
    "rbc_min_airflow": RBCConfig(airflow_mode="safe_floor"),
}


# Every rule a site can fall back to (service.site fallback_controller) and so a residual policy's
# base: the two of algorithm 4 above, and Guideline 36 (policies.g36; a stateful controller whose
# zone actions the export replays over the logged ticks, service.learning.export).
SITE_RULES: tuple[str, ...] = (*BASE_RULES, "g36")


def base_rule_config(name: str, *, min_deadband_c: float | None = None,
                     summer_months: tuple[int, ...] | None = None) -> RBCConfig:
    """The named base rule's config (site deadband / summer months applied when given)."""
    if name not in BASE_RULES:
        raise ValueError(f"unknown base rule {name!r}; one of {sorted(BASE_RULES)}")
    cfg = BASE_RULES[name]
    return RBCConfig(min_deadband_c=cfg.min_deadband_c if min_deadband_c is None else min_deadband_c,
                     airflow_mode=cfg.airflow_mode,
                     summer_months=cfg.summer_months if summer_months is None else tuple(summer_months))



class RuleTrack:
    """Algorithm 4 as it runs alone: each zone's pair (and held VAV minimum) taken from the rule's
    own last command instead of the setpoints in force - the decision-time base of a residual policy.

    The rule nudges the pair in force, i.e. it integrates its past commands. Under a residual
    policy the pair in force is base + correction, so a rule fed the pair in force integrates every
    correction: a correction d adds d to every later base, and a deadband correction is one-sided
    (the rule widens a pair but never narrows it below the site's deadband), so zero-mean fit noise
    alone drifts the deadband wider. Measured (1 June day, BC of a noisy rbc_min_airflow history):
    -8.5 % energy, tdis 1.11 vs 0.59 K.h/zone with the pair in force as the base. Tracked, the
    base is what the site's rule would command had it been in charge, and a correction stays a
    bounded offset from it. A zone without a command of the rule one tick back (first tick, a
    restart, a gap, a degraded tick) starts from the setpoints in force, as the rule itself does.
    """

    def __init__(self, config: RBCConfig, tick_s: float):
        self.config = config
        self.tick_s = float(tick_s)
        self._last: dict[str, tuple[object, float, float, float]] = {}  # zone -> (ts, heat, cool, airflow)

    def actions(self, ts, zone_ids, states_raw: np.ndarray) -> np.ndarray:
        """Physical actions (N, 3) of the tracked rule for ``zone_ids`` at ``ts`` (once per tick)."""
        s = np.array(np.atleast_2d(states_raw), dtype=np.float64)
        ih, ic, ia = (STATE_INDEX[k] for k in ("heating_setpoint_c", "cooling_setpoint_c",
                                               "supply_airflow_setpoint_cfm"))
        for k, z in enumerate(zone_ids):
            prev = self._last.get(z)
            if prev is not None and 0.0 < (ts - prev[0]).total_seconds() <= 1.5 * self.tick_s:
                s[k, ih], s[k, ic], s[k, ia] = prev[1], prev[2], prev[3]
        a = rbc_actions(s, self.config)
        for k, z in enumerate(zone_ids):
            if np.all(np.isfinite(a[k])):
                self._last[z] = (ts, a[k, 0] - a[k, 1] / 2.0, a[k, 0] + a[k, 1] / 2.0, a[k, 2])
            else:
                self._last.pop(z, None)
        return a
