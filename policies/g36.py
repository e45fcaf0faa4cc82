"""ASHRAE Guideline 36 (High-Performance Sequences of Operation for HVAC Systems) as far as
Regula's points allow: a rule baseline for multiple-zone VAV air handlers with reheat boxes.

Pure logic, no I/O. Four pieces, each usable and tested on its own:

* **Zone group modes and setpoints** (G36-2018 §5.4.6, zone group operating modes; OBC block
  ``G36.ZoneGroups.OperationMode``): occupied setpoints in the occupied hours of the building's
  schedule, unoccupied setpoints otherwise, and in between *warm-up* (occupied heating,
  unoccupied cooling setpoint) or *cool-down* (the reverse) started by **optimal start**
  (§5.4.6.2/5.4.6.3; OBC ``Utilities.OptimalStart``): the lead time is the zone's distance to its
  occupied setpoint over a temperature slope learned from the previous ``optimal_start_days``
  mornings, at most ``optimal_start_max_h``.
* **Zone VAV minimum** at the ventilation floor (§5.2.1.3, zone minimum outdoor air): the safe
  floor of 10 L/s per design occupant the site already carries (what ``rbc_min_airflow`` does).
* **Zone cooling SAT reset requests** (§5.6.8.1, VAV box with reheat; OBC
  ``G36.TerminalUnits.Reheat.Subsequences.SystemRequests``): 3 requests when the zone is
  ``request_3_delta_k`` above its cooling setpoint, 2 at ``request_2_delta_k``, 1 while the
  cooling loop is above ``cooling_loop_on`` (until it drops below ``cooling_loop_off``), else 0;
  the temperature requests are suppressed after a setpoint change (§5.1.20).
* **AHU supply-air temperature** (§5.16.2; OBC ``G36.AHUs.MultiZone.VAV.SetPoints.
  SupplyTemperature``): in occupied mode the SAT setpoint is ``T_max`` at outdoor air at or
  below ``oat_min_c``, ``sat_min_c`` at or above ``oat_max_c``, linear between; ``T_max`` itself
  is reset by **trim & respond** (§5.1.14) between ``tr_min_c`` and ``tr_max_c`` from the zones'
  cooling requests. Cool-down / setup: ``sat_min_c``; warm-up / setback: ``warmup_sat_c``; fan
  off: the average zone setpoint limited to 21-24 degC.

Points Regula does not have, and how they are stood in for:

* the zone's *cooling loop* (PI output): the box airflow above its minimum as a share of the
  range to its maximum, counted only when the zone is in the upper half of its deadband
  (a reheat box in heating sits at the minimum); see :func:`cooling_loop_signal`;
* the supply fan status: the AHU's fan power when the adapter reads it, else the mode; G36
  commands the fan on in every mode but unoccupied, so the SAT setpoint is that mode's whenever
  G36 would run the fan (the BMS's own night cycle may start it before Regula sees it running);
* samples come once per tick (9 min), not every 2 min: a request condition seen at a tick is
  taken to hold over that tick (so the 2-minute persistence of §5.6.8.1 is met by one sample),
  and trim & respond runs ``floor(elapsed / tr_period_s)`` times per tick on the latest
  request count, which is what a 2-minute controller sampling a 9-minute signal does.

Clause numbers follow ASHRAE Guideline 36-2018 (5.16.2 = multiple-zone VAV AHU supply air
temperature control); the OBC block names are the Modelica Buildings Library implementation of
the same clause, where each default can be checked. SI defaults are G36's IP values converted
(55 degF = 12.8 degC, 60 degF = 15.6, 65 degF = 18.3 rounded to the OBC's 18, 70 degF = 21.1).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from policies.features import STATE_INDEX


class Mode(enum.IntEnum):
    """Zone group operating modes (G36 §5.4.6), in the standard's priority order."""

    OCCUPIED = 1
    COOLDOWN = 2
    SETUP = 3
    WARMUP = 4
    SETBACK = 5
    UNOCCUPIED = 7


