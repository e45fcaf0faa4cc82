"""``regula bms-sim``: the simulated office (EnergyPlus) served as BACnet/IP device(s).

The building (:class:`adapters.energyplus.EnergyPlusBuilding`) runs on its own simulated clock:
one tick (9 simulated minutes) every ``540 / accelerate`` wall seconds. Each tick the commanded
setpoints (the present values of the commandable objects) are written into the simulation; a point
with nothing commanded (every priority slot empty) is handed back to the building's own schedule
(``EnergyPlusBuilding.relinquish``), and its relinquishDefault follows the schedule value the
building reports.

Objects (device 0 holds the site points; zones are spread over ``devices`` devices by floor, on
ports ``port``, ``port + 1``, ...; device instance ``instance + k``). Zone ``i`` (0-based, site file
order) uses instances ``100 * (i + 1) + n``; air handler ``k`` (the site's ``[[ahus]]``, 0-based) uses
``A = 10000 + 100 * (k + 1)`` (``analog-value,10101`` is the first AHU's SAT setpoint), on the device of
its zones' floor:

====================  ================================  ==========================================
object                name                              value
====================  ================================  ==========================================
analog-input  +1      <zone>/zone_air_temp_c            zone air temperature, degC
analog-input  +2      <zone>/zone_rh_pct                zone relative humidity, %
analog-input  +3      <zone>/supply_airflow_cfm         terminal supply airflow, cfm
analog-input  +4      <zone>/supply_air_temp_c          terminal supply air temperature, degC
analog-input  +5      <zone>/occupancy_people           occupant count
analog-input  +6      <zone>/reheat_power_w             electric reheat, W
analog-input  +7..+9  <zone>/heating_setpoint_c, ...    setpoints in force in the simulation
analog-value  +1..+3  <zone>/heating_setpoint, cooling_setpoint, supply_airflow_setpoint
                                                        commandable (16-slot priority array)
analog-input  A+1     <ahu>/sat_setpoint_c              the AHU's SAT setpoint in force in the simulation
analog-input  A+2..4  <ahu>/supply_air_temp_c, mixed_air_temp_c, outdoor_air_temp_c   measured, degC
analog-input  A+5, 6  <ahu>/fan_power_w, supply_airflow_cfm   supply fan electric power W, airflow cfm
analog-value  A+1     <ahu>/sat_setpoint                commandable SAT setpoint; relinquish default:
                                                        the AHU's own schedule (12.8 degC here)
analog-input  1..4    site/outdoor_air_temp_c, site/outdoor_rh_pct, site/hvac_electricity_kwh,
                      site/hvac_gas_kwh (cumulative meters, kWh)                      (device 0)
analog-value  1       site/heartbeat                    commandable, relinquish default 0
analog-value  2       site/tick_ack                     commandable; with --lockstep the clock
                                                        waits for a new value before each tick
characterstring-value 1  site/simulated_time            ISO date-time of the last tick
binary-value  1       site/simulation_finished          active after the run period's last tick
====================  ================================  ==========================================

Test hooks: SIGUSR1 makes every device but device 0 stop answering (requests are dropped), SIGUSR2
brings them back; ``--no-rpm-device K`` makes device K reject ReadPropertyMultiple;
``--hold-until-heartbeat`` keeps the clock at the start until the heartbeat is first written;
``--lockstep`` makes each tick also wait for the client's ``tick_ack`` (the adapter's
``tick_ack_point``: written when it has consumed a reading), so a slow client never misses a tick.

``--watchdog-intervals N --watchdog-interval-s S [--watchdog-priority P]``: the BMS-side heartbeat
watchdog (:mod:`service.sim.bms_watchdog`): heartbeat unchanged for N scans S seconds apart -> Null at
priority P on every zone's and AHU's commandable point, logged.

Each tick an AHU whose SAT setpoint has a slot commanded gets it written into the simulation
(``EnergyPlusBuilding.write_ahus``); with every slot empty it is handed back to its own schedule
(``relinquish_ahus``), whose value the relinquishDefault follows.
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

log = logging.getLogger(__name__)

__all__ = ["BMSSim", "bacnet_site", "ZONE_AI", "ZONE_AV", "SITE_AI", "AHU_AI", "AHU_AV", "ahu_instance"]

ZONE_AI = ("zone_air_temp_c", "zone_rh_pct", "supply_airflow_cfm", "supply_air_temp_c", "occupancy_people",
           "reheat_power_w", "heating_setpoint_c", "cooling_setpoint_c", "supply_airflow_setpoint_cfm")
ZONE_AV = ("heating_setpoint", "cooling_setpoint", "supply_airflow_setpoint")
SITE_AI = ("outdoor_air_temp_c", "outdoor_rh_pct", "hvac_electricity_kwh", "hvac_gas_kwh")
AHU_AI = ("sat_setpoint_c", "supply_air_temp_c", "mixed_air_temp_c", "outdoor_air_temp_c", "fan_power_w",
          "supply_airflow_cfm")
AHU_AV = ("sat_setpoint",)
_UNITS = {"zone_air_temp_c": "degreesCelsius", "supply_air_temp_c": "degreesCelsius",
          "heating_setpoint_c": "degreesCelsius", "cooling_setpoint_c": "degreesCelsius",
          "heating_setpoint": "degreesCelsius", "cooling_setpoint": "degreesCelsius",
          "outdoor_air_temp_c": "degreesCelsius", "zone_rh_pct": "percentRelativeHumidity",
          "outdoor_rh_pct": "percentRelativeHumidity", "supply_airflow_cfm": "cubicFeetPerMinute",
          "supply_airflow_setpoint_cfm": "cubicFeetPerMinute", "supply_airflow_setpoint": "cubicFeetPerMinute",
          "reheat_power_w": "watts", "hvac_electricity_kwh": "kilowattHours", "hvac_gas_kwh": "kilowattHours",
          "occupancy_people": "noUnits", "sat_setpoint_c": "degreesCelsius", "sat_setpoint": "degreesCelsius",
          "mixed_air_temp_c": "degreesCelsius", "fan_power_w": "watts"}


# A thermostat keeps heating below cooling (EnergyPlus stops on an inverted dual setpoint).
_MIN_DEADBAND_C = 0.1
_THERMOSTAT_DEADBAND_C = 1.0


def zone_instance(index: int, n: int) -> int:
    return 100 * (index + 1) + n


def ahu_instance(index: int, n: int) -> int:
    return 10000 + 100 * (index + 1) + n


def ahu_device(base: Any, ahu: Any, devices: int) -> int:
    """An AHU lives on the device of its (first) zone's floor."""
    floors = [z.floor for z in base.zones]
    return device_of_floor(floors, base.zone(ahu.zones[0]).floor, devices)


