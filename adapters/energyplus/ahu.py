"""Air handlers (AHUs) of an EnergyPlus model: supply-air temperature as a writable point.

In the DOE reference models every ``AirLoopHVAC`` takes its supply-air temperature (SAT) from a
``SetpointManager:Scheduled`` on the loop's supply outlet node, and the coil / mixed-air
setpoints follow it through ``SetpointManager:MixedAir`` objects. The medium office's three loops
share one schedule (``Seasonal-Reset-Supply-Air-Temp-Sch``, 12.8 degC all year), so the copy of
the model gives each loop's manager **its own copy** of its schedule ("<loop> SAT Sch", same
object type and values: nothing changes until a command comes) and the SAT point is the
schedule actuator (<schedule type>, "Schedule Value", "<loop> SAT Sch"). Actuating the outlet
node's setpoint instead does nothing (the MixedAir managers have placed the coil setpoints from
the schedule already; see shared/notes/ahu.md). Relinquish resets the actuator: the loop is back
on its own schedule.

Read per loop, at the end of each tick (instantaneous values of its last timestep):
"System Node Setpoint Temperature" and "System Node Temperature" of the supply outlet node (SAT
setpoint in force, measured SAT), "System Node Temperature" of the outdoor-air mixer's mixed-air
and outdoor-air inlet nodes, "System Node Mass Flow Rate" of the supply outlet node and the supply
fan's "Fan Electricity Rate" (the fan whose outlet is the supply outlet node, when there is one).

The simulation (:mod:`adapters.energyplus.simulation`) calls the hooks of :class:`AirLoopPoints`
from its model preparation, variable requests, handle set-up and observation; the building
(:mod:`adapters.energyplus.building`) turns its observations into ``AhuReading`` and its commands
into actuator values. This module imports nothing else of the package.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["AirLoopMap", "AirLoopPoints", "discover_air_loops", "SAT_SCHEDULE_SUFFIX"]

SAT_SCHEDULE_SUFFIX = " SAT Sch"
_FAN_TYPES = ("Fan:SystemModel", "Fan:VariableVolume", "Fan:ConstantVolume", "Fan:OnOff")
_SCHEDULE_TYPES = ("Schedule:Compact", "Schedule:Constant", "Schedule:Year", "Schedule:File")
_TERMINAL_TYPES = ("AirTerminal:SingleDuct:VAV:Reheat", "AirTerminal:SingleDuct:VAV:NoReheat")

# name -> (output variable, which node / object of the loop)
_LOOP_VARS = {
    "sat_sp": ("System Node Setpoint Temperature", "supply_outlet_node"),
    "sat": ("System Node Temperature", "supply_outlet_node"),
    "mat": ("System Node Temperature", "mixed_air_node"),
    "oat": ("System Node Temperature", "outdoor_air_node"),
    "mdot": ("System Node Mass Flow Rate", "supply_outlet_node"),
    "fan_w": ("Fan Electricity Rate", "fan"),
}


@dataclass(frozen=True)
class AirLoopMap:
    """Where one air loop's points live in the model."""

    loop: str  # AirLoopHVAC name as spelled in the model
    supply_outlet_node: str
    mixed_air_node: str | None
    outdoor_air_node: str | None
    fan: str | None
    setpoint_manager: str
    own_schedule: str  # the schedule the manager had in the original model
    schedule_type: str  # its object type, also the actuator's component type
    sat_schedule: str  # the loop's own copy, the actuated SAT point
    zones: tuple[str, ...]  # EnergyPlus zones served (through the loop's zone splitters)


def _upper(d: dict[str, Any]) -> dict[str, tuple[str, Any]]:
    return {k.upper(): (k, v) for k, v in d.items()}


def _find_schedule(model: dict[str, Any], name: str) -> str | None:
    for stype in _SCHEDULE_TYPES:
        if name.upper() in (k.upper() for k in model.get(stype, {})):
            return stype
    return None


def _zones_by_inlet_node(model: dict[str, Any]) -> dict[str, str]:
    """Terminal inlet node (upper) -> EnergyPlus zone name."""
    adus = _upper(model.get("ZoneHVAC:AirDistributionUnit", {}))
    eq_lists = _upper(model.get("ZoneHVAC:EquipmentList", {}))
    terminals: dict[str, dict[str, Any]] = {}
    for ttype in _TERMINAL_TYPES:
        for name, obj in model.get(ttype, {}).items():
            terminals[name.upper()] = obj
    out: dict[str, str] = {}
    for conn in model.get("ZoneHVAC:EquipmentConnections", {}).values():
        eql = eq_lists.get(str(conn.get("zone_conditioning_equipment_list_name", "")).upper())
        for eq in (eql[1].get("equipment", []) if eql else []):
            adu = adus.get(str(eq.get("zone_equipment_name", "")).upper())
            term = terminals.get(str(adu[1].get("air_terminal_name", "")).upper()) if adu else None
            if term and term.get("air_inlet_node_name"):
                out[str(term["air_inlet_node_name"]).upper()] = conn["zone_name"]
    return out


