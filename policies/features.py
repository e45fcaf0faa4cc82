"""The observation and action spec shared by the tick, the replay store, export and the RL code.

Spec ``regula-state/3`` (:data:`SPEC_NAME`). Bundles and datasets record the spec they were built
with and are refused when it differs (``regula-state/2`` had no comfort band in the policy input;
``regula-state/1`` held the setpoints in force in it, see below).

State
-----
A state is one zone at one tick, as raw physical values (units in the names). It has two parts:

* the **policy input** (:data:`INPUT_NAMES`): what a controller legitimately knows before it
  decides - the zone's readings, their recent trend, the occupancy the zone reports and how long
  it has been occupied, the weather and its trend, the calendar, the seasonal comfort band the site
  is judged on at this tick, and the zone's fixed airflow limits. The RL code sees these columns only (:func:`policy_inputs`), normalized with
  statistics saved in the policy bundle.
* the **context** (:data:`CONTEXT_NAMES`): the setpoints in force and the zone's safe action box.
  No network ever reads them. The setpoints in force are the command decided one tick earlier:
  as a policy input they are an echo of the decision (98 % of logged native actions equal them;
  in closed loop the input is the policy's own last output, so a learner copies its input and its
  errors compound - causal confusion, de Haan et al. 2019). They stay in the record because the
  rule of algorithm 4 is defined on them (it nudges the pair in force) and RUBICON needs that
  rule's action for every stored state. The box columns let any stored state be mapped between
  physical actions and the policies' [-1, 1] without the site file.

For the same reason the measured supply airflow and discharge temperature are not in the state
(at low load the box delivers exactly its VAV minimum, the previous command; the discharge
temperature is the reheat's answer to the previous heating setpoint); they stay in the
observations table. ``comfort_index`` keeps its small air-speed term (from delivered airflow).

History features come from :class:`StateBuilder`, the one stateful piece (one per control loop):

* ``zone_air_temp_trend_c_per_h``: (T_now - T_then) / dt over the last :data:`ZONE_TREND_MINUTES`
  (the oldest finite reading of the zone inside that window, at least one tick back);
* ``outdoor_air_temp_trend_c_per_h``: the same over :data:`OUTDOOR_TREND_MINUTES`;
* ``occupied_hours``: hours since the zone's reported occupancy last went from 0 to > 0
  (0 while unoccupied). The next occupied period is not a feature: for a building's weekly
  schedule the calendar columns carry it.

The seasonal band (``comfort_band_low_c`` / ``comfort_band_high_c``, :func:`seasonal_band_c`: summer
23-26 degC in the site's ``summer_months``, otherwise 20-23.5 degC - algorithm 4's band, the one the
band reward term and the KPIs' tdis use) is a function of the month and the site file, so it is no
echo of any decision. It is in the input because the reward changes with it as a step on the
switch dates: from the month alone a network must learn that step from the few days around each
switch, and on unseen weather an offline policy trained on the raw month carried July's
band-top cooling into May and October (issue #15, docs/bench/control-wide-year-s0.json: warm tdis
187 K.h/zone in Apr-Jun against the rule's 28).

With no history (the first tick of a run, or after a restart whose stored history is shorter
than the window) a trend is 0.0 and ``occupied_hours`` counts from the first occupied tick it has
seen - never NaN into a policy. After a restart the loop feeds the builder the stored
observations of the last :data:`REBUILD_HOURS` hours (:meth:`StateBuilder.build` in order), so
the first ticks after a restart have the same state as an uninterrupted run.

Action
------
A zone temperature setpoint (centre) with its heating/cooling deadband, and the VAV minimum
(supply-airflow setpoint). Policies work in [-1, 1] and the box is **exactly what the guard
accepts** for that zone (policies.guard.SafetyGuard): the deadband between the guard's bounds
``[deadband_min_c, deadband_max_c]``; the centre between ``setpoint_min_c + deadband / 2`` and
``setpoint_max_c - deadband / 2`` (so heating >= min and cooling <= max for every output); the VAV
minimum between the zone's safe airflow floor and its box maximum. A policy output is therefore
never clamped for being out of range (the guard's rate limits may still act).
:func:`normalize_actions` / :func:`denormalize_actions` map with the box read from the state.

Action modes
------------
A bundle records its ``action_mode`` (:data:`ACTION_MODES`):

* ``absolute``: the policy's [-1, 1] output is the command, mapped onto the safe box as above;
* ``residual``: the policy's [-1, 1] output is a bounded **correction** to a named base rule's
  command (the site's fallback: ``rbc``, ``rbc_min_airflow`` or ``g36``, recorded in the bundle as
  ``base_rule``). Each dimension's correction is at most :data:`RESIDUAL_BOUNDS` (centre +/- 1.5 K,
  deadband +/- 1 K, VAV minimum +/- 25 % of the zone's range from its safe floor to its box
  maximum); the sum base + correction is then placed in the safe box (deadband first, then the
  centre within the box of that deadband, then the airflow), so a residual command is never
  clamped for range either (:func:`residual_to_physical`). The base rule's command is computed at
  decision time from the state and its context (the rule is not learned): g36's zone actions of
  the tick, or algorithm 4 as it runs alone (policies.rbc.RuleTrack: from its own last command,
  since from the setpoints in force it would integrate every correction). Training targets are
  the logged action minus the base rule's action at the logged state (:func:`residual_targets`;
  service.learning.export records it), clipped to the bounds. Under g36 the AHU supply-air
  temperature stays the rule's: a residual policy decides the zones only.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Iterable, Mapping, Sequence

import numpy as np

SPEC_NAME = "regula-state/3"

INPUT_FEATURES: tuple[tuple[str, str], ...] = (
    ("zone_air_temp_c", "degC"),
    ("zone_air_temp_trend_c_per_h", "degC/h"),
    ("zone_rh_pct", "%"),
    ("comfort_index", "PMV"),
    ("occupancy_people", "people"),
    ("occupied_hours", "h"),  # since the zone's occupancy began; 0 while unoccupied
    ("outdoor_air_temp_c", "degC"),
    ("outdoor_air_temp_trend_c_per_h", "degC/h"),
    ("outdoor_rh_pct", "%"),
    ("hour", "h"),  # 0..24, fractional
    ("weekday", "0=Mon..6=Sun"),
    ("month", "1..12"),
    ("comfort_band_low_c", "degC"),  # the seasonal band in force (seasonal_band_c)
    ("comfort_band_high_c", "degC"),
    ("hour_sin", "1"),
    ("hour_cos", "1"),
    ("safe_airflow_floor_cfm", "cfm"),
    ("supply_airflow_max_cfm", "cfm"),
)
CONTEXT_FEATURES: tuple[tuple[str, str], ...] = (
    ("heating_setpoint_c", "degC"),  # in force (the previous command): the rule's input, never a policy's
    ("cooling_setpoint_c", "degC"),
    ("supply_airflow_setpoint_cfm", "cfm"),
    ("setpoint_min_c", "degC"),  # the zone's bounds (site file)
    ("setpoint_max_c", "degC"),
    ("deadband_min_c", "degC"),  # the guard's deadband bounds for this zone
    ("deadband_max_c", "degC"),
)
STATE_FEATURES: tuple[tuple[str, str], ...] = INPUT_FEATURES + CONTEXT_FEATURES
STATE_NAMES: tuple[str, ...] = tuple(n for n, _ in STATE_FEATURES)
STATE_INDEX: dict[str, int] = {n: i for i, n in enumerate(STATE_NAMES)}
STATE_DIM = len(STATE_NAMES)
INPUT_NAMES: tuple[str, ...] = tuple(n for n, _ in INPUT_FEATURES)
CONTEXT_NAMES: tuple[str, ...] = tuple(n for n, _ in CONTEXT_FEATURES)
INPUT_INDEX: np.ndarray = np.array([STATE_INDEX[n] for n in INPUT_NAMES], dtype=np.intp)
INPUT_DIM = len(INPUT_NAMES)

ACTION_FEATURES: tuple[tuple[str, str], ...] = (
    ("zone_temp_setpoint_c", "degC"),
    ("deadband_c", "degC"),
    ("supply_airflow_setpoint_cfm", "cfm"),
)
ACTION_NAMES: tuple[str, ...] = tuple(n for n, _ in ACTION_FEATURES)
ACTION_DIM = len(ACTION_NAMES)

# Algorithm 4's seasonal comfort band (the rule, the reward's band term and the KPIs' tdis).
SUMMER_BAND_C = (23.0, 26.0)
WINTER_BAND_C = (20.0, 23.5)
DEFAULT_SUMMER_MONTHS: tuple[int, ...] = (6, 7, 8, 9)  # June 1 - September 30 (service.site's default)


def seasonal_band_c(month, summer_months: Sequence[int] = DEFAULT_SUMMER_MONTHS) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) degC of the seasonal band for each month (1..12; a non-finite month gives NaN)."""
    m = np.asarray(month, dtype=np.float64)
    finite = np.isfinite(m)
    mi = np.where(finite, np.rint(m), 0).astype(int)
    # a month -> summer table (index 0: not a month) instead of np.isin: the same answer, a gather
    table = np.zeros(13, dtype=bool)
    table[[k for k in summer_months if 1 <= int(k) <= 12]] = True
    summer = table[np.where((mi >= 1) & (mi <= 12), mi, 0)]
    lo, hi = band_limits_c(summer)
    return np.where(finite, lo, np.nan), np.where(finite, hi, np.nan)