def device_of_floor(floors: Sequence[int], floor: int, devices: int) -> int:
    order = sorted(set(floors))
    return order.index(floor) % devices


def bacnet_site(base: Any, *, host: str = "127.0.0.1", port: int = 47808, devices: int = 1,
                instance: int = 1001, local_port: int | None = None, local_address: str | None = None,
                clock_wait_s: float = 5.0, heartbeat_interval_s: float = 10.0, **options: Any) -> dict[str, Any]:
    """Site-file data (a dict) for Regula over ``bms-sim`` serving the site ``base`` (a SiteConfig)."""
    floors = [z.floor for z in base.zones]
    devs = {f"bms{k}": {"address": f"{host}:{port + k}", "instance": instance + k} for k in range(devices)}
    zones = []
    for i, z in enumerate(base.zones):
        d = device_of_floor(floors, z.floor, devices)
        pts: dict[str, Any] = {"device": f"bms{d}"}
        for n, name in enumerate(ZONE_AI, start=1):
            pts[name] = f"analog-input,{zone_instance(i, n)}"
        for n, name in enumerate(ZONE_AV, start=1):
            pts[name] = f"analog-value,{zone_instance(i, n)}"
        zd = z.model_dump(mode="json", exclude_defaults=True)
        for key in ("id", "floor", "area_m2", "height_m", "design_occupancy_people", "supply_airflow_max_cfm"):
            zd[key] = getattr(z, key)
        zd["points"] = pts
        zones.append(zd)
    opts: dict[str, Any] = {
        "local_address": local_address or host,
        "local_port": local_port if local_port is not None else port + devices,
        "priority": 13,
        "devices": devs,
        "site_device": "bms0",
        "site_points": {name: f"analog-input,{n}" for n, name in enumerate(SITE_AI, start=1)},
        "heartbeat_point": "analog-value,1",
        "heartbeat_interval_s": heartbeat_interval_s,
        "clock_point": "characterstring-value,1",
        "clock_wait_s": clock_wait_s,
        "finished_point": "binary-value,1",
        **options,
    }
    ahus = []
    for k, a in enumerate(base.ahus):
        pts = {"device": f"bms{ahu_device(base, a, devices)}"}
        for n, name in enumerate(AHU_AI, start=1):
            pts[name] = f"analog-input,{ahu_instance(k, n)}"
        for n, name in enumerate(AHU_AV, start=1):
            pts[name] = f"analog-value,{ahu_instance(k, n)}"
        ahus.append({"id": a.id, "zones": list(a.zones), "sat_min_c": a.sat_min_c, "sat_max_c": a.sat_max_c,
                     "points": pts})
    site = base.site.model_dump(mode="json", exclude_defaults=True)
    site["name"] = f"{base.site.name} over BACnet"
    out: dict[str, Any] = {"site": site, "adapter": {"kind": "bacnet", "options": opts}}
    for section in ("guard", "reward"):
        d = getattr(base, section).model_dump(mode="json", exclude_defaults=True)
        if d:
            out[section] = d
    out["zones"] = zones
    if ahus:
        out["ahus"] = ahus
    return out


