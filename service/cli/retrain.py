"""``regula retrain``: the nightly job, on demand."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def _learning_cli(json_out: Optional[Path], site_file: Optional[Path], run_name: Optional[str], run) -> None:
    """Open the store, run ``run(store, site, site_id, registry, settings, comfort)``, print and
    write the JSON report; exit 1 when the job failed."""
    from policies.comfort_gbdt import load_default_comfort
    from service.cli.common import print_json
    from service.learning.registry import PolicyRegistry

    s, site, store, site_id = _open(site_file, run_name)
    try:
        comfort, _ = load_default_comfort(s.model_dir, site.site.comfort_model)
        report = run(store, site, site_id, PolicyRegistry(store, site_id), s, comfort)
    finally:
        store.close()
    print_json(report, json_out)
    if report["outcome"] == "failed":
        raise typer.Exit(1)


def retrain(
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report here"),
    group: Optional[list[str]] = typer.Option(None, "--group", help="Zone group(s), e.g. floor-1 (default: every floor)"),
    algo: str = typer.Option("bcm", help="bcm | rubicon (what the service ships); bcq | td3bc | bc | wismaq "
                                         "(baselines)"),
    steps: int = typer.Option(20_000, min=1),
    seed: int = typer.Option(0),
    time_budget_s: float = typer.Option(3600.0, min=1.0),
    warm_start: bool = typer.Option(False, help="Start from the incumbent's networks (same algorithm)"),
    candidate: Optional[Path] = typer.Option(None, help="Gate this bundle instead of training one"),
    site_file: Optional[Path] = typer.Option(None, "--site"),
    run_name: Optional[str] = typer.Option(None, help="Site / run name in the store (default: the site's name)"),
) -> None:
    """Export, train (separate process, time/memory budget), gate, and promote or reject."""
    from service.learning.retrain import RetrainConfig, retrain_site

    cfg = RetrainConfig(algorithm=algo, steps=steps, seed=seed, time_budget_s=time_budget_s, warm_start=warm_start)
    _learning_cli(json_out, site_file, run_name, lambda store, site, site_id, reg, s, comfort: retrain_site(
        store, site, site_id, reg, cfg, s.model_dir, groups=group or None, comfort=comfort, actor="cli",
        candidate=candidate))


def finetune(
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report here"),
    group: Optional[list[str]] = typer.Option(None, "--group", help="Zone group(s) (default: every group with a promoted policy)"),
    seed: int = typer.Option(0),
    holdout_days: float = typer.Option(1.0, min=0.01, help="The newest days held out for the gate"),
    max_window_days: float = typer.Option(7.0, min=0.01),
    updates_per_transition: float = typer.Option(1.0, min=0.001),
    max_updates: int = typer.Option(20_000, min=1),
    time_budget_s: float = typer.Option(1800.0, min=1.0),
    steps: int = typer.Option(2_000, min=1, help="Updates of a warm-started fine-tune (BCM, RUBICON, ...)"),
    site_file: Optional[Path] = typer.Option(None, "--site"),
    run_name: Optional[str] = typer.Option(None, help="Site / run name in the store (default: the site's name)"),
) -> None:
    """Fine-tune the promoted policies on their recent transitions, gated: WISMAQ online (algorithm 5),
    the others by a warm start of ``--steps`` updates from their own networks."""
    from service.learning.retrain import FineTuneConfig, finetune_site

    cfg = FineTuneConfig(seed=seed, holdout_days=holdout_days, max_window_days=max_window_days,
                         updates_per_transition=updates_per_transition, max_updates=max_updates,
                         time_budget_s=time_budget_s, steps=steps)
    _learning_cli(json_out, site_file, run_name, lambda store, site, site_id, reg, s, comfort: finetune_site(
        store, site, site_id, reg, cfg, s.model_dir, groups=group or None, comfort=comfort, actor="cli"))


shadow_app = typer.Typer(help="Shadow mode: a candidate decides beside the live policy; nothing it decides is written.",
                         no_args_is_help=True)
model_app = typer.Typer(help="The model registry: register, promote, roll back, list.", no_args_is_help=True)


def _open(site_file: Optional[Path], run_name: Optional[str]):
    from service.cli.common import _load_site_or_exit, _settings, fail
    from service.store.db import Store

    s = _settings(site_file)
    site = _load_site_or_exit(s.site_file)
    store = Store(s.database_url)
    store.check_schema()
    site_id = store.site_id(run_name or site.site.name)
    if site_id is None:
        store.close()
        fail(f"no site {run_name or site.site.name!r} in the store")
    return s, site, store, site_id


def _registry_call(fn):
    from service.cli.common import fail
    from service.learning.registry import RegistryError

    try:
        return fn()
    except RegistryError as exc:
        fail(str(exc))


@shadow_app.command("start")
def shadow_start(model: int = typer.Option(..., help="Registered model id"),
                 days: float = typer.Option(7.0, min=0.01, max=365),
                 group: Optional[str] = typer.Option(None, help="Zone group (default: every group)"),
                 site_file: Optional[Path] = typer.Option(None, "--site"),
                 run_name: Optional[str] = typer.Option(None)) -> None:
    from service.learning.shadow import ShadowBoard

    _, _, store, site_id = _open(site_file, run_name)
    try:
        run = _registry_call(lambda: ShadowBoard(store, site_id).start(model, days=days, actor="cli", zone_group=group))
        print(json.dumps({"shadow_run": run.id, "model_id": model, "ends_at": run.ends_at.isoformat()}))
    finally:
        store.close()


@shadow_app.command("stop")
def shadow_stop(run: int = typer.Option(..., help="Shadow run id"),
                site_file: Optional[Path] = typer.Option(None, "--site"),
                run_name: Optional[str] = typer.Option(None)) -> None:
    from service.learning.shadow import ShadowBoard

    _, _, store, site_id = _open(site_file, run_name)
    try:
        _registry_call(lambda: ShadowBoard(store, site_id).stop(run, actor="cli"))
    finally:
        store.close()


@shadow_app.command("report")
def shadow_report_cmd(model: int = typer.Option(...), json_out: Optional[Path] = typer.Option(None, "--json"),
                      simulate: bool = typer.Option(True, help="On a simulated building, also score the candidate closed-loop"),
                      site_file: Optional[Path] = typer.Option(None, "--site"),
                      run_name: Optional[str] = typer.Option(None)) -> None:
    from service.cli.common import print_json
    from service.learning.shadow import shadow_report
    from service.sim.simulate import Controller, run_simulation

    s, site, store, site_id = _open(site_file, run_name)
    sim = None
    if simulate and site.adapter.kind == "energyplus":
        def sim(path, start, days):
            return run_simulation(site, Controller.parse(f"policy:{path}"), days=days, store=None,
                                  start_month=start.month, start_day=start.day)
    try:
        report = _registry_call(lambda: shadow_report(store, site_id, model, simulate=sim))
    finally:
        store.close()
    print_json(report, json_out)


@model_app.command("list")
def model_list(site_file: Optional[Path] = typer.Option(None, "--site"), run_name: Optional[str] = typer.Option(None)) -> None:
    from service.learning.registry import PolicyRegistry

    _, _, store, site_id = _open(site_file, run_name)
    try:
        rows = [{"id": m.id, "algorithm": m.algorithm, "version": m.version, "group": m.zone_group, "status": m.status,
                 "path": m.path} for m in PolicyRegistry(store, site_id).list()]
    finally:
        store.close()
    print(json.dumps(rows, indent=2))


@model_app.command("register")
def model_register(bundle: Path = typer.Argument(...), group: Optional[str] = typer.Option(None),
                   site_file: Optional[Path] = typer.Option(None, "--site"), run_name: Optional[str] = typer.Option(None)) -> None:
    from service.learning.registry import PolicyRegistry

    _, _, store, site_id = _open(site_file, run_name)
    try:
        rec = _registry_call(lambda: PolicyRegistry(store, site_id).register(bundle, actor="cli", zone_group=group))
        print(json.dumps({"id": rec.id, "version": rec.version}))
    finally:
        store.close()


@model_app.command("promote")
def model_promote(model: int = typer.Argument(...), group: Optional[str] = typer.Option(None),
                  site_file: Optional[Path] = typer.Option(None, "--site"), run_name: Optional[str] = typer.Option(None)) -> None:
    """Promote without the gate (an operator's decision, audited). Takes effect at the next tick."""
    from service.learning.registry import PolicyRegistry

    _, _, store, site_id = _open(site_file, run_name)
    try:
        rec = _registry_call(lambda: PolicyRegistry(store, site_id).promote(model, actor="cli", zone_group=group))
        print(json.dumps({"promoted": rec.id, "group": rec.zone_group}))
    finally:
        store.close()


@model_app.command("rollback")
def model_rollback(group: Optional[str] = typer.Option(None, help="Zone group (default: the all-groups slot)"),
                   site_file: Optional[Path] = typer.Option(None, "--site"), run_name: Optional[str] = typer.Option(None)) -> None:
    """Back to the previously promoted bundle (or the RBC); effective at the next tick boundary."""
    from service.learning.registry import PolicyRegistry

    _, _, store, site_id = _open(site_file, run_name)
    try:
        prev = _registry_call(lambda: PolicyRegistry(store, site_id).rollback(group, actor="cli"))
        print(json.dumps({"now_serving": prev.id if prev else "rbc"}))
    finally:
        store.close()
