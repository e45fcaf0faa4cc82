"""``regula bms-sim`` and ``regula bacnet discover`` (mounted with :func:`register`)."""

from __future__ import annotations

import asyncio
import csv
import io
import re
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from adapters.bacnet import AHU_READ_POINTS, AHU_WRITE_POINTS, READ_POINTS, SITE_POINTS, WRITE_POINTS

bacnet_app = typer.Typer(help="BACnet/IP helpers.", no_args_is_help=True)

_AHU_KNOWN = set(AHU_READ_POINTS) | set(AHU_WRITE_POINTS)
_KNOWN = set(READ_POINTS) | set(WRITE_POINTS) | _AHU_KNOWN


def bms_sim(
    address: str = typer.Option("127.0.0.1", help="IP address to serve on"),
    port: int = typer.Option(47808, min=1, max=65535, help="UDP port of device 0 (device k: port + k)"),
    accelerate: float = typer.Option(60.0, min=0, help="Simulated / wall time (0: advance only on SIGHUP)"),
    days: Optional[int] = typer.Option(None, min=1, max=365, help="Simulated days (default: the site's)"),
    start_month: Optional[int] = typer.Option(None, min=1, max=12, help="First simulated month (default: the site's)"),
    start_day: Optional[int] = typer.Option(None, min=1, max=31, help="First simulated day of the month"),
    site_file: Optional[Path] = typer.Option(None, "--site", help="Site TOML whose zones are simulated"),
    devices: int = typer.Option(1, min=1, max=16, help="BACnet devices to spread the zones over (by floor)"),
    instance: int = typer.Option(1001, min=0, max=4194300, help="Device instance of device 0"),
    hold_until_heartbeat: bool = typer.Option(False, help="Keep the clock at the start until a heartbeat arrives"),
    no_rpm_device: list[int] = typer.Option([], help="Device index that rejects ReadPropertyMultiple (tests)"),
    exit_when_done: bool = typer.Option(False, help="Exit after the run period's last tick"),
    lockstep: bool = typer.Option(False, help="Each tick also waits for the client's tick_ack (tests, slow clients)"),
    watchdog_intervals: int = typer.Option(0, min=0, max=1000, help=(
        "BMS heartbeat watchdog: clear the supervised slots after this many scans without a heartbeat change "
        "(0: off; see README 'BMS watchdog')")),
    watchdog_interval_s: float = typer.Option(15.0, min=0.1, max=3600, help="Watchdog scan period, s (Regula's "
                                                                            "heartbeat_interval_s)"),
    watchdog_priority: int = typer.Option(13, min=1, max=16, help="The priority the watchdog clears (Regula's)"),
    write_site: Optional[Path] = typer.Option(None, help="Also write a Regula site file for this simulator"),
    local_port: Optional[int] = typer.Option(None, help="Regula's own port in --write-site (default port+devices)"),
) -> None:
    """Serve the simulated office (EnergyPlus) as BACnet/IP device(s) with its own accelerated clock."""
    import logging

    from service.sim.bms_sim import BMSSim, bacnet_site
    from service.settings import DEFAULT_SITE_FILE
    from service.site import SiteFileError, load_site

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    try:
        site = load_site(site_file or DEFAULT_SITE_FILE)
    except SiteFileError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2)
    if write_site is not None:
        import tomli_w

        data = bacnet_site(site, host=address, port=port, devices=devices, instance=instance, local_port=local_port)
        write_site.write_text(tomli_w.dumps(data))
        typer.echo(f"wrote {write_site}", err=True)
    try:
        sim = BMSSim(site, address=address, port=port, accelerate=accelerate, days=days, devices=devices,
                     start_month=start_month, start_day=start_day,
                     instance=instance, hold_until_heartbeat=hold_until_heartbeat, no_rpm_devices=no_rpm_device,
                     lockstep=lockstep, watchdog_intervals=watchdog_intervals,
                     watchdog_interval_s=watchdog_interval_s, watchdog_priority=watchdog_priority)
    except ValueError as exc:
        typer.echo(f"bms-sim: {exc}", err=True)
        raise typer.Exit(2)
    asyncio.run(sim.run(exit_when_done=exit_when_done))


def _guess(name: str) -> tuple[str, str]:
    """An object name -> (zone id, point) guess: "core_bot/zone_air_temp_c" -> ("core_bot", ...)."""
    m = re.match(r"^\s*([^/.:]+)[/.:]\s*(.+?)\s*$", name)
    if m:
        zone, point = m.group(1), m.group(2)
        if zone.lower() == "site":
            return "site", point
        return zone, point
    return "", name