@dataclass(frozen=True)
class G36Config:
    # -- zone setpoints (G36 §5.3.1 / 3.1.1.2; defaults are the reference model's own schedule,
    #    G36's 70/75 degF occupied and 60 degF unoccupied heating to within 0.5 K)
    occupied_heating_c: float = 21.0
    occupied_cooling_c: float = 24.0
    unoccupied_heating_c: float = 15.6
    # G36's default unoccupied cooling is 90 degF (32.2 degC); the model's 26.7 degC is kept
    # because the site's setpoint bounds (setpoint_max_c 28) would clamp 32.2 anyway.
    unoccupied_cooling_c: float = 26.7
    # -- the building's occupancy schedule (the model's HVACOperationSchd): local hours, [start, end)
    weekday_occupied_h: tuple[float, float] | None = (6.0, 22.0)
    saturday_occupied_h: tuple[float, float] | None = (6.0, 18.0)
    sunday_occupied_h: tuple[float, float] | None = None
    # -- optimal start (§5.4.6.2 warm-up, §5.4.6.3 cool-down; OBC Utilities.OptimalStart)
    optimal_start_max_h: float = 3.0  # tOptMax = 10800 s; also the OBC preWarCooTim
    optimal_start_initial_h: float = 1.5  # tOptIni = tOptMax / 2, used before a slope is learned
    optimal_start_days: int = 3  # nDay: mornings averaged for the temperature slope
    optimal_start_start_k: float = 0.5  # uHigh: start only when this far from the occupied setpoint
    optimal_start_reached_k: float = 0.0  # uLow: the setpoint counts as reached within this
    # -- setback / setup (§5.4.6.4-5): entered when a zone is past an unoccupied setpoint, ended
    #    when every zone is this far back inside (OBC bouLim). The model's own night-cycle manager
    #    starts the fans; the mode picks the zone setpoints and the SAT.
    setback_end_margin_k: float = 1.1
    # -- zone cooling SAT reset requests (§5.6.8.1)
    request_3_delta_k: float = 3.0  # 5 degF above the cooling setpoint -> 3 requests
    request_2_delta_k: float = 2.0  # 3 degF -> 2 requests
    request_duration_s: float = 120.0  # the condition must persist 2 min
    cooling_loop_on: float = 0.95  # 1 request while the cooling loop is above 95 % ...
    cooling_loop_off: float = 0.85  # ... until it drops below 85 %
    # §5.1.20 time-based suppression after a setpoint change: 5 min per degF = 9 min per K, <= 30 min
    suppression_s_per_k: float = 540.0
    suppression_max_s: float = 1800.0
    # -- AHU supply air temperature (§5.16.2)
    sat_min_c: float = 12.8  # Min_ClgSAT, 55 degF: no lower than the design coil leaving air (the model's 12.8)
    sat_max_c: float = 18.0  # Max_ClgSAT, 65 degF (OBC 18 degC: mild/dry climates; 16 or lower if humid)
    oat_min_c: float = 15.6  # OAT_Min, 60 degF: at or below it the SAT setpoint is T_max
    oat_max_c: float = 21.1  # OAT_Max, 70 degF: at or above it the SAT setpoint is Min_ClgSAT
    warmup_sat_c: float = 35.0  # §5.16.2.3 warm-up and setback modes: 95 degF
    fan_off_sat_limits_c: tuple[float, float] = (21.0, 24.0)  # fan off: avg zone setpoint within 70-75 degF
    # -- trim & respond of T_max (§5.1.14, parameters of the §5.16.2.2 table)
    tr_initial_c: float | None = None  # SP0 = SPmax (None: tr_max_c)
    tr_min_c: float | None = None  # SPmin = Min_ClgSAT (None: sat_min_c)
    tr_max_c: float | None = None  # SPmax = Max_ClgSAT (None: sat_max_c)
    tr_delay_s: float = 600.0  # Td: hold SP0 for 10 min after the supply fan starts
    tr_period_s: float = 120.0  # T: one trim or respond every 2 min
    tr_ignored_requests: int = 2  # I: requests ignored (so one rogue zone cannot drive the AHU)
    tr_trim_k: float = 0.1  # SPtrim: +0.2 degF (OBC +0.1 K) when requests <= I
    tr_respond_k: float = -0.2  # SPres: -0.3 degF (OBC -0.2 K) per request beyond I
    tr_max_response_k: float = -0.6  # SPres_max: -1.0 degF (OBC -0.6 K) per period at most
    # -- zone VAV minimum (§5.2.1.3): "safe_floor" = 10 L/s per design occupant (the site's floor)
    airflow_mode: str = "safe_floor"

    def __post_init__(self) -> None:
        if not self.sat_min_c < self.sat_max_c:
            raise ValueError(f"sat_min_c {self.sat_min_c} must be below sat_max_c {self.sat_max_c}")
        if not self.oat_min_c < self.oat_max_c:
            raise ValueError(f"oat_min_c {self.oat_min_c} must be below oat_max_c {self.oat_max_c}")
        if self.tr_period_s <= 0 or self.tr_delay_s < 0:
            raise ValueError("tr_period_s must be > 0 and tr_delay_s >= 0")
        if self.tr_respond_k > 0 or self.tr_max_response_k > 0 or self.tr_trim_k < 0:
            raise ValueError("for T_max, trim raises (tr_trim_k >= 0) and a response lowers (<= 0)")
        if not self.cooling_loop_off < self.cooling_loop_on:
            raise ValueError("cooling_loop_off must be below cooling_loop_on")
        if self.airflow_mode not in ("safe_floor", "hold"):
            raise ValueError(f"airflow_mode must be 'safe_floor' or 'hold', got {self.airflow_mode!r}")

    @property
    def tr_bounds_c(self) -> tuple[float, float]:
        lo = self.sat_min_c if self.tr_min_c is None else self.tr_min_c
        hi = self.sat_max_c if self.tr_max_c is None else self.tr_max_c
        return lo, hi

    @property
    def tr_start_c(self) -> float:
        return self.tr_bounds_c[1] if self.tr_initial_c is None else self.tr_initial_c