def band_limits_c(summer) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) degC of the band in force where ``summer`` (a bool or array of them) holds."""
    return np.where(summer, SUMMER_BAND_C[0], WINTER_BAND_C[0]), np.where(summer, SUMMER_BAND_C[1], WINTER_BAND_C[1])


ZONE_TREND_MINUTES = 27.0  # three 9-minute ticks
OUTDOOR_TREND_MINUTES = 60.0
REBUILD_HOURS = 24.0  # stored history fed to the builder after a restart (covers a day's occupancy)

ACTION_BOX = {
    "zone_temp_setpoint_c": "[setpoint_min_c + deadband_c / 2, setpoint_max_c - deadband_c / 2]",
    "deadband_c": "[deadband_min_c, deadband_max_c]",
    "supply_airflow_setpoint_cfm": "[safe_airflow_floor_cfm, supply_airflow_max_cfm]",
}


ACTION_MODE_ABSOLUTE = "absolute"
ACTION_MODE_RESIDUAL = "residual"
ACTION_MODES: tuple[str, ...] = (ACTION_MODE_ABSOLUTE, ACTION_MODE_RESIDUAL)
# Largest correction a residual policy adds to its base rule, per action dimension: degC for the
# centre and the deadband; for the VAV minimum a share of the zone's range (box maximum - safe
# floor). 1.5 K covers the centre moves of an operator's afternoon or of the commissioning
# excitation (+/- 1 K, service.sim.explore) with margin; the deadband's +/- 1 K is the excitation's.
RESIDUAL_BOUNDS: dict[str, float] = {
    "zone_temp_setpoint_c": 1.5,
    "deadband_c": 1.0,
    "supply_airflow_setpoint_cfm": 0.25,
}


class SpecError(ValueError):
    """A dataset, bundle or stored row was built with another feature/action spec."""


@dataclass(frozen=True, slots=True)
class FeatureSpec:
    """What a dataset or bundle was built with; compared on load."""

    name: str = SPEC_NAME
    state_names: tuple[str, ...] = STATE_NAMES
    input_names: tuple[str, ...] = INPUT_NAMES
    action_names: tuple[str, ...] = ACTION_NAMES

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "state_features": [{"name": n, "unit": u} for n, u in STATE_FEATURES],
            "policy_input": list(self.input_names),
            "action_features": [{"name": n, "unit": u} for n, u in ACTION_FEATURES],
            "action_normalization": {"method": "[-1, 1] <-> the zone's safe box, read from the state",
                                     "box": dict(ACTION_BOX)},
        }


def spec_name(spec: Mapping | None) -> str:
    """The name a recorded spec was built with (specs before ``regula-state/2`` carried none)."""
    if not isinstance(spec, Mapping):
        return "none recorded"
    return str(spec.get("name") or "regula-state/1 (unnamed: policy input with the setpoints in force)")


def check_spec_dict(spec: Mapping | None, what: str) -> None:
    """Raise :class:`SpecError` naming both specs unless ``spec`` is this build's."""
    import json

    current = FeatureSpec().to_dict()
    if json.dumps(spec, sort_keys=True) != json.dumps(current, sort_keys=True):
        raise SpecError(f"{what} was built with feature spec {spec_name(spec)!r}; this build uses {SPEC_NAME!r} "
                        f"(policies.features). Regenerate/re-export the data and retrain.")


