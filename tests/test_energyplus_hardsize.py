"""``sizing_weather``: size the HVAC with one weather file, run with another (the building stays fixed)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("pyenergyplus")

from adapters.energyplus import (  # noqa: E402
    DEFAULT_WEATHER,
    EnergyPlusOptions,
    _apply_hard_sizes,
    _field_key,
    _parse_component_sizes,
    _Simulation,
)

OTHER = "USA_IL_University.of.Illinois-Willard.AP.725315_TMY3.epw"
ZONES = {"core": "Core_bottom", "p1": "Perimeter_bot_ZN_1", "p3": "Perimeter_top_ZN_3"}


def _max_flows(**opts) -> dict[str, float]:
    sim = _Simulation(EnergyPlusOptions(days=1, timesteps_per_hour=6, ticks_timesteps=1, **opts), ZONES)
    try:
        return dict(sim.terminal_max_m3s), json.loads(sim.model_file.read_text())
    finally:
        sim.close()


def test_field_names_and_eio_parsing(tmp_path):
    assert _field_key("Design Size Maximum Air Flow Rate [m3/s]") == "maximum_air_flow_rate"
    assert _field_key("Design Size nominal_capacity [W]") == "nominal_capacity"
    assert _field_key("Design Size high_speed_rated_sensible_heat_ratio") == "high_speed_rated_sensible_heat_ratio"
    eio = tmp_path / "x.eio"
    eio.write_text(
        "! <Component Sizing Information>, Component Type, Component Name, Input Field Description, Value\n"
        " Component Sizing Information, AirTerminal:SingleDuct:VAV:Reheat, BOX A, "
        "Design Size Maximum Air Flow Rate [m3/s], 1.25000\n"
        " Component Sizing Information, Coil:Heating:Electric, COIL A, Design Size nominal_capacity [W], 900.5\n"
    )
    sizes = _parse_component_sizes(eio)
    model = {"AirTerminal:SingleDuct:VAV:Reheat": {"Box A": {"maximum_air_flow_rate": "Autosize", "x": 1}},
             "Coil:Heating:Electric": {"Coil A": {"nominal_capacity": "Autosize"}, "Coil B": {"nominal_capacity": 5.0}}}
    assert _apply_hard_sizes(model, sizes) == 2
    assert model["AirTerminal:SingleDuct:VAV:Reheat"]["Box A"]["maximum_air_flow_rate"] == 1.25
    assert model["Coil:Heating:Electric"]["Coil B"]["nominal_capacity"] == 5.0


def test_other_weather_keeps_the_chicago_sizes():
    chicago, _ = _max_flows()
    other_auto, _ = _max_flows(weather=OTHER)
    other_fixed, model = _max_flows(weather=OTHER, sizing_weather=DEFAULT_WEATHER)
    # Without hard sizing the other weather file re-sizes the terminals ...
    assert any(abs(other_auto[z] - chicago[z]) > 1e-4 * chicago[z] for z in ZONES)
    # ... with sizing_weather = Chicago the terminal max flows are Chicago's (eio precision 1e-5).
    for z in ZONES:
        assert other_fixed[z] == pytest.approx(chicago[z], abs=1e-5)
    # and coils, fans and outdoor air are fixed values in the run's model, no longer autosized
    for otype in ("AirTerminal:SingleDuct:VAV:Reheat", "Coil:Heating:Electric", "Coil:Heating:Fuel",
                  "Coil:Cooling:DX:TwoSpeed", "Controller:OutdoorAir", "AirLoopHVAC"):
        for obj in model[otype].values():
            for k, v in obj.items():
                if k in ("maximum_hot_water_or_steam_flow_rate",):
                    continue
                assert not (isinstance(v, str) and v.lower() == "autosize"), (otype, k)
    # sizing with the run's own weather is the default behaviour
    same, _ = _max_flows(sizing_weather=DEFAULT_WEATHER)
    assert same == chicago