# --------------------------------------------------------------------------------------------
# Schedule


def _window(weekday: int, cfg: G36Config) -> tuple[float, float] | None:
    if weekday <= 4:
        return cfg.weekday_occupied_h
    return cfg.saturday_occupied_h if weekday == 5 else cfg.sunday_occupied_h


def is_occupied(hour: float, weekday: int, cfg: G36Config) -> bool:
    w = _window(int(weekday), cfg)
    return w is not None and w[0] <= hour < w[1]


def hours_to_occupancy(hour: float, weekday: int, cfg: G36Config, horizon_days: int = 8) -> float:
    """0 while occupied; else hours until the next scheduled occupied start (inf if none)."""
    if is_occupied(hour, weekday, cfg):
        return 0.0
    for d in range(horizon_days):
        w = _window((int(weekday) + d) % 7, cfg)
        if w is None:
            continue
        start = w[0] + 24.0 * d
        if start > hour:
            return start - hour
    return math.inf


# --------------------------------------------------------------------------------------------
# Optimal start


@dataclass
class OptimalStart:
    """Learns one zone's warm-up and cool-down slopes [K/h] from the mornings it has seen.

    A morning starts when the zone enters warm-up (cool-down); it ends when the zone reaches its
    occupied setpoint within ``optimal_start_reached_k`` or occupancy starts, whichever first. The
    slope is the temperature change over the elapsed time; the last ``optimal_start_days`` are
    averaged (OBC ``OptimalStart``).
    """

    config: G36Config
    heating_slopes_k_per_h: list[float] = field(default_factory=list)
    cooling_slopes_k_per_h: list[float] = field(default_factory=list)
    _run: tuple[str, float, float] | None = None  # (mode, start time h, start temperature)
    _done: str | None = None  # the run of this morning already ended (setpoint reached)

    def lead_time_h(self, zone_air_temp_c: float, heating_c: float, cooling_c: float) -> tuple[float, str | None]:
        """(hours before occupancy to start, "warmup" | "cooldown" | None) for this zone now."""
        cfg = self.config
        need_heat = heating_c - zone_air_temp_c
        need_cool = zone_air_temp_c - cooling_c
        if need_heat > cfg.optimal_start_start_k:
            return self._time(need_heat, self.heating_slopes_k_per_h), "warmup"
        if need_cool > cfg.optimal_start_start_k:
            return self._time(need_cool, self.cooling_slopes_k_per_h), "cooldown"
        return 0.0, None

    def _time(self, delta_k: float, slopes: list[float]) -> float:
        cfg = self.config
        if not slopes:
            return min(cfg.optimal_start_initial_h, cfg.optimal_start_max_h)
        slope = float(np.mean(slopes[-cfg.optimal_start_days:]))
        return min(delta_k / slope, cfg.optimal_start_max_h) if slope > 0 else cfg.optimal_start_max_h

    def observe(self, t_h: float, zone_air_temp_c: float, mode: Mode, heating_c: float, cooling_c: float) -> None:
        """Track a warm-up / cool-down run; record its slope when it ends. ``t_h``: monotonic hours."""
        cfg = self.config
        if mode in (Mode.WARMUP, Mode.COOLDOWN):
            kind = "warmup" if mode == Mode.WARMUP else "cooldown"
            if self._done == kind:
                return
            if self._run is None or self._run[0] != kind:
                self._run = (kind, t_h, zone_air_temp_c)
                return
            target = heating_c if kind == "warmup" else cooling_c
            reached = (zone_air_temp_c >= target - cfg.optimal_start_reached_k if kind == "warmup"
                       else zone_air_temp_c <= target + cfg.optimal_start_reached_k)
            if reached:
                self._finish(t_h, zone_air_temp_c)
                self._done = kind
        else:
            self._done = None
            if self._run is not None:
                self._finish(t_h, zone_air_temp_c)

    def _finish(self, t_h: float, zone_air_temp_c: float) -> None:
        kind, t0, temp0 = self._run  # type: ignore[misc]
        self._run = None
        elapsed = t_h - t0
        change = (zone_air_temp_c - temp0) if kind == "warmup" else (temp0 - zone_air_temp_c)
        if elapsed > 0 and change > 0:
            slopes = self.heating_slopes_k_per_h if kind == "warmup" else self.cooling_slopes_k_per_h
            slopes.append(change / elapsed)
            del slopes[:-self.config.optimal_start_days]


