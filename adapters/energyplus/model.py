"""The edited copy of the model (epJSON) and hard sizing from another weather file.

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

``sizing_weather``: ``_design_sizes`` runs a sizing pass with that weather file and
``_apply_hard_sizes`` writes its component sizes into the copy as fixed values.
"""

from __future__ import annotations

import json
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters.base import AdapterError
from adapters.energyplus.options import (
    _VAV_TERMINALS,
    DEFAULT_MIN_FLOW_FRACTION,
    SIM_YEAR,
    EnergyPlusOptions,
)
from adapters.energyplus.runtime import _api


def std_air_density(elevation_m: float) -> float:
    """EnergyPlus' ``StdRhoAir``: dry air at 20 C and the standard pressure of the elevation."""
    p = 101325.0 * (1.0 - 2.25577e-05 * elevation_m) ** 5.2559
    # Psychrometrics::PsyRhoAirFnPbTdbW(p, 20, 0): R_da = 287 J/kg K, humidity ratio floored at 1e-5.
    return p / (287.0 * (20.0 + 273.15) * (1.0 + 1.6077687e-5))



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
