"""``regula dataset generate``: offline datasets from the simulated office.

The run goes through the same loop, replay store and export as the daemon, so a generated
dataset has exactly the shape of a real site's history.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from service.control.names import Controller as ControllerName

app = typer.Typer(help="Offline datasets from the simulated building.", no_args_is_help=True)

# The simulate controllers without a policy, plus the behaviour profiles run under native control.
BEHAVIOUR_PROFILES = ("mixed", "random")
CONTROLLERS = (ControllerName.NATIVE, ControllerName.RBC, ControllerName.RBC_MIN_AIRFLOW, ControllerName.G36,
               *BEHAVIOUR_PROFILES)


@app.command()
def generate(
    out: Path = typer.Option(..., "--out", help="Dataset file (.npz); its run's KPIs go to <out>.json"),
    days: float = typer.Option(365, min=0.05, max=366),
    controller: str = typer.Option("native", help="native | rbc | rbc_min_airflow | g36 | mixed | random"),
    noise: float = typer.Option(1.0, min=0.0, max=10.0, help="Behaviour variability (0 = deterministic)"),
    seed: int = typer.Option(0),
    weather: Optional[str] = typer.Option(None, help="EPW file (package name or path)"),
    start_month: Optional[int] = typer.Option(None, min=1, max=12),
    start_day: Optional[int] = typer.Option(None, min=1, max=31),
    site_file: Optional[Path] = typer.Option(None, "--site"),
    comfort_kind: Optional[str] = typer.Option(None, "--comfort", help="gbdt | iso (default: the site's)"),
    store_url: Optional[str] = typer.Option(None, help="Replay store for the run (default: sqlite next to --out)"),
) -> None:
    """Simulate ``days`` under ``controller`` with behaviour variability, store, export."""
    from policies.comfort_gbdt import load_default_comfort
    from service.sim.behaviour import BehaviourNoise
    from service.cli.common import _load_site_or_exit, _settings, console, fail, progress
    from service.learning.export import export_dataset
    from service.sim.simulate import Controller, run_simulation, ticks_per_day
    from service.store.db import Store

    if controller not in CONTROLLERS:
        fail(f"unknown controller {controller!r}: one of {', '.join(CONTROLLERS)}")
    s = _settings(site_file)
    site = _load_site_or_exit(s.site_file)
    comfort, reason = load_default_comfort(s.model_dir, comfort_kind or site.site.comfort_model)
    if reason:
        console.print(f"comfort model: falling back to ISO PMV ({reason})", style="yellow", markup=False)
    base = ControllerName.NATIVE if controller in BEHAVIOUR_PROFILES else controller
    profile = controller if controller in BEHAVIOUR_PROFILES else "native"
    behaviour = BehaviourNoise(seed=seed, profile=profile, scale=noise) if noise > 0 or profile != "native" else None
    out.parent.mkdir(parents=True, exist_ok=True)
    db = out.with_suffix(".db")
    if store_url is None and db.exists():
        db.unlink()
    store = Store(store_url or f"sqlite:///{db}")
    store.upgrade()
    run_name = f"dataset {controller} noise={noise} seed={seed}"
    total = int(round(days * ticks_per_day(site)))
    with progress() as prog:
        task = prog.add_task(f"dataset {controller}", total=total)
        kpis = run_simulation(site, Controller.parse(base), days=days, store=store, run_name=run_name, weather=weather,
                              start_month=start_month, start_day=start_day, seed=seed, comfort=comfort,
                              behaviour=behaviour, on_tick=lambda r: prog.advance(task))
    info = export_dataset(store, out, site_id=store.site_id(run_name), site=site)  # + the site rules' actions
    store.close()
    meta = {"dataset": info, "controller": controller, "noise": noise, "seed": seed, "days": days,
            "weather": weather, "comfort_model": kpis["comfort_model"], "kpis": kpis}
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps(meta, indent=2))
