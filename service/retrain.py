"""Nightly retrain with a gated, reversible promotion.

For each zone group (floor by default): export the training window of transitions from the store
(the most recent ``holdout_days`` held out), train the configured algorithm in a separate process
within a time and memory budget, then pass the candidate through the gate
(:mod:`service.gate`). A candidate that passes is registered and promoted (atomically, effective
at the next tick boundary, recorded in the audit log, reversible with ``rollback``); one that
fails is registered as ``rejected`` with the report. A failure anywhere leaves the incumbent
untouched. The last ``keep_bundles`` bundle directories of a group are kept.
"""

from __future__ import annotations

import json
import logging
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Callable

import numpy as np
from sqlalchemy import func, select

from service.export import export_dataset
from service.gate import GateConfig, evaluate, policy_fn, rbc_policy
from service.registry import ALL_GROUPS, PolicyRegistry, audit
from service.site import SiteConfig
from service.store.db import Store
from service.store.models import ModelRecord, Transition

log = logging.getLogger(__name__)


class RetrainError(RuntimeError):
    pass


class NotEnoughData(RetrainError):
    """Nothing to learn from yet: the retrain is skipped, not failed."""


@dataclass(frozen=True)
class RetrainConfig:
    algorithm: str = "bcm"
    steps: int = 20_000
    seed: int = 0
    time_budget_s: float = 3600.0
    memory_limit_mb: int = 8192
    window_days: float = 365.0
    holdout_days: float = 7.0
    min_transitions: int = 500
    keep_bundles: int = 5
    hparams: dict = field(default_factory=dict)
    gate: GateConfig = field(default_factory=GateConfig)


def _limit_memory(mb: int) -> Callable[[], None]:
    def apply() -> None:  # runs in the child before exec
        limit = mb * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    return apply


def train_candidate(data: Path, out: Path, cfg: RetrainConfig) -> Path:
    """Train in a child process; raise RetrainError on overrun, crash or memory exhaustion."""
    cmd = [sys.executable, "-m", "service.retrain_worker", "--algo", cfg.algorithm, "--data", str(data),
           "--steps", str(cfg.steps), "--seed", str(cfg.seed), "--out", str(out), "--hp", json.dumps(cfg.hparams)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=cfg.time_budget_s,
                           preexec_fn=_limit_memory(cfg.memory_limit_mb))
    except subprocess.TimeoutExpired:
        raise RetrainError(f"training exceeded its time budget of {cfg.time_budget_s:.0f} s") from None
    if p.returncode != 0:
        tail = (p.stderr or "").strip().splitlines()[-5:]
        raise RetrainError(f"training failed (exit {p.returncode}): {' | '.join(tail)}")
    return out


def _window(store: Store, site_id: int, cfg: RetrainConfig) -> tuple[datetime, datetime, datetime]:
    with store.sessions() as s:
        last = s.scalar(select(func.max(Transition.tick_time)).where(Transition.site_id == site_id))
    if last is None:
        raise NotEnoughData("no transitions in the store yet")
    holdout_start = last - timedelta(days=cfg.holdout_days)
    return last - timedelta(days=cfg.window_days), holdout_start, last + timedelta(seconds=1)


