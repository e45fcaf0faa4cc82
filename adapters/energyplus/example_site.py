"""The example site: the 15 conditioned zones of the DOE medium office on EnergyPlus.

``medium_office_site()`` builds the site-file data (a dict that the service's site-file parser
accepts); ``write_example_site(path)`` writes it as TOML (the shipped
``sites/medium-office-chicago.toml`` is its output with the defaults).

Every size comes from EnergyPlus itself, from a short sizing run of the same model and weather
(:func:`adapters.energyplus.describe_model`, a few seconds): floor area and height from the
internal variables "Zone Floor Area" / "Zone Air Volume" (height = volume / area), the terminal
maximum airflow from the autosized design flows (it equals the .eio "Design Size Maximum Air Flow
Rate"). The weather file re-sizes the HVAC, so a site for another weather file gets other maxima.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from adapters.energyplus.ahu import discover_air_loops
from adapters.energyplus.building import describe_model
from adapters.energyplus.model import _convert_to_epjson
from adapters.energyplus.options import DEFAULT_MODEL, DEFAULT_WEATHER, EnergyPlusOptions

__all__ = ["medium_office_site", "medium_office_ahus", "write_example_site", "medium_office_zone_id",
           "DESIGN_M2_PER_PERSON"]

# Design occupant density of the DOE medium office: 5.38 people / 100 m2 = 18.58 m2 per person.
DESIGN_M2_PER_PERSON = 18.58
SETPOINT_MIN_C = 15.5
SETPOINT_MAX_C = 28.0
TIMESTEPS_PER_HOUR = 20
TICKS_TIMESTEPS = 3  # 3 x 3 min = 9 min per tick
_FLOORS = {"bot": 1, "bottom": 1, "mid": 2, "top": 3}
# SAT bounds of the example AHUs: the model's design 12.8 degC (the guard's dew-point-safe floor)
# up to G36's 35 degC warm-up / setback supply (policies.g36).
SAT_MIN_C = 12.8
SAT_MAX_C = 35.0


def medium_office_ahus(model: str = DEFAULT_MODEL) -> list[dict[str, Any]]:
    """``[[ahus]]`` entries for the model's air loops (one per floor in the medium office)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="regula-eplus-probe-") as tmp:
        loops = discover_air_loops(_convert_to_epjson(EnergyPlusOptions(model=model).model_path(), Path(tmp)))
    out = []
    for m in sorted(loops.values(), key=lambda m: m.loop):
        zones = sorted((medium_office_zone_id(z) for z in m.zones), key=lambda zf: (not zf[0].startswith("core"), zf[0]))
        out.append({"id": m.loop.lower(), "zones": [zid for zid, _ in zones], "sat_min_c": SAT_MIN_C,
                    "sat_max_c": SAT_MAX_C, "points": {"air_loop": m.loop}})
    return out


def medium_office_zone_id(ep_zone: str) -> tuple[str, int]:
    """EnergyPlus zone name -> (zone id, floor).

    Core_bottom -> ("core_bot", 1), Perimeter_mid_ZN_3 -> ("perim_mid_3", 2).
    """
    m = re.fullmatch(r"Core_(bottom|mid|top)", ep_zone, flags=re.I)
    if m:
        level = m.group(1).lower()
        return f"core_{'bot' if level == 'bottom' else level}", _FLOORS[level]
    m = re.fullmatch(r"Perimeter_(bot|mid|top)_ZN_(\d+)", ep_zone, flags=re.I)
    if m:
        level = m.group(1).lower()
        return f"perim_{level}_{m.group(2)}", _FLOORS[level]
    raise ValueError(f"{ep_zone!r} is not a medium-office zone name")


