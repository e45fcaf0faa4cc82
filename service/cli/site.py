"""``regula site from-brick MODEL.ttl [--bacnet] --out site.toml``: a draft site file from a Brick model
(:mod:`service.site_brick`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from service.cli.common import fail

site_app = typer.Typer(help="Site files: draft one from a Brick model.", no_args_is_help=True)


@site_app.command("from-brick")
def from_brick(
    model: Path = typer.Argument(..., help="Brick model (Turtle)."),
    out: Path = typer.Option(..., "--out", dir_okay=False, help="Site file to write (TOML)."),
    bacnet: bool = typer.Option(False, "--bacnet", help="Draft the BACnet adapter from the points' external "
                                                         "BACnet references (devices, objects)."),
    timezone: Optional[str] = typer.Option(None, "--timezone", help="Site time zone (Brick has none), "
                                                                     "e.g. America/Chicago."),
    name: Optional[str] = typer.Option(None, "--name", help="Site name (default: the brick:Building's label)."),
    local_address: str = typer.Option("0.0.0.0", "--local-address", help="With --bacnet: Regula's own BACnet/IP "
                                                                         "address."),
    local_port: int = typer.Option(47808, "--local-port", min=1, max=65535,
                                   help="With --bacnet: Regula's own UDP port (never a device's port on this host)."),
    report: Optional[Path] = typer.Option(None, "--report", dir_okay=False,
                                          help="Also write the mapping report (JSON) here."),
) -> None:
    """Map HVAC zones, their VAV boxes and air handlers, zone sensors and setpoints (and with --bacnet their
    BACnet objects) to a draft site file that load_site validates; what is not mapped is listed, never guessed."""
    from service.site_brick import BrickMappingError, draft_from_brick, render

    try:
        draft = draft_from_brick(model, bacnet=bacnet, site_name=name, timezone=timezone,
                                 local_address=local_address, local_port=local_port)
    except BrickMappingError as e:
        fail(str(e))
    text = render(draft)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(text)
    tmp.replace(out)
    rep = draft.report()
    if report is not None:
        report.write_text(json.dumps(rep, indent=2) + "\n")
    print(json.dumps({"out": str(out), "coverage": rep["coverage"],
                      "not_mapped": [f"{n['what']}: {n['why']} [{n['uri']}]" for n in rep["not_mapped"]]},
                     indent=2))
