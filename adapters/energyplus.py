"""The simulated building: an EnergyPlus model driven step by step (the default BMS).

``EnergyPlusBuilding(site)`` implements :class:`adapters.base.BMSAdapter`. It runs EnergyPlus
(``pyenergyplus``) in a daemon thread on an edited, temporary copy of the model and hands one
observation per *tick* (``ticks_timesteps`` zone timesteps) to the caller through queues; the
EnergyPlus thread blocks inside its timestep callback until the caller asks for the next tick.

How the copy of the model is edited (epJSON, see ``_prepare_model``):

* one ``RunPeriod`` from the options, in calendar year :data:`SIM_YEAR` (2017: non-leap, Jan 1 is a
  Sunday like the reference models' own run period); sizing periods are not simulated (sizing is);
* ``Timestep`` = ``timesteps_per_hour``; ``Sizing:Parameters`` averaging window = one hour of
  timesteps (the model's own 6 timesteps at its native Timestep 6), so the autosized equipment
  does not depend on the chosen timestep;
* SQLite, HTML / summary tables and all Output:Variable / Output:Meter objects are dropped (the
  adapter reads everything through the API);
* every conditioned zone's VAV terminal gets "Zone Minimum Air Flow Input Method" = Scheduled with
  its own ``Schedule:Constant`` "<zone> MinFlowFrac" (0.3; the Constant fraction 0.3 is kept, it
  sizes the reheat coil). That schedule is the writable VAV-minimum point.

Reading semantics (one :class:`SiteReading` per ``read_zones()``):

* The first call returns the state at the start of the run period (sampled at the first
  ``callback_begin_zone_timestep_after_init_heat_balance`` after warmup, i.e. the converged warmup
  state) with zero metered energy. Every later call advances ``ticks_timesteps`` zone timesteps
  and returns a snapshot taken at ``callback_end_zone_timestep_after_zone_reporting`` of the
  tick's last timestep. ``timestamp`` = run-period start + step count x timestep, in year
  :data:`SIM_YEAR` (checked every tick against EnergyPlus' ``hour()`` + ``zone_time_step_number()``).
  This is EnergyPlus' clock, local *standard* time: it never jumps, but from March to November the
  model's schedules (RunPeriodControl:DaylightSavingTime) run one hour ahead of it (fans start at
  05:00 on the timestamps). ``daylight_saving=False`` removes DST from the copy of the model.
  A ``days``-day run gives ``1 + days * 24 * 60 / tick_minutes`` readings (161 for a day of 9-min
  ticks: 00:00 ... 24:00), then ``SimulationFinished``.
* Zone values are instantaneous values of that last timestep: "Zone Air Temperature" [C] (plus
  seeded Gaussian noise of ``sensor_noise_c``), "Zone Air Relative Humidity" [%], the terminal
  outlet node's "System Node Mass Flow Rate" converted to cfm with EnergyPlus' own standard air
  density ``StdRhoAir`` (dry air, 20 C, standard barometric pressure at the weather file's
  elevation: 1.17588 kg/m3 for Chicago O'Hare, 201 m). It is the density EnergyPlus uses to turn
  the terminal's maximum volume flow into a mass flow, so a box at 100 % reads exactly
  ``terminal_max_airflow_cfm``), "System Node Temperature" of that
  node [C], "Zone People Occupant Count", "Zone Thermostat Heating/Cooling Setpoint Temperature"
  [C], "Zone Air Terminal Minimum Air Flow Fraction" x terminal max flow [cfm] and the reheat coil's
  "Heating Coil Electricity Rate" [W] (``None`` when the terminal has no electric reheat).
* ``hvac_electricity_kwh`` / ``hvac_gas_kwh``: the meters Electricity:HVAC / NaturalGas:HVAC read at
  the end-of-zone-timestep-after-reporting point, summed over the tick's timesteps, J -> kWh.
* After the last tick of the run period the next ``read_zones()`` raises ``SimulationFinished``.

Writing: ``write_setpoints`` stores the actuator values; they are applied at the next tick's
first ``callback_begin_zone_timestep_after_init_heat_balance`` and persist until changed.
``relinquish`` resets the actuators so the model's own schedules ("native" BMS) rule again.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import queue
import shutil
import socket
import tempfile
import threading
import weakref
from dataclasses import dataclass
from datetime import date, datetime, timedelta
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from adapters.base import (
    AdapterError,
    parse_options,
    SimulationFinished,
    SiteReading,
    WriteResult,
    ZoneCommand,
    ZoneReading,
)

__all__ = [
    "EnergyPlusBuilding",
    "EnergyPlusOptions",
    "ModelZoneInfo",
    "describe_model",
    "DEFAULT_MODEL",
    "DEFAULT_WEATHER",
    "SIM_YEAR",
    "M3S_TO_CFM",
]

DEFAULT_MODEL = "RefBldgMediumOfficeNew2004_Chicago.idf"
DEFAULT_WEATHER = "USA_IL_Chicago-OHare.Intl.AP.725300_TMY3.epw"
# Calendar year of every run period: not a leap year, January 1st is a Sunday (as in the DOE
# reference models' RunPeriod "day of week for start day" = Sunday).
SIM_YEAR = 2017
M3S_TO_CFM = 2118.880003  # 1 m3/s in ft3/min
J_PER_KWH = 3.6e6
# The constant VAV minimum fraction of the reference models; kept for sizing the reheat coils.
DEFAULT_MIN_FLOW_FRACTION = 0.3
_VALID_TIMESTEPS = (1, 2, 3, 4, 5, 6, 10, 12, 15, 20, 30, 60)
_VAV_TERMINALS = ("AirTerminal:SingleDuct:VAV:Reheat", "AirTerminal:SingleDuct:VAV:NoReheat")

_api_lock = threading.Lock()
_api_instance: Any = None
# Simulations still open: closed at interpreter exit so no temporary directory is left behind.
_open_sims: "weakref.WeakSet[_Simulation]" = weakref.WeakSet()


@atexit.register
def _close_open_simulations() -> None:
    for sim in list(_open_sims):
        try:
            sim.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


def _api() -> Any:
    global _api_instance
    with _api_lock:
        if _api_instance is None:
            try:
                from pyenergyplus.api import EnergyPlusAPI
            except ImportError as exc:  # pragma: no cover - depends on the install
                raise AdapterError(f"pyenergyplus is not installed: {exc}") from exc
            _api_instance = EnergyPlusAPI()
        return _api_instance


def _data_dir() -> Path:
    import pyenergyplus

    return Path(pyenergyplus.__file__).resolve().parent / "data"


def std_air_density(elevation_m: float) -> float:
    """EnergyPlus' ``StdRhoAir``: dry air at 20 C and the standard pressure of the elevation."""
    p = 101325.0 * (1.0 - 2.25577e-05 * elevation_m) ** 5.2559
    # Psychrometrics::PsyRhoAirFnPbTdbW(p, 20, 0): R_da = 287 J/kg K, humidity ratio floored at 1e-5.
    return p / (287.0 * (20.0 + 273.15) * (1.0 + 1.6077687e-5))