def calendar_features(ts: datetime) -> tuple[float, float, float, float, float]:
    """(hour, weekday, month, hour_sin, hour_cos) of a site-local timestamp."""
    hour = ts.hour + ts.minute / 60.0 + ts.second / 3600.0
    ang = 2.0 * np.pi * hour / 24.0
    return hour, float(ts.weekday()), float(ts.month), float(np.sin(ang)), float(np.cos(ang))


def policy_inputs(states_raw: np.ndarray) -> np.ndarray:
    """(N, STATE_DIM) full states -> (N, INPUT_DIM) policy inputs; (N, INPUT_DIM) passes through."""
    s = np.asarray(states_raw)
    if s.ndim == 1:
        s = s[None, :]
    if s.shape[1] == STATE_DIM:
        return s[:, INPUT_INDEX]
    if s.shape[1] == INPUT_DIM:
        return s
    raise SpecError(f"states must have {STATE_DIM} ({SPEC_NAME} state) or {INPUT_DIM} (policy input) columns, "
                    f"got {s.shape[1]}")


# ----------------------------------------------------------------------------------- actions


def action_box(states_raw: np.ndarray) -> dict[str, np.ndarray]:
    """Per-row bounds of the safe box, from the context and airflow columns of full states."""
    s = np.atleast_2d(np.asarray(states_raw, dtype=np.float64))
    if s.shape[1] != STATE_DIM:
        raise SpecError(f"the action box needs full {SPEC_NAME} states ({STATE_DIM} columns), got {s.shape[1]}")
    col = lambda n: s[:, STATE_INDEX[n]]  # noqa: E731
    return {"sp_min": col("setpoint_min_c"), "sp_max": col("setpoint_max_c"), "db_min": col("deadband_min_c"),
            "db_max": col("deadband_max_c"), "flow_min": col("safe_airflow_floor_cfm"),
            "flow_max": col("supply_airflow_max_cfm")}