def group_mode(hour: float, weekday: int, lead_times_h: list[tuple[float, str | None]],
               zone_air_temps_c: list[float], cfg: G36Config, previous: Mode | None = None) -> Mode:
    """The zone group's mode (§5.4.6): occupied by schedule; otherwise warm-up / cool-down when
    the longest zone lead time reaches the time to occupancy (once started, it lasts until
    occupancy or until every zone is within the start threshold of its occupied setpoint);
    setback / setup when a zone is past an unoccupied setpoint, until every zone is
    ``setback_end_margin_k`` back inside; else unoccupied."""
    if is_occupied(hour, weekday, cfg):
        return Mode.OCCUPIED
    to_occ = hours_to_occupancy(hour, weekday, cfg)
    if previous in (Mode.WARMUP, Mode.COOLDOWN):
        kind = "warmup" if previous == Mode.WARMUP else "cooldown"
        if to_occ <= cfg.optimal_start_max_h and any(k == kind for _, k in lead_times_h):
            return previous
    m = cfg.setback_end_margin_k
    if previous == Mode.SETUP and any(t > cfg.unoccupied_cooling_c - m for t in zone_air_temps_c):
        return Mode.SETUP
    if previous == Mode.SETBACK and any(t < cfg.unoccupied_heating_c + m for t in zone_air_temps_c):
        return Mode.SETBACK
    cool = max((t for t, k in lead_times_h if k == "cooldown"), default=0.0)
    warm = max((t for t, k in lead_times_h if k == "warmup"), default=0.0)
    if cool > 0 and to_occ <= cool:
        return Mode.COOLDOWN
    if warm > 0 and to_occ <= warm:
        return Mode.WARMUP
    if any(t > cfg.unoccupied_cooling_c for t in zone_air_temps_c):
        return Mode.SETUP
    if any(t < cfg.unoccupied_heating_c for t in zone_air_temps_c):
        return Mode.SETBACK
    return Mode.UNOCCUPIED


def zone_setpoints(mode: Mode, cfg: G36Config) -> tuple[float, float]:
    """(heating, cooling) setpoint of a zone in the group's mode (§5.3 / §5.4.6)."""
    if mode == Mode.OCCUPIED:
        return cfg.occupied_heating_c, cfg.occupied_cooling_c
    if mode == Mode.WARMUP:
        return cfg.occupied_heating_c, cfg.unoccupied_cooling_c
    if mode == Mode.COOLDOWN:
        return cfg.unoccupied_heating_c, cfg.occupied_cooling_c
    return cfg.unoccupied_heating_c, cfg.unoccupied_cooling_c