# --------------------------------------------------------------------------------------------
# Options


class EnergyPlusOptions(BaseModel):
    """``[adapter.options]`` of a site whose adapter kind is ``energyplus``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = Field(default=DEFAULT_MODEL, min_length=1)
    weather: str = Field(default=DEFAULT_WEATHER, min_length=1)
    start_month: int = Field(default=1, ge=1, le=12)
    start_day: int = Field(default=1, ge=1, le=31)
    days: int = Field(default=365, ge=1, le=365)
    timesteps_per_hour: int = 20
    ticks_timesteps: int = Field(default=3, ge=1, le=60)
    sensor_noise_c: float = Field(default=0.0, ge=0.0, le=5.0)
    seed: int = 0
    # False drops the model's RunPeriodControl:DaylightSavingTime (schedules then run on standard
    # time, like the timestamps).
    daylight_saving: bool = True
    # How long one tick may take before the adapter gives up (the first one includes sizing).
    step_timeout_s: float = Field(default=300.0, gt=0, le=3600)
    # Size the HVAC with this weather file instead of ``weather`` (None: size with the run's
    # weather, EnergyPlus' own behaviour). The design sizes of a sizing pass with this file
    # (terminal max flows, coil, fan, outdoor-air and loop sizes) are written into the copy of the
    # model as fixed values, then the run uses ``weather``: the building stays the same and only
    # the weather changes (an honest "unseen weather" test).
    sizing_weather: str | None = Field(default=None, min_length=1)
    # EnergyPlus takes the VAV minimum in force at the start of the run period's environment as a
    # floor for the whole run: a "<zone> MinFlowFrac" command *below* it (0.3) is reported by the
    # schedule but the terminal keeps 0.3 (raising it works). True primes the floor: the first
    # warmup timesteps of the run period run with the minimum actuated to 0 (night, fans off),
    # then the actuator is released, so every later command down to 0 takes effect.
    prime_vav_minimum: bool = True  # without it, VAV-minimum commands below 0.3 do nothing

    @field_validator("timesteps_per_hour")
    @classmethod
    def _tph(cls, v: int) -> int:
        if v not in _VALID_TIMESTEPS:
            raise ValueError(f"timesteps_per_hour must divide 60, one of {list(_VALID_TIMESTEPS)}")
        return v

    @model_validator(mode="after")
    def _start_date(self) -> "EnergyPlusOptions":
        try:
            date(SIM_YEAR, self.start_month, self.start_day)
        except ValueError:
            raise ValueError(
                f"start_month/start_day {self.start_month}/{self.start_day} is not a date in a non-leap year"
            ) from None
        return self

    @property
    def timestep_minutes(self) -> float:
        return 60.0 / self.timesteps_per_hour

    @property
    def tick_minutes(self) -> float:
        return self.timestep_minutes * self.ticks_timesteps

    @property
    def start(self) -> datetime:
        return datetime(SIM_YEAR, self.start_month, self.start_day)

    @property
    def end_date(self) -> date:
        """The last simulated day (inclusive)."""
        return (self.start + timedelta(days=self.days - 1)).date()

    @property
    def total_timesteps(self) -> int:
        return self.days * 24 * self.timesteps_per_hour

    @classmethod
    def parse(cls, options: dict[str, Any] | None) -> "EnergyPlusOptions":
        """Validate ``adapter.options``; errors become one ``ValueError`` naming each field."""
        return parse_options(cls, "energyplus", options)

    def model_path(self) -> Path:
        return _resolve(self.model, "model", ("*.idf", "*.epJSON"))

    def weather_path(self) -> Path:
        return _resolve(self.weather, "weather", ("*.epw",))

    def sizing_weather_path(self) -> Path | None:
        """The weather file the HVAC is hard-sized with; None when it is the run's own."""
        if self.sizing_weather is None:
            return None
        p = _resolve(self.sizing_weather, "weather", ("*.epw",))
        return None if p == self.weather_path() else p


def _resolve(name: str, kind: str, patterns: tuple[str, ...]) -> Path:
    p = Path(name).expanduser()
    if p.is_file():
        return p.resolve()
    sub = _data_dir() / kind
    q = sub / name
    if q.is_file():
        return q
    available = sorted(f.name for pat in patterns for f in sub.glob(pat))
    raise ValueError(
        f"adapter.options.{kind}: {name!r} is neither a file nor one of the packaged {kind}s "
        f"in {sub}: {', '.join(available)}"
    )


# --------------------------------------------------------------------------------------------
# The model copy


@dataclass(frozen=True)
class _ZoneMap:
    """Where a conditioned EnergyPlus zone's points live in the model."""

    zone: str  # EnergyPlus zone name as spelled in the model
    terminal: str
    terminal_type: str
    outlet_node: str
    reheat_coil: str | None  # electric reheat coil name, else None
    min_flow_schedule: str


