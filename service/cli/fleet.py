"""``regula fleet``: the portfolio's shared jobs (``fleet retrain``: the night's learning on Ray)."""

from __future__ import annotations

from datetime import date
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(help="A portfolio of sites on one store: the shared nightly learning on Ray.",
                  no_args_is_help=True)

FAILED_OUTCOMES = ("failed", "timeout", "lost")
_STYLE = {"promoted": "green", "rejected": "yellow", "skipped": "dim", "already_done": "dim", "failed": "red",
          "timeout": "red", "lost": "red"}


def _table(report: dict):
    from rich.table import Table

    t = Table(title=f"fleet retrain, night {report['night']}: {len(report['jobs'])} jobs "
                    f"in {report['wall_s']:.0f} s")
    for col, kw in (("site", {}), ("group", {}), ("outcome", {}), ("failing check", {"overflow": "fold"}),
                    ("wall s", {"justify": "right"}), ("attempts", {"justify": "right"})):
        t.add_column(col, **kw)
    for r in report["jobs"]:
        t.add_row(r["site"], r["group"], f"[{_STYLE.get(r['outcome'], '')}]{r['outcome']}[/]",
                  r.get("failing_check") or "", f"{r.get('wall_s') or 0:.1f}", str(r.get("attempts", "")))
    return t


@app.command("retrain")
def retrain(
    sites: Optional[list[str]] = typer.Option(
        None, "--sites", help="Site names in the store, repeated or comma-separated (default: every live site)"),
    address: Optional[str] = typer.Option(
        None, help="ray://HOST:PORT (Ray client) | HOST:PORT (a head's GCS) | auto | local "
                   "(default REGULA_FLEET_RAY_ADDRESS)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report here"),
    site_dir: Optional[Path] = typer.Option(None, help="The sites' TOML files (default REGULA_FLEET_SITE_DIR)"),
    night: Optional[str] = typer.Option(None, help="YYYY-MM-DD (default: this night, noon to noon UTC)"),
    algo: Optional[str] = typer.Option(None, help="Default REGULA_RETRAIN_ALGORITHM"),
    steps: Optional[int] = typer.Option(None, min=1, help="Default REGULA_RETRAIN_STEPS"),
    seed: int = typer.Option(0),
    job_budget_s: Optional[float] = typer.Option(
        None, min=1.0, help="One job's budget (default REGULA_RETRAIN_TIME_BUDGET_S)"),
    job_cpus: float = typer.Option(1.0, min=0.1, help="CPUs each job declares to Ray"),
    job_memory_mb: Optional[int] = typer.Option(
        None, min=64, help="Memory each job declares to Ray (default REGULA_RETRAIN_MEMORY_MB)"),
    max_retries: int = typer.Option(2, min=0, help="Retries of a job whose worker died"),
    window_s: Optional[float] = typer.Option(
        None, min=1.0, help="The night window: jobs still running when it closes are killed"),
    local_cpus: Optional[int] = typer.Option(None, min=1, help="CPUs of a --address local cluster (default: all)"),
    metrics_file: Optional[Path] = typer.Option(
        None, help="Write the run's Prometheus metrics here (node-exporter textfile)"),
) -> None:
    """The night's retrain of every (site, zone group) due, one Ray task each: export, train, gate,
    promote or reject in the site's registry, as the single-site nightly job does."""
    from service.cli.common import console, fail, print_json
    from service.learning.fleet import (FleetConfig, FleetError, connect, disconnect, load_site_dir,
                                        retrain_fleet)
    from service.learning.retrain import RetrainConfig
    from service.metrics import FleetMetrics
    from service.settings import Settings
    from service.store.db import Store, StoreError

    s = Settings()
    names = [n.strip() for item in sites or [] for n in item.split(",") if n.strip()] or None
    if night is not None:
        try:
            date.fromisoformat(night)
        except ValueError:
            fail(f"--night must be YYYY-MM-DD, not {night!r}")
    site_dir = site_dir or s.fleet_site_dir
    if not site_dir.is_dir():
        fail(f"no site directory {site_dir} (--site-dir or REGULA_FLEET_SITE_DIR)")
    configs, refused = load_site_dir(site_dir)
    for msg in refused:
        console.print(f"site file refused: {msg}", style="yellow", markup=False)
    budget = job_budget_s or s.retrain_time_budget_s
    retrain_cfg = RetrainConfig(algorithm=algo or s.retrain_algorithm, steps=steps or s.retrain_steps, seed=seed,
                                time_budget_s=budget, memory_limit_mb=s.retrain_memory_mb,
                                warm_start=s.retrain_warm_start)
    cfg = FleetConfig(retrain=retrain_cfg, job_budget_s=budget, job_cpus=job_cpus,
                      job_memory_mb=job_memory_mb or s.retrain_memory_mb, max_retries=max_retries,
                      window_s=window_s)
    store = Store(s.database_url)
    try:
        store.check_schema()
    except StoreError as exc:
        store.close()
        fail(str(exc))
    address = address or s.fleet_ray_address
    try:
        connected = connect(address, local_cpus=local_cpus)
    except FleetError as exc:  # before anything was submitted: every incumbent keeps serving
        store.close()
        fail(str(exc))
    metrics = FleetMetrics()
    try:
        report = retrain_fleet(store, configs, s.model_dir, cfg, names=names, night=night, metrics=metrics)
    finally:
        store.close()
        if connected:
            disconnect()
    report["address"] = address
    report["site_files_refused"] = refused
    console.print(_table(report))
    if metrics_file is not None:
        metrics.write_textfile(metrics_file)
    print_json(report, json_out)
    if any(r["outcome"] in FAILED_OUTCOMES for r in report["jobs"]):
        raise typer.Exit(1)