# --------------------------------------------------------------------------------------------
# Zone requests


def cooling_loop_signal(zone_air_temp_c, heating_c, cooling_c, airflow_cfm, airflow_min_cfm, airflow_max_cfm):
    """Stand-in for the zone's cooling loop in [0, 1] (see the module docstring), vectorized."""
    t = np.asarray(zone_air_temp_c, dtype=float)
    span = np.maximum(np.asarray(airflow_max_cfm, float) - np.asarray(airflow_min_cfm, float), 1e-9)
    loop = np.clip((np.asarray(airflow_cfm, float) - airflow_min_cfm) / span, 0.0, 1.0)
    cooling_side = t >= 0.5 * (np.asarray(heating_c, float) + np.asarray(cooling_c, float))
    return np.where(cooling_side, loop, 0.0)


@dataclass
class CoolingRequests:
    """Per-zone cooling SAT reset requests (§5.6.8.1) with the loop hysteresis and suppression."""

    config: G36Config
    _loop_high: dict[str, bool] = field(default_factory=dict)
    _above_s: dict[str, tuple[float, float]] = field(default_factory=dict)  # seconds the 3 / 2 condition held
    _suppressed_until_s: dict[str, float] = field(default_factory=dict)
    _last_cooling_c: dict[str, float] = field(default_factory=dict)

    def requests(self, zone_id: str, t_s: float, dt_s: float, zone_air_temp_c: float, cooling_c: float,
                 cooling_loop: float) -> int:
        """Requests of one zone at time ``t_s`` for a sample that stands for the last ``dt_s`` s."""
        cfg = self.config
        prev = self._last_cooling_c.get(zone_id)
        if prev is not None and cooling_c != prev:
            hold = min(abs(cooling_c - prev) * cfg.suppression_s_per_k, cfg.suppression_max_s)
            self._suppressed_until_s[zone_id] = t_s + hold
            self._above_s[zone_id] = (0.0, 0.0)
        self._last_cooling_c[zone_id] = cooling_c
        excess = zone_air_temp_c - cooling_c
        s3, s2 = self._above_s.get(zone_id, (0.0, 0.0))
        s3 = s3 + dt_s if excess > cfg.request_3_delta_k else 0.0
        s2 = s2 + dt_s if excess > cfg.request_2_delta_k else 0.0
        self._above_s[zone_id] = (s3, s2)
        high = self._loop_high.get(zone_id, False)
        high = cooling_loop > cfg.cooling_loop_on if not high else cooling_loop >= cfg.cooling_loop_off
        self._loop_high[zone_id] = high
        if t_s >= self._suppressed_until_s.get(zone_id, -math.inf):
            if s3 >= cfg.request_duration_s:
                return 3
            if s2 >= cfg.request_duration_s:
                return 2
        return 1 if high else 0


# --------------------------------------------------------------------------------------------
# Trim & respond and the SAT setpoint


def trim_respond_step(setpoint_c: float, requests: int, cfg: G36Config) -> float:
    """One trim & respond period (§5.1.14) on T_max: more than I requests -> respond by
    SPres x (R - I), at most SPres_max; otherwise trim by SPtrim; always within [SPmin, SPmax]."""
    excess = int(requests) - cfg.tr_ignored_requests
    if excess > 0:
        change = max(cfg.tr_respond_k * excess, cfg.tr_max_response_k)
    else:
        change = cfg.tr_trim_k
    lo, hi = cfg.tr_bounds_c
    return float(min(max(setpoint_c + change, lo), hi))


@dataclass
class TrimRespond:
    """T_max of one AHU over time: SP0 while the fan is off and for Td after it starts."""

    config: G36Config
    setpoint_c: float = float("nan")
    _on_s: float = 0.0  # seconds the fan has been on
    _since_step_s: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.setpoint_c):
            self.setpoint_c = self.config.tr_start_c

    def advance(self, dt_s: float, fan_on: bool, requests: int) -> float:
        cfg = self.config
        if not fan_on:
            self.setpoint_c, self._on_s, self._since_step_s = cfg.tr_start_c, 0.0, 0.0
            return self.setpoint_c
        before = self._on_s
        self._on_s += dt_s
        # Only the part of this interval after the delay Td counts toward periods.
        self._since_step_s += max(0.0, self._on_s - max(before, cfg.tr_delay_s))
        while self._since_step_s >= cfg.tr_period_s - 1e-9:
            self._since_step_s -= cfg.tr_period_s
            self.setpoint_c = trim_respond_step(self.setpoint_c, requests, cfg)
        return self.setpoint_c