@dataclass
class _ZoneObjects:
    zone_id: str
    device: int
    ai: dict[str, Any]
    av: dict[str, Any]


@dataclass
class _AhuObjects:
    ahu_id: str
    device: int
    ai: dict[str, Any]
    av: Any  # the commandable SAT setpoint


def _make_app_class():
    from bacpypes3.app import Application
    from bacpypes3.errors import UnrecognizedService

    class SimApplication(Application):
        muted = False
        rpm = True

        async def indication(self, apdu) -> None:  # type: ignore[override]
            if self.muted:
                return  # a device that stopped answering
            await super().indication(apdu)

        async def do_ReadPropertyMultipleRequest(self, apdu) -> None:  # noqa: N802 - bacpypes3 naming
            if not self.rpm:
                raise UnrecognizedService("ReadPropertyMultiple is not supported by this device")
            await super().do_ReadPropertyMultipleRequest(apdu)

    return SimApplication


class BMSSim:
    """The simulated building behind one or more BACnet/IP devices (run with :meth:`run`)."""

    def __init__(self, site: Any, *, address: str = "127.0.0.1", port: int = 47808, accelerate: float = 60.0,
                 days: int | None = None, devices: int = 1, instance: int = 1001, start_month: int | None = None,
                 start_day: int | None = None, hold_until_heartbeat: bool = False,
                 no_rpm_devices: Sequence[int] = (), ready_file: Path | None = None, lockstep: bool = False,
                 watchdog_intervals: int = 0, watchdog_interval_s: float = 15.0, watchdog_priority: int = 13) -> None:
        from adapters.energyplus import EnergyPlusBuilding
        from adapters.factory import with_adapter_options
        from service.site import AdapterConfig

        if accelerate < 0:
            raise ValueError("accelerate must be >= 0 (0: advance only on a step signal, SIGHUP)")
        if devices < 1:
            raise ValueError("devices must be >= 1")
        if site.adapter.kind != "energyplus":  # serve the site's zones from the default building
            site = site.model_copy(update={"adapter": AdapterConfig(kind="energyplus", options={})})
        self.site = with_adapter_options(site, days=days, start_month=start_month, start_day=start_day)
        self.address, self.port, self.accelerate = address, port, accelerate
        self.n_devices, self.instance = devices, instance
        self.hold_until_heartbeat = hold_until_heartbeat
        self.no_rpm_devices = set(no_rpm_devices)
        self.ready_file = ready_file
        self.lockstep = lockstep
        if watchdog_intervals < 0 or not watchdog_interval_s > 0 or not 1 <= watchdog_priority <= 16:
            raise ValueError("watchdog: intervals >= 0 (0: off), interval > 0 s, 1 <= priority <= 16")
        self.watchdog_args = (watchdog_intervals, watchdog_interval_s, watchdog_priority)
        self.watchdog = None  # service.sim.bms_watchdog.HeartbeatWatchdog, built with the objects
        self._last_ack: float | None = None
        self.tick_minutes = float(self.site.site.tick_minutes)
        self.building = EnergyPlusBuilding(self.site)
        self.reading = self.building.read_zones()  # the start of the run period
        self.ticks = 0
        self.finished = False
        self.apps: list[Any] = []
        self.zones: list[_ZoneObjects] = []
        self.ahus: list[_AhuObjects] = []
        self.site_ai: dict[str, Any] = {}
        self._meters = {"hvac_electricity_kwh": 0.0, "hvac_gas_kwh": 0.0}
        self.last_commands: dict[str, dict[str, float | None]] = {}
        self.last_ahu_commands: dict[str, float | None] = {}
        # Scheduled points moved away by the thermostat's deadband (their reading is not the schedule).
        self._pushed: set[tuple[str, str]] = set()

    # ------------------------------------------------------------------ objects
    def _build(self) -> None:
        from bacpypes3.argparse import SimpleArgumentParser
        from bacpypes3.local.analog import AnalogInputObject, AnalogValueObjectCmd
        from bacpypes3.local.binary import BinaryValueObject
        from bacpypes3.local.object import Object as _LocalObject
        from bacpypes3.object import CharacterStringValueObject

        class LocalCharacterStringValue(_LocalObject, CharacterStringValueObject):
            pass

        App = _make_app_class()
        for k in range(self.n_devices):
            args = SimpleArgumentParser().parse_args(
                ["--name", f"regula-bms-sim-{k}", "--instance", str(self.instance + k),
                 "--address", f"{self.address}/32:{self.port + k}"])
            app = App.from_args(args)
            app.rpm = k not in self.no_rpm_devices
            self.apps.append(app)

        def ai(app, inst: int, name: str, value: float | None) -> Any:
            obj = AnalogInputObject(objectIdentifier=("analog-input", inst), objectName=name,
                                    presentValue=_num(value), units=_UNITS.get(name.split("/")[-1], "noUnits"),
                                    statusFlags=[0, 0, 0, 0], covIncrement=0.1,
                                    reliability="noFaultDetected" if value is not None else "noSensor")
            app.add_object(obj)
            return obj

        def av(app, inst: int, name: str, default: float) -> Any:
            obj = AnalogValueObjectCmd(objectIdentifier=("analog-value", inst), objectName=name,
                                       presentValue=float(default), relinquishDefault=float(default),
                                       units=_UNITS.get(name.split("/")[-1], "noUnits"), statusFlags=[0, 0, 0, 0])
            app.add_object(obj)
            return obj

        r = self.reading
        floors = [z.floor for z in self.site.zones]
        for i, z in enumerate(self.site.zones):
            d = device_of_floor(floors, z.floor, self.n_devices)
            app = self.apps[d]
            zr = r.zones[z.id]
            ais = {name: ai(app, zone_instance(i, n), f"{z.id}/{name}", getattr(zr, name))
                   for n, name in enumerate(ZONE_AI, start=1)}
            avs = {}
            for n, name in enumerate(ZONE_AV, start=1):
                default = getattr(zr, name + ("_cfm" if name.endswith("airflow_setpoint") else "_c"))
                avs[name] = av(app, zone_instance(i, n), f"{z.id}/{name}", default)
            self.zones.append(_ZoneObjects(z.id, d, ais, avs))
        for k, a in enumerate(self.site.ahus):
            d = ahu_device(self.site, a, self.n_devices)
            app = self.apps[d]
            ar = r.ahus.get(a.id)
            ais = {name: ai(app, ahu_instance(k, n), f"{a.id}/{name}", getattr(ar, name, None))
                   for n, name in enumerate(AHU_AI, start=1)}
            own = getattr(ar, "sat_setpoint_c", None)
            if own is None or not math.isfinite(own):
                raise ValueError(f"ahu {a.id!r}: the simulation reports no SAT setpoint to serve as its relinquish default")
            sat = av(app, ahu_instance(k, 1), f"{a.id}/{AHU_AV[0]}", own)
            self.ahus.append(_AhuObjects(a.id, d, ais, sat))
        app0 = self.apps[0]
        site_vals = {"outdoor_air_temp_c": r.outdoor_air_temp_c, "outdoor_rh_pct": r.outdoor_rh_pct,
                     "hvac_electricity_kwh": 0.0, "hvac_gas_kwh": 0.0}
        for n, name in enumerate(SITE_AI, start=1):
            self.site_ai[name] = ai(app0, n, f"site/{name}", site_vals[name])
        self.heartbeat = av(app0, 1, "site/heartbeat", 0.0)
        self.tick_ack = av(app0, 2, "site/tick_ack", 0.0)
        self.clock = LocalCharacterStringValue(objectIdentifier=("characterstring-value", 1),
                                               objectName="site/simulated_time",
                                               presentValue=r.timestamp.isoformat(), statusFlags=[0, 0, 0, 0])
        app0.add_object(self.clock)
        self.finished_obj = BinaryValueObject(objectIdentifier=("binary-value", 1), objectName="site/simulation_finished",
                                              presentValue="inactive", statusFlags=[0, 0, 0, 0])
        app0.add_object(self.finished_obj)

    # ------------------------------------------------------------------ the tick
    def commanded(self, zo: _ZoneObjects) -> dict[str, float | None]:
        """Each writable point's commanded value (None: every slot empty -> the building's schedule)."""
        out: dict[str, float | None] = {}
        for name, obj in zo.av.items():
            active = any(getattr(pv, "_choice", "null") != "null" for pv in obj.priorityArray)
            out[name] = float(obj.presentValue) if active else None
        return out

    def _apply_commands(self) -> None:
        from adapters.base import AhuCommand, ZoneCommand

        b = self.building
        for ao in self.ahus:
            sat = _commanded(ao.av)
            self.last_ahu_commands[ao.ahu_id] = sat
            if sat is None:
                b.relinquish_ahus([ao.ahu_id])  # every slot empty: the AHU's own SAT schedule
            else:
                res = b.write_ahus([AhuCommand(ao.ahu_id, sat)])
                if res.failed:
                    log.warning("ahu %s: %s", ao.ahu_id, res.failed)
        self._pushed: set[tuple[str, str]] = set()
        for zo in self.zones:
            c = self.commanded(zo)
            self.last_commands[zo.zone_id] = c
            h, cl, f = c["heating_setpoint"], c["cooling_setpoint"], c["supply_airflow_setpoint"]
            if h is None and cl is None and f is None:
                b.relinquish([zo.zone_id])
            elif None not in (h, cl, f) and cl - h >= _MIN_DEADBAND_C:
                res = b.write_setpoints([ZoneCommand(zo.zone_id, (h + cl) / 2, cl - h, f)])
                if res.failed:
                    log.warning("zone %s: %s", zo.zone_id, res.failed)
            else:
                # Mixed: point by point; the schedule rules the empty ones. Like a thermostat, keep
                # heating below cooling: a commanded one pushes the scheduled one away; an inverted
                # commanded pair is ignored (the schedule rules both).
                maxf = b.terminal_max_airflow_cfm[zo.zone_id]
                vals = {"htg": h, "clg": cl, "min_frac": None if f is None else min(max(f / maxf, 0.0), 1.0)}
                h_eff = h if h is not None else float(zo.av["heating_setpoint"].relinquishDefault)
                c_eff = cl if cl is not None else float(zo.av["cooling_setpoint"].relinquishDefault)
                if c_eff - h_eff < _MIN_DEADBAND_C:
                    if h is not None and cl is not None:
                        vals["htg"], vals["clg"] = None, None
                        log.warning("zone %s: commanded heating %.2f >= cooling %.2f, ignored", zo.zone_id, h, cl)
                    elif h is not None:
                        vals["clg"] = h + _THERMOSTAT_DEADBAND_C
                        self._pushed.add((zo.zone_id, "cooling_setpoint"))
                    else:
                        vals["htg"] = c_eff - _THERMOSTAT_DEADBAND_C
                        self._pushed.add((zo.zone_id, "heating_setpoint"))
                for what, v in vals.items():
                    b._pending[(zo.zone_id, what)] = v  # noqa: SLF001 - per-point relinquish

    def _publish(self) -> None:
        r = self.reading
        for zo in self.zones:
            zr = r.zones.get(zo.zone_id)
            for name, obj in zo.ai.items():
                v = None if zr is None else getattr(zr, name)
                _set_ai(obj, v)
            cmds = self.last_commands.get(zo.zone_id, {})
            for name, obj in zo.av.items():
                if zr is not None and cmds.get(name) is None and (zo.zone_id, name) not in self._pushed:
                    sched = getattr(zr, name + ("_cfm" if name.endswith("airflow_setpoint") else "_c"))
                    if sched is not None and math.isfinite(sched):
                        obj.relinquishDefault = float(sched)
                        obj.recalculating()
        for ao in self.ahus:
            ar = r.ahus.get(ao.ahu_id)
            for name, obj in ao.ai.items():
                _set_ai(obj, None if ar is None else getattr(ar, name))
            own = None if ar is None else ar.sat_setpoint_c
            if self.last_ahu_commands.get(ao.ahu_id) is None and own is not None and math.isfinite(own):
                ao.av.relinquishDefault = float(own)  # uncommanded: the schedule's value is the default
                ao.av.recalculating()
        for name in ("hvac_electricity_kwh", "hvac_gas_kwh"):
            v = getattr(r, name)
            if v is not None:
                self._meters[name] += float(v)
        _set_ai(self.site_ai["outdoor_air_temp_c"], r.outdoor_air_temp_c)
        _set_ai(self.site_ai["outdoor_rh_pct"], r.outdoor_rh_pct)
        _set_ai(self.site_ai["hvac_electricity_kwh"], self._meters["hvac_electricity_kwh"])
        _set_ai(self.site_ai["hvac_gas_kwh"], self._meters["hvac_gas_kwh"])
        self.clock.presentValue = r.timestamp.isoformat()

    def tick(self) -> bool:
        """Advance one tick; False once the run period is over."""
        from adapters.base import SimulationFinished

        if self.finished:
            return False
        self._apply_commands()
        try:
            self.reading = self.building.read_zones()
        except SimulationFinished:
            self.finished = True
            self.finished_obj.presentValue = "active"
            return False
        except Exception as exc:  # noqa: BLE001 - EnergyPlus stopped: keep serving the last state
            log.error("the simulation stopped: %s", exc)
            self.finished = True
            self.finished_obj.presentValue = "active"
            return False
        self.ticks += 1
        self._publish()
        return True

    # ------------------------------------------------------------------ run
    def _heartbeat_written(self) -> bool:
        return any(getattr(pv, "_choice", "null") != "null" for pv in self.heartbeat.priorityArray)

    def _acked(self) -> bool:
        """Lockstep: the client has written a new tick_ack since the last tick."""
        if not self.lockstep:
            return True
        if not any(getattr(pv, "_choice", "null") != "null" for pv in self.tick_ack.priorityArray):
            return False
        v = float(self.tick_ack.presentValue)
        if v == self._last_ack:
            return False
        self._last_ack = v
        return True

    def mute(self, on: bool) -> None:
        for app in self.apps[1:]:
            app.muted = on
        log.warning("devices 1..%d %s", self.n_devices - 1, "muted" if on else "answering again")

    async def _watchdog_loop(self) -> None:
        while True:
            await asyncio.sleep(self.watchdog.interval_s)
            self.watchdog.scan()

    async def run(self, *, exit_when_done: bool = False) -> None:
        self._build()
        self._publish()
        loop = asyncio.get_running_loop()
        watchdog_task = None
        n, every, prio = self.watchdog_args
        if n > 0:  # the BMS program: clear the supervised slots when the heartbeat stops
            from service.sim.bms_watchdog import HeartbeatWatchdog

            supervised = [(f"{zo.zone_id}/{name}", obj) for zo in self.zones for name, obj in zo.av.items()]
            supervised += [(f"{ao.ahu_id}/{AHU_AV[0]}", ao.av) for ao in self.ahus]
            self.watchdog = HeartbeatWatchdog(self.heartbeat, supervised, intervals=n, interval_s=every, priority=prio)
            watchdog_task = loop.create_task(self._watchdog_loop())
        step = asyncio.Event()
        stop = asyncio.Event()
        for sig, fn in ((signal.SIGUSR1, lambda: self.mute(True)), (signal.SIGUSR2, lambda: self.mute(False)),
                        (signal.SIGHUP, step.set), (signal.SIGTERM, stop.set), (signal.SIGINT, stop.set)):
            try:
                loop.add_signal_handler(sig, fn)
            except (NotImplementedError, RuntimeError):  # pragma: no cover - not the main thread
                pass
        ports = f"{self.port}" if self.n_devices == 1 else f"{self.port}..{self.port + self.n_devices - 1}"
        line = (f"bms-sim: serving {len(self.zones)} zones and {len(self.ahus)} AHUs on {self.n_devices} device(s) at {self.address}:{ports}, "
                f"instance {self.instance}, clock {self.reading.timestamp.isoformat()}, x{self.accelerate:g}")
        if self.watchdog is not None:
            line += (f", watchdog: priority {prio} cleared after {n} x {every:g} s without a heartbeat change")
        print(line, flush=True)
        if self.ready_file is not None:
            self.ready_file.write_text(line + "\n")
        if self.hold_until_heartbeat:
            while not self._heartbeat_written() and not stop.is_set():
                await asyncio.sleep(0.02)
        period = 60.0 * self.tick_minutes / self.accelerate if self.accelerate > 0 else None
        next_at = time.monotonic() + (period or 0)
        try:
            while not stop.is_set():
                if period is None:
                    await _wait_any(step, stop, None)
                    step.clear()
                else:
                    await _wait_any(step, stop, max(0.0, next_at - time.monotonic()))
                    if step.is_set():
                        step.clear()
                    next_at = max(next_at + period, time.monotonic())
                while self.lockstep and not self._acked() and not stop.is_set() and not step.is_set():
                    await asyncio.sleep(0.005)
                step.clear()
                if stop.is_set():
                    break
                if not self.tick():
                    if exit_when_done:
                        break
                    await _wait_any(stop, stop, None)
        finally:
            if watchdog_task is not None:
                watchdog_task.cancel()
            for app in self.apps:
                app.close()
            self.building.close()


