"""The simulated building: an EnergyPlus model driven step by step (the default BMS).

``EnergyPlusBuilding(site)`` implements :class:`adapters.base.BMSAdapter`. It runs EnergyPlus
(``pyenergyplus``) in a daemon thread on an edited, temporary copy of the model and hands one
observation per *tick* (``ticks_timesteps`` zone timesteps) to the caller through queues; the
EnergyPlus thread blocks inside its timestep callback until the caller asks for the next tick.

How the copy of the model is edited: :mod:`adapters.energyplus.model`.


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

Air handlers: a site's AHUs (``points.air_loop`` = the EnergyPlus AirLoopHVAC) are read into
``SiteReading.ahus`` and written with ``write_ahus`` / ``relinquish_ahus`` (one SAT schedule per
loop, see :mod:`adapters.energyplus.ahu`); ``relinquish()`` of all zones hands the AHUs back too.
"""

from __future__ import annotations

import math
import tempfile
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from adapters.base import (
    AdapterError,
    AdapterSite,
    AhuCommand,
    AhuReading,
    SupportsAdapterSite,
    as_adapter_site,
    SiteReading,
    WriteResult,
    ZoneCommand,
    ZoneReading,
)
from adapters.energyplus.ahu import AirLoopPoints
from adapters.energyplus.model import _conditioned_zones, _convert_to_epjson
from adapters.energyplus.options import (
    DEFAULT_MODEL,
    DEFAULT_WEATHER,
    J_PER_KWH,
    M3S_TO_CFM,
    EnergyPlusOptions,
)
from adapters.energyplus.simulation import ModelZoneInfo, _Simulation


class EnergyPlusBuilding:
    """A simulated building behind :class:`adapters.base.BMSAdapter`.

    ``EnergyPlusBuilding(site)`` (an :class:`adapters.base.AdapterSite`, or a site that provides one)
    validates ``site.adapter.options`` (:class:`EnergyPlusOptions`), maps each zone's
    ``points["zone"]`` to an EnergyPlus zone (``ValueError`` before anything runs when it is
    unknown), then runs sizing and warmup (a few seconds) so that ``terminal_max_airflow_cfm`` is
    known when the constructor returns.
    """

    def __init__(self, site: AdapterSite | SupportsAdapterSite) -> None:
        site = as_adapter_site(site)
        if site.adapter.kind != "energyplus":
            raise ValueError(f"site adapter kind is {site.adapter.kind!r}, not 'energyplus'")
        opts = EnergyPlusOptions.parse(site.adapter.options)
        if abs(opts.tick_minutes - float(site.tick_minutes)) > 1e-9:
            raise ValueError(
                f"adapter.options: ticks_timesteps {opts.ticks_timesteps} x {opts.timestep_minutes:g} min "
                f"(timesteps_per_hour {opts.timesteps_per_hour}) = {opts.tick_minutes:g} min, but "
                f"site.tick_minutes is {site.tick_minutes:g}"
            )
        zones: dict[str, str] = {}
        for z in site.zones:
            name = z.points.get("zone")
            if not isinstance(name, str) or not name:
                raise ValueError(f"zone {z.zone_id!r}: points.zone must name the EnergyPlus zone (got {name!r})")
            zones[z.zone_id] = name
        served = {a.ahu_id: [zones[z] for z in a.zones if z in zones] for a in site.ahus}
        ahu_points = AirLoopPoints({a.ahu_id: a.points.get("air_loop") for a in site.ahus}, served)
        self.site: AdapterSite = site
        self.options = opts
        self.zone_ids: tuple[str, ...] = tuple(zones)
        #: AHU ids of the site, in site-file order
        self.ahu_ids: tuple[str, ...] = tuple(a.ahu_id for a in site.ahus)
        self._rng = np.random.default_rng(opts.seed)
        self._sim = _Simulation(opts, zones, ahu_points)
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
        self._pending_ahu: dict[str, float | None] = {}
        self._in_flight = False  # advance() sent this tick's commands; read_zones() receives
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
        elif self._in_flight:  # started by advance(): its actions are applied already
            self._in_flight = False
            obs = self._sim.receive()
            self.ticks += 1
        else:
            actions = self._take_actions()
            obs = self._sim.step(actions)
            self.ticks += 1
        return self._reading(obs)

    def advance(self) -> None:
        """The tick's writes are done: with ``step_ahead`` on, hand EnergyPlus the pending
        commands now and let it run the next tick's timesteps while the caller finishes this tick
        (the next :meth:`read_zones` returns their end). Off (the default), or when a step is in
        flight already, nothing happens: the commands go with the next read, as always."""
        if self._closed:
            raise AdapterError("the EnergyPlus building is closed")
        if not self.options.step_ahead or self._in_flight or self._first is not None:
            return
        self._sim.send(self._take_actions())
        self._in_flight = True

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
        if zone_ids is None:  # everything back to the building (SIGTERM, shutdown): the AHUs too
            self.relinquish_ahus()

    # -- AhuAdapter ----------------------------------------------------------------------------

    def write_ahus(self, commands: Sequence[AhuCommand]) -> WriteResult:
        """Store SAT setpoints; applied like zone commands at the next tick's first timestep."""
        if self._closed:
            raise AdapterError("the EnergyPlus building is closed")
        written: list[str] = []
        failed: dict[str, str] = {}
        for cmd in commands:
            if cmd.ahu_id not in self._sim.ahu_points.actuators:
                failed[cmd.ahu_id] = "unknown ahu id"
            elif not math.isfinite(cmd.sat_setpoint_c):
                failed[cmd.ahu_id] = f"non-finite SAT setpoint {cmd.sat_setpoint_c}"
            else:
                self._pending_ahu[cmd.ahu_id] = float(cmd.sat_setpoint_c)
                written.append(cmd.ahu_id)
        return WriteResult(written=tuple(written), failed=failed)

    def relinquish_ahus(self, ahu_ids: Sequence[str] | None = None) -> None:
        """Back to the loop's own SAT schedule (the actuator is reset)."""
        if self._closed:
            raise AdapterError("the EnergyPlus building is closed")
        ids = self.ahu_ids if ahu_ids is None else tuple(ahu_ids)
        unknown = [a for a in ids if a not in self._sim.ahu_points.actuators]
        if unknown:
            raise AdapterError(f"relinquish_ahus: unknown ahu id(s) {unknown}")
        for a in ids:
            self._pending_ahu[a] = None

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
        ahu_acts = self._sim.ahu_points.actuators
        out += [(ahu_acts[a], value) for a, value in self._pending_ahu.items()]
        self._pending = {}
        self._pending_ahu = {}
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
        ahus = {}
        for aid, v in obs.get("ahus", {}).items():
            mdot = v["mdot"]
            ahus[aid] = AhuReading(
                ahu_id=aid, sat_setpoint_c=v["sat_sp"], supply_air_temp_c=v["sat"], mixed_air_temp_c=v["mat"],
                outdoor_air_temp_c=v["oat"], fan_power_w=v["fan_w"],
                supply_airflow_cfm=None if mdot is None else mdot * to_cfm,
            )
        e = obs["energy"]
        return SiteReading(
            timestamp=ts,
            outdoor_air_temp_c=obs["site"]["oat"],
            outdoor_rh_pct=obs["site"]["orh"],
            zones=zones,
            hvac_electricity_kwh=None if e["elec"] is None else e["elec"] / J_PER_KWH,
            hvac_gas_kwh=None if e["gas"] is None else e["gas"] / J_PER_KWH,
            ahus=ahus,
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