def discover_air_loops(model: dict[str, Any]) -> dict[str, AirLoopMap]:
    """Every air loop with a scheduled SAT manager on its supply outlet, keyed by upper-case name."""
    spms = {str(o.get("setpoint_node_or_nodelist_name", "")).upper(): (n, o)
            for n, o in model.get("SetpointManager:Scheduled", {}).items()
            if str(o.get("control_variable", "")).lower() == "temperature"}
    mixers = {str(o.get("return_air_stream_node_name", "")).upper(): o
              for o in model.get("OutdoorAir:Mixer", {}).values()}
    fans = {}
    for ftype in _FAN_TYPES:
        for n, o in model.get(ftype, {}).items():
            fans[str(o.get("air_outlet_node_name", "")).upper()] = n
    splitters = _upper(model.get("AirLoopHVAC:ZoneSplitter", {}))
    zone_of_inlet = _zones_by_inlet_node(model)
    loops: dict[str, AirLoopMap] = {}
    for name, loop in model.get("AirLoopHVAC", {}).items():
        outlet = str(loop.get("supply_side_outlet_node_names", ""))
        spm = spms.get(outlet.upper())
        if spm is None:
            continue
        sched = str(spm[1].get("schedule_name", ""))
        stype = _find_schedule(model, sched)
        if stype is None:
            continue
        mixer = mixers.get(str(loop.get("supply_side_inlet_node_name", "")).upper())
        demand_inlet = str(loop.get("demand_side_inlet_node_names", "")).upper()
        zones: list[str] = []
        for path in model.get("AirLoopHVAC:SupplyPath", {}).values():
            if str(path.get("supply_air_path_inlet_node_name", "")).upper() != demand_inlet:
                continue
            for comp in path.get("components", []):
                sp = splitters.get(str(comp.get("component_name", "")).upper())
                for node in (sp[1].get("nodes", []) if sp else []):
                    z = zone_of_inlet.get(str(node.get("outlet_node_name", "")).upper())
                    if z:
                        zones.append(z)
        loops[name.upper()] = AirLoopMap(
            loop=name, supply_outlet_node=outlet,
            mixed_air_node=mixer.get("mixed_air_node_name") if mixer else None,
            outdoor_air_node=mixer.get("outdoor_air_stream_node_name") if mixer else None,
            fan=fans.get(outlet.upper()), setpoint_manager=spm[0], own_schedule=sched, schedule_type=stype,
            sat_schedule=f"{name}{SAT_SCHEDULE_SUFFIX}", zones=tuple(zones),
        )
    return loops


class AirLoopPoints:
    """The AHU side of one simulation: model edit, variable requests, handles, observation.

    ``ahus``: AHU id -> air loop name (``points.air_loop`` of the site's ``[[ahus]]``).
    ``served``: AHU id -> the EnergyPlus zone names the site says it serves; each must be one
    of the loop's zones (``ValueError`` otherwise, before anything runs).
    """

    def __init__(self, ahus: dict[str, str], served: dict[str, list[str]] | None = None) -> None:
        self.ahus = dict(ahus)
        self.served = served or {}
        self.loops: dict[str, AirLoopMap] = {}
        self.actuators: dict[str, int] = {}
        self._handles: dict[str, dict[str, int]] = {}

    def prepare(self, model: dict[str, Any], model_name: str = "the model") -> None:
        """Validate the AHUs against ``model`` (epJSON) and give each loop its own SAT schedule."""
        found = discover_air_loops(model)
        valid = ", ".join(sorted(m.loop for m in found.values())) or "(none)"
        for ahu_id, loop_name in self.ahus.items():
            if not isinstance(loop_name, str) or not loop_name:
                raise ValueError(f"ahu {ahu_id!r}: points.air_loop must name the EnergyPlus air loop (got {loop_name!r})")
            m = found.get(loop_name.upper())
            if m is None:
                raise ValueError(f"ahu {ahu_id!r}: {loop_name!r} is not an air loop of {model_name} with a scheduled "
                                 f"SAT setpoint manager; valid air loops: {valid}")
            other = next((a for a, lm in self.loops.items() if lm.loop == m.loop), None)
            if other is not None:
                raise ValueError(f"ahus {other!r} and {ahu_id!r} both name air loop {m.loop!r}")
            loop_zones = {z.upper() for z in m.zones}
            stray = [z for z in self.served.get(ahu_id, []) if str(z).upper() not in loop_zones]
            if stray:
                raise ValueError(f"ahu {ahu_id!r}: air loop {m.loop!r} does not serve {stray}; it serves "
                                 f"{', '.join(m.zones)}")
            self.loops[ahu_id] = m
        for m in self.loops.values():
            src = next(v for k, v in model[m.schedule_type].items() if k.upper() == m.own_schedule.upper())
            model[m.schedule_type][m.sat_schedule] = copy.deepcopy(src)
            model["SetpointManager:Scheduled"][m.setpoint_manager]["schedule_name"] = m.sat_schedule

    def _key(self, m: AirLoopMap, what: str) -> str | None:
        return getattr(m, what)

    def request(self, exchange: Any, state: Any) -> None:
        for m in self.loops.values():
            for var, what in _LOOP_VARS.values():
                key = self._key(m, what)
                if key:
                    exchange.request_variable(state, var, key)

    def init_handles(self, exchange: Any, state: Any) -> list[str]:
        """Variable and actuator handles; what the model lacks (a missing SAT point is fatal)."""
        missing: list[str] = []
        for ahu_id, m in self.loops.items():
            hs = {}
            for name, (var, what) in _LOOP_VARS.items():
                key = self._key(m, what)
                hs[name] = exchange.get_variable_handle(state, var, key) if key else -1
            if hs["sat"] < 0:
                missing.append(f"ahu {ahu_id}: System Node Temperature of {m.supply_outlet_node}")
            self._handles[ahu_id] = hs
            h = exchange.get_actuator_handle(state, m.schedule_type, "Schedule Value", m.sat_schedule)
            if h < 0:
                missing.append(f"ahu {ahu_id}: actuator {m.schedule_type} Schedule Value of {m.sat_schedule}")
            self.actuators[ahu_id] = h
        return missing

    def observe(self, get: Callable[[Any, int], float], state: Any) -> dict[str, dict[str, float | None]]:
        return {a: {k: (get(state, h) if h >= 0 else None) for k, h in hs.items()} for a, hs in self._handles.items()}