def _convert_to_epjson(model: Path, workdir: Path) -> dict[str, Any]:
    if model.suffix.lower() == ".epjson":
        return json.loads(model.read_text())
    api = _api()
    conv_dir = workdir / "convert"
    conv_dir.mkdir()
    src = conv_dir / ("model" + model.suffix.lower())
    shutil.copyfile(model, src)
    state = api.state_manager.new_state()
    try:
        api.runtime.set_console_output_status(state, False)
        rc = api.runtime.run_energyplus(state, ["--convert-only", "-d", str(conv_dir), str(src)])
    finally:
        api.state_manager.delete_state(state)
    out = conv_dir / "model.epJSON"
    if rc != 0 or not out.is_file():
        raise AdapterError(f"EnergyPlus could not convert {model} to epJSON (rc {rc}): {_err_tail(conv_dir)}")
    data = json.loads(out.read_text())
    shutil.rmtree(conv_dir, ignore_errors=True)
    return data


def _conditioned_zones(model: dict[str, Any]) -> dict[str, _ZoneMap]:
    """Zones served by a single-duct VAV terminal, keyed by upper-case zone name."""
    adus = {k.upper(): v for k, v in model.get("ZoneHVAC:AirDistributionUnit", {}).items()}
    eq_lists = {k.upper(): v for k, v in model.get("ZoneHVAC:EquipmentList", {}).items()}
    terminals: dict[str, tuple[str, str, dict[str, Any]]] = {}
    for ttype in _VAV_TERMINALS:
        for name, obj in model.get(ttype, {}).items():
            terminals[name.upper()] = (ttype, name, obj)
    zones: dict[str, _ZoneMap] = {}
    for conn in model.get("ZoneHVAC:EquipmentConnections", {}).values():
        zname = conn["zone_name"]
        eql = eq_lists.get(str(conn.get("zone_conditioning_equipment_list_name", "")).upper())
        if not eql:
            continue
        for eq in eql.get("equipment", []):
            if eq.get("zone_equipment_object_type", "").upper() != "ZONEHVAC:AIRDISTRIBUTIONUNIT":
                continue
            adu = adus.get(str(eq.get("zone_equipment_name", "")).upper())
            if not adu or adu.get("air_terminal_object_type") not in _VAV_TERMINALS:
                continue
            term = terminals.get(str(adu.get("air_terminal_name", "")).upper())
            if not term:
                continue
            ttype, tname, tobj = term
            coil = None
            if tobj.get("reheat_coil_object_type") == "Coil:Heating:Electric":
                coil = tobj.get("reheat_coil_name")
            zones[zname.upper()] = _ZoneMap(
                zone=zname,
                terminal=tname,
                terminal_type=ttype,
                outlet_node=tobj.get("air_outlet_node_name") or adu["air_distribution_unit_outlet_node_name"],
                reheat_coil=coil,
                min_flow_schedule=f"{zname} MinFlowFrac",
            )
            break
    return zones


_DROP_OUTPUTS = (
    "Output:SQLite",
    "OutputControl:Table:Style",
    "Output:Table:SummaryReports",
    "Output:Table:Monthly",
    "Output:Table:TimeBins",
    "Output:Table:Annual",
    "Output:Variable",
    "Output:Meter",
    "Output:Meter:MeterFileOnly",
    "Output:Meter:Cumulative",
    "Output:Meter:Cumulative:MeterFileOnly",
    "Output:Surfaces:Drawing",
    "Output:Surfaces:List",
    "Output:Constructions",
    "Output:VariableDictionary",
    "Output:EnvironmentalImpactFactors",
)


def _prepare_model(model: dict[str, Any], opts: EnergyPlusOptions, zones: dict[str, _ZoneMap]) -> None:
    """Edit the epJSON in place (see the module docstring)."""
    end = opts.end_date
    model["RunPeriod"] = {
        "Regula run period": {
            "begin_month": opts.start_month,
            "begin_day_of_month": opts.start_day,
            "begin_year": SIM_YEAR,
            "end_month": end.month,
            "end_day_of_month": end.day,
            "end_year": end.year,
            "day_of_week_for_start_day": opts.start.strftime("%A"),
            "apply_weekend_holiday_rule": "No",
            "use_weather_file_daylight_saving_period": "No",
            "use_weather_file_holidays_and_special_days": "No",
            "use_weather_file_rain_indicators": "Yes",
            "use_weather_file_snow_indicators": "Yes",
        }
    }
    model["Timestep"] = {"Timestep 1": {"number_of_timesteps_per_hour": opts.timesteps_per_hour}}
    for sp in model.get("Sizing:Parameters", {}).values():
        sp["timesteps_in_averaging_window"] = opts.timesteps_per_hour
    sims = model.setdefault("SimulationControl", {"SimulationControl 1": {}})
    for sc in sims.values():
        sc["run_simulation_for_sizing_periods"] = "No"
        sc["run_simulation_for_weather_file_run_periods"] = "Yes"
        sc["do_hvac_sizing_simulation_for_sizing_periods"] = "No"
    for key in _DROP_OUTPUTS:
        model.pop(key, None)
    # One run-period total (tiny .eso/.mtr) so EnergyPlus does not warn "no reporting elements".
    model["Output:Meter"] = {
        "Regula HVAC total": {"key_name": "Electricity:HVAC", "reporting_frequency": "RunPeriod"}
    }
    if not opts.daylight_saving:
        model.pop("RunPeriodControl:DaylightSavingTime", None)
    limits = model.setdefault("ScheduleTypeLimits", {})
    if "Fraction" not in limits:
        limits["Fraction"] = {
            "lower_limit_value": 0.0,
            "upper_limit_value": 1.0,
            "numeric_type": "Continuous",
        }
    consts = model.setdefault("Schedule:Constant", {})
    for zm in zones.values():
        term = model[zm.terminal_type][zm.terminal]
        frac = term.get("constant_minimum_air_flow_fraction", DEFAULT_MIN_FLOW_FRACTION)
        if not isinstance(frac, (int, float)):  # "Autosize" etc.
            frac = DEFAULT_MIN_FLOW_FRACTION
        term["zone_minimum_air_flow_input_method"] = "Scheduled"
        term["constant_minimum_air_flow_fraction"] = frac
        term["minimum_air_flow_fraction_schedule_name"] = zm.min_flow_schedule
        consts[zm.min_flow_schedule] = {"schedule_type_limits_name": "Fraction", "hourly_value": frac}


_SIZING_CACHE: dict[tuple[str, str], dict[tuple[str, str, str], float]] = {}
_SIZING_LOCK = threading.Lock()