def _discover(address: str, local: str, timeout: float) -> list[dict[str, Any]]:
    from adapters.bacnet.client import BACnetClient, ObjRef

    host, _, lport = local.rpartition(":")
    client = BACnetClient(host or "0.0.0.0", int(lport or 47809), 4194300, "regula-discover")
    try:
        def run(coro_fn):
            return client.call(coro_fn, timeout * 4 + 30)

        iams = run(lambda: client.who_is(address, timeout))
        if not iams:
            raise RuntimeError(f"no I-Am from {address} within {timeout:g} s (Who-Is is sent unicast)")
        dev_inst = int(iams[0].iAmDeviceIdentifier[1])
        dev = ObjRef("device", dev_inst)
        r = run(lambda: client.read(address, dev, "object-list", timeout_s=timeout, retries=1))
        if not r.ok:
            raise RuntimeError(f"object-list of device {dev_inst}: {r.describe()}")
        objs = []
        for oid in r.value:
            otype, inst = (str(oid[0]), int(oid[1])) if isinstance(oid, tuple) else str(oid).split(",")
            objs.append(ObjRef(str(otype), int(inst)))
        wanted = [o for o in objs if o.object_type in ("analog-input", "analog-value", "analog-output",
                                                       "binary-value", "characterstring-value")]
        specs = [(o, p) for o in wanted for p in ("object-name", "units")]

        async def names():
            out = {}
            for i in range(0, len(specs), 40):
                res = await client.read_multiple(address, specs[i:i + 40], timeout_s=timeout, retries=1)
                if res.ok:
                    out.update(res.value)
                else:  # no RPM: one by one
                    for o, p in specs[i:i + 40]:
                        out[(o, p)] = await client.read(address, o, p, timeout_s=timeout, retries=1)
            return out

        got = run(names)
        rows = []
        for o in wanted:
            nm = got.get((o, "object-name"))
            un = got.get((o, "units"))
            name = str(nm.value) if nm is not None and nm.ok else ""
            zone, point = _guess(name)
            rows.append({"zone_id": zone, "point": point, "device_address": address, "device_instance": dev_inst,
                         "object_type": o.object_type, "object_instance": o.instance,
                         "units": "", "scale": "", "offset": "",
                         "object_name": name, "bacnet_units": str(un.value) if un is not None and un.ok else "",
                         "known": "yes" if (point in _KNOWN or (zone == "site" and point in SITE_POINTS)) else "no"})
        return rows
    finally:
        client.close()


@bacnet_app.command("discover")
def discover(
    address: str = typer.Option(..., help="Device HOST:PORT (Who-Is is sent unicast to it)"),
    out: Optional[Path] = typer.Option(None, help="Draft point map: .csv (point list) or .toml (zones.points)"),
    local: str = typer.Option("0.0.0.0:47809", help="Our own HOST:PORT (not the device's: one port per process)"),
    timeout: float = typer.Option(3.0, min=0.1, help="Seconds per request"),
) -> None:
    """Who-Is, read the object list and names, write a draft point map for the operator to edit."""
    try:
        rows = _discover(address, local, timeout)
    except (RuntimeError, TimeoutError, OSError) as exc:
        typer.echo(f"discover: {exc}", err=True)
        raise typer.Exit(1)
    text = _as_toml(rows) if out is not None and out.suffix.lower() == ".toml" else _as_csv(rows)
    if out is None:
        sys.stdout.write(text)
    else:
        out.write_text(text)
        typer.echo(f"wrote {len(rows)} objects to {out} ({sum(r['known'] == 'yes' for r in rows)} recognised)", err=True)


def _as_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    cols = ["zone_id", "point", "device_address", "device_instance", "object_type", "object_instance", "units",
            "scale", "offset", "object_name", "bacnet_units", "known"]
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue()


def _as_toml(rows: list[dict[str, Any]]) -> str:
    lines = ["# Draft point map from `regula bacnet discover`: paste each [zones.points] into the site file,",
             "# check every point, delete what is not needed. Unrecognised objects are commented out.", ""]
    zones: dict[str, list[dict[str, Any]]] = {}
    site: list[dict[str, Any]] = []
    for r in rows:
        (site if r["zone_id"] == "site" else zones.setdefault(r["zone_id"] or "UNASSIGNED", [])).append(r)
    special = {"heartbeat": "heartbeat_point", "simulated_time": "clock_point", "simulation_finished": "finished_point"}
    if site:
        lines.append("[adapter.options]")
        for r in site:
            if r["point"] in special:
                lines.append(f'{special[r["point"]]} = "{r["object_type"]},{r["object_instance"]}"')
        lines.append("")
        lines.append("[adapter.options.site_points]")
        for r in site:
            if r["point"] in special:
                continue
            pre = "" if r["point"] in SITE_POINTS else "# "
            lines.append(f'{pre}{r["point"]} = "{r["object_type"]},{r["object_instance"]}"')
        lines.append("")
    for zid, rs in zones.items():
        # an id whose recognised points are all AHU points (sat_setpoint, ...) is an air handler
        known = [r["point"] for r in rs if r["known"] == "yes"]
        ahu = bool(known) and all(p in _AHU_KNOWN for p in known) and not any(p in WRITE_POINTS for p in known)
        lines.append(f"# {'AHU' if ahu else 'zone'} {zid}")
        lines.append("[ahus.points]" if ahu else "[zones.points]")
        lines.append(f'device_address = "{rs[0]["device_address"]}"')
        lines.append(f'device_instance = {rs[0]["device_instance"]}')
        for r in rs:
            pre = "" if r["known"] == "yes" else "# "
            key = r["point"] if r["known"] == "yes" else re.sub(r"\W+", "_", r["object_name"] or "object")
            lines.append(f'{pre}{key} = "{r["object_type"]},{r["object_instance"]}"  # {r["bacnet_units"]}')
        lines.append("")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    """Add ``bms-sim`` and ``bacnet discover`` to the ``regula`` command line."""
    app.command("bms-sim")(bms_sim)
    app.add_typer(bacnet_app, name="bacnet", help="BACnet/IP helpers: discovery.")


if __name__ == "__main__":  # pragma: no cover - `python -m service.cli.bacnet bms-sim ...`
    _root = typer.Typer(no_args_is_help=True, add_completion=False)
    register(_root)
    _root()