async def _wait_any(a: asyncio.Event, b: asyncio.Event, timeout: float | None) -> None:
    ta, tb = asyncio.ensure_future(a.wait()), asyncio.ensure_future(b.wait())
    try:
        await asyncio.wait({ta, tb}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
    finally:
        ta.cancel()
        tb.cancel()


def _commanded(obj: Any) -> float | None:
    """A commandable object's value while any slot is commanded (None: every slot empty)."""
    active = any(getattr(pv, "_choice", "null") != "null" for pv in obj.priorityArray)
    return float(obj.presentValue) if active else None


def _num(v: float | None) -> float:
    return float(v) if v is not None and math.isfinite(v) else 0.0


def _set_ai(obj: Any, v: float | None) -> None:
    if v is None or not math.isfinite(v):
        obj.reliability = "noSensor"
        obj.statusFlags = [0, 1, 0, 0]  # fault
        return
    obj.presentValue = float(v)
    if obj.reliability != "noFaultDetected":
        obj.reliability = "noFaultDetected"
        obj.statusFlags = [0, 0, 0, 0]


def main(argv: Sequence[str] | None = None) -> None:  # pragma: no cover - thin wrapper for tests
    import argparse

    from service.settings import DEFAULT_SITE_FILE
    from service.site import load_site

    ap = argparse.ArgumentParser("bms-sim")
    ap.add_argument("--site", type=Path, default=DEFAULT_SITE_FILE)
    ap.add_argument("--address", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=47808)
    ap.add_argument("--accelerate", type=float, default=60.0)
    ap.add_argument("--days", type=int, default=None)
    ap.add_argument("--devices", type=int, default=1)
    ap.add_argument("--instance", type=int, default=1001)
    ap.add_argument("--hold-until-heartbeat", action="store_true")
    ap.add_argument("--no-rpm-device", type=int, action="append", default=[])
    ap.add_argument("--exit-when-done", action="store_true")
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--watchdog-intervals", type=int, default=0)
    ap.add_argument("--watchdog-interval-s", type=float, default=15.0)
    ap.add_argument("--watchdog-priority", type=int, default=13)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    sim = BMSSim(load_site(a.site), address=a.address, port=a.port, accelerate=a.accelerate, days=a.days,
                 devices=a.devices, instance=a.instance, hold_until_heartbeat=a.hold_until_heartbeat,
                 no_rpm_devices=a.no_rpm_device, lockstep=a.lockstep, watchdog_intervals=a.watchdog_intervals,
                 watchdog_interval_s=a.watchdog_interval_s, watchdog_priority=a.watchdog_priority)
    asyncio.run(sim.run(exit_when_done=a.exit_when_done))


if __name__ == "__main__":  # pragma: no cover
    main()