def _field_key(description: str) -> str:
    """eio "Design Size Maximum Air Flow Rate [m3/s]" -> epJSON field "maximum_air_flow_rate"."""
    d = description.strip()
    if d.lower().startswith("design size "):
        d = d[len("design size "):]
    d = d.split("[", 1)[0]
    return "_".join("".join(c if c.isalnum() else " " for c in d.lower()).split())


def _parse_component_sizes(eio: Path) -> dict[tuple[str, str, str], float]:
    """(object type upper, object name upper, epJSON field) -> size from "Component Sizing Information"."""
    sizes: dict[tuple[str, str, str], float] = {}
    for line in eio.read_text(errors="replace").splitlines():
        if not line.startswith(" Component Sizing Information,"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 5:
            continue
        try:
            value = float(parts[4])
        except ValueError:
            continue
        sizes[(parts[1].upper(), parts[2].upper(), _field_key(parts[3]))] = value
    return sizes


def _design_sizes(model: dict[str, Any], opts: EnergyPlusOptions, sizing_weather: Path, workdir: Path
                  ) -> dict[tuple[str, str, str], float]:
    """Run EnergyPlus sizing (and one day) of ``model`` with ``sizing_weather``; its component sizes.

    Cached per process on (model, weather): every run of a benchmark with the same building and
    sizing weather gets the same fixed sizes without another sizing pass.
    """
    copy = json.loads(json.dumps(model))
    copy["RunPeriod"] = {"Regula sizing pass": {**next(iter(model["RunPeriod"].values())),
                                                "begin_month": 1, "begin_day_of_month": 1,
                                                "end_month": 1, "end_day_of_month": 1,
                                                "end_year": SIM_YEAR, "day_of_week_for_start_day": "Sunday"}}
    text = json.dumps(copy, sort_keys=True)
    import hashlib

    key = (hashlib.sha256(text.encode()).hexdigest(), str(sizing_weather))
    with _SIZING_LOCK:
        if key in _SIZING_CACHE:
            return _SIZING_CACHE[key]
        d = workdir / "sizing"
        d.mkdir(exist_ok=True)
        (d / "in.epJSON").write_text(text)
        api = _api()
        state = api.state_manager.new_state()
        try:
            api.runtime.set_console_output_status(state, False)
            rc = api.runtime.run_energyplus(state, ["-d", str(d / "out"), "-w", str(sizing_weather), str(d / "in.epJSON")])
        finally:
            api.state_manager.delete_state(state)
        eio = d / "out" / "eplusout.eio"
        if rc != 0 or not eio.is_file():
            raise AdapterError(f"the sizing pass with {sizing_weather.name} failed (rc {rc}): {_err_tail(d / 'out')}")
        sizes = _parse_component_sizes(eio)
        shutil.rmtree(d, ignore_errors=True)
        _SIZING_CACHE[key] = sizes
        return sizes


def _apply_hard_sizes(model: dict[str, Any], sizes: dict[tuple[str, str, str], float]) -> int:
    """Replace every "Autosize" field that the sizing pass reported with its value; count them."""
    n = 0
    for otype, objs in model.items():
        if not isinstance(objs, dict):
            continue
        ot = otype.upper()
        for name, obj in objs.items():
            if not isinstance(obj, dict):
                continue
            for fld, val in list(obj.items()):
                if isinstance(val, str) and val.lower() == "autosize":
                    v = sizes.get((ot, name.upper(), fld))
                    if v is not None:
                        obj[fld] = v
                        n += 1
    return n


def _epw_elevation(epw: Path) -> float | None:
    """Field 10 of the EPW LOCATION header line, metres."""
    try:
        with epw.open(errors="replace") as fh:
            fields = fh.readline().strip().split(",")
        return float(fields[9]) if fields[0].upper() == "LOCATION" else None
    except (OSError, ValueError, IndexError):
        return None


def _err_tail(outdir: Path, n: int = 12) -> str:
    """The severe / fatal messages of eplusout.err (with their continuation lines)."""
    err = outdir / "eplusout.err"
    try:
        lines = err.read_text(errors="replace").splitlines()
    except OSError:
        return "(no eplusout.err)"
    keep: list[str] = []
    in_severe = False
    for ln in lines:
        if "** Severe" in ln or "**  Fatal" in ln:
            in_severe = True
        elif "**   ~~~   **" not in ln:
            in_severe = False
        if in_severe:
            keep.append(ln.strip())
    return " | ".join((keep or [ln.strip() for ln in lines])[-n:])


# --------------------------------------------------------------------------------------------
# The simulation thread

_ZONE_VARS = {
    "temp": ("Zone Air Temperature", "zone"),
    "rh": ("Zone Air Relative Humidity", "zone"),
    "occ": ("Zone People Occupant Count", "zone"),
    "htg_sp": ("Zone Thermostat Heating Setpoint Temperature", "zone"),
    "clg_sp": ("Zone Thermostat Cooling Setpoint Temperature", "zone"),
    "mdot": ("System Node Mass Flow Rate", "node"),
    "sat": ("System Node Temperature", "node"),
    "min_frac": ("Schedule Value", "schedule"),
    "reheat_w": ("Heating Coil Electricity Rate", "coil"),
}
_SITE_VARS = {
    "oat": ("Site Outdoor Air Drybulb Temperature", "Environment"),
    "orh": ("Site Outdoor Air Relative Humidity", "Environment"),
}
_METERS = {"elec": "Electricity:HVAC", "gas": "NaturalGas:HVAC"}


_WORKDIR_PREFIX = "regula-eplus-"
_OWNER_FILE = "owner.pid"


def _sweep_stale_workdirs() -> None:
    """Remove temp dirs left by processes that died without close() (SIGKILL, SIGTERM).

    Only dirs carrying an owner file of this host whose process is gone are touched.
    """
    host = socket.gethostname()
    try:
        candidates = list(Path(tempfile.gettempdir()).glob(_WORKDIR_PREFIX + "*"))
    except OSError:
        return
    for d in candidates:
        try:
            pid_s, owner_host = (d / _OWNER_FILE).read_text().split()
            pid = int(pid_s)
        except (OSError, ValueError):
            continue
        if owner_host != host or pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue  # still running
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except OSError:  # e.g. PermissionError: someone else's live process
            continue


class _Done:
    """Sentinel on the observation queue: the run ended (``error`` None) or failed."""

    def __init__(self, error: str | None = None) -> None:
        self.error = error


@dataclass(frozen=True)
class ModelZoneInfo:
    """Sizes of one conditioned zone, read from EnergyPlus after sizing."""

    zone: str
    floor_area_m2: float
    volume_m3: float
    terminal_max_airflow_m3s: float

    @property
    def height_m(self) -> float:
        return self.volume_m3 / self.floor_area_m2

    @property
    def terminal_max_airflow_cfm(self) -> float:
        return self.terminal_max_airflow_m3s * M3S_TO_CFM


class _Simulation:
    """EnergyPlus in a daemon thread, stepped tick by tick from the caller's thread."""

    def __init__(self, opts: EnergyPlusOptions, zones: dict[str, str]) -> None:
        """``zones``: zone id -> EnergyPlus zone name (validated against the model here)."""
        self.opts = opts
        self._api = _api()
        self._state: Any = None
        self._thread: threading.Thread | None = None
        self._obs_q: queue.Queue[Any] = queue.Queue(maxsize=1)
        self._act_q: queue.Queue[Any] = queue.Queue(maxsize=1)
        self._closing = threading.Event()
        self._closed = False
        self._finished = False
        _sweep_stale_workdirs()
        self._workdir = Path(tempfile.mkdtemp(prefix=_WORKDIR_PREFIX))
        (self._workdir / _OWNER_FILE).write_text(f"{os.getpid()} {socket.gethostname()}\n")
        _open_sims.add(self)
        try:
            self._setup(zones)
        except BaseException:
            self.close()
            raise

    # -- set-up (caller's thread) --------------------------------------------------------------

    def _setup(self, zones: dict[str, str]) -> None:
        opts = self.opts
        model_path = opts.model_path()
        weather_path = opts.weather_path()
        model = _convert_to_epjson(model_path, self._workdir)
        conditioned = _conditioned_zones(model)
        valid = sorted(z.zone for z in conditioned.values())
        self.zone_maps: dict[str, _ZoneMap] = {}
        for zid, ep_name in zones.items():
            zm = conditioned.get(str(ep_name).upper())
            if zm is None:
                raise ValueError(
                    f"zone {zid!r}: {ep_name!r} is not a VAV-conditioned zone of {model_path.name}; "
                    f"valid EnergyPlus zone names: {', '.join(valid)}"
                )
            other = next((z for z, m in self.zone_maps.items() if m.zone == zm.zone), None)
            if other is not None:
                raise ValueError(f"zones {other!r} and {zid!r} both name EnergyPlus zone {zm.zone!r}")
            self.zone_maps[zid] = zm
        _prepare_model(model, opts, conditioned)
        # Hard sizing with another weather file: terminal max flows then come from the model.
        self.hard_sized_terminal_m3s: dict[str, float] = {}
        sizing_path = opts.sizing_weather_path()
        if sizing_path is not None:
            sizes = _design_sizes(model, opts, sizing_path, self._workdir)
            self.hard_sized_fields = _apply_hard_sizes(model, sizes)
            for zid, zm in self.zone_maps.items():
                v = model[zm.terminal_type][zm.terminal].get("maximum_air_flow_rate")
                if not isinstance(v, (int, float)):
                    raise AdapterError(f"sizing pass with {sizing_path.name}: no maximum air flow for {zm.terminal}")
                self.hard_sized_terminal_m3s[zid] = float(v)
        # EnergyPlus takes the site elevation from the weather file for weather-file run periods.
        elevation = _epw_elevation(weather_path)
        if elevation is None:
            site_loc = next(iter(model.get("Site:Location", {}).values()), {})
            elevation = float(site_loc.get("elevation", 0.0))
        self.elevation_m = elevation
        self.air_density_kg_m3 = std_air_density(elevation)
        self.model_file = self._workdir / "in.epJSON"
        self.model_file.write_text(json.dumps(model))
        self.outdir = self._workdir / "out"
        self.outdir.mkdir()

        api = self._api
        self._state = api.state_manager.new_state()
        st = self._state
        api.runtime.set_console_output_status(st, False)
        for zm in self.zone_maps.values():
            for var, kind in _ZONE_VARS.values():
                key = self._key(zm, kind)
                if key:
                    api.exchange.request_variable(st, var, key)
        for var, key in _SITE_VARS.values():
            api.exchange.request_variable(st, var, key)
        api.runtime.callback_begin_zone_timestep_after_init_heat_balance(st, self._on_begin)
        api.runtime.callback_end_zone_timestep_after_zone_reporting(st, self._on_end)

        self._handles_ready = False
        self._steps = 0
        self._started = False
        self._pending: list[tuple[int, float | None]] = []
        self._meter_acc = {k: 0.0 for k in _METERS}
        self._args = ["-d", str(self.outdir), "-w", str(weather_path), str(self.model_file)]
        self._thread = threading.Thread(target=self._run, name="energyplus", daemon=True)
        self._thread.start()
        first = self._get()  # blocks through sizing and warmup
        self.first_observation = first

    @staticmethod
    def _key(zm: _ZoneMap, kind: str) -> str | None:
        return {
            "zone": zm.zone,
            "node": zm.outlet_node,
            "terminal": zm.terminal,
            "coil": zm.reheat_coil,
            "schedule": zm.min_flow_schedule,
        }[kind]

    # -- EnergyPlus thread ---------------------------------------------------------------------

    def _run(self) -> None:
        try:
            rc = self._api.runtime.run_energyplus(self._state, self._args)
        except BaseException as exc:  # noqa: BLE001 - anything must reach the caller
            self._put(_Done(f"EnergyPlus raised {type(exc).__name__}: {exc}"))
            return
        if self._closing.is_set():
            self._put(_Done(None))
        elif rc != 0:
            self._put(_Done(f"EnergyPlus exited with code {rc}: {_err_tail(self.outdir)}"))
        elif self._steps < self.opts.total_timesteps:
            self._put(
                _Done(
                    f"EnergyPlus ended after {self._steps} of {self.opts.total_timesteps} timesteps: "
                    f"{_err_tail(self.outdir)}"
                )
            )
        else:
            self._put(_Done(None))

    def _put(self, item: Any) -> None:
        while not self._closing.is_set():
            try:
                self._obs_q.put(item, timeout=0.2)
                return
            except queue.Full:
                continue

    def _wait_action(self) -> list[tuple[int, float | None]] | None:
        while True:
            try:
                return self._act_q.get(timeout=0.2)
            except queue.Empty:
                if self._closing.is_set():
                    return None

    def _active(self, st: Any) -> bool:
        if self._closing.is_set() or self._failed_in_callback:
            return False
        if not self._started:
            # Sizing, warmup or another environment: not ours. Once the run period has begun
            # (one RunPeriod, no sizing-period simulations) these flags cannot change again.
            ex = self._api.exchange
            if not ex.api_data_fully_ready(st) or ex.warmup_flag(st) or ex.kind_of_sim(st) != 3:
                return False
        return self._steps < self.opts.total_timesteps

    _failed_in_callback = False

    def _fail(self, st: Any, exc: BaseException) -> None:
        self._failed_in_callback = True
        self._put(_Done(f"error in the EnergyPlus callback: {type(exc).__name__}: {exc}"))
        self._api.runtime.stop_simulation(st)

    _PRIME_STEPS = 3

    def _prime(self, st: Any) -> None:
        """``prime_vav_minimum``: the run period's first warmup timesteps at VAV minimum 0."""
        ex = self._api.exchange
        if not ex.api_data_fully_ready(st) or not ex.warmup_flag(st) or ex.kind_of_sim(st) != 3:
            return
        if not hasattr(self, "_prime_h"):
            self._prime_h = [ex.get_actuator_handle(st, "Schedule:Constant", "Schedule Value", zm.min_flow_schedule)
                             for zm in self.zone_maps.values()]
            self._prime_n = 0
        self._prime_n += 1
        for h in self._prime_h:
            if h >= 0:
                if self._prime_n <= self._PRIME_STEPS:
                    ex.set_actuator_value(st, h, 0.0)
                elif self._prime_n == self._PRIME_STEPS + 1:
                    ex.reset_actuator(st, h)

    def _on_begin(self, st: Any) -> None:
        try:
            if self.opts.prime_vav_minimum and not self._started and not self._closing.is_set():
                self._prime(st)
            if not self._active(st):
                return
            if not self._started:
                self._started = True
                self._init_handles(st)
                obs = self._observe(st)
                obs["energy"] = {k: (0.0 if self._meter_h[k] >= 0 else None) for k in _METERS}
                obs["steps"] = 0
                self._put(obs)
                action = self._wait_action()
                if action is None:
                    self._api.runtime.stop_simulation(st)
                    return
                self._pending = action
            if self._pending:
                ex = self._api.exchange
                for handle, value in self._pending:
                    if value is None:
                        ex.reset_actuator(st, handle)
                    else:
                        ex.set_actuator_value(st, handle, value)
                self._pending = []
        except BaseException as exc:  # noqa: BLE001
            self._fail(st, exc)

    def _on_end(self, st: Any) -> None:
        try:
            if not self._active(st) or not self._started:
                return
            ex = self._api.exchange
            for k, h in self._meter_h.items():
                if h >= 0:
                    self._meter_acc[k] += ex.get_meter_value(st, h)
            self._steps += 1
            if self._steps % self.opts.ticks_timesteps and self._steps < self.opts.total_timesteps:
                return
            # The step count is the clock; cross-check it against EnergyPlus' own.
            step_min = self._steps * self.opts.timestep_minutes
            ep_min = ex.hour(st) * 60 + ex.zone_time_step_number(st) * self.opts.timestep_minutes
            if abs((step_min - ep_min) % 1440) > 1e-6 and abs((step_min - ep_min) % 1440 - 1440) > 1e-6:
                raise RuntimeError(
                    f"clock out of step: step {self._steps} is {step_min % 1440:.0f} min into the day, "
                    f"EnergyPlus says hour {ex.hour(st)} timestep {ex.zone_time_step_number(st)}"
                )
            obs = self._observe(st)
            obs["energy"] = {k: (v if self._meter_h[k] >= 0 else None) for k, v in self._meter_acc.items()}
            obs["steps"] = self._steps
            self._meter_acc = {k: 0.0 for k in _METERS}
            self._put(obs)
            action = self._wait_action()
            if action is None:
                self._api.runtime.stop_simulation(st)
                return
            self._pending = action
        except BaseException as exc:  # noqa: BLE001
            self._fail(st, exc)

    def _init_handles(self, st: Any) -> None:
        ex = self._api.exchange
        self._zone_h: dict[str, dict[str, int]] = {}
        self.actuators: dict[str, dict[str, int]] = {}
        self.terminal_max_m3s: dict[str, float] = {}
        self.zone_area_m2: dict[str, float] = {}
        self.zone_volume_m3: dict[str, float] = {}
        missing: list[str] = []
        for zid, zm in self.zone_maps.items():
            hs: dict[str, int] = {}
            for name, (var, kind) in _ZONE_VARS.items():
                key = self._key(zm, kind)
                hs[name] = ex.get_variable_handle(st, var, key) if key else -1
            if hs["temp"] < 0:
                missing.append(f"{zid}: output variable Zone Air Temperature of {zm.zone}")
            self._zone_h[zid] = hs
            acts = {
                "htg": ex.get_actuator_handle(st, "Zone Temperature Control", "Heating Setpoint", zm.zone),
                "clg": ex.get_actuator_handle(st, "Zone Temperature Control", "Cooling Setpoint", zm.zone),
                "min_frac": ex.get_actuator_handle(
                    st, "Schedule:Constant", "Schedule Value",
                    zm.min_flow_schedule,
                ),
            }
            for what, h in acts.items():
                if h < 0:
                    missing.append(f"{zid}: actuator {what} of {zm.zone}")
            self.actuators[zid] = acts
            # The terminal's autosized maximum = max(final zone design cooling, heating volume
            # flow) (SingleDuct VAV sizing); matches the .eio "Design Size Maximum Air Flow Rate".
            flows = []
            for var in ("Final Zone Design Cooling Volume Flow", "Final Zone Design Heating Volume Flow"):
                h = ex.get_internal_variable_handle(st, var, zm.zone)
                if h >= 0:
                    flows.append(ex.get_internal_variable_value(st, h))
            if not flows:
                missing.append(f"{zid}: internal variable Final Zone Design Cooling Volume Flow of {zm.zone}")
            self.terminal_max_m3s[zid] = max(flows) if flows else float("nan")
            if zid in self.hard_sized_terminal_m3s:  # fixed from the sizing weather's design
                self.terminal_max_m3s[zid] = self.hard_sized_terminal_m3s[zid]
            sizes = (("Zone Floor Area", self.zone_area_m2), ("Zone Air Volume", self.zone_volume_m3))
            for var, target in sizes:
                h = ex.get_internal_variable_handle(st, var, zm.zone)
                target[zid] = ex.get_internal_variable_value(st, h) if h >= 0 else float("nan")
        self._site_h = {k: ex.get_variable_handle(st, v, key) for k, (v, key) in _SITE_VARS.items()}
        # The raw ctypes function skips the wrapper's per-call type checks (~15 % of a year's
        # run time); the handles are ints we got above.
        raw = getattr(getattr(ex, "api", None), "getVariableValue", None)
        self._get_value = raw if callable(raw) else ex.get_variable_value
        self._meter_h = {k: ex.get_meter_handle(st, m) for k, m in _METERS.items()}
        if missing:
            raise RuntimeError("the model lacks: " + "; ".join(missing))
        self._handles_ready = True

    def _observe(self, st: Any) -> dict[str, Any]:
        get = self._get_value
        zones = {}
        for zid, hs in self._zone_h.items():
            zones[zid] = {k: (get(st, h) if h >= 0 else None) for k, h in hs.items()}
        site = {k: (get(st, h) if h >= 0 else None) for k, h in self._site_h.items()}
        return {"zones": zones, "site": site}

    # -- caller's thread -----------------------------------------------------------------------

    def _get(self) -> dict[str, Any]:
        deadline = self.opts.step_timeout_s
        waited = 0.0
        while True:
            try:
                item = self._obs_q.get(timeout=0.25)
                break
            except queue.Empty:
                waited += 0.25
                if self._thread is not None and not self._thread.is_alive():
                    try:
                        item = self._obs_q.get_nowait()
                        break
                    except queue.Empty:
                        raise AdapterError("the EnergyPlus thread ended without a result") from None
                if waited >= deadline:
                    raise AdapterError(f"EnergyPlus did not answer within {deadline:.0f} s")
        if isinstance(item, _Done):
            self._finished = True
            if item.error:
                self._error = item.error
                raise AdapterError(item.error)
            raise SimulationFinished(f"the run period ended after {self.opts.days} day(s)")
        return item

    _error: str | None = None

    def step(self, actions: list[tuple[int, float | None]]) -> dict[str, Any]:
        if self._closed:
            raise AdapterError("the simulation is closed")
        if self._finished:
            if self._error:
                raise AdapterError(self._error)
            raise SimulationFinished(f"the run period ended after {self.opts.days} day(s)")
        try:
            self._act_q.put(actions, timeout=self.opts.step_timeout_s)
        except queue.Full:
            raise AdapterError("the EnergyPlus thread is not taking actions") from None
        return self._get()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        thread = self._thread
        if thread is not None and thread.is_alive():
            try:
                self._act_q.put_nowait(None)
            except queue.Full:
                pass
            thread.join(timeout=60)
        if self._state is not None:
            if thread is None or not thread.is_alive():
                self._api.state_manager.delete_state(self._state)
            self._state = None
        shutil.rmtree(self._workdir, ignore_errors=True)
        _open_sims.discard(self)


# --------------------------------------------------------------------------------------------
# The adapter


class EnergyPlusBuilding:
    """A simulated building behind :class:`adapters.base.BMSAdapter`.

    ``EnergyPlusBuilding(site)`` validates ``site.adapter.options`` (:class:`EnergyPlusOptions`),
    maps each zone's ``points["zone"]`` to an EnergyPlus zone (``ValueError`` before anything runs
    when it is unknown), then runs sizing and warmup (a few seconds) so that
    ``terminal_max_airflow_cfm`` is known when the constructor returns.
    """

    def __init__(self, site: Any) -> None:
        if site.adapter.kind != "energyplus":
            raise ValueError(f"site adapter kind is {site.adapter.kind!r}, not 'energyplus'")
        opts = EnergyPlusOptions.parse(site.adapter.options)
        if abs(opts.tick_minutes - float(site.site.tick_minutes)) > 1e-9:
            raise ValueError(
                f"adapter.options: ticks_timesteps {opts.ticks_timesteps} x {opts.timestep_minutes:g} min "
                f"(timesteps_per_hour {opts.timesteps_per_hour}) = {opts.tick_minutes:g} min, but "
                f"site.tick_minutes is {site.site.tick_minutes:g}"
            )
        zones: dict[str, str] = {}
        for z in site.zones:
            name = z.points.get("zone")
            if not isinstance(name, str) or not name:
                raise ValueError(f"zone {z.id!r}: points.zone must name the EnergyPlus zone (got {name!r})")
            zones[z.id] = name
        self.site = site
        self.options = opts
        self.zone_ids: tuple[str, ...] = tuple(zones)
        self._rng = np.random.default_rng(opts.seed)
        self._sim = _Simulation(opts, zones)
        sim = self._sim
        #: zone id -> EnergyPlus zone name, as spelled in the model
        self.energyplus_zones: dict[str, str] = {zid: zm.zone for zid, zm in sim.zone_maps.items()}
        #: zone id -> autosized terminal maximum airflow [cfm]
        self.terminal_max_airflow_cfm: dict[str, float] = {
            zid: v * M3S_TO_CFM for zid, v in sim.terminal_max_m3s.items()
        }
        #: zone id -> floor area [m2] / air volume [m3] (EnergyPlus internal variables)
        self.zone_floor_area_m2: dict[str, float] = dict(sim.zone_area_m2)
        self.zone_volume_m3: dict[str, float] = dict(sim.zone_volume_m3)
        #: density used for kg/s -> m3/s (EnergyPlus' standard air density at the site elevation)
        self.air_density_kg_m3: float = sim.air_density_kg_m3
        self.tick_minutes: float = opts.tick_minutes
        self.ticks_per_day: int = round(1440 / opts.tick_minutes)
        self.start: datetime = opts.start
        self._first: dict[str, Any] | None = sim.first_observation
        self._pending: dict[tuple[str, str], float | None] = {}
        self.ticks = 0  # ticks advanced so far (the first reading is tick 0)
        self._closed = False

    # -- BMSAdapter ----------------------------------------------------------------------------

    @property
    def output_dir(self) -> Path:
        """EnergyPlus' temporary output directory (removed by :meth:`close`)."""
        return self._sim.outdir

    @property
    def workdir(self) -> Path:
        return self._sim._workdir

    def read_zones(self) -> SiteReading:
        if self._closed:
            raise AdapterError("the EnergyPlus building is closed")
        if self._first is not None:
            obs, self._first = self._first, None
        else:
            actions = self._take_actions()
            obs = self._sim.step(actions)
            self.ticks += 1
        return self._reading(obs)

    def write_setpoints(self, commands: Sequence[ZoneCommand]) -> WriteResult:
        if self._closed:
            raise AdapterError("the EnergyPlus building is closed")
        written: list[str] = []
        failed: dict[str, str] = {}
        for cmd in commands:
            zid = cmd.zone_id
            if zid not in self.terminal_max_airflow_cfm:
                failed[zid] = "unknown zone id"
                continue
            htg, clg, flow = cmd.heating_setpoint_c, cmd.cooling_setpoint_c, cmd.supply_airflow_setpoint_cfm
            if not all(math.isfinite(v) for v in (htg, clg, flow)):
                failed[zid] = f"non-finite command (heating {htg}, cooling {clg}, airflow {flow})"
                continue
            if htg > clg:
                failed[zid] = f"heating setpoint {htg} above cooling setpoint {clg}"
                continue
            frac = min(max(flow / self.terminal_max_airflow_cfm[zid], 0.0), 1.0)
            self._pending[(zid, "htg")] = float(htg)
            self._pending[(zid, "clg")] = float(clg)
            self._pending[(zid, "min_frac")] = frac
            written.append(zid)
        return WriteResult(written=tuple(written), failed=failed)

    def relinquish(self, zone_ids: Sequence[str] | None = None) -> None:
        if self._closed:
            raise AdapterError("the EnergyPlus building is closed")
        ids = self.zone_ids if zone_ids is None else tuple(zone_ids)
        unknown = [z for z in ids if z not in self.terminal_max_airflow_cfm]
        if unknown:
            raise AdapterError(f"relinquish: unknown zone id(s) {unknown}")
        for zid in ids:
            for what in ("htg", "clg", "min_frac"):
                self._pending[(zid, what)] = None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._sim.close()

    def __enter__(self) -> "EnergyPlusBuilding":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------

    def _take_actions(self) -> list[tuple[int, float | None]]:
        acts = self._sim.actuators
        out = [(acts[zid][what], value) for (zid, what), value in self._pending.items()]
        self._pending = {}
        return out

    def _reading(self, obs: dict[str, Any]) -> SiteReading:
        ts = self.start + timedelta(minutes=obs["steps"] * self.options.timestep_minutes)
        noise = self.options.sensor_noise_c
        to_cfm = M3S_TO_CFM / self.air_density_kg_m3
        zones: dict[str, ZoneReading] = {}
        for zid in self.zone_ids:
            v = obs["zones"][zid]
            temp = v["temp"]
            if temp is not None and noise > 0:
                temp = temp + float(self._rng.normal(0.0, noise))
            mdot, frac = v["mdot"], v["min_frac"]
            max_cfm = self.terminal_max_airflow_cfm[zid]
            zones[zid] = ZoneReading(
                zone_id=zid,
                zone_air_temp_c=temp,
                zone_rh_pct=v["rh"],
                supply_airflow_cfm=None if mdot is None else mdot * to_cfm,
                supply_air_temp_c=v["sat"],
                occupancy_people=v["occ"],
                heating_setpoint_c=v["htg_sp"],
                cooling_setpoint_c=v["clg_sp"],
                supply_airflow_setpoint_cfm=None if frac is None else frac * max_cfm,
                reheat_power_w=v["reheat_w"],
            )
        e = obs["energy"]
        return SiteReading(
            timestamp=ts,
            outdoor_air_temp_c=obs["site"]["oat"],
            outdoor_rh_pct=obs["site"]["orh"],
            zones=zones,
            hvac_electricity_kwh=None if e["elec"] is None else e["elec"] / J_PER_KWH,
            hvac_gas_kwh=None if e["gas"] is None else e["gas"] / J_PER_KWH,
        )


def describe_model(
    model: str = DEFAULT_MODEL,
    weather: str = DEFAULT_WEATHER,
    timesteps_per_hour: int = 20,
) -> dict[str, ModelZoneInfo]:
    """Sizes of every VAV-conditioned zone (EnergyPlus zone name -> info) from a sizing run.

    Runs sizing and warmup of a one-day copy (a few seconds) and stops at the run period.
    """
    opts = EnergyPlusOptions(model=model, weather=weather, days=1, timesteps_per_hour=timesteps_per_hour)
    with tempfile.TemporaryDirectory(prefix="regula-eplus-probe-") as tmp:
        model = _convert_to_epjson(opts.model_path(), Path(tmp))
        names = sorted(z.zone for z in _conditioned_zones(model).values())
    sim = _Simulation(opts, {n: n for n in names})
    try:
        return {
            n: ModelZoneInfo(
                zone=sim.zone_maps[n].zone,
                floor_area_m2=sim.zone_area_m2[n],
                volume_m3=sim.zone_volume_m3[n],
                terminal_max_airflow_m3s=sim.terminal_max_m3s[n],
            )
            for n in names
        }
    finally:
        sim.close()