def retrain_group(
    store: Store,
    site: SiteConfig,
    site_id: int,
    registry: PolicyRegistry,
    group: str,
    cfg: RetrainConfig,
    model_dir: Path,
    *,
    simulate: Callable[[Path, Path | None, datetime, float], dict] | None = None,
    actor: str = "retrain",
    candidate: Path | None = None,
) -> dict:
    """One group's retrain. ``simulate(candidate, incumbent_or_None, start, days)`` returns the
    closed-loop KPIs of {"candidate", "incumbent", "rbc"} on a simulated building. ``candidate``
    skips training and gates the given bundle."""
    t0 = time.perf_counter()
    report: dict = {"group": group, "algorithm": cfg.algorithm, "started_at": datetime.utcnow().isoformat()}
    zone_ids = {z.id for z in site.zones if group == ALL_GROUPS or z.group == group}
    work = Path(tempfile.mkdtemp(prefix="regula-retrain-"))
    try:
        since, holdout_start, until = _window(store, site_id, cfg)
        train_info = export_dataset(store, work / "train.npz", site_id=site_id, since=since, until=holdout_start,
                                    zone_ids=zone_ids)
        hold_info = export_dataset(store, work / "holdout.npz", site_id=site_id, since=holdout_start, until=until,
                                   zone_ids=zone_ids)
        report["data"] = {"train": train_info, "holdout": hold_info, "holdout_start": holdout_start.isoformat()}
        if candidate is None and train_info["transitions"] < cfg.min_transitions:
            raise NotEnoughData(f"{train_info['transitions']} training transitions < {cfg.min_transitions}")
        if hold_info["transitions"] == 0:
            raise NotEnoughData("no held-out transitions")
        if candidate is None:
            out = model_dir / "bundles" / group.replace("*", "all") / f"{datetime.utcnow():%Y%m%dT%H%M%S}-{cfg.algorithm}"
            out.parent.mkdir(parents=True, exist_ok=True)
            candidate = train_candidate(work / "train.npz", out, cfg)
        from policies.rl.bundle import load_bundle

        cand = load_bundle(candidate)
        promoted = registry.promoted()
        inc_rec = promoted.get(group) or promoted.get(ALL_GROUPS)
        incumbent = policy_fn(load_bundle(inc_rec.path)) if inc_rec else rbc_policy(site)
        report["incumbent"] = {"id": inc_rec.id, "version": inc_rec.version} if inc_rec else {"rbc": True}
        holdout = dict(np.load(work / "holdout.npz"))
        sim = None
        if simulate is not None:
            days = max(1.0, cfg.holdout_days)
            sim = lambda: simulate(Path(candidate), Path(inc_rec.path) if inc_rec else None, holdout_start, days)  # noqa: E731
        gate = evaluate(holdout, policy_fn(cand), incumbent, site, cfg.gate, simulate=sim, seed=cfg.seed)
        report["gate"] = gate
        rec = registry.register(candidate, actor=actor, zone_group=None if group == ALL_GROUPS else group,
                                metrics={"gate": _json_safe(gate)})
        report["candidate"] = {"id": rec.id, "version": rec.version, "path": str(candidate)}
        if gate["passed"]:
            registry.promote(rec.id, actor=actor, zone_group=None if group == ALL_GROUPS else group)
            report["outcome"] = "promoted"
        else:
            with store.sessions.begin() as s:
                row = s.get(ModelRecord, rec.id)
                row.status = "rejected"
                audit(s, actor, "model.reject", f"model:{rec.id}", None,
                      {"failed_checks": gate["failed_checks"]})
            report["outcome"] = "rejected"
        _prune(registry, group, cfg.keep_bundles)
    except NotEnoughData as exc:
        report["outcome"] = "skipped"
        report["reason"] = str(exc)
    except Exception as exc:  # noqa: BLE001 - a failed retrain leaves the incumbent serving
        log.error("retrain of %s failed: %s", group, exc)
        report["outcome"] = "failed"
        report["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        shutil.rmtree(work, ignore_errors=True)
        report["duration_s"] = round(time.perf_counter() - t0, 2)
    return report


def _prune(registry: PolicyRegistry, group: str, keep: int) -> None:
    """Delete the bundle directories of old, unused models of the group (never the promoted one
    or the last retired one, the rollback target)."""
    g = None if group == ALL_GROUPS else group
    rows = [m for m in registry.list() if m.zone_group == g and m.kind == "policy"]
    protected = {m.id for m in rows if m.status == "promoted"}
    retired = sorted((m for m in rows if m.status == "retired"), key=lambda m: m.promoted_at or m.created_at)
    if retired:
        protected.add(retired[-1].id)
    candidates = [m for m in rows if m.id not in protected]
    for m in candidates[: max(0, len(candidates) - keep)]:
        shutil.rmtree(m.path, ignore_errors=True)


def _json_safe(obj):
    return json.loads(json.dumps(obj, default=float))


def config_dict(cfg: RetrainConfig) -> dict:
    return asdict(cfg)


def simulated_replay(site: SiteConfig, comfort=None) -> Callable[[Path, Path | None, datetime, float], dict]:
    """Closed-loop replays of a held-out period on the simulated building (gate check (b))."""
    from service.simulate import Controller, run_simulation

    def run(candidate: Path, incumbent: Path | None, start: datetime, days: float) -> dict:
        def one(spec: str) -> dict:
            return run_simulation(site, Controller.parse(spec), days=days, store=None, start_month=start.month,
                                  start_day=start.day, comfort=comfort)

        out = {"candidate": one(f"policy:{candidate}"), "rbc": one("rbc")}
        out["incumbent"] = one(f"policy:{incumbent}") if incumbent else out["rbc"]
        return out

    return run


def retrain_site(store: Store, site: SiteConfig, site_id: int, registry: PolicyRegistry, cfg: RetrainConfig,
                 model_dir: Path, *, groups: list[str] | None = None, comfort=None, actor: str = "retrain",
                 candidate: Path | None = None) -> dict:
    groups = groups or sorted({z.group for z in site.zones})
    simulate = simulated_replay(site, comfort) if site.adapter.kind == "energyplus" else None
    reports = [retrain_group(store, site, site_id, registry, g, cfg, model_dir, simulate=simulate, actor=actor,
                             candidate=candidate) for g in groups]
    outcomes = [r["outcome"] for r in reports]
    overall = ("failed" if "failed" in outcomes else "promoted" if "promoted" in outcomes
               else "rejected" if "rejected" in outcomes else "skipped")
    return {"outcome": overall, "groups": reports, "config": _json_safe(config_dict(cfg))}