def medium_office_site(
    weather: str = DEFAULT_WEATHER,
    days: int = 365,
    start_month: int = 1,
    start_day: int = 1,
    *,
    model: str = DEFAULT_MODEL,
    name: str | None = None,
    timezone: str = "America/Chicago",
) -> dict[str, Any]:
    """Site-file data for the medium office on ``weather`` (runs a short EnergyPlus sizing run)."""
    info = describe_model(model=model, weather=weather, timesteps_per_hour=TIMESTEPS_PER_HOUR)
    zones = []
    for ep_zone, z in info.items():
        zid, floor = medium_office_zone_id(ep_zone)
        zones.append(
            {
                "id": zid,
                "floor": floor,
                "area_m2": round(z.floor_area_m2, 2),
                "height_m": round(z.height_m, 3),
                "design_occupancy_people": round(z.floor_area_m2 / DESIGN_M2_PER_PERSON, 2),
                "setpoint_min_c": SETPOINT_MIN_C,
                "setpoint_max_c": SETPOINT_MAX_C,
                "supply_airflow_max_cfm": round(z.terminal_max_airflow_cfm, 1),
                "points": {"zone": z.zone},
            }
        )
    zones.sort(key=lambda z: (z["floor"], not z["id"].startswith("core"), z["id"]))
    where = Path(weather).stem.split(".")[0].replace("USA_", "").replace("_", " ")
    return {
        "site": {
            "name": name or f"DOE medium office (new 2004), EnergyPlus, {where}",
            "timezone": timezone,
            "tick_minutes": 60 / TIMESTEPS_PER_HOUR * TICKS_TIMESTEPS,
        },
        "adapter": {
            "kind": "energyplus",
            "options": {
                "model": model,
                "weather": weather,
                "start_month": start_month,
                "start_day": start_day,
                "days": days,
                "timesteps_per_hour": TIMESTEPS_PER_HOUR,
                "ticks_timesteps": TICKS_TIMESTEPS,
                "sensor_noise_c": 0.0,
                "seed": 0,
            },
        },
        "zones": zones,
        "ahus": medium_office_ahus(model),
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_table(lines: list[str], header: str, table: dict[str, Any]) -> None:
    lines.append(f"[{header}]")
    subtables = {}
    for k, v in table.items():
        if isinstance(v, dict) and header not in ("[zones]", "[ahus]"):
            subtables[k] = v
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    lines.append("")
    for k, v in subtables.items():
        _toml_table(lines, f"{header}.{k}", v)


def to_toml(data: dict[str, Any], header_comment: str = "") -> str:
    lines = [f"# {ln}" if ln else "#" for ln in header_comment.splitlines()]
    if lines:
        lines.append("")
    for key, value in data.items():
        if key in ("zones", "ahus"):
            continue
        _toml_table(lines, key, value)
    for zone in data.get("zones", []):
        _toml_table(lines, "[zones]", zone)
    for ahu in data.get("ahus", []):
        _toml_table(lines, "[ahus]", ahu)
    return "\n".join(lines).rstrip() + "\n"


def write_example_site(path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`medium_office_site` (``kwargs`` passed on) to ``path`` as TOML."""
    data = medium_office_site(**kwargs)
    comment = (
        "Example site: the 15 conditioned zones of the DOE reference medium office (new 2004),\n"
        "simulated by EnergyPlus (adapters.energyplus). Generated by\n"
        "adapters.energyplus.write_example_site(): areas and heights from the EnergyPlus internal\n"
        'variables "Zone Floor Area" / "Zone Air Volume", supply_airflow_max_cfm = the autosized VAV\n'
        "terminal maximum flow (sizing run with this weather file),\n"
        f"design occupancy = area / {DESIGN_M2_PER_PERSON} m2 per person.\n"
        "One tick = 3 EnergyPlus timesteps of 3 min. Timestamps are EnergyPlus' local standard time.\n"
        "[[ahus]]: the model's air loops (adapters.energyplus.ahu), SAT between the design 12.8 degC\n"
        "and G36's 35 degC warm-up supply."
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_toml(data, comment), encoding="utf-8")
    return path
