"""EnergyPlus in a daemon thread, stepped one tick at a time from the caller's thread.

:class:`_Simulation` runs EnergyPlus on the edited copy of the model (:mod:`adapters.energyplus.model`)
in a temporary directory and hands one observation per tick through queues; the EnergyPlus thread
blocks inside its timestep callback until the caller asks for the next tick.
"""

from __future__ import annotations

import atexit
import json
import os
import queue
import shutil
import socket
import tempfile
import threading
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters.base import AdapterError, SimulationFinished
from adapters.energyplus.ahu import AirLoopPoints
from adapters.energyplus.model import (
    _apply_hard_sizes,
    _conditioned_zones,
    _convert_to_epjson,
    _design_sizes,
    _epw_elevation,
    _err_tail,
    _prepare_model,
    _ZoneMap,
    std_air_density,
)
from adapters.energyplus.options import M3S_TO_CFM, EnergyPlusOptions
from adapters.energyplus.runtime import _api

# Simulations still open: closed at interpreter exit so no temporary directory is left behind.
_open_sims: "weakref.WeakSet[_Simulation]" = weakref.WeakSet()


@atexit.register
def _close_open_simulations() -> None:
    for sim in list(_open_sims):
        try:
            sim.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass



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

    def __init__(self, opts: EnergyPlusOptions, zones: dict[str, str],
                 ahu_points: AirLoopPoints | None = None) -> None:
        """``zones``: zone id -> EnergyPlus zone name (validated against the model here);
        ``ahu_points``: the site's air handlers (adapters.energyplus.ahu), if any."""
        self.opts = opts
        self.ahu_points = ahu_points or AirLoopPoints({})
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
        # After the sizing pass (its cache key is the model without them): one SAT schedule per loop.
        self.ahu_points.prepare(model, model_path.name)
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
        self.ahu_points.request(api.exchange, st)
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
        missing += self.ahu_points.init_handles(ex, st)
        if missing:
            raise RuntimeError("the model lacks: " + "; ".join(missing))
        self._handles_ready = True

    def _observe(self, st: Any) -> dict[str, Any]:
        get = self._get_value
        zones = {}
        for zid, hs in self._zone_h.items():
            zones[zid] = {k: (get(st, h) if h >= 0 else None) for k, h in hs.items()}
        site = {k: (get(st, h) if h >= 0 else None) for k, h in self._site_h.items()}
        return {"zones": zones, "site": site, "ahus": self.ahu_points.observe(get, st)}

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
        self.send(actions)
        return self.receive()

    def send(self, actions: list[tuple[int, float | None]]) -> None:
        """Hand EnergyPlus the next tick's actions: it runs that tick's timesteps from here on, in
        its own thread, while the caller goes on (:meth:`receive` waits for the observation)."""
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

    def receive(self) -> dict[str, Any]:
        """The observation at the end of the tick the last :meth:`send` started."""
        if self._closed:
            raise AdapterError("the simulation is closed")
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