def _to_unit(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    width = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(width > 1e-9, 2.0 * (x - lo) / np.where(width > 1e-9, width, 1.0) - 1.0, 0.0)
    return u


def _from_unit(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return lo + (np.clip(u, -1.0, 1.0) + 1.0) * 0.5 * (hi - lo)


def normalize_actions(actions_raw: np.ndarray, states_raw: np.ndarray) -> np.ndarray:
    """Physical (N, 3) actions -> [-1, 1] in each row's safe box. Values outside the box map outside
    [-1, 1] (the centre relative to the box of the action's own deadband)."""
    a = np.atleast_2d(np.asarray(actions_raw, dtype=np.float64))
    b = action_box(states_raw)
    out = np.empty_like(a)
    out[:, 1] = _to_unit(a[:, 1], b["db_min"], b["db_max"])
    db = a[:, 1]
    out[:, 0] = _to_unit(a[:, 0], b["sp_min"] + db / 2.0, b["sp_max"] - db / 2.0)
    out[:, 2] = _to_unit(a[:, 2], b["flow_min"], b["flow_max"])
    return out


def denormalize_actions(actions_unit: np.ndarray, states_raw: np.ndarray) -> np.ndarray:
    """[-1, 1] (N, 3) actions -> physical units inside each row's safe box (inputs clipped to [-1, 1])."""
    u = np.atleast_2d(np.asarray(actions_unit, dtype=np.float64))
    b = action_box(states_raw)
    out = np.empty_like(u)
    db = _from_unit(u[:, 1], b["db_min"], b["db_max"])
    out[:, 1] = db
    out[:, 0] = _from_unit(u[:, 0], b["sp_min"] + db / 2.0, b["sp_max"] - db / 2.0)
    out[:, 2] = _from_unit(u[:, 2], b["flow_min"], b["flow_max"])
    return out


def residual_half_widths(states_raw: np.ndarray, bounds: Mapping[str, float] | None = None) -> np.ndarray:
    """(N, 3) physical size of a full correction (+/- 1) for each row: degC, degC, cfm."""
    b = action_box(states_raw)
    r = dict(RESIDUAL_BOUNDS if bounds is None else bounds)
    n = len(b["sp_min"])
    out = np.empty((n, ACTION_DIM))
    out[:, 0] = float(r["zone_temp_setpoint_c"])
    out[:, 1] = float(r["deadband_c"])
    out[:, 2] = float(r["supply_airflow_setpoint_cfm"]) * np.maximum(b["flow_max"] - b["flow_min"], 0.0)
    return out


def place_in_box(actions_raw: np.ndarray, states_raw: np.ndarray) -> np.ndarray:
    """Physical (N, 3) actions moved into each row's safe box: the deadband into its bounds, then the
    centre into the box of that deadband, then the airflow (what the guard accepts, unclamped)."""
    a = np.array(np.atleast_2d(actions_raw), dtype=np.float64)
    b = action_box(states_raw)
    db = np.clip(a[:, 1], b["db_min"], b["db_max"])
    a[:, 1] = db
    a[:, 0] = np.clip(a[:, 0], b["sp_min"] + db / 2.0, b["sp_max"] - db / 2.0)
    a[:, 2] = np.clip(a[:, 2], b["flow_min"], b["flow_max"])
    return a


def residual_to_physical(correction_unit: np.ndarray, base_raw: np.ndarray, states_raw: np.ndarray,
                         bounds: Mapping[str, float] | None = None) -> np.ndarray:
    """A residual policy's command: base rule's physical action + correction (in [-1, 1], scaled
    by :data:`RESIDUAL_BOUNDS`), placed in the safe box (:func:`place_in_box`)."""
    u = np.clip(np.atleast_2d(np.asarray(correction_unit, dtype=np.float64)), -1.0, 1.0)
    base = np.atleast_2d(np.asarray(base_raw, dtype=np.float64))
    return place_in_box(base + u * residual_half_widths(states_raw, bounds), states_raw)


def residual_targets(actions_raw: np.ndarray, base_raw: np.ndarray, states_raw: np.ndarray,
                     bounds: Mapping[str, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(corrections in [-1, 1] (N, 3), per-row flag: a dimension needed more than the bound): the
    logged action minus the base rule's at the logged state, in units of the bounds."""
    a = np.atleast_2d(np.asarray(actions_raw, dtype=np.float64))
    base = np.atleast_2d(np.asarray(base_raw, dtype=np.float64))
    half = residual_half_widths(states_raw, bounds)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(half > 1e-9, (a - base) / np.where(half > 1e-9, half, 1.0), 0.0)
    clipped = (np.abs(u) > 1.0 + 1e-6).any(axis=1)
    return np.clip(u, -1.0, 1.0), clipped


# The zone readings every tick validates and stores (the loop's required fields).
READING_FIELDS: tuple[str, ...] = (
    "zone_air_temp_c", "zone_rh_pct", "supply_airflow_cfm", "supply_air_temp_c", "occupancy_people",
    "heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm",
)


# ----------------------------------------------------------------------------------- the builder


@dataclass(frozen=True, slots=True)
class ZoneStatics:
    """Per-zone constants of the state (site file and guard), arrays in zone order."""

    safe_airflow_floor_cfm: np.ndarray
    supply_airflow_max_cfm: np.ndarray
    setpoint_min_c: np.ndarray
    setpoint_max_c: np.ndarray
    deadband_min_c: np.ndarray
    deadband_max_c: np.ndarray

    @classmethod
    def from_zones(cls, zones: Sequence, min_deadband_c: float, max_deadband_c: float) -> "ZoneStatics":
        """``zones``: objects with safe_airflow_floor_cfm, supply_airflow_max_cfm, setpoint_min_c,
        setpoint_max_c (service.site.ZoneConfig); deadband bounds as the guard computes them."""
        sp_min = np.array([z.setpoint_min_c for z in zones], dtype=np.float64)
        sp_max = np.array([z.setpoint_max_c for z in zones], dtype=np.float64)
        db_max = np.minimum(max_deadband_c, sp_max - sp_min)
        db_min = np.minimum(min_deadband_c, db_max)
        return cls(np.array([z.safe_airflow_floor_cfm for z in zones], dtype=np.float64),
                   np.array([z.supply_airflow_max_cfm for z in zones], dtype=np.float64), sp_min, sp_max, db_min, db_max)


# The readings that go into a state as they are (the setpoints in force as context only).
STATE_READING_FIELDS: tuple[str, ...] = (
    "zone_air_temp_c", "zone_rh_pct", "occupancy_people", "heating_setpoint_c", "cooling_setpoint_c",
    "supply_airflow_setpoint_cfm",
)


class StateBuilder:
    """Builds every zone's state at one tick and keeps the short history the trends need.

    Call :meth:`build` once per tick, in time order (also to rebuild after a restart).
    ``summer_months``: the site's (service.site ``[site] summer_months``), for the seasonal band."""

    def __init__(self, statics: ZoneStatics, summer_months: Sequence[int] = DEFAULT_SUMMER_MONTHS):
        self.statics = statics
        self.summer_months = tuple(int(m) for m in summer_months)
        self.n = len(statics.safe_airflow_floor_cfm)
        keep = max(ZONE_TREND_MINUTES, OUTDOOR_TREND_MINUTES)
        self._keep = timedelta(minutes=keep + 1.0)
        self._hist: deque[tuple[datetime, np.ndarray, float]] = deque()  # (ts, zone temps, outdoor temp)
        # Per zone, when its reported occupancy last went from 0 to > 0 (NaT: unoccupied).
        self._occ_since = np.full(self.n, np.datetime64("NaT"), dtype="datetime64[us]")
        self._last_ts: datetime | None = None

    def set_statics(self, statics: ZoneStatics) -> None:
        """A reloaded site file with the same zones (new bounds); history is kept."""
        if len(statics.safe_airflow_floor_cfm) != self.n:
            raise ValueError("StateBuilder.set_statics: the number of zones differs")
        self.statics = statics

    def _trend(self, ts: datetime, now: np.ndarray, minutes: float, pick) -> np.ndarray:
        out = np.zeros_like(now, dtype=np.float64)
        todo = np.isfinite(now)
        for t, zt, ot in self._hist:  # oldest first: the oldest finite sample inside the window
            if not todo.any():
                break
            dt_h = (ts - t).total_seconds() / 3600.0
            if dt_h <= 0 or dt_h * 60.0 > minutes + 0.5:
                continue
            old = np.broadcast_to(pick(zt, ot), now.shape)
            ok = todo & np.isfinite(old)
            out[ok] = (now[ok] - old[ok]) / dt_h
            todo &= ~ok
        return out

    def build(self, col: Mapping[str, np.ndarray], outdoor_air_temp_c: float, outdoor_rh_pct: float,
              comfort_index: np.ndarray, ts: datetime) -> np.ndarray:
        """Raw state vectors (STATE_NAMES) of every zone at ``ts``; updates the history."""
        n, st = self.n, self.statics
        if self._last_ts is not None and ts <= self._last_ts:
            # The same tick again (or time went back): start over rather than mix histories.
            self.reset()
        temp = np.asarray(col["zone_air_temp_c"], dtype=np.float64)
        occ = np.asarray(col["occupancy_people"], dtype=np.float64)
        out_t = float(outdoor_air_temp_c) if outdoor_air_temp_c is not None else np.nan
        states = np.full((n, STATE_DIM), np.nan)
        for f in STATE_READING_FIELDS:
            states[:, STATE_INDEX[f]] = col[f]
        states[:, STATE_INDEX["zone_air_temp_trend_c_per_h"]] = self._trend(ts, temp, ZONE_TREND_MINUTES,
                                                                            lambda zt, ot: zt)
        o_now = np.full(n, out_t)
        states[:, STATE_INDEX["outdoor_air_temp_trend_c_per_h"]] = np.where(
            np.isfinite(o_now), self._trend(ts, o_now, OUTDOOR_TREND_MINUTES, lambda zt, ot: np.float64(ot)), np.nan)
        finite_occ = np.isfinite(occ)
        occupied = finite_occ & (occ > 0)
        now = np.datetime64(ts, "us")
        self._occ_since[finite_occ & ~occupied] = np.datetime64("NaT")
        self._occ_since[occupied & np.isnat(self._occ_since)] = now
        occ_hours = np.zeros(n)
        # Whole microseconds / 1e6, as timedelta.total_seconds() divides them (the same float).
        occ_hours[occupied] = (now - self._occ_since[occupied]).astype(np.int64) / 1e6 / 3600.0
        occ_hours[~finite_occ] = np.nan  # an invalid reading: the zone is degraded this tick anyway
        states[:, STATE_INDEX["occupied_hours"]] = occ_hours
        states[:, STATE_INDEX["outdoor_air_temp_c"]] = out_t
        states[:, STATE_INDEX["outdoor_rh_pct"]] = outdoor_rh_pct if outdoor_rh_pct is not None else np.nan
        states[:, STATE_INDEX["comfort_index"]] = comfort_index
        hour, weekday, month, hsin, hcos = calendar_features(ts)
        states[:, STATE_INDEX["hour"]] = hour
        states[:, STATE_INDEX["weekday"]] = weekday
        states[:, STATE_INDEX["month"]] = month
        band_lo, band_hi = seasonal_band_c(month, self.summer_months)
        states[:, STATE_INDEX["comfort_band_low_c"]] = band_lo
        states[:, STATE_INDEX["comfort_band_high_c"]] = band_hi
        states[:, STATE_INDEX["hour_sin"]] = hsin
        states[:, STATE_INDEX["hour_cos"]] = hcos
        states[:, STATE_INDEX["safe_airflow_floor_cfm"]] = st.safe_airflow_floor_cfm
        states[:, STATE_INDEX["supply_airflow_max_cfm"]] = st.supply_airflow_max_cfm
        states[:, STATE_INDEX["setpoint_min_c"]] = st.setpoint_min_c
        states[:, STATE_INDEX["setpoint_max_c"]] = st.setpoint_max_c
        states[:, STATE_INDEX["deadband_min_c"]] = st.deadband_min_c
        states[:, STATE_INDEX["deadband_max_c"]] = st.deadband_max_c

        self._hist.append((ts, temp.copy(), out_t))
        while self._hist and ts - self._hist[0][0] > self._keep:
            self._hist.popleft()
        self._last_ts = ts
        return states

    def reset(self) -> None:
        self._hist.clear()
        self._occ_since = np.full(self.n, np.datetime64("NaT"), dtype="datetime64[us]")
        self._last_ts = None

    def rebuild(self, history: Iterable[tuple[datetime, Mapping[str, np.ndarray], float, float, np.ndarray]]
                ) -> np.ndarray | None:
        """Replay stored ticks ``(ts, col, outdoor_t, outdoor_rh, comfort)`` in time order; return the
        last tick's states (None when there is none)."""
        self.reset()
        last = None
        for ts, col, out_t, out_rh, comfort in history:
            last = self.build(col, out_t, out_rh, comfort, ts)
        return last
