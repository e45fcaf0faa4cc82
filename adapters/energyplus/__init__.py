"""The simulated building: the DOE medium office on EnergyPlus (pyenergyplus), the default BMS.

Owns everything EnergyPlus: the ``[adapter.options]`` of an ``energyplus`` site (``options``), the
edited copy of the model and its hard sizing (``model``), EnergyPlus in its own thread stepped tick
by tick (``simulation``), the :class:`adapters.base.BMSAdapter` on top (``building``), the air
handlers' SAT points (``ahu``) and the example site generator (``example_site``). It may import :mod:`adapters.base`, pyenergyplus, numpy
and pydantic; never ``service``, ``policies`` or the other adapters. The public names are
re-exported here (``from adapters.energyplus import EnergyPlusBuilding``).
"""

from adapters.energyplus.ahu import AirLoopMap, discover_air_loops
from adapters.energyplus.building import EnergyPlusBuilding, describe_model
from adapters.energyplus.example_site import (
    DESIGN_M2_PER_PERSON,
    medium_office_ahus,
    medium_office_site,
    medium_office_zone_id,
    to_toml,
    write_example_site,
)
from adapters.energyplus.model import (
    _apply_hard_sizes,
    _conditioned_zones,
    _convert_to_epjson,
    _field_key,
    _parse_component_sizes,
    _prepare_model,
    std_air_density,
)
from adapters.energyplus.options import (
    DEFAULT_MODEL,
    DEFAULT_WEATHER,
    J_PER_KWH,
    M3S_TO_CFM,
    SIM_YEAR,
    EnergyPlusOptions,
)
from adapters.energyplus.simulation import ModelZoneInfo, _Simulation

__all__ = [
    "EnergyPlusBuilding",
    "EnergyPlusOptions",
    "ModelZoneInfo",
    "describe_model",
    "DEFAULT_MODEL",
    "DEFAULT_WEATHER",
    "SIM_YEAR",
    "M3S_TO_CFM",
    "J_PER_KWH",
    "std_air_density",
    "medium_office_site",
    "medium_office_ahus",
    "discover_air_loops",
    "AirLoopMap",
    "medium_office_zone_id",
    "write_example_site",
    "to_toml",
    "DESIGN_M2_PER_PERSON",
    # private, re-exported for the tests that exercise them
    "_Simulation",
    "_apply_hard_sizes",
    "_conditioned_zones",
    "_convert_to_epjson",
    "_field_key",
    "_parse_component_sizes",
    "_prepare_model",
]
