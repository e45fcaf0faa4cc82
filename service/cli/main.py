"""The ``regula`` command line: the app, its core commands, and the mounting of the others."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from service.cli.common import _load_site_or_exit, _settings, console, fail, print_json, progress
from service.settings import Settings

app = typer.Typer(help="Regula: supervisory HVAC control with offline-RL policies behind a safety guard.",
                  no_args_is_help=True, add_completion=False)
db_app = typer.Typer(help="The store's schema.", no_args_is_help=True)
app.add_typer(db_app, name="db")


@app.callback()
def _main(log_level: str = typer.Option("WARNING", envvar="REGULA_LOG_LEVEL", help="Python log level"),
          log_format: str = typer.Option("auto", envvar="REGULA_LOG_FORMAT",
                                         help="text | json | auto (text on a terminal, JSON lines otherwise)")) -> None:
    from service.console_out import configure_logging

    try:
        configure_logging(log_level, log_format)
    except ValueError as exc:
        fail(str(exc))


@app.command()
def run(
    site_file: Optional[Path] = typer.Option(None, "--site", help="Site TOML (default REGULA_SITE_FILE)"),
    accelerated: Optional[bool] = typer.Option(None, "--accelerated/--wall-clock", help="Ticks back to back in simulated time"),
    max_ticks: Optional[int] = typer.Option(None, min=1, help="Stop ticking after this many ticks"),
    exit_when_done: bool = typer.Option(False, help="Exit when the simulated run period (or --max-ticks) ends"),
    host: Optional[str] = typer.Option(None, help="API bind address (default REGULA_API_HOST)"),
    port: Optional[int] = typer.Option(None, help="API port (default REGULA_API_PORT)"),
) -> None:
    """Run the daemon: the control loop on its scheduler, and the HTTP server."""
    from service.daemon import serve

    s = _settings(site_file)
    if accelerated is not None:
        s.accelerated = accelerated
    if host:
        s.api_host = host
    if port is not None:
        s.api_port = port
    _load_site_or_exit(s.site_file)
    serve(s, max_ticks=max_ticks, exit_when_done=exit_when_done)


@app.command()
def simulate(
    days: float = typer.Option(7.0, min=0.01, max=366, help="Simulated days"),
    controller: str = typer.Option("rbc", help="native | rbc | rbc_min_airflow | g36 | policy:BUNDLE"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the KPIs here"),
    site_file: Optional[Path] = typer.Option(None, "--site"),
    weather: Optional[str] = typer.Option(None, help="EPW file (name in the EnergyPlus package, or a path)"),
    start_month: Optional[int] = typer.Option(None, min=1, max=12),
    start_day: Optional[int] = typer.Option(None, min=1, max=31),
    seed: int = typer.Option(0, help="Seed of the simulation (sensor noise, behaviour variability)"),
    run_name: Optional[str] = typer.Option(None, help="Run name in the store (same name resumes); default <site> <controller>"),
    no_store: bool = typer.Option(False, "--no-store", help="Keep nothing in the database"),
    comfort_kind: Optional[str] = typer.Option(None, "--comfort", help="gbdt | iso (default: the site's)"),
) -> None:
    """Closed-loop control of the simulated building as fast as possible; prints and writes KPIs."""
    from service.sim.simulate import Controller, run_simulation, ticks_per_day
    from service.store.db import Store

    s = _settings(site_file)
    site = _load_site_or_exit(s.site_file)
    try:
        ctl = Controller.parse(controller)
    except ValueError as exc:
        fail(str(exc))
    store = None
    if not no_store:
        store = Store(s.database_url, sync_commits=False)  # a broken-off run resumes by replay
        store.upgrade()
    from policies.comfort_gbdt import load_default_comfort

    if comfort_kind not in (None, "gbdt", "iso"):
        fail("--comfort must be gbdt or iso")
    comfort, reason = load_default_comfort(s.model_dir, comfort_kind or site.site.comfort_model)
    if reason:
        console.print(f"[yellow]comfort model: falling back to ISO PMV ({reason})[/yellow]")
    total = int(round(days * ticks_per_day(site)))
    with progress() as prog:
        task = prog.add_task(f"simulate {ctl}", total=total)
        kpis = run_simulation(site, ctl, days=days, store=store, comfort=comfort, weather=weather,
                              start_month=start_month, start_day=start_day, seed=seed,
                              run_name=run_name or f"{site.site.name} [{ctl}]",
                              on_tick=lambda r: prog.advance(task))
    if store is not None:
        store.close()
    print_json(kpis, json_out, sort_keys=True)


@app.command()
def export(
    out: Path = typer.Option(..., "--out", help="Dataset file (.npz)"),
    run_name: Optional[str] = typer.Option(None, help="Site / run name in the store (default: all)"),
    site_file: Optional[Path] = typer.Option(None, "--site", help="Site file: the export then also holds its "
                                                                  "fallback rules' actions (residual training)"),
) -> None:
    """Transitions in the store -> an offline-RL dataset with its feature and action spec."""
    from service.cli.common import _load_site_or_exit, _settings
    from service.learning.export import export_dataset
    from service.store.db import Store

    s = _settings(site_file) if site_file is not None else Settings()
    site = _load_site_or_exit(s.site_file) if site_file is not None else None
    store = Store(s.database_url)
    try:
        store.check_schema()
        site_id = None
        if run_name:
            site_id = store.site_id(run_name)
            if site_id is None:
                fail(f"no run named {run_name!r} in the store")
        info = export_dataset(store, out, site_id=site_id, site=site)
    finally:
        store.close()
    print(json.dumps(info, indent=2))


@db_app.command("upgrade")
def db_upgrade() -> None:
    """Apply the Alembic migrations to REGULA_DATABASE_URL."""
    from service.store.db import upgrade

    s = Settings()
    upgrade(s.database_url)
    console.print(f"schema at head on {s.database_url.split('@')[-1]}")


@db_app.command("maintain")
def db_maintain(
    ahead_months: Optional[int] = typer.Option(None, min=0, max=24,
                                               help="Months created ahead (default REGULA_STORE_PARTITIONS_AHEAD_MONTHS)"),
    retention_months: Optional[int] = typer.Option(None, min=0,
                                                   help="Months kept, 0 = all (default REGULA_STORE_RETENTION_MONTHS)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report here too"),
) -> None:
    """Partitioned PostgreSQL store: create partitions ahead for every site, drop expired months."""
    from datetime import datetime

    from service.store.db import Store, StoreError

    s = Settings()
    store = Store(s.database_url)
    try:
        store.check_schema()
        report = store.maintain(datetime.utcnow(), s.store_partitions_ahead_months if ahead_months is None else ahead_months,
                                s.store_retention_months if retention_months is None else retention_months)
    except StoreError as exc:
        fail(str(exc))
    finally:
        store.close()
    for d in report["dropped"]:
        console.print(f"dropped {d['partition']} ({d['rows']} rows of {d['month']})", markup=False)
    print_json(report, json_out)


def _mount() -> None:
    """The commands other parts of the project provide."""
    from service.cli import bacnet as cli_bacnet
    from service.cli import comfort as cli_comfort
    from service.cli import dataset as cli_dataset
    from service.cli import explore as cli_explore
    from service.cli import fleet as cli_fleet
    from service.cli import model_export as cli_model_export
    from service.cli import retrain as cli_retrain
    from service.cli import site as cli_site
    from service.cli import status as cli_status
    from service.cli import token as cli_token
    from service.cli import train as cli_train

    app.add_typer(cli_comfort.app, name="comfort", help="Comfort model: train and evaluate.")
    app.add_typer(cli_dataset.app, name="dataset", help="Offline datasets from the simulated building.")
    app.command("train", help="Train an offline-RL policy bundle.")(cli_train.train)
    app.command("status", help="A running daemon's summary, from its API.")(cli_status.status)
    app.command("retrain", help="The nightly retrain, now: export, train, gate, promote or reject.")(cli_retrain.retrain)
    app.command("finetune", help="WISMAQ online fine-tuning on live transitions, now: gated like a retrain.")(
        cli_retrain.finetune)
    app.add_typer(cli_retrain.shadow_app, name="shadow")
    app.add_typer(cli_retrain.model_app, name="model")
    cli_retrain.model_app.command("export")(cli_model_export.export)  # regula model export
    app.add_typer(cli_site.site_app, name="site")  # regula site from-brick
    cli_bacnet.register(app)  # bms-sim, bacnet discover
    cli_token.register(app)  # token create / list / revoke
    app.add_typer(cli_fleet.app, name="fleet")  # regula fleet retrain (Ray)
    app.command("explore", help="Commissioning exploration on the simulated building: the rule with bounded excitation.")(
        cli_explore.explore)


_mount()

