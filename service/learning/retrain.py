"""Nightly retrain with a gated, reversible promotion.

For each zone group (floor by default): export the training window of transitions from the store
(the most recent ``holdout_days`` held out), train the configured algorithm in a separate process
within a time and memory budget, then pass the candidate through the gate
(:mod:`service.learning.gate`). A candidate that passes is registered and promoted (atomically, effective
at the next tick boundary, recorded in the audit log, reversible with ``rollback``); one that
fails is registered as ``rejected`` with the report. A failure anywhere leaves the incumbent
untouched. The last ``keep_bundles`` bundle directories of a group are kept.

Between full retrains, :func:`finetune_group` continues a promoted policy on what the building
logged recently, in the same kind of child process, and passes the fine-tuned weights through the
same gate before they may be promoted: a WISMAQ policy online (dissertation ch. 5, algorithm 5, on
the transitions since it was last trained), any other (BCM, RUBICON) by a warm start of a few
thousand updates from its own networks on the last week. The daemon's cadence (weekly retrain,
nightly fine-tune) is in :mod:`service.daemon`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Callable

import numpy as np
from sqlalchemy import func, select

from service.learning.export import export_dataset
from service.learning.gate import GateConfig, evaluate, policy_fn, rbc_policy
from service.learning.registry import ALL_GROUPS, PolicyRegistry
from service.store.queries import audit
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
    algorithm: str = "rubicon"  # the daemon's default (service.settings: retrain_algorithm)
    steps: int = 20_000
    seed: int = 0
    time_budget_s: float = 3600.0
    memory_limit_mb: int = 8192
    window_days: float = 365.0
    holdout_days: float = 7.0
    min_transitions: int = 500
    keep_bundles: int = 5
    warm_start: bool = False  # continue from the incumbent's networks when it is the same algorithm
    # The policy trains from scratch, its separate OOD VAE (RUBICON, TD3+BC) continues the same-algorithm
    # incumbent's for a quarter of the steps (policies.rl.train): the VAE models the building's
    # logged (s, a) pairs, which a week changes little; from scratch it was ~40 % of the retrain.
    ood_warm_start: bool = True
    hparams: dict = field(default_factory=dict)
    gate: GateConfig = field(default_factory=GateConfig)
    # While the store holds less than ``short_history_days`` of transitions, only the newest
    # ``short_holdout_days`` are held out (a 7-day hold-out would need 8 days of data before the
    # first retrain could train on anything); 0 = always ``holdout_days``.
    short_history_days: float = 14.0
    short_holdout_days: float = 1.0
    # Train a residual policy: a bounded correction to the site's fallback rule (policies.features;
    # bc, bcq, bcm, td3bc, rubicon). RUBICON regularizes toward the site's fallback either way.
    residual: bool = False

    def holdout_for(self, history_days: float) -> float:
        """The hold-out (days) for a store holding ``history_days`` of transitions."""
        if history_days < self.short_history_days:
            return min(self.holdout_days, self.short_holdout_days)
        return self.holdout_days


@dataclass(frozen=True)
class FineTuneConfig:
    """Online fine-tuning of a promoted WISMAQ policy on live transitions (between nightly retrains)."""

    seed: int = 0
    time_budget_s: float = 1800.0
    memory_limit_mb: int = 4096
    holdout_days: float = 1.0  # the newest day is held out for the gate, trained on next time
    max_window_days: float = 7.0  # never replay more than this much history
    min_transitions: int = 500
    updates_per_transition: float = 1.0  # algorithm 5: one update per environment step
    max_updates: int = 20_000
    continuing: bool = False  # not_done = 1 (when the offline phase was trained without terminals)
    alpha_by_behaviour: bool = True  # BC weight by the share of logged actions the policy did not decide
    keep_bundles: int = 5
    hparams: dict = field(default_factory=dict)
    gate: GateConfig = field(default_factory=GateConfig)
    # Offline algorithms (BCM, RUBICON, ...): updates of the warm-started fine-tune (the incumbent's
    # weights.pt and normalization, on the last ``max_window_days`` minus the hold-out).
    steps: int = 2_000


def _limit_memory(mb: int) -> Callable[[], None]:
    def apply() -> None:  # runs in the child before exec
        limit = mb * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        _die_with_parent()

    return apply


def _die_with_parent() -> None:
    """Linux: the training child is killed when its parent dies (a daemon or a fleet worker killed
    with SIGKILL), so no orphan goes on writing a bundle nobody will register."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


