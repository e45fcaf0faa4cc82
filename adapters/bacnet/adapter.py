"""A BMS over BACnet/IP (bacpypes3), behind :class:`adapters.base.BMSAdapter`.

``BACnetAdapter(site)`` validates ``[adapter.options]`` (:class:`BACnetOptions`) and the point map
(each zone's ``points`` table and/or a CSV ``point_list``), then starts one bacpypes3 Application on
its own event loop in a daemon thread (:class:`adapters.bacnet.client.BACnetClient`).

Point map. Per zone, in the site file::

    [[zones]]
    id = "core_bot"
    ...
    [zones.points]
    device = "ahu1"                     # a name from [adapter.options.devices] ...
    # device_address = "10.0.0.5:47808" # ... or the device inline (instance optional)
    # device_instance = 1001
    zone_air_temp_c = "analog-input,101"
    zone_rh_pct = { object = "analog-input,102" }
    supply_airflow_cfm = { object = "analog-input,103", units = "L/s" }
    supply_air_temp_c = { object = "analog-input,104", units = "degF" }
    occupancy_people = "analog-input,105"
    reheat_power_w = { object = "analog-input,106", units = "kW" }
    heating_setpoint = "analog-value,101"         # writable (commandable) points
    cooling_setpoint = "analog-value,102"
    supply_airflow_setpoint = "analog-value,103"
    # Optional read-backs of what is in force (default: the writable point's present value):
    heating_setpoint_c = "analog-input,107"
    cooling_setpoint_c = "analog-input,108"
    supply_airflow_setpoint_cfm = "analog-input,109"

A point is ``"object-type,instance"`` or a table ``{object = ..., units = ..., scale = 1.0,
offset = 0.0, device = ...}`` (``object_type`` + ``object_instance`` also accepted). The value in
Regula's units is ``convert(raw * scale + offset, units)``; writes apply the inverse.
Units: temperatures degC | degF, airflow cfm | L/s | m3/s | m3/h, power W | kW, energy kWh | Wh |
MWh | J | MJ, humidity % | fraction, people.

Site points go in ``[adapter.options.site_points]``: ``outdoor_air_temp_c``, ``outdoor_rh_pct``,
``hvac_electricity_kwh``, ``hvac_gas_kwh`` (energy points are cumulative meters by default:
``cumulative = false`` for an interval value; the reading is the difference since the last read).

Air handlers (``[[ahus]]``, :class:`adapters.base.AhuAdapter`), points like a zone's::

    [[ahus]]
    id = "vav_1"
    zones = ["core_bot", ...]
    [ahus.points]
    device = "bms0"
    sat_setpoint = "analog-value,10101"       # writable (commandable): the SAT setpoint
    sat_setpoint_c = "analog-input,10101"     # read-back in force (default: sat_setpoint's present value)
    supply_air_temp_c = "analog-input,10102"  # measured supply air (required, like the setpoint)
    mixed_air_temp_c = "analog-input,10103"
    outdoor_air_temp_c = "analog-input,10104"
    fan_power_w = { object = "analog-input,10105", units = "kW" }
    supply_airflow_cfm = "analog-input,10106"

Each read also fetches the AHU points' status-flags: a point the device flags fault or
out-of-service is missing (``ahu_errors``). An AHU without a usable measured SAT or SAT setpoint is
left out of ``SiteReading.ahus`` (the loop degrades it, "missing:<point>: <why>"; its zones keep their
own control, its SAT is not written); range checks are the loop's (``service.control.g36``).
``write_ahus`` writes the SAT at ``priority`` with the zones' discipline (outranked when a higher
slot is active; ``write_deadband_c``); ``relinquish_ahus`` writes Null at ``priority``, and so do
``relinquish(None)`` and ``close()`` (the AHU's relinquishDefault, its own schedule, takes over).

CSV point list (``point_list = "points.csv"``), one row per point, header
``zone_id,point,device_address,device_instance,object_type,object_instance,units,scale,offset``
(only the first five are required; ``zone_id = "site"`` for site points, an AHU id for its points). CSV rows and TOML points
are merged; the same point defined twice is an error.

Reads: every present value of every device in ReadPropertyMultiple requests (at most
``rpm_max_objects`` objects each, concurrently); a device that rejects or aborts RPM is switched to
ReadProperty. A point that fails is ``None`` and the zone's ``zone_errors`` names it; a zone with
no point read at all is left out of ``zones`` (the loop marks it degraded, "missing:<why>").
A device that times out is skipped for the rest of that read and retried on the next one.

Writes: a zone with any point commanded above our priority (slot 1..priority-1 active) is
*outranked*: none of its points is written (the heating/cooling pair must stay consistent), our own
slots are left as they are, and the loop records it (decision ``write_error`` "outranked:...").
The check: each read also fetches the writable points' current-command-priority; a point held above
us is outranked at once, a point we hold within the deadband of the new value needs nothing, and
every other point has its priority array read just before the write (higher slots active ->
outranked; our slot within the deadband -> not rewritten). A point is written at ``priority`` only
when its value changes by more than ``write_deadband_c`` / ``write_deadband_cfm`` (controller
memory). Devices without current-command-priority get the priority array read every time.

Relinquish writes Null at ``priority`` where our slot is occupied (or cannot be read): zones on
``relinquish(ids)``, all zones on ``relinquish(None)``; ``close()`` stops the heartbeat and
relinquishes the heartbeat and any slot still held, then closes the socket.

BACnet errors, per class (the request helpers return them, nothing is raised to the loop):

* timeout (no answer within ``timeout_s``, after ``retries``; or abort "no-response"): reads - every
  point of that device is missing for this read (zones degraded "missing:..."; the device is not
  waited for again in the same read) and it is retried on the next read; writes - the zone fails
  (``WriteResult.failed``); the clock/site device timing out fails the whole read (AdapterError).
* reject (e.g. unrecognized-service) or abort (e.g. segmentation-not-supported) on
  ReadPropertyMultiple: the device is switched to ReadProperty for good (logged once), the same read
  is completed with ReadProperty. On a write: the zone fails.
* error unknown-object / unknown-property: that point is missing (``None`` + ``zone_errors``), never
  invented; on current-command-priority the point falls back to priority-array reads; on the
  priority array of a writable point the zone fails ("not commandable"), nothing is written.
* error write-access-denied (or any other Error PDU) on a write: the zone fails with the error
  class and code; the points of the zone that were written stay recorded as held, so they are
  relinquished later.
* relinquish: failures are collected and raised once as AdapterError after trying every point.

Lockstep with a simulator: ``tick_ack_point`` (``bms-sim --lockstep``) is written, a counter at our
priority, at each read after the first, meaning "the last reading is consumed and its writes are
done"; the simulator's next tick waits for it, so a slow tick never misses a simulated one.

SIGTERM: the daemon (service.daemon.serve) stops the loop and calls ``relinquish(None)`` then
``close()``; ``close()`` also relinquishes every slot still held.

Clock: with ``clock_point`` (a characterstring with an ISO date-time, e.g. the simulator's
"simulated-time") ``SiteReading.timestamp`` is the device's clock, and ``read_zones`` waits up to
``clock_wait_s`` for it to move past the previous reading (an accelerated simulator); a clock that
does not advance or cannot be read fails the whole read (``AdapterError``: a timestamp is never
invented). ``finished_point`` (a binary value) active -> ``SimulationFinished``. Without a clock the
timestamp is the site-local wall clock.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Sequence
from zoneinfo import ZoneInfo

from adapters.bacnet.client import BACnetClient, ObjRef, Result, priority_slots
from adapters.bacnet.options import (
    AHU_READ_POINTS,
    AHU_WRITE_POINTS,
    READ_POINTS,
    SITE_POINTS,
    WRITE_POINTS,
    BACnetOptions,
    PointSpec,
)
from adapters.bacnet.points import load_point_map
from adapters.base import (
    AdapterError,
    AdapterSite,
    AhuCommand,
    AhuReading,
    SimulationFinished,
    SiteReading,
    SupportsAdapterSite,
    WriteResult,
    ZoneCommand,
    ZoneReading,
    as_adapter_site,
)

# The package's logger name, as before the split into modules (log configuration refers to it).
log = logging.getLogger("adapters.bacnet")


@dataclass
class _Stats:
    reads: int = 0
    writes: int = 0
    skipped_deadband: int = 0
    outranked: int = 0
    relinquished: int = 0
    errors: dict[str, int] = field(default_factory=dict)

    def error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1


class BACnetAdapter:
    """A BMS over BACnet/IP. See the module docstring for the point map and the discipline."""

    def __init__(self, site: AdapterSite | SupportsAdapterSite, *, client: BACnetClient | None = None) -> None:
        site = as_adapter_site(site)
        if site.adapter.kind != "bacnet":
            raise ValueError(f"site adapter kind is {site.adapter.kind!r}, not 'bacnet'")
        self.site: AdapterSite = site
        self.options = opts = BACnetOptions.parse(site.adapter.options)
        self.points = load_point_map(site, opts)
        self.zone_ids = site.zone_ids
        self.ahu_ids: tuple[str, ...] = tuple(a.ahu_id for a in site.ahus)
        self._tz = ZoneInfo(site.timezone)
        self.priority = opts.priority
        self.stats = _Stats()
        self._lock = threading.RLock()
        self._closed = False
        self._no_rpm: set[str] = {k for k, d in self.points.devices.items() if not d.use_rpm}
        self._held: set[tuple[str, ObjRef]] = set()  # slots we wrote and have not relinquished
        # Our last value written per point (raw units), and each writable point's
        # current-command-priority from the last read (the cheap pre-check before the priority array).
        self._last_written: dict[tuple[str, ObjRef], float] = {}
        self._ccp: dict[tuple[str, ObjRef], Any] = {}
        self._no_ccp: set[tuple[str, ObjRef]] = set()
        self._last_ts: datetime | None = None
        self._meter_last: dict[str, float] = {}
        self._hb_value = 0
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.heartbeat_failures = 0
        max_timeout = max([d.timeout_s for d in self.points.devices.values()] + [opts.timeout_s])
        try:
            self.client = client or BACnetClient(opts.local_address, opts.local_port, opts.device_instance,
                                                 opts.device_name, max_timeout_s=max_timeout)
        except RuntimeError as exc:
            raise AdapterError(str(exc)) from exc
        if self.points.heartbeat is not None:
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="bacnet-heartbeat", daemon=True)
            self._hb_thread.start()

    # ------------------------------------------------------------------ helpers
    def _dev(self, key: str):
        return self.points.devices[key]

    def _budget(self, keys: Sequence[str], n_requests: int = 1) -> float:
        """Wall-clock bound of a batch: the slowest device's timeout x attempts, a few rounds."""
        worst = max((self._dev(k).timeout_s * (self._dev(k).retries + 1) for k in keys), default=self.options.timeout_s)
        return worst * (2 + n_requests) + 5.0

    async def _read_device(self, dkey: str, specs: list[tuple[ObjRef, str]]) -> dict[tuple[ObjRef, str], Result]:
        """All specs of one device: RPM in chunks (concurrently), ReadProperty when RPM is refused."""
        dev = self._dev(dkey)
        out: dict[tuple[ObjRef, str], Result] = {}
        uniq = list(dict.fromkeys(specs))
        if dkey not in self._no_rpm:
            n = self.options.rpm_max_objects
            chunks = [uniq[i:i + n] for i in range(0, len(uniq), n)]
            results = await asyncio.gather(*(self.client.read_multiple(dev.address, c, timeout_s=dev.timeout_s,
                                                                       retries=dev.retries) for c in chunks))
            fallback: list[tuple[ObjRef, str]] = []
            for chunk, r in zip(chunks, results):
                if r.ok:
                    out.update(r.value)
                elif r.kind in ("reject", "abort") or (r.kind == "error" and "service" in r.detail):
                    log.warning("device %s refused ReadPropertyMultiple (%s): using ReadProperty", dkey, r.describe())
                    self._no_rpm.add(dkey)
                    self.stats.error(r.kind)
                    fallback += chunk
                else:
                    self.stats.error(r.kind)
                    for s in chunk:
                        out[s] = r
            if not fallback:
                return out
            uniq = fallback
        # ReadProperty, one by one but concurrently; the first timeout stops the rest of this device.
        first = await self.client.read(dev.address, uniq[0][0], uniq[0][1], timeout_s=dev.timeout_s, retries=dev.retries)
        out[uniq[0]] = first
        if first.kind == "timeout":
            self.stats.error("timeout")
            for s in uniq[1:]:
                out[s] = first
            return out
        rest = await asyncio.gather(*(self.client.read(dev.address, o, p, timeout_s=dev.timeout_s, retries=dev.retries)
                                      for o, p in uniq[1:]))
        for s, r in zip(uniq[1:], rest):
            out[s] = r
            if not r.ok:
                self.stats.error(r.kind)
        return out

    async def _read_all(self, wanted: dict[str, list[tuple[ObjRef, str]]]) -> dict[str, dict[tuple[ObjRef, str], Result]]:
        keys = list(wanted)
        res = await asyncio.gather(*(self._read_device(k, wanted[k]) for k in keys))
        return dict(zip(keys, res))

    def _run(self, coro_fn, keys: Sequence[str], n: int = 1):
        try:
            return self.client.call(coro_fn, self._budget(keys, n))
        except TimeoutError as exc:
            raise AdapterError(f"BACnet: {exc}") from None
        except RuntimeError as exc:
            raise AdapterError(f"BACnet: {exc}") from None

    def _check_open(self) -> None:
        if self._closed:
            raise AdapterError("the BACnet adapter is closed")

    # ------------------------------------------------------------------ clock
    def _read_clock(self) -> tuple[datetime, bool]:
        assert self.points.clock is not None
        dkey, spec = self.points.clock
        specs = {dkey: [(spec.ref, "present-value")]}
        fin = self.points.finished
        if fin is not None:
            specs.setdefault(fin[0], []).append((fin[1].ref, "present-value"))
        res = self._run(lambda: self._read_all(specs), list(specs))
        r = res[dkey][(spec.ref, "present-value")]
        if not r.ok:
            raise AdapterError(f"BACnet clock point {spec.object} on {dkey}: {r.describe()}")
        try:
            ts = datetime.fromisoformat(str(r.value).strip())
        except ValueError:
            raise AdapterError(f"BACnet clock point {spec.object} on {dkey}: not an ISO date-time: {r.value!r}") from None
        if ts.tzinfo is not None:
            ts = ts.astimezone(self._tz).replace(tzinfo=None)
        finished = False
        if fin is not None:
            rf = res[fin[0]][(fin[1].ref, "present-value")]
            finished = rf.ok and str(rf.value) in ("active", "1", "1.0", "True")
        return ts, finished

    def _ack(self) -> None:
        assert self.points.tick_ack is not None
        dkey, spec = self.points.tick_ack
        dev = self._dev(dkey)
        self._ack_value = (getattr(self, "_ack_value", 0) + 1) % 65536
        val = float(self._ack_value)
        r = self._run(lambda: self.client.write(dev.address, spec.ref, val, priority=self.priority,
                                                timeout_s=dev.timeout_s, retries=dev.retries), [dkey])
        if r.ok:
            self._held.add((dkey, spec.ref))
        else:
            log.warning("tick_ack write failed: %s", r.describe())

    def _timestamp(self) -> datetime:
        if self.points.tick_ack is not None and self._last_ts is not None:
            self._ack()
        if self.points.clock is None:
            return datetime.now(self._tz).replace(tzinfo=None)
        deadline = time.monotonic() + self.options.clock_wait_s
        while True:
            ts, finished = self._read_clock()
            if self._last_ts is None or ts > self._last_ts:
                return ts
            if finished:
                raise SimulationFinished(f"the simulated BMS finished its run at {ts.isoformat()}")
            if time.monotonic() >= deadline:
                raise AdapterError(
                    f"the BMS clock has not advanced past {self._last_ts.isoformat()} (read {ts.isoformat()})")
            time.sleep(min(0.02, max(0.0, deadline - time.monotonic())))

    # ------------------------------------------------------------------ read
    def _read_specs(self) -> dict[str, list[tuple[ObjRef, str]]]:
        wanted: dict[str, list[tuple[ObjRef, str]]] = {}
        for pts in self.points.zones.values():
            for name, (dkey, spec) in pts.items():
                wanted.setdefault(dkey, []).append((spec.ref, "present-value"))
                if name in WRITE_POINTS and (dkey, spec.ref) not in self._no_ccp:
                    wanted[dkey].append((spec.ref, "current-command-priority"))
        for pts in self.points.ahus.values():
            for name, (dkey, spec) in pts.items():
                # An AHU point the device flags as faulty or out of service is not a current value.
                wanted.setdefault(dkey, []).extend([(spec.ref, "present-value"), (spec.ref, "status-flags")])
                if name in AHU_WRITE_POINTS and (dkey, spec.ref) not in self._no_ccp:
                    wanted[dkey].append((spec.ref, "current-command-priority"))
        for dkey, spec in self.points.site.values():
            wanted.setdefault(dkey, []).append((spec.ref, "present-value"))
        return wanted

    def read_zones(self) -> SiteReading:
        with self._lock:
            self._check_open()
            ts = self._timestamp()
            wanted = self._read_specs()
            res = self._run(lambda: self._read_all(wanted), list(wanted))
            self.stats.reads += 1
            self._ccp = {}
            for dkey, got in res.items():
                for (ref, prop), r in got.items():
                    if prop != "current-command-priority":
                        continue
                    if r.ok:
                        self._ccp[(dkey, ref)] = r.value  # int priority, or None (nothing commanded)
                    elif r.kind == "error" and "unknown-property" in r.detail:
                        self._no_ccp.add((dkey, ref))  # an older device: full priority arrays only

            def value(dkey: str, spec: PointSpec) -> tuple[float | None, str | None]:
                r = res[dkey][(spec.ref, "present-value")]
                if not r.ok:
                    return None, f"{spec.object}@{self._dev(dkey).address}: {r.describe()}"
                try:
                    v = float(r.value)
                except (TypeError, ValueError):
                    return None, f"{spec.object}@{self._dev(dkey).address}: not a number ({r.value!r})"
                if not math.isfinite(v):
                    return None, f"{spec.object}@{self._dev(dkey).address}: non-finite value"
                return spec.to_regula(v), None

            def flagged(dkey: str, spec: PointSpec) -> str | None:
                """The device's own word that the value is not current (status-flags fault / out-of-service)."""
                r = res[dkey].get((spec.ref, "status-flags"))
                if r is None or not r.ok or not isinstance(r.value, list) or len(r.value) < 4:
                    return None  # no flags: nothing known against the value
                bad = [n for n, i in (("fault", 1), ("out-of-service", 3)) if r.value[i]]
                return f"{spec.object}@{self._dev(dkey).address}: status-flags {'+'.join(bad)}" if bad else None

            zones: dict[str, ZoneReading] = {}
            zone_errors: dict[str, str] = {}
            for zid in self.zone_ids:
                pts = self.points.zones[zid]
                vals: dict[str, float | None] = {}
                errs: list[str] = []
                for name in READ_POINTS:
                    src = pts.get(name)
                    if src is None:
                        # read-backs default to the writable point's present value
                        for wname, (_cmd, back) in WRITE_POINTS.items():
                            if back == name and wname in pts:
                                src = pts[wname]
                    if src is None:
                        vals[name] = None
                        continue
                    v, err = value(*src)
                    vals[name] = v
                    if err:
                        errs.append(f"{name}: {err}")
                mapped = [n for n in READ_POINTS if vals.get(n) is not None]
                if errs:
                    zone_errors[zid] = "; ".join(errs)
                if not mapped:
                    continue  # nothing could be read: the loop marks the zone missing
                zones[zid] = ZoneReading(zone_id=zid, **vals)  # type: ignore[arg-type]

            ahus: dict[str, AhuReading] = {}
            ahu_errors: dict[str, str] = {}
            for aid in self.ahu_ids:
                pts = self.points.ahus.get(aid, {})
                avals: dict[str, float | None] = {}
                aerrs: list[str] = []
                for name in AHU_READ_POINTS:
                    src = pts.get(name)
                    if src is None:
                        for wname, (_cmd, back) in AHU_WRITE_POINTS.items():
                            if back == name and wname in pts:
                                src = pts[wname]
                    if src is None:
                        avals[name] = None
                        continue
                    v, err = value(*src)
                    if err is None:
                        err = flagged(*src)
                        if err is not None:
                            v = None
                    avals[name] = v
                    if err:
                        aerrs.append(f"{name}: {err}")
                if aerrs:
                    ahu_errors[aid] = "; ".join(aerrs)
                # Without its measured SAT or the setpoint in force the AHU is degraded; leaving it out
                # makes the loop's reason "missing:<which point and why>".
                if all(avals.get(n) is not None for n in ("supply_air_temp_c", "sat_setpoint_c")):
                    ahus[aid] = AhuReading(ahu_id=aid, **avals)  # type: ignore[arg-type]
                elif aid not in ahu_errors:
                    ahu_errors[aid] = "no SAT setpoint / supply-air temperature point mapped"

            site_vals: dict[str, float | None] = {}
            for name in SITE_POINTS:
                src = self.points.site.get(name)
                if src is None:
                    site_vals[name] = None
                    continue
                v, err = value(*src)
                if err:
                    log.warning("site point %s: %s", name, err)
                if name in ("hvac_electricity_kwh", "hvac_gas_kwh") and src[1].cumulative:
                    prev = self._meter_last.get(name)
                    if v is not None:
                        self._meter_last[name] = v
                    v = None if (v is None or prev is None or v < prev) else v - prev
                site_vals[name] = v
            self._last_ts = ts
            return SiteReading(timestamp=ts, zones=zones, zone_errors=zone_errors, ahus=ahus, ahu_errors=ahu_errors,
                               **site_vals)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ write
    def _priority_arrays(self, points: list[tuple[str, ObjRef]]) -> dict[tuple[str, ObjRef], Result]:
        wanted: dict[str, list[tuple[ObjRef, str]]] = {}
        for dkey, ref in points:
            wanted.setdefault(dkey, []).append((ref, "priority-array"))
        res = self._run(lambda: self._read_all(wanted), list(wanted), 2)
        return {(d, ref): res[d][(ref, "priority-array")] for d, ref in points}

    def write_setpoints(self, commands: Sequence[ZoneCommand]) -> WriteResult:
        with self._lock:
            self._check_open()
            failed: dict[str, str] = {}
            plan: dict[str, list[tuple[str, str, PointSpec, float]]] = {}
            for cmd in commands:
                zid = cmd.zone_id
                pts = self.points.zones.get(zid)
                if pts is None:
                    failed[zid] = "unknown zone id"
                    continue
                missing = [w for w in WRITE_POINTS if w not in pts]
                if missing:
                    failed[zid] = f"no writable point(s) {missing} in the point map"
                    continue
                htg, clg = cmd.heating_setpoint_c, cmd.cooling_setpoint_c
                vals = [getattr(cmd, WRITE_POINTS[w][0]) for w in WRITE_POINTS]
                if not all(math.isfinite(v) for v in vals):
                    failed[zid] = f"non-finite command {vals}"
                    continue
                if htg > clg:
                    failed[zid] = f"heating setpoint {htg} above cooling setpoint {clg}"
                    continue
                plan[zid] = [(w, pts[w][0], pts[w][1], getattr(cmd, WRITE_POINTS[w][0])) for w in WRITE_POINTS]
            db_of = {w: (self.options.write_deadband_cfm if w == "supply_airflow_setpoint" else self.options.write_deadband_c)
                     for w in WRITE_POINTS}
            return self._write_plan(plan, db_of, failed)

    def write_ahus(self, commands: Sequence[AhuCommand]) -> WriteResult:
        """Each AHU's SAT setpoint at our priority, with the zones' discipline (outranked, deadband)."""
        with self._lock:
            self._check_open()
            failed: dict[str, str] = {}
            plan: dict[str, list[tuple[str, str, PointSpec, float]]] = {}
            for cmd in commands:
                pts = self.points.ahus.get(cmd.ahu_id)
                if pts is None:
                    failed[cmd.ahu_id] = "unknown ahu id"
                    continue
                missing = [w for w in AHU_WRITE_POINTS if w not in pts]
                if missing:
                    failed[cmd.ahu_id] = f"no writable point(s) {missing} in the point map"
                    continue
                if not math.isfinite(cmd.sat_setpoint_c):
                    failed[cmd.ahu_id] = f"non-finite SAT setpoint {cmd.sat_setpoint_c}"
                    continue
                plan[cmd.ahu_id] = [(w, pts[w][0], pts[w][1], getattr(cmd, AHU_WRITE_POINTS[w][0]))
                                    for w in AHU_WRITE_POINTS]
            return self._write_plan(plan, {w: self.options.write_deadband_c for w in AHU_WRITE_POINTS}, failed)

    def _write_plan(self, plan: dict[str, list[tuple[str, str, PointSpec, float]]], db_of: dict[str, float],
                    failed: dict[str, str]) -> WriteResult:
        """Write each target's points (a zone's three, an AHU's SAT) at our priority, all or none per target:
        outranked when any is held above us, deadband per point. ``failed`` holds the targets refused already."""
        outranked: dict[str, str] = {}
        if not plan:
            return WriteResult((), failed, outranked)
        # Pre-check with the current-command-priority read with the zones a moment ago: a point
        # commanded above us is outranked; a point we hold within the deadband of its new value
        # needs nothing. Every other point gets its priority array read now, just before the write.
        need_pa: list[tuple[str, ObjRef]] = []
        pre: dict[tuple[str, ObjRef], str] = {}
        for zid, items in plan.items():
            for w, dkey, spec, value in items:
                key = (dkey, spec.ref)
                ccp = self._ccp.get(key, "unknown")
                raw = spec.from_regula(value)
                db_raw = abs(spec.from_regula(value + db_of[w]) - raw)
                last = self._last_written.get(key)
                if isinstance(ccp, (int, float)) and ccp < self.priority:  # decoded as a number (8.0)
                    pre[key] = f"{w} held at priority {int(ccp)}"
                elif ccp == self.priority and last is not None and abs(last - raw) <= db_raw + 1e-6:
                    pre[key] = "deadband"
                else:
                    need_pa.append(key)
        arrays = self._priority_arrays(need_pa) if need_pa else {}
        to_write: list[tuple[str, str, str, PointSpec, float]] = []
        for zid, items in plan.items():
            above: list[str] = []
            errs: list[str] = []
            zone_writes = []
            for w, dkey, spec, value in items:
                key = (dkey, spec.ref)
                if key in pre:
                    if pre[key] == "deadband":
                        self.stats.skipped_deadband += 1
                    else:
                        above.append(pre[key])
                    continue
                r = arrays[key]
                if not r.ok:
                    errs.append(f"{w} ({spec.object}) priority-array: {r.describe()}")
                    continue
                try:
                    slots = priority_slots(r.value)
                except TypeError:
                    errs.append(f"{w} ({spec.object}): no priority array (not commandable)")
                    continue
                higher = [(i + 1, v) for i, v in enumerate(slots[: self.priority - 1]) if v is not None]
                if higher:
                    p, v = higher[0]
                    above.append(f"{w} held at priority {p} ({v:g})" if isinstance(v, float) else
                                 f"{w} held at priority {p}")
                    continue
                raw = spec.from_regula(value)
                mine = slots[self.priority - 1]
                db_raw = abs(spec.from_regula(value + db_of[w]) - raw)
                if isinstance(mine, float) and abs(mine - raw) <= db_raw + 1e-6:
                    self._last_written[key] = mine
                    self.stats.skipped_deadband += 1
                    continue
                zone_writes.append((zid, w, dkey, spec, raw))
            if above:
                outranked[zid] = "; ".join(above)
                self.stats.outranked += 1
                continue
            if errs:
                failed[zid] = "; ".join(errs)
                continue
            to_write += zone_writes

        async def _write_all():
            return await asyncio.gather(*(
                self.client.write(self._dev(d).address, s.ref, raw, priority=self.priority,
                                  timeout_s=self._dev(d).timeout_s, retries=self._dev(d).retries)
                for _z, _w, d, s, raw in to_write))

        results = self._run(_write_all, list({d for _z, _w, d, _s, _r in to_write}) or list(self.points.devices),
                            2) if to_write else []
        for (zid, w, dkey, spec, _raw), r in zip(to_write, results):  # noqa: B007
            if r.ok:
                self._held.add((dkey, spec.ref))
                self._last_written[(dkey, spec.ref)] = _raw
                self.stats.writes += 1
            else:
                self.stats.error(r.kind)
                prev = failed.get(zid)
                msg = f"{w} ({spec.object}): {r.describe()}"
                failed[zid] = f"{prev}; {msg}" if prev else msg
        written = tuple(z for z in plan if z not in failed and z not in outranked)
        return WriteResult(written, failed, outranked)

    # ------------------------------------------------------------------ relinquish
    def _relinquish_points(self, points: list[tuple[str, ObjRef]]) -> list[str]:
        """Write Null at our priority where our slot is held (or unknown). Returns the failures."""
        if not points:
            return []
        arrays = self._priority_arrays(points)
        targets = []
        for key in points:
            r = arrays[key]
            if not r.ok and r.kind == "error" and "unknown-property" in r.detail and key not in self._held:
                continue  # not commandable, never written by us: nothing to relinquish
            if r.ok:
                try:
                    if priority_slots(r.value)[self.priority - 1] is None:
                        self._held.discard(key)
                        self._last_written.pop(key, None)
                        continue
                except TypeError:
                    pass
            targets.append(key)

        async def _all():
            return await asyncio.gather(*(
                self.client.write(self._dev(d).address, ref, None, priority=self.priority,
                                  timeout_s=self._dev(d).timeout_s, retries=self._dev(d).retries)
                for d, ref in targets))

        results = self._run(_all, list({d for d, _ in targets}) or list(self.points.devices), 2) if targets else []
        failures = []
        for (d, ref), r in zip(targets, results):
            if r.ok:
                self._held.discard((d, ref))
                self._last_written.pop((d, ref), None)
                self.stats.relinquished += 1
            else:
                self.stats.error(r.kind)
                failures.append(f"{ref}@{self._dev(d).address}: {r.describe()}")
        return failures

    def relinquish(self, zone_ids: Sequence[str] | None = None) -> None:
        with self._lock:
            self._check_open()
            ids = self.zone_ids if zone_ids is None else tuple(zone_ids)
            unknown = [z for z in ids if z not in self.points.zones]
            if unknown:
                raise AdapterError(f"relinquish: unknown zone id(s) {unknown}")
            points = [(self.points.zones[z][w][0], self.points.zones[z][w][1].ref)
                      for z in ids for w in WRITE_POINTS if w in self.points.zones[z]]
            if zone_ids is None:  # everything back to the BMS: the AHUs too, and all we ever wrote
                points += [p for p in self._ahu_points(self.ahu_ids) if p not in points]
                points += [p for p in self._held if p not in points]
            failures = self._relinquish_points(points)
            if failures:
                raise AdapterError(f"relinquish failed for {len(failures)} point(s): {'; '.join(failures[:5])}")

    def _ahu_points(self, ahu_ids: Sequence[str]) -> list[tuple[str, ObjRef]]:
        return [(self.points.ahus[a][w][0], self.points.ahus[a][w][1].ref)
                for a in ahu_ids for w in AHU_WRITE_POINTS if w in self.points.ahus[a]]

    def relinquish_ahus(self, ahu_ids: Sequence[str] | None = None) -> None:
        """Null at our priority on the AHUs' SAT setpoints: back to the AHU's own logic (its relinquish
        default: in bms-sim the model's SAT schedule, 12.8 degC)."""
        with self._lock:
            self._check_open()
            ids = self.ahu_ids if ahu_ids is None else tuple(ahu_ids)
            unknown = [a for a in ids if a not in self.points.ahus]
            if unknown:
                raise AdapterError(f"relinquish_ahus: unknown ahu id(s) {unknown}")
            failures = self._relinquish_points(self._ahu_points(ids))
            if failures:
                raise AdapterError(f"relinquish failed for {len(failures)} AHU point(s): {'; '.join(failures[:5])}")

    # ------------------------------------------------------------------ heartbeat
    def heartbeat_once(self) -> Result:
        assert self.points.heartbeat is not None
        dkey, spec = self.points.heartbeat
        dev = self._dev(dkey)
        self._hb_value = (self._hb_value + 1) % 65536
        val = float(self._hb_value)
        r = self.client.call(lambda: self.client.write(dev.address, spec.ref, val, priority=self.priority,
                                                       timeout_s=dev.timeout_s, retries=0), dev.timeout_s + 2)
        if r.ok:
            self._held.add((dkey, spec.ref))
        return r

    def _heartbeat_loop(self) -> None:
        interval = self.options.heartbeat_interval_s
        while not self._hb_stop.is_set():
            try:
                r = self.heartbeat_once()
                if not r.ok:
                    self.heartbeat_failures += 1
                    if self.heartbeat_failures in (1, 10) or self.heartbeat_failures % 100 == 0:
                        log.warning("heartbeat write failed (%d so far): %s", self.heartbeat_failures, r.describe())
            except Exception as exc:  # noqa: BLE001 - the heartbeat never kills the process
                self.heartbeat_failures += 1
                log.debug("heartbeat: %s", exc)
            self._hb_stop.wait(interval)

    # ------------------------------------------------------------------ close
    def close(self) -> None:
        if self._closed:
            return
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=10)
        with self._lock:
            held = list(self._held)
            if self.points.heartbeat is not None:
                hb = (self.points.heartbeat[0], self.points.heartbeat[1].ref)
                if hb not in held:
                    held.append(hb)
            try:
                failures = self._relinquish_points(held)
                if failures:
                    log.error("relinquish on close failed for %d point(s): %s", len(failures), "; ".join(failures[:5]))
            except AdapterError as exc:
                log.error("relinquish on close failed: %s", exc)
            self._closed = True
            self.client.close()

    def __enter__(self) -> "BACnetAdapter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