def occupied_sat_c(t_max_c: float, outdoor_air_temp_c: float, cfg: G36Config) -> float:
    """§5.16.2.2: T_max at OAT <= OAT_min, Min_ClgSAT at OAT >= OAT_max, linear between."""
    oat = outdoor_air_temp_c
    if oat <= cfg.oat_min_c:
        return float(t_max_c)
    if oat >= cfg.oat_max_c:
        return float(cfg.sat_min_c)
    f = (oat - cfg.oat_min_c) / (cfg.oat_max_c - cfg.oat_min_c)
    return float(t_max_c + f * (cfg.sat_min_c - t_max_c))


def sat_setpoint_c(mode: Mode, fan_on: bool, t_max_c: float, outdoor_air_temp_c: float,
                   zone_setpoint_avg_c: float, cfg: G36Config) -> float:
    """The AHU's SAT setpoint (§5.16.2.1-3) in the zone group's mode."""
    if not fan_on:
        lo, hi = cfg.fan_off_sat_limits_c
        return float(min(max(zone_setpoint_avg_c, lo), hi))
    if mode in (Mode.COOLDOWN, Mode.SETUP):
        return float(cfg.sat_min_c)
    if mode in (Mode.WARMUP, Mode.SETBACK):
        return float(cfg.warmup_sat_c)
    return occupied_sat_c(t_max_c, outdoor_air_temp_c, cfg)


# --------------------------------------------------------------------------------------------
# The controller


@dataclass(frozen=True)
class AhuDecision:
    ahu_id: str
    mode: Mode
    requests: int
    t_max_c: float
    sat_setpoint_c: float


