"""``regula explore``: commissioning exploration on the simulated building (service.sim.explore)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from service.cli.common import _load_site_or_exit, _settings, console, fail, print_json, progress


def source_shares(decisions_by_source: dict[str, int]) -> dict[str, float]:
    """Each source's share of the zone decisions of a run."""
    total = sum(decisions_by_source.values())
    return {s: round(n / total, 5) for s, n in sorted(decisions_by_source.items())} if total else {}


def explore(
    days: float = typer.Option(..., "--days", min=0.01, max=366, help="Simulated days of exploration"),
    seed: int = typer.Option(0, help="Seed of the excitation and of the simulation"),
    hold_ticks: int = typer.Option(4, "--hold-ticks", min=1, max=1000, help="Ticks each excitation step is held"),
    setpoint_span_c: float = typer.Option(1.0, "--setpoint-span-c", min=0.01, max=3.0,
                                          help="Largest move of the rule's centre (K)"),
    deadband_span_c: float = typer.Option(1.0, "--deadband-span-c", min=0.01, max=3.0,
                                          help="Largest move of the rule's deadband (K)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the KPIs here"),
    site_file: Optional[Path] = typer.Option(None, "--site"),
    weather: Optional[str] = typer.Option(None, help="EPW file (name in the EnergyPlus package, or a path)"),
    start_month: Optional[int] = typer.Option(None, min=1, max=12),
    start_day: Optional[int] = typer.Option(None, min=1, max=31),
    run_name: Optional[str] = typer.Option(None, help="Run name in the store (same name resumes); default <site> [explore]"),
    no_store: bool = typer.Option(False, "--no-store", help="Keep nothing in the database"),
    comfort_kind: Optional[str] = typer.Option(None, "--comfort", help="gbdt | iso (default: the site's)"),
) -> None:
    """The site's rule with bounded, seeded excitation (source "explore") on the simulated building;
    prints the KPIs and each source's share of decisions."""
    from policies.comfort_gbdt import load_default_comfort
    from service.sim.explore import Excitation
    from service.sim.simulate import Controller, run_simulation, ticks_per_day
    from service.store.db import Store

    s = _settings(site_file)
    site = _load_site_or_exit(s.site_file)
    if comfort_kind not in (None, "gbdt", "iso"):
        fail("--comfort must be gbdt or iso")
    store = None
    if not no_store:
        store = Store(s.database_url)
        store.upgrade()
    comfort, reason = load_default_comfort(s.model_dir, comfort_kind or site.site.comfort_model)
    if reason:
        console.print(f"[yellow]comfort model: falling back to ISO PMV ({reason})[/yellow]")
    total = int(round(days * ticks_per_day(site)))
    try:
        with progress() as prog:
            task = prog.add_task("explore", total=total)
            kpis = run_simulation(site, Controller.explore(), days=days, store=store, comfort=comfort,
                                  weather=weather, start_month=start_month, start_day=start_day, seed=seed,
                                  run_name=run_name or f"{site.site.name} [explore]",
                                  behaviour=Excitation(seed=seed, hold_ticks=hold_ticks, setpoint_span_c=setpoint_span_c,
                                                       deadband_span_c=deadband_span_c),
                                  on_tick=lambda r: prog.advance(task))
    finally:
        if store is not None:
            store.close()
    kpis.update({"controller": "explore", "explore_seed": seed, "explore_hold_ticks": hold_ticks,
                 "explore_setpoint_span_c": setpoint_span_c, "explore_deadband_span_c": deadband_span_c,
                 "source_share": source_shares(kpis["decisions_by_source"])})
    print_json(kpis, json_out, sort_keys=True)