@contextlib.contextmanager
def _phase(report: dict, name: str):
    """Record the wall time of a job's phase (and the CPU of the training children it reaped) in
    ``report["timings_s"]``: what an operator (and bench/deployment.py) reads to see where a night went."""
    t0 = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        yield
    finally:
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        timings = report.setdefault("timings_s", {})
        timings[name] = round(timings.get(name, 0.0) + time.perf_counter() - t0, 3)
        child = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)
        if child > 0:
            timings[f"{name}_child_cpu"] = round(timings.get(f"{name}_child_cpu", 0.0) + child, 3)


_children: set[subprocess.Popen] = set()
_children_lock = threading.Lock()
_stopping = threading.Event()  # set at shutdown: no job starts another training child after it


def stop_training() -> int:
    """Kill every training child process (daemon shutdown) and start no other (a retrain of
    several groups would go on to the next one); their jobs then fail, the incumbents keep
    serving. Returns how many were killed."""
    with _children_lock:
        _stopping.set()
        procs = list(_children)
    for p in procs:
        p.kill()
    return len(procs)


def allow_training() -> None:
    """Training children may start again (a daemon started after another stopped, in one process)."""
    _stopping.clear()


def _run_worker(args: list[str], out: Path, time_budget_s: float, memory_limit_mb: int) -> Path:
    """``python -m service.learning.retrain_worker ARGS`` with a time and memory limit; RetrainError on
    overrun, crash or memory exhaustion."""
    cmd = [sys.executable, "-m", "service.learning.retrain_worker", *args, "--out", str(out)]
    with _children_lock:
        if _stopping.is_set():
            raise RetrainError("the daemon is shutting down: no training started")
        # A session of its own: a Ctrl-C on the daemon's terminal reaches the daemon, which stops
        # the child itself (stop_training), not the child as well (a KeyboardInterrupt traceback
        # reported as the job's failure). It still dies with the daemon (PR_SET_PDEATHSIG).
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=_limit_memory(memory_limit_mb), start_new_session=True)
        _children.add(p)
    try:
        _, stderr = p.communicate(timeout=time_budget_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        shutil.rmtree(out, ignore_errors=True)  # no half-written bundle is left behind
        raise RetrainError(f"training exceeded its time budget of {time_budget_s:.0f} s") from None
    finally:
        with _children_lock:
            _children.discard(p)
    if p.returncode != 0:
        shutil.rmtree(out, ignore_errors=True)
        if _stopping.is_set():
            raise RetrainError("training stopped: the daemon is shutting down (the incumbent keeps serving)")
        tail = (stderr or "").strip().splitlines()[-5:]
        raise RetrainError(f"training failed (exit {p.returncode}): {' | '.join(tail)}")
    return out


def train_candidate(data: Path, out: Path, cfg: RetrainConfig, warm_start: Path | None = None,
                    fallback_rule: str | None = None, ood_warm_start: Path | None = None) -> Path:
    """Train in a child process; raise RetrainError on overrun, crash or memory exhaustion.
    ``fallback_rule``: the site's fallback - RUBICON's pi_rbc, and the base of a residual policy."""
    hp = dict(cfg.hparams)
    if cfg.algorithm == "rubicon" and fallback_rule is not None:
        hp.setdefault("base_rule", fallback_rule)  # item 4 of issue 15: the rule the site actually uses
    args = ["--algo", cfg.algorithm, "--data", str(data), "--steps", str(cfg.steps), "--seed", str(cfg.seed),
            "--hp", json.dumps(hp)]
    if warm_start is not None:
        args += ["--warm-start", str(warm_start)]
    elif ood_warm_start is not None:
        args += ["--ood-warm-start", str(ood_warm_start)]
    if cfg.residual:
        if fallback_rule is None:
            raise RetrainError("a residual retrain needs the site's fallback rule")
        args += ["--residual-base", str(fallback_rule)]
    return _run_worker(args, out, cfg.time_budget_s, cfg.memory_limit_mb)


def fine_tune_candidate(bundle: Path, data: Path, out: Path, cfg: FineTuneConfig) -> Path:
    args = ["--fine-tune", str(bundle), "--data", str(data), "--seed", str(cfg.seed),
            "--updates-per-transition", str(cfg.updates_per_transition), "--max-updates", str(cfg.max_updates),
            "--hp", json.dumps(cfg.hparams)] + (["--continuing"] if cfg.continuing else []) \
        + ([] if cfg.alpha_by_behaviour else ["--alpha-online-only"])
    return _run_worker(args, out, cfg.time_budget_s, cfg.memory_limit_mb)


def _window(store: Store, site_id: int, cfg: RetrainConfig) -> tuple[datetime, datetime, datetime, float]:
    """(since, holdout_start, until, holdout_days): the hold-out follows :meth:`RetrainConfig.holdout_for`."""
    with store.sessions() as s:
        first, last = s.execute(select(func.min(Transition.tick_time), func.max(Transition.tick_time))
                                .where(Transition.site_id == site_id)).one()
    if last is None:
        raise NotEnoughData("no transitions in the store yet")
    holdout_days = cfg.holdout_for((last - first).total_seconds() / 86400.0)
    holdout_start = last - timedelta(days=holdout_days)
    return last - timedelta(days=cfg.window_days), holdout_start, last + timedelta(seconds=1), holdout_days


def _group_zone_ids(site: SiteConfig, group: str) -> set[str]:
    return {z.id for z in site.zones if group == ALL_GROUPS or z.group == group}


def _incumbent(registry: PolicyRegistry, group: str) -> ModelRecord | None:
    promoted = registry.promoted()
    return promoted.get(group) or promoted.get(ALL_GROUPS)


def _new_bundle_dir(model_dir: Path, group: str, algorithm: str) -> Path:
    out = model_dir / "bundles" / group.replace("*", "all") / f"{datetime.utcnow():%Y%m%dT%H%M%S%f}-{algorithm}"
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _gate_and_decide(store: Store, site: SiteConfig, registry: PolicyRegistry, group: str, candidate: Path,
                     inc_rec: ModelRecord | None, holdout_npz: Path, holdout_start: datetime, holdout_days: float,
                     gate_cfg: GateConfig, seed: int, simulate, actor: str, report: dict,
                     extra_metrics: dict | None = None) -> None:
    """Gate ``candidate`` against the incumbent (or the RBC); register it and promote or reject."""
    from policies.rl.bundle import load_bundle

    fallback = site.site.fallback_controller  # a residual bundle must correct this rule
    with _phase(report, "gate_load"):
        cand = load_bundle(candidate, fallback_rule=fallback)
        holdout = dict(np.load(holdout_npz))
        incumbent = policy_fn(load_bundle(inc_rec.path, fallback_rule=fallback), site, holdout) if inc_rec \
            else rbc_policy(site)
    report["incumbent"] = {"id": inc_rec.id, "version": inc_rec.version} if inc_rec else {"rbc": True}
    sim = None
    if simulate is not None:
        days = max(1.0, holdout_days)
        sim = lambda: simulate(Path(candidate), Path(inc_rec.path) if inc_rec else None, holdout_start, days)  # noqa: E731
    gate = evaluate(holdout, policy_fn(cand, site, holdout), incumbent, site, gate_cfg, simulate=sim, seed=seed)
    report["gate"] = gate
    timings = report.setdefault("timings_s", {})
    for name, wall_s in gate.get("timings_s", {}).items():
        timings[f"gate_{name}"] = wall_s
    zone_group = None if group == ALL_GROUPS else group
    rec = registry.register(candidate, actor=actor, zone_group=zone_group,
                            metrics={"gate": _json_safe(gate), **_json_safe(extra_metrics or {}),
                                     "timings_s": dict(timings), "training": report.get("training")})
    report["candidate"] = {"id": rec.id, "version": rec.version, "path": str(candidate)}
    if gate["passed"]:
        registry.promote(rec.id, actor=actor, zone_group=zone_group)
        report["outcome"] = "promoted"
    else:
        with store.sessions.begin() as s:
            row = s.get(ModelRecord, rec.id)
            row.status = "rejected"
            audit(s, actor, "model.reject", f"model:{rec.id}", None, {"failed_checks": gate["failed_checks"]})
        report["outcome"] = "rejected"


def _guarded(report: dict, group: str, what: str, work: Path, t0: float, body: Callable[[], None]) -> dict:
    """Run ``body``; any failure is recorded in the report and leaves the incumbent serving."""
    try:
        body()
    except NotEnoughData as exc:
        report["outcome"] = "skipped"
        report["reason"] = str(exc)
    except Exception as exc:  # noqa: BLE001 - a failed retrain leaves the incumbent serving
        log.error("%s of %s failed: %s", what, group, exc)
        report["outcome"] = "failed"
        report["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        shutil.rmtree(work, ignore_errors=True)
        report["duration_s"] = round(time.perf_counter() - t0, 2)
    return report


def _export_split(store: Store, work: Path, site_id: int, zone_ids: set[str], since: datetime,
                  holdout_start: datetime, until: datetime, report: dict, min_train: int | None,
                  site: SiteConfig | None = None) -> dict:
    """The window's transitions -> ``work/train.npz`` (before ``holdout_start``) and
    ``work/holdout.npz`` (from it); the counts go in ``report["data"]``. NotEnoughData when the
    held-out part is empty or the training part has fewer than ``min_train`` (None: no minimum)."""
    with _phase(report, "export"):
        train_info = export_dataset(store, work / "train.npz", site_id=site_id, since=since, until=holdout_start,
                                    zone_ids=zone_ids, site=site)
        hold_info = export_dataset(store, work / "holdout.npz", site_id=site_id, since=holdout_start, until=until,
                                   zone_ids=zone_ids, site=site)
    report.setdefault("data", {}).update(train=train_info, holdout=hold_info, since=since.isoformat(),
                                         holdout_start=holdout_start.isoformat())
    if min_train is not None and train_info["transitions"] < min_train:
        raise NotEnoughData(f"{train_info['transitions']} training transitions < {min_train}")
    if hold_info["transitions"] == 0:
        raise NotEnoughData("no held-out transitions")
    return train_info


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
    extra_metrics: dict | None = None,
) -> dict:
    """One group's retrain. ``simulate(candidate, incumbent_or_None, start, days)`` returns the
    closed-loop KPIs of {"candidate", "incumbent", "rbc"} on a simulated building. ``candidate``
    skips training and gates the given bundle. ``extra_metrics`` are recorded with the registered
    candidate (the fleet retrain tags its night there)."""
    t0 = time.perf_counter()
    report: dict = {"group": group, "kind": "retrain", "algorithm": cfg.algorithm,
                    "started_at": datetime.utcnow().isoformat()}
    work = Path(tempfile.mkdtemp(prefix="regula-retrain-"))

    def body() -> None:
        nonlocal candidate
        zone_ids = _group_zone_ids(site, group)
        since, holdout_start, until, holdout_days = _window(store, site_id, cfg)
        report["holdout_days"] = holdout_days
        # with the site: the export holds its fallback rules' actions (RUBICON toward g36, residual bases)
        _export_split(store, work, site_id, zone_ids, since, holdout_start, until, report,
                      cfg.min_transitions if candidate is None else None, site=site)
        inc_rec = _incumbent(registry, group)
        if candidate is None:
            same = inc_rec is not None and inc_rec.algorithm == cfg.algorithm
            warm = Path(inc_rec.path) if cfg.warm_start and same else None
            ood_warm = Path(inc_rec.path) if cfg.ood_warm_start and same and warm is None else None
            report["warm_start"] = {"id": inc_rec.id, "version": inc_rec.version} if warm else None
            report["ood_warm_start"] = {"id": inc_rec.id, "version": inc_rec.version} if ood_warm else None
            report["residual_base"] = site.site.fallback_controller if cfg.residual else None
            with _phase(report, "train"):
                candidate = train_candidate(work / "train.npz", _new_bundle_dir(model_dir, group, cfg.algorithm),
                                            cfg, warm_start=warm, fallback_rule=site.site.fallback_controller,
                                            ood_warm_start=ood_warm)
            report["training"] = _training_summary(Path(candidate))
        _gate_and_decide(store, site, registry, group, Path(candidate), inc_rec, work / "holdout.npz", holdout_start,
                         holdout_days, cfg.gate, cfg.seed, simulate, actor, report,
                         extra_metrics={**(extra_metrics or {}), "trained_until": holdout_start.isoformat()})
        _prune(registry, group, cfg.keep_bundles)

    return _guarded(report, group, "retrain", work, t0, body)


def _finetune_window(store: Store, site_id: int, inc_rec: ModelRecord, zone_ids: set[str],
                     cfg: FineTuneConfig) -> tuple[datetime, datetime, datetime, str]:
    """(since, holdout_start, until, anchor) in site time: the transitions logged since the
    incumbent was last trained (its ``trained_until``), else since it first decided, else the last
    ``max_window_days`` (a policy the OOD check kept from deciding still learns from what ran:
    the updates are off-policy); never more than ``max_window_days``."""
    with store.sessions() as s:
        last = s.scalar(select(func.max(Transition.tick_time)).where(Transition.site_id == site_id,
                                                                     Transition.zone_id.in_(sorted(zone_ids))))
        first_own = s.scalar(select(func.min(Transition.tick_time)).where(
            Transition.site_id == site_id, Transition.zone_id.in_(sorted(zone_ids)),
            Transition.policy_version.in_([inc_rec.version, f"{inc_rec.algorithm}:{inc_rec.version}"])))
    if last is None:
        raise NotEnoughData("no transitions in the store yet")
    earliest = last - timedelta(days=cfg.max_window_days)
    trained_until = (inc_rec.metrics or {}).get("trained_until")
    if trained_until:
        since, anchor = datetime.fromisoformat(trained_until), "trained_until"
    elif first_own is not None:
        since, anchor = first_own, "first_decision"
    else:
        since, anchor = earliest, "max_window"
    since = max(since, earliest)
    holdout_start = last - timedelta(days=cfg.holdout_days)
    if holdout_start <= since:
        raise NotEnoughData(f"only {(last - since).total_seconds() / 86400:.2f} days of new transitions; "
                            f"{cfg.holdout_days:g} are held out for the gate")
    return since, holdout_start, last + timedelta(seconds=1), anchor


def _warm_window(store: Store, site_id: int, zone_ids: set[str], cfg: FineTuneConfig
                 ) -> tuple[datetime, datetime, datetime]:
    """(since, holdout_start, until) of a warm-started fine-tune: the last ``max_window_days`` of the
    group's transitions, the newest ``holdout_days`` held out (each night's hold-out is a new day;
    the days held out before are trained on now)."""
    with store.sessions() as s:
        last = s.scalar(select(func.max(Transition.tick_time)).where(Transition.site_id == site_id,
                                                                     Transition.zone_id.in_(sorted(zone_ids))))
    if last is None:
        raise NotEnoughData("no transitions in the store yet")
    return (last - timedelta(days=cfg.max_window_days), last - timedelta(days=cfg.holdout_days),
            last + timedelta(seconds=1))


def incumbent_hparams(bundle: Path, algorithm: str) -> dict:
    """The hyper-parameters the incumbent was trained with (its manifest), as overrides of
    ``algorithm``'s config: a warm start continues the same networks and the same objective."""
    from dataclasses import fields

    from policies.rl.bundle import load_bundle
    from policies.rl.registry import algorithm as algorithm_cls

    names = {f.name for f in fields(algorithm_cls(algorithm).Config)}
    return {k: v for k, v in (load_bundle(bundle).manifest.get("hyperparameters") or {}).items() if k in names}


def warm_finetune_candidate(incumbent: Path, algorithm: str, data: Path, out: Path, cfg: FineTuneConfig) -> Path:
    """``cfg.steps`` updates of ``algorithm`` from the incumbent bundle's networks (child process),
    with the incumbent's own hyper-parameters (``cfg.hparams`` override them)."""
    rc = RetrainConfig(algorithm=algorithm, steps=cfg.steps, seed=cfg.seed, time_budget_s=cfg.time_budget_s,
                       memory_limit_mb=cfg.memory_limit_mb,
                       hparams={**incumbent_hparams(incumbent, algorithm), **cfg.hparams})
    return train_candidate(data, out, rc, warm_start=incumbent)


def finetune_group(
    store: Store,
    site: SiteConfig,
    site_id: int,
    registry: PolicyRegistry,
    group: str,
    cfg: FineTuneConfig,
    model_dir: Path,
    *,
    simulate: Callable[[Path, Path | None, datetime, float], dict] | None = None,
    actor: str = "finetune",
) -> dict:
    """Fine-tune the group's promoted policy on its recent transitions and gate the result.

    A WISMAQ incumbent (with its warm-start checkpoint) runs its online phase on the transitions
    logged since it was last trained (algorithm 5 on the log). Any other incumbent with a
    ``weights.pt`` (BCM, RUBICON, the offline baselines) is warm-started: ``cfg.steps`` updates of
    its own algorithm from its networks and normalization, on the last ``max_window_days``.
    Skipped (incumbent untouched) when the group runs the rule, when the incumbent has neither,
    or when too few transitions were logged."""
    from policies.rl.bundle import load_bundle
    from policies.rl.train import WEIGHTS_FILE
    from policies.rl.wismaq import CHECKPOINT_FILE

    t0 = time.perf_counter()
    report: dict = {"group": group, "kind": "finetune", "started_at": datetime.utcnow().isoformat()}
    work = Path(tempfile.mkdtemp(prefix="regula-finetune-"))

    def body() -> None:
        inc_rec = _incumbent(registry, group)
        if inc_rec is None:
            raise NotEnoughData("no promoted policy to fine-tune (the rule serves this group)")
        files = load_bundle(inc_rec.path).manifest["files"]
        online = CHECKPOINT_FILE in files
        if not online and WEIGHTS_FILE not in files:
            raise NotEnoughData(f"the incumbent {inc_rec.version} ({inc_rec.algorithm}) has neither {CHECKPOINT_FILE} "
                                f"(WISMAQ's online phase) nor {WEIGHTS_FILE} (a warm start): it cannot be fine-tuned")
        report["algorithm"] = "wismaq" if online else inc_rec.algorithm
        report["method"] = "online-from-log" if online else "warm-start"
        report["parent"] = {"id": inc_rec.id, "version": inc_rec.version}
        zone_ids = _group_zone_ids(site, group)
        if online:
            since, holdout_start, until, anchor = _finetune_window(store, site_id, inc_rec, zone_ids, cfg)
        else:
            (since, holdout_start, until), anchor = _warm_window(store, site_id, zone_ids, cfg), "max_window"
        report["data"] = {"since_anchor": anchor}
        train_info = _export_split(store, work, site_id, zone_ids, since, holdout_start, until, report,
                                   cfg.min_transitions)
        with _phase(report, "train"):
            if online:
                out = fine_tune_candidate(Path(inc_rec.path), work / "train.npz",
                                          _new_bundle_dir(model_dir, group, "wismaq-ft"), cfg)
            else:
                report["steps"] = cfg.steps
                out = warm_finetune_candidate(Path(inc_rec.path), inc_rec.algorithm, work / "train.npz",
                                              _new_bundle_dir(model_dir, group, f"{inc_rec.algorithm}-ft"), cfg)
        report["training"] = _training_summary(Path(out))
        _gate_and_decide(store, site, registry, group, out, inc_rec, work / "holdout.npz", holdout_start,
                         cfg.holdout_days, cfg.gate, cfg.seed, simulate, actor, report,
                         extra_metrics={"trained_until": holdout_start.isoformat(), "parent_id": inc_rec.id,
                                        "fine_tuned_on": train_info["transitions"], "method": report["method"]})
        _prune(registry, group, cfg.keep_bundles)

    return _guarded(report, group, "fine-tune", work, t0, body)


def _training_summary(bundle: Path) -> dict:
    """Where the training child's time went (its bundle manifest): the updates, the OOD scorer."""
    try:
        tr = json.loads((bundle / "manifest.json").read_text()).get("training") or {}
    except (OSError, ValueError):
        return {}
    return {k: tr[k] for k in ("steps", "wall_s", "update_s", "ood_s", "steps_per_s", "warm_start",
                               "ood_warm_start") if k in tr}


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


def simulated_replay(site: SiteConfig, comfort=None) -> Callable[[Path, Path | None, datetime, float], dict]:
    """Closed-loop replays of a held-out period on the simulated building (gate check (b)); "rbc"
    is the site's own rule (its ``fallback_controller``), what runs where no policy is promoted.
    Without the site's fault injection (a chaos drill's): the gate compares models on the building,
    and a drill's fault adapter in these runs logged faults of the held-out days into the daemon's
    log, which a soak's audit took for the daemon's own (bench/soak_audit)."""
    from adapters.factory import without_fault_injection
    from service.sim.simulate import Controller, run_simulation

    site = without_fault_injection(site)
    # The gate judges the candidate as a controller: [site] policy_months is a serving choice, and a
    # replay in a month outside it would never let the candidate decide (nor judge it).
    site = site.model_copy(update={"site": site.site.model_copy(update={"policy_months": None})})

    def run(candidate: Path, incumbent: Path | None, start: datetime, days: float) -> dict:
        def one(spec: str) -> dict:
            t0 = time.perf_counter()
            kpis = run_simulation(site, Controller.parse(spec), days=days, store=None, start_month=start.month,
                                  start_day=start.day, comfort=comfort)
            return {**kpis, "wall_s": round(time.perf_counter() - t0, 3)}

        out = {"candidate": one(f"policy:{candidate}"), "rbc": one(site.site.fallback_controller)}
        out["incumbent"] = one(f"policy:{incumbent}") if incumbent else out["rbc"]
        return out

    return run


def _site_report(reports: list[dict], cfg) -> dict:
    outcomes = [r["outcome"] for r in reports]
    overall = ("failed" if "failed" in outcomes else "promoted" if "promoted" in outcomes
               else "rejected" if "rejected" in outcomes else "skipped")
    return {"outcome": overall, "groups": reports, "config": _json_safe(asdict(cfg))}


def retrain_site(store: Store, site: SiteConfig, site_id: int, registry: PolicyRegistry, cfg: RetrainConfig,
                 model_dir: Path, *, groups: list[str] | None = None, comfort=None, actor: str = "retrain",
                 candidate: Path | None = None, extra_metrics: dict | None = None) -> dict:
    groups = groups or sorted({z.group for z in site.zones})
    simulate = simulated_replay(site, comfort) if site.adapter.kind == "energyplus" else None
    return _site_report([retrain_group(store, site, site_id, registry, g, cfg, model_dir, simulate=simulate,
                                       actor=actor, candidate=candidate, extra_metrics=extra_metrics)
                         for g in groups], cfg)


def finetune_site(store: Store, site: SiteConfig, site_id: int, registry: PolicyRegistry, cfg: FineTuneConfig,
                  model_dir: Path, *, groups: list[str] | None = None, comfort=None, actor: str = "finetune") -> dict:
    """Fine-tune every group with a promoted policy (:func:`finetune_group`; one policy promoted for
    all groups is fine-tuned once, on every zone's transitions)."""
    promoted = registry.promoted()
    if groups is None:
        floors = sorted({z.group for z in site.zones})
        groups = [g for g in floors if g in promoted]
        if ALL_GROUPS in promoted and any(g not in promoted for g in floors):
            groups.append(ALL_GROUPS)
    simulate = simulated_replay(site, comfort) if site.adapter.kind == "energyplus" else None
    return _site_report([finetune_group(store, site, site_id, registry, g, cfg, model_dir, simulate=simulate,
                                        actor=actor) for g in groups or [ALL_GROUPS]], cfg)
