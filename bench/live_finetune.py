"""Online fine-tuning from live transitions, the daemon's way, on the simulated office (issue 7).

    python bench/live_finetune.py --json out/live_ft.json --quick     # a few minutes
    python bench/live_finetune.py --json out/live_ft.json             # 10 live days, 5 fine-tunes

Unlike ``bench/o2o.py`` (algorithm 5's own outer loop: act, store, update every tick), this runs
the service's path end to end:

1. RBC history with behaviour variability (``bench.o2o.rbc_dataset``, cached), terminals off.
2. WISMAQ pre-trained offline by the retrain worker in a child process (the nightly job's code
   path), registered and promoted in a real store (SQLite).
3. The office runs under the registry's promoted policy (``ControlLoop``, ``controller="auto"``,
   one registry snapshot per tick, exploration noise as ``REGULA_EXPLORATION_NOISE``, the guard,
   the OOD fallback to the RBC); every transition goes to the store.
4. Every ``--every-days`` the fine-tune job runs (``service.learning.retrain.finetune_group``): export of
   the transitions since the incumbent was last trained, WISMAQ online updates in a child process,
   the gate (FQE on the newest held-out day, a closed-loop replay of that day against the
   incumbent and the RBC, safety), then promotion at the next tick boundary or rejection.

Printed and written: per cycle the gate's numbers and outcome, the live KPIs of each period under
the policy that served it, the wall time of each fine-tune; ``<json stem>.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import date, timedelta
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.o2o import _progress, comfort_with_identity, continuing, load_bench_site, rbc_dataset  # noqa: E402
from bench.provenance import code_version, git_commit  # noqa: E402

SIM_YEAR = 2017


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="3 RBC days, 300 offline steps, 4 live days, 64-64 nets, K=2")
    p.add_argument("--history-days", type=float, default=None, help="default 21 (quick: 3)")
    p.add_argument("--start", type=int, nargs=2, default=(6, 19), metavar=("MONTH", "DAY"),
                   help="first day of the RBC history; the live days follow it")
    p.add_argument("--offline-steps", type=int, default=None, help="default 20000 (quick: 300)")
    p.add_argument("--live-days", type=int, default=None, help="default 10 (quick: 4)")
    p.add_argument("--every-days", type=int, default=2, help="days between fine-tunes")
    p.add_argument("--holdout-days", type=float, default=1.0)
    p.add_argument("--updates-per-transition", type=float, default=1.0)
    p.add_argument("--exploration-noise", type=float, default=0.1, help="reference --expl_noise")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="default 64 64")
    p.add_argument("--ensemble", type=int, default=None, help="K; default 10 (quick: 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", type=Path, default=ROOT / "out" / "live_ft")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    q = a.quick
    a.history_days = a.history_days if a.history_days is not None else (3.0 if q else 21.0)
    a.offline_steps = a.offline_steps if a.offline_steps is not None else (300 if q else 20_000)
    a.live_days = a.live_days if a.live_days is not None else (4 if q else 10)
    a.hidden = a.hidden or [64, 64]
    a.ensemble = a.ensemble if a.ensemble is not None else (2 if q else 10)
    return a


def _kpi_row(k: dict) -> dict:
    return {f: k.get(f) for f in ("energy_kwh", "tdis_kh_per_zone", "comfort_violation_pct", "mean_reward",
                                  "fallback_share", "safe_airflow_violations")}


def _gate_row(rep: dict) -> dict:
    g = rep.get("gate") or {}
    checks = g.get("checks", {})
    row = {"outcome": rep["outcome"], "failed_checks": g.get("failed_checks"), "duration_s": rep.get("duration_s"),
           "reason": rep.get("reason") or rep.get("error"),
           "train_transitions": (rep.get("data") or {}).get("train", {}).get("transitions")}
    if "fqe" in checks:
        row["fqe_candidate"] = checks["fqe"]["candidate"]["mean"]
        row["fqe_candidate_std"] = checks["fqe"]["candidate"].get("std")
        row["fqe_incumbent"] = checks["fqe"]["incumbent"]["mean"]
    if "simulation" in checks:
        row["simulated"] = checks["simulation"]["kpis"]
    if "safety" in checks:
        row["clamp_share"] = checks["safety"]["clamp_share"]
        row["action_divergence"] = checks["safety"]["action_divergence"]
    return row


def plot(result: dict, png: Path) -> None:
    """Per day: the live periods (the served policy, exploration on) beside the gate's closed-loop
    replays of each held-out day (incumbent, candidate, RBC; deterministic, no exploration)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    periods, cycles = result["periods"], result["cycles"]
    every = result["settings"]["every_days"]
    x = [p["day"] for p in periods]
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for ax, key, label in zip(axes, ("energy_kwh", "tdis_kh_per_zone"),
                              ("HVAC energy per day (kWh)", "discomfort per day (Kh/zone)")):
        ax.plot(x, [p[key] / p.get("days", every) for p in periods], marker="o", label="live, served policy (per day)")
        for who, style in (("incumbent", "b--"), ("candidate", "r-."), ("rbc", "k:")):
            pts = [(c["day"], c["simulated"][who][key]) for c in cycles if c.get("simulated") and who in c["simulated"]]
            if pts:
                ax.plot(*zip(*pts), style, marker="x", label=f"gate replay of the held-out day: {who}")
        for c in cycles:
            ax.axvline(c["day"], color="g" if c["outcome"] == "promoted" else "0.85", lw=3 if c["outcome"] == "promoted" else 1,
                       zorder=0)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("live day")
    axes[0].legend(fontsize=7)
    fig.suptitle("Live WISMAQ fine-tuning: every 2 days a fine-tune is gated (green line: promoted, grey: rejected)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    import torch

    a = parse_args(argv)
    torch.set_num_threads(a.threads)
    from adapters.base import SimulationFinished
    from adapters.factory import make_adapter, with_adapter_options
    from service.sim.kpi import KpiAccumulator
    from service.loop import ControlLoop
    from service.learning.registry import ALL_GROUPS, PolicyRegistry
    from service.learning.retrain import FineTuneConfig, RetrainConfig, finetune_group, simulated_replay, train_candidate
    from service.sim.simulate import ticks_per_day
    from service.store.db import Store

    t_start = time.perf_counter()
    a.work.mkdir(parents=True, exist_ok=True)
    site = load_bench_site()
    comfort, comfort_id = comfort_with_identity()
    # The cached history is keyed by the simulation code and the comfort model that computed it.
    versions = {"sim": code_version(exclude=("policies/rl",)), "full": code_version(), "comfort": comfort_id}
    prog = _progress()
    prog.start()
    try:
        data, meta = rbc_dataset(site, a.history_days, a.seed, a.work, comfort, prog, start=tuple(a.start),
                                 versions=versions)
        hist = a.work / f"{data.stem}-continuing.npz"
        np.savez_compressed(hist, **continuing(data))
        hp = {"hidden": a.hidden, "n_ensemble": a.ensemble}
        t0 = time.perf_counter()
        run_dir = a.work / f"run-{int(time.time())}"
        bundle = train_candidate(hist, run_dir / "wismaq-offline",
                                 RetrainConfig(algorithm="wismaq", steps=a.offline_steps, seed=a.seed, hparams=hp,
                                               time_budget_s=6 * 3600))
        offline_s = time.perf_counter() - t0
        # The gate's safety check of the pre-trained policy on its own history, for context: the
        # bench promotes it by hand (the nightly gate would judge it against the RBC first).
        from policies.rl.bundle import load_bundle
        from service.learning.gate import GateConfig, policy_fn, safety_check

        hist_arrays = dict(np.load(hist))
        pre_safety = safety_check(hist_arrays, policy_fn(load_bundle(bundle)), site,
                                  np.asarray(hist_arrays["zone_ids"]), GateConfig())

        store = Store(f"sqlite:///{run_dir / 'live.db'}")
        store.upgrade()
        sid = store.ensure_site(site, controller="auto", name="live fine-tune")
        reg = PolicyRegistry(store, sid)
        reg.promote(reg.register(bundle, actor="bench").id, actor="bench")
        live_start = date(SIM_YEAR, a.start[0], a.start[1]) + timedelta(days=int(np.ceil(a.history_days)))
        live_site = with_adapter_options(site, days=a.live_days, start_month=live_start.month,
                                         start_day=live_start.day, seed=a.seed + 1)
        adapter = make_adapter(live_site)
        ft_cfg = FineTuneConfig(seed=a.seed, holdout_days=a.holdout_days, updates_per_transition=a.updates_per_transition,
                                continuing=True, time_budget_s=6 * 3600, min_transitions=200)
        simulate = simulated_replay(site, comfort)
        periods, cycles = [], []
        tpd = ticks_per_day(site)
        task = prog.add_task("live days", total=a.live_days * tpd, info="")
        try:
            loop = ControlLoop(live_site, adapter, store, site_id=sid, comfort=comfort, controller="auto",
                               policy_snapshot=reg.snapshot, exploration_noise=a.exploration_noise,
                               exploration_seed=a.seed)
            day = 0
            while day < a.live_days:
                chunk = min(a.every_days, a.live_days - day)
                kpi = KpiAccumulator(len(site.zones), {z.id: z.safe_airflow_floor_cfm for z in site.zones},
                                     site.site.summer_months)
                serving = reg.promoted()[ALL_GROUPS].version
                for _ in range(chunk * tpd):
                    try:
                        kpi.add(loop.tick())
                    except SimulationFinished:
                        break
                    prog.advance(task)
                day += chunk
                periods.append({"day": day, "days": chunk, "served_by": serving, **_kpi_row(kpi.result())})
                if day < a.live_days:  # the last period only measures what the last fine-tune left serving
                    prog.update(task, info=f"fine-tune after day {day}")
                    rep = finetune_group(store, site, sid, reg, ALL_GROUPS, ft_cfg, run_dir / "models",
                                         simulate=simulate, actor="bench")
                    cycles.append({"day": day, **_gate_row(rep)})
                    prog.update(task, info=f"day {day}: {rep['outcome']}")
        finally:
            adapter.close()
            store.close()
    finally:
        prog.stop()

    result = {
        "benchmark": "live_finetune", "argv": sys.argv[1:] if argv is None else list(argv), "git": git_commit(),
        "code_version": versions["full"], "comfort_model": comfort_id,
        "seeds": {"history_training_and_fine_tune": a.seed, "live_simulation": a.seed + 1},
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
        "history": meta, "offline_wall_s": round(offline_s, 1), "live_start": live_start.isoformat(),
        "pretrained_safety_on_history": pre_safety,
        "periods": periods, "cycles": cycles,
        "promoted": sum(c["outcome"] == "promoted" for c in cycles),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    png = a.json.with_suffix(".png")
    plot(result, png)
    result["png"] = str(png)
    print(f"pre-trained policy on its history: guard would clamp {pre_safety['clamp_share']:.1%}, "
          f"action divergence {pre_safety['action_divergence']:.3f}")
    for p in periods:
        print(f"day {p['day']:>3}: {p['energy_kwh']:.0f} kWh, tdis {p['tdis_kh_per_zone']:.2f} Kh/zone, "
              f"reward {p['mean_reward']:.3f}, fallback {p['fallback_share']:.2f}  ({p['served_by']})")
    for c in cycles:
        sim = c.get("simulated") or {}
        sims = ", ".join(f"{k} {v['energy_kwh']:.0f} kWh / {v['tdis_kh_per_zone']:.2f}" for k, v in sim.items())
        print(f"fine-tune after day {c['day']}: {c['outcome']} {c.get('failed_checks') or ''} "
              f"FQE {c.get('fqe_candidate', float('nan')):.3f} vs {c.get('fqe_incumbent', float('nan')):.3f}; "
              f"{sims}; {c['duration_s']} s")
    print(f"wall {result['wall_s']} s -> {a.json}, {png}")
    return result


if __name__ == "__main__":
    main()