class G36Controller:
    """Stateful G36 controller over one site's zones and air handlers, called once per tick.

    ``groups``: AHU id -> the zone ids it serves; zones in no group form a group of their own
    (setpoints and optimal start, no SAT). :meth:`decide` returns the zones' actions in the
    columns of :func:`policies.rbc.rbc_actions` (zone temperature setpoint, deadband, VAV
    minimum) and one :class:`AhuDecision` per AHU; the caller's guard has the last word.
    """

    def __init__(self, zone_ids: list[str], groups: dict[str, list[str]], config: G36Config = G36Config()):
        self.config = config
        self.zone_ids = list(zone_ids)
        index = {z: i for i, z in enumerate(self.zone_ids)}
        served: set[str] = set()
        self.groups: dict[str, list[int]] = {}
        for ahu_id, zones in groups.items():
            unknown = [z for z in zones if z not in index]
            if unknown:
                raise ValueError(f"AHU {ahu_id!r} serves unknown zone(s) {unknown}")
            self.groups[ahu_id] = [index[z] for z in zones]
            served.update(zones)
        self.ahu_ids = list(groups)
        for z in self.zone_ids:
            if z not in served:
                self.groups[f"zone:{z}"] = [index[z]]
        self.optimal_start = {z: OptimalStart(config) for z in self.zone_ids}
        self.cooling_requests = CoolingRequests(config)
        self.trim_respond = {a: TrimRespond(config) for a in self.ahu_ids}
        self.modes: dict[str, Mode] = {}
        self._t_s = 0.0

    def decide(self, states_raw: np.ndarray, dt_s: float, fan_on: dict[str, bool] | None = None,
               schedule_shift_h: float = 0.0, *, supply_airflow_cfm: np.ndarray) -> tuple[np.ndarray, list[AhuDecision]]:
        """Raw states (N, STATE_DIM) in ``zone_ids`` order, ``dt_s`` since the last call ->
        (actions (N, 3), AHU decisions). ``supply_airflow_cfm``: each box's measured airflow (N,), read
        from the flow sensor as a box controller would (it is no part of the policy's state).
        ``fan_on``: AHU id -> fan proven on (None: by mode).
        ``schedule_shift_h``: hours the building's schedule runs ahead of the states' clock
        (1 in daylight-saving time when the states carry standard time, as EnergyPlus' do)."""
        cfg = self.config
        s = np.atleast_2d(np.asarray(states_raw, dtype=np.float64))
        if s.shape[0] != len(self.zone_ids):
            raise ValueError(f"expected {len(self.zone_ids)} zone states, got {s.shape[0]}")
        self._t_s += dt_s
        t_h = self._t_s / 3600.0
        col = {k: s[:, STATE_INDEX[k]] for k in ("zone_air_temp_c", "heating_setpoint_c", "cooling_setpoint_c",
                                                  "supply_airflow_setpoint_cfm",
                                                  "supply_airflow_max_cfm", "safe_airflow_floor_cfm",
                                                  "outdoor_air_temp_c", "hour", "weekday")}
        col["supply_airflow_cfm"] = np.broadcast_to(np.asarray(supply_airflow_cfm, dtype=np.float64), (len(s),))
        hour, weekday = float(col["hour"][0]) + schedule_shift_h, int(col["weekday"][0])
        if hour >= 24.0:
            hour, weekday = hour - 24.0, (weekday + 1) % 7
        actions = np.empty((len(self.zone_ids), 3))
        heat = np.empty(len(self.zone_ids))
        cool = np.empty(len(self.zone_ids))
        for gid, idx in self.groups.items():
            temps = [float(col["zone_air_temp_c"][i]) for i in idx]
            leads = [self.optimal_start[self.zone_ids[i]].lead_time_h(temps[k], cfg.occupied_heating_c,
                                                                      cfg.occupied_cooling_c)
                     for k, i in enumerate(idx)]
            mode = group_mode(hour, weekday, leads, temps, cfg, self.modes.get(gid))
            self.modes[gid] = mode
            h, c = zone_setpoints(mode, cfg)
            for k, i in enumerate(idx):
                self.optimal_start[self.zone_ids[i]].observe(t_h, temps[k], mode, cfg.occupied_heating_c,
                                                             cfg.occupied_cooling_c)
                heat[i], cool[i] = h, c
        actions[:, 0] = 0.5 * (heat + cool)
        actions[:, 1] = cool - heat
        floor = col["safe_airflow_floor_cfm"]
        actions[:, 2] = floor if cfg.airflow_mode == "safe_floor" else np.maximum(col["supply_airflow_setpoint_cfm"], floor)

        # Requests from what is in force now (the reading), as a real box controller would.
        loop = cooling_loop_signal(col["zone_air_temp_c"], col["heating_setpoint_c"], col["cooling_setpoint_c"],
                                   col["supply_airflow_cfm"], col["supply_airflow_setpoint_cfm"],
                                   col["supply_airflow_max_cfm"])
        reqs = np.array([self.cooling_requests.requests(z, self._t_s, dt_s, float(col["zone_air_temp_c"][i]),
                                                        float(col["cooling_setpoint_c"][i]), float(loop[i]))
                         for i, z in enumerate(self.zone_ids)], dtype=int)
        decisions = []
        for ahu_id in self.ahu_ids:
            idx = self.groups[ahu_id]
            mode = self.modes[ahu_id]
            # G36 runs the supply fan in every mode but unoccupied; here the BMS's own schedule and
            # night-cycle manager start it. Trim & respond follows the fan as measured (reset while
            # it is off); the SAT setpoint is the one of a fan G36 would have on, so that a fan the
            # BMS starts (e.g. a night-cycle run in setup mode) gets the mode's SAT at once.
            commanded = mode != Mode.UNOCCUPIED
            measured = (fan_on or {}).get(ahu_id)
            on = commanded if measured is None else measured
            n_req = int(reqs[idx].sum())
            t_max = self.trim_respond[ahu_id].advance(dt_s, on, n_req)
            oat = float(col["outdoor_air_temp_c"][idx[0]])
            avg = float(np.mean(actions[idx, 0]))
            sat = sat_setpoint_c(mode, on or commanded, t_max, oat, avg, cfg)
            decisions.append(AhuDecision(ahu_id, mode, n_req, t_max, sat))
        return actions, decisions
