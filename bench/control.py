"""Closed-loop control benchmark: offline RL trained on the building's own history vs three rules.

1. Dataset: a ``native`` year (the building's own schedules, Chicago O'Hare TMY3) with operator
   behaviour variability (service.sim.behaviour, profile ``native``), run through the same loop,
   replay store and export as ``regula dataset generate``. The reward is computed at tick time
   with the benchmark's reward weights (a copy of the site with its RewardConfig replaced).
2. Training: BC, BCQ, BCM, TD3+BC, RUBICON (policies.rl.train.train), seeded, on that dataset.
3. Evaluation: closed loops of ``--days`` days on weather not used in training (Champaign IL,
   University of Illinois-Willard TMY3), a summer and a winter fortnight, with the HVAC hard-sized
   from the Chicago design (EnergyPlusOptions.sizing_weather): only the weather changes. Controllers
   native, rbc, rbc_min_airflow and policy:BUNDLE for each algorithm (service.sim.simulate).

Everything is cached under ``--workdir`` keyed by its settings (dataset, bundles, each run's KPIs),
so an interrupted run resumes. Prints the result JSON (and writes it to ``--json FILE``) and PNGs.

    python bench/control.py --json out.json                     # the full benchmark (hours on 2 cores)
    python bench/control.py --quick --json quick.json           # 3 training days, 1 eval day, 300 steps
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.datasets import cache_key, simulated_dataset  # noqa: E402

TRAIN_WEATHER = "USA_IL_Chicago-OHare.Intl.AP.725300_TMY3.epw"
EVAL_WEATHER = "USA_IL_University.of.Illinois-Willard.AP.725315_TMY3.epw"
SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
ALGOS = ("bc", "bcq", "bcm", "td3bc", "rubicon")
RULES = ("native", "rbc", "rbc_min_airflow")
# Both fortnights start on a Monday of the simulation year (2017) and hold none of the model's
# holidays (RunPeriodControl:SpecialDays: MLK day is Jan 16, Independence Day Jul 4).
SEASONS = {"summer": (7, 10), "winter": (1, 23)}
KPI_KEYS = ("energy_kwh", "energy_electricity_kwh", "energy_gas_kwh", "tdis_kh_per_zone", "tdis_cold_kh_per_zone",
            "tdis_warm_kh_per_zone", "comfort_violation_pct", "safe_airflow_violations", "fallback_share",
            "fallbacks_by_reason", "decisions_by_source", "mean_reward", "ticks", "wall_s")


def _progress():
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), transient=False)


def bench_site(args):
    """The shipped site with the benchmark's reward weights (used for generation and evaluation)."""
    from adapters.factory import with_adapter_options
    from service.site import RewardConfig, load_site

    site = load_site(args.site)
    reward = RewardConfig(**{**site.reward.model_dump(), "alpha": args.alpha, "beta_per_kw": args.beta,
                             "delta_per_cfm": args.delta, "comfort_term": args.comfort_term})
    # prime_vav_minimum: without it EnergyPlus keeps the model's 0.3 VAV minimum as a floor and a
    # lower airflow command has no effect (EnergyPlusOptions.prime_vav_minimum).
    site = with_adapter_options(site, prime_vav_minimum=not args.no_prime)
    return site.model_copy(update={"reward": reward})


def comfort_model():
    from policies.comfort_gbdt import load_default_comfort
    from service.settings import Settings

    model, why = load_default_comfort(Settings().model_dir, "gbdt")
    if why:
        print(f"comfort model: ISO PMV ({why})", file=sys.stderr)
    return model


# ---------------------------------------------------------------------------- 1. dataset

def generate_dataset(args, site, work: Path) -> tuple[Path, dict]:
    """The native year with behaviour variability -> <work>/data/native-<key>.npz (cached)."""
    from adapters.factory import with_adapter_options
    from service.sim.behaviour import BehaviourNoise
    from service.sim.simulate import ticks_per_day

    spec = {"controller": "native", "days": args.train_days, "noise": args.noise, "seed": args.seed,
            "weather": TRAIN_WEATHER, "reward": site.reward.model_dump(), "start": [1, 1],
            "adapter": site.adapter.options, "v": 1}
    with _progress() as prog:
        task = prog.add_task(f"dataset native, {args.train_days:g} d Chicago", total=int(args.train_days * ticks_per_day(site)))
        return simulated_dataset(with_adapter_options(site, weather=TRAIN_WEATHER), "native", days=args.train_days,
                                 seed=args.seed, start=(1, 1), weather=TRAIN_WEATHER, comfort=comfort_model(),
                                 behaviour=BehaviourNoise(seed=args.seed, profile="native", scale=args.noise), spec=spec,
                                 prefix="native", run_name=f"bench dataset native noise={args.noise} seed={args.seed}",
                                 work=work, kpi_keys=KPI_KEYS, on_tick=lambda r: prog.advance(task))


def training_dataset(path: Path, episode_ends: str) -> tuple[Path, dict]:
    """The arrays the agents train on. ``episode_ends="none"``: a continuing task (terminals off).

    The export marks a transition terminal when |comfort| leaves the band while occupied (the
    dissertation's episode end). With rewards that are all negative, a terminal transition
    *stops* the penalties, so a bootstrapped critic learns that discomfort is good; the building
    never resets, so the benchmark trains on the continuing task by default.
    """
    d = dict(np.load(path, allow_pickle=False))
    stats = {"transitions": len(d["rewards"]), "terminal_share_in_export": round(float(d["terminals"].mean()), 4),
             "episode_ends": episode_ends}
    if episode_ends == "comfort":
        return path, stats
    out = path.with_name(path.stem + "-continuing.npz")
    if not out.is_file():
        d["terminals"] = np.zeros_like(d["terminals"])
        tmp = out.with_name(out.name + f".{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **d)
        os.replace(tmp, out)  # atomic: an interrupted run never leaves a truncated file
    return out, stats


def dataset_summary(path: Path) -> dict:
    from policies.features import STATE_INDEX as I

    d = np.load(path)
    s, a = d["observations"], d["actions_raw"]
    frac = a[:, 2] / np.maximum(s[:, I["supply_airflow_max_cfm"]], 1e-9)
    floor = s[:, I["safe_airflow_floor_cfm"]] / np.maximum(s[:, I["supply_airflow_max_cfm"]], 1e-9)
    return {"airflow_fraction_pct_5_50_95": [round(float(x), 3) for x in np.percentile(frac, [5, 50, 95])],
            "share_airflow_within_0.02_of_floor": round(float((frac - floor < 0.02).mean()), 4),
            "deadband_c_pct_5_50_95": [round(float(x), 2) for x in np.percentile(a[:, 1], [5, 50, 95])],
            "reward_mean": round(float(d["rewards"].mean()), 4)}


# ---------------------------------------------------------------------------- 2. training

def train_all(args, data: Path, work: Path) -> dict[str, dict]:
    import torch

    from policies.rl import train as train_mod
    from policies.rl.bundle import load_bundle

    torch.set_num_threads(args.threads)
    train_mod.OOD_PERCENTILE = args.ood_percentile
    digest = hashlib.sha256(data.read_bytes()).hexdigest()[:12]
    out: dict[str, dict] = {}
    for algo in args.algos:
        key = cache_key({"algo": algo, "steps": args.steps, "seed": args.seed, "data": digest,
                    "ood": args.ood_percentile, "ood_vae_steps": args.ood_vae_steps, "v": 1})
        bdir = work / "bundles" / f"{algo}-{key}"
        info_path = bdir.with_suffix(".json")
        if not (info_path.is_file() and bdir.is_dir()):
            shutil.rmtree(bdir, ignore_errors=True)
            t0 = time.perf_counter()
            train_mod.train(algo, data, steps=args.steps, seed=args.seed, out_dir=bdir,
                            eval_every=max(args.steps, 1), progress=True, ood_vae_steps=args.ood_vae_steps)
            wall = time.perf_counter() - t0
            b = load_bundle(bdir)  # verifies the checksum; the loop loads it the same way
            man = json.loads((bdir / "manifest.json").read_text()) if (bdir / "manifest.json").is_file() else {}
            training = man.get("training", {})
            info = {"bundle": str(bdir), "wall_s": round(wall, 1), "steps": args.steps,
                    "steps_per_s": training.get("steps_per_s"), "ood_threshold": float(b.ood_threshold),
                    "ood_info": man.get("ood", man.get("ood_info")), "final_metrics": training.get("final_metrics")}
            info_path.write_text(json.dumps(info, indent=2, default=str))
        out[algo] = json.loads(info_path.read_text())
    return out


# ---------------------------------------------------------------------------- 3. evaluation

def evaluate(args, site, bundles: dict[str, dict], work: Path) -> dict[str, dict[str, dict]]:
    import torch

    from adapters.factory import with_adapter_options
    from service.sim.simulate import Controller, run_simulation, ticks_per_day

    torch.set_num_threads(args.threads)
    esite = with_adapter_options(site, weather=args.eval_weather, sizing_weather=TRAIN_WEATHER)
    comfort = comfort_model()
    runs = work / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    jobs = []
    for season in args.seasons:
        for ctl in args.controllers:
            spec = ctl if ctl in RULES else f"policy:{bundles[ctl]['bundle']}"
            jobs.append((season, ctl, spec))
    results: dict[str, dict[str, dict]] = {s: {} for s in args.seasons}
    with _progress() as prog:
        overall = prog.add_task("closed loops", total=len(jobs))
        for season, ctl, spec in jobs:
            m, d = SEASONS[season]
            key = cache_key({"spec": spec, "season": season, "start": [m, d], "days": args.days, "weather": args.eval_weather,
                        "reward": site.reward.model_dump(), "adapter": site.adapter.options, "v": 1})
            path = runs / f"{season}-{ctl}-{key}.json"
            if not path.is_file():
                task = prog.add_task(f"{season} {ctl}", total=int(args.days * ticks_per_day(site)))
                t0 = time.perf_counter()
                k = run_simulation(esite, Controller.parse(spec), days=args.days, store=None, weather=args.eval_weather,
                                   start_month=m, start_day=d, seed=args.seed, comfort=comfort,
                                   on_tick=lambda r, t=task: prog.advance(t))
                k["wall_s"] = round(time.perf_counter() - t0, 1)
                prog.remove_task(task)
                path.write_text(json.dumps(k, indent=2, default=str))
            k = json.loads(path.read_text())
            results[season][ctl] = {x: k[x] for x in KPI_KEYS if x in k}
            prog.advance(overall)
    return results


def _dominates(a: dict, b: dict) -> bool:
    """Less energy and no more discomfort (tdis) than ``b``."""
    return a["energy_kwh"] < b["energy_kwh"] and a["tdis_kh_per_zone"] <= b["tdis_kh_per_zone"] + 1e-9


def summarize(results: dict[str, dict[str, dict]], args) -> dict:
    """Energy change vs native, Pareto dominance of each rule, per season and both seasons together."""
    seasons = list(results)
    ctls = list(next(iter(results.values())))
    total: dict[str, dict] = {}
    for c in ctls:
        rs = [results[s][c] for s in seasons]
        total[c] = {"energy_kwh": round(sum(r["energy_kwh"] for r in rs), 3),
                    "tdis_kh_per_zone": round(sum(r["tdis_kh_per_zone"] for r in rs), 3),
                    "safe_airflow_violations": sum(r["safe_airflow_violations"] for r in rs),
                    "comfort_violation_pct": round(float(np.mean([r["comfort_violation_pct"] for r in rs])), 3),
                    "fallback_share": round(float(np.mean([r["fallback_share"] for r in rs])), 5),
                    "mean_reward": round(float(np.mean([r["mean_reward"] for r in rs])), 5)}
    tables = {**{s: results[s] for s in seasons}, "both": total}
    for name, tab in tables.items():
        if "native" not in tab:
            continue
        base = tab["native"]["energy_kwh"]
        for c, r in tab.items():
            r["energy_change_vs_native_pct"] = round(100.0 * (r["energy_kwh"] - base) / base, 2) if base else None
            r["pareto_dominates"] = {b: _dominates(r, tab[b]) for b in RULES if b in tab and b != c}
    targets = {}
    for c in ("bcm", "rubicon"):
        if c not in total or "native" not in total:
            continue
        checks = {}
        for name, tab in tables.items():
            r = tab[c]
            checks[name] = {"energy_at_least_20pct_below_native": r["energy_change_vs_native_pct"] <= -20.0,
                            "tdis_no_worse_than_native": r["tdis_kh_per_zone"] <= tab["native"]["tdis_kh_per_zone"] + 1e-9,
                            "zero_safe_airflow_violations": r["safe_airflow_violations"] == 0,
                            "dominates_all_rules": all(r["pareto_dominates"].get(b, False) for b in RULES)}
            checks[name]["met"] = all(checks[name].values())
        targets[c] = checks
    diagnostics = {}
    for name, tab in tables.items():
        if "rbc" in tab and "rbc_min_airflow" in tab:
            # The two rules differ only in the VAV minimum they write: identical energy means the
            # simulated building did not act on the airflow command.
            diagnostics[f"{name}_rbc_min_airflow_energy_equals_rbc"] = (
                abs(tab["rbc"]["energy_kwh"] - tab["rbc_min_airflow"]["energy_kwh"]) < 1e-6)
    return {"per_season": {s: results[s] for s in seasons}, "both_seasons": total, "targets": targets,
            "diagnostics": diagnostics}


# ---------------------------------------------------------------------------- plots

def plots(summary: dict, bundles: dict[str, dict], work: Path, png_prefix: Path) -> list[str]:
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    tabs = {**summary["per_season"], "both": summary["both_seasons"]}
    fig, axes = plt.subplots(1, len(tabs), figsize=(5.2 * len(tabs), 4.2), squeeze=False)
    for ax, (name, tab) in zip(axes.flat, tabs.items()):
        for c, r in tab.items():
            rule = c in RULES
            ax.scatter(r["energy_kwh"], r["tdis_kh_per_zone"], marker="s" if rule else "o", s=46,
                       color="tab:gray" if rule else None, zorder=3)
            ax.annotate(c, (r["energy_kwh"], r["tdis_kh_per_zone"]), fontsize=8, xytext=(4, 3), textcoords="offset points")
        ax.set_xlabel("metered HVAC energy [kWh]")
        ax.set_ylabel("thermal discomfort [K.h / zone]")
        ax.set_title(f"{name} (unseen weather)" if name != "both" else "both fortnights")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    p = png_prefix.with_name(png_prefix.name + "-pareto.png")
    fig.savefig(p, dpi=100)
    plt.close(fig)
    written.append(str(p))

    curves_dir = work / "curves"
    curves_dir.mkdir(exist_ok=True)
    metrics = ("critic_loss", "q_mean", "actor_loss", "vae_loss")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    for algo, info in bundles.items():
        b = Path(info["bundle"])
        if (b / "curves.png").is_file():
            shutil.copyfile(b / "curves.png", curves_dir / f"{algo}.png")
            written.append(str(curves_dir / f"{algo}.png"))
        if not (b / "curves.csv").is_file():
            continue
        with open(b / "curves.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        for ax, m in zip(axes.flat, metrics):
            pts = [(float(r["step"]), float(r[m])) for r in rows if r.get(m) not in (None, "")]
            if pts:
                x, y = zip(*pts)
                ax.plot(x, y, label=algo)
    for ax, m in zip(axes.flat, metrics):
        ax.set_title(m, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    p = png_prefix.with_name(png_prefix.name + "-curves.png")
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(str(p))
    return written


# ---------------------------------------------------------------------------- main

def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", nargs="?", const="-", default="-", help="write the result JSON here (also printed)")
    ap.add_argument("--days", type=float, default=None, help="days of each closed loop (default 14; quick 1)")
    ap.add_argument("--steps", type=int, default=None, help="training steps per algorithm (default 20000; quick 300)")
    ap.add_argument("--train-days", type=float, default=None, help="days of the native dataset (default 365; quick 3)")
    ap.add_argument("--quick", action="store_true", help="3 training days, 1-day loops, 300 steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=3.0, help="BehaviourNoise scale of the native history")
    ap.add_argument("--alpha", type=float, default=2.0, help="reward: comfort weight")
    ap.add_argument("--beta", type=float, default=0.1, help="reward: energy weight per kW")
    ap.add_argument("--delta", type=float, default=0.01, help="reward: safe-airflow shortfall weight per cfm")
    ap.add_argument("--comfort-term", choices=("band", "abs"), default="band")
    ap.add_argument("--episode-ends", choices=("none", "comfort"), default="none",
                    help="none: continuing task (terminals off); comfort: the export's comfort terminals")
    ap.add_argument("--ood-percentile", type=float, default=99.0, help="OOD threshold percentile of training scores")
    ap.add_argument("--ood-vae-steps", type=int, default=None,
                    help="TD3+BC / RUBICON: steps of the (s, a) VAE of the OOD scorer (default: train's)")
    ap.add_argument("--algos", default=",".join(ALGOS))
    ap.add_argument("--controllers", default=None, help="comma list (default: the rules and every algo)")
    ap.add_argument("--seasons", default="summer,winter")
    ap.add_argument("--eval-weather", default=EVAL_WEATHER)
    ap.add_argument("--site", type=Path, default=SITE_FILE)
    ap.add_argument("--no-prime", action="store_true",
                    help="do not prime the VAV-minimum floor (airflow commands below 0.3 then do nothing)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--workdir", type=Path, default=None, help="cache (default out/bench-control[-quick])")
    ap.add_argument("--png", type=Path, default=None, help="PNG prefix (default <workdir>/control)")
    args = ap.parse_args(argv)
    q = args.quick
    args.days = args.days if args.days is not None else (1.0 if q else 14.0)
    args.steps = args.steps if args.steps is not None else (300 if q else 20_000)
    args.train_days = args.train_days if args.train_days is not None else (3.0 if q else 365.0)
    args.algos = [a for a in args.algos.split(",") if a]
    args.controllers = [c for c in (args.controllers.split(",") if args.controllers else [*RULES, *args.algos]) if c]
    args.seasons = [s for s in args.seasons.split(",") if s]
    bad = [c for c in args.controllers if c not in RULES and c not in args.algos]
    if bad or any(s not in SEASONS for s in args.seasons) or any(a not in ALGOS for a in args.algos):
        ap.error(f"unknown controller/season/algo in {args.controllers} {args.seasons} {args.algos}")
    args.workdir = args.workdir or ROOT / "out" / ("bench-control-quick" if q else "bench-control")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    site = bench_site(args)
    raw, meta = generate_dataset(args, site, work)
    t_data = time.perf_counter() - t0
    data, tstats = training_dataset(raw, args.episode_ends)
    bundles = train_all(args, data, work)
    t_train = time.perf_counter() - t0 - t_data
    results = evaluate(args, site, bundles, work)
    t_eval = time.perf_counter() - t0 - t_data - t_train
    summary = summarize(results, args)
    pngs = plots(summary, bundles, work, args.png or work / "control")
    out = {
        "benchmark": "bench/control.py",
        "settings": {"quick": args.quick, "train_days": args.train_days, "eval_days": args.days, "steps": args.steps,
                     "seed": args.seed, "noise": args.noise, "reward": site.reward.model_dump(),
                     "episode_ends": args.episode_ends, "ood_percentile": args.ood_percentile,
                     "train_weather": TRAIN_WEATHER, "eval_weather": args.eval_weather,
                     "sizing_weather": TRAIN_WEATHER, "prime_vav_minimum": not args.no_prime,
                     "seasons": {s: f"2017-{SEASONS[s][0]:02d}-{SEASONS[s][1]:02d} + {args.days:g} d" for s in args.seasons},
                     "torch_threads": args.threads},
        "dataset": {**meta, "training_arrays": tstats, "summary": dataset_summary(raw)},
        "training": bundles,
        **summary,
        "pngs": pngs,
        "timings_s": {"dataset": round(t_data, 1), "training": round(t_train, 1), "evaluation": round(t_eval, 1),
                      "total": round(time.perf_counter() - t0, 1),
                      # what each stage took when it ran (this call may have found it cached)
                      "as_measured": {"dataset_generation": meta.get("generation_wall_s"),
                                      "training_per_algo": {a: b.get("wall_s") for a, b in bundles.items()},
                                      "closed_loops_sum": round(sum(r.get("wall_s", 0.0) for t in results.values()
                                                                    for r in t.values()), 1)}},
    }
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json and args.json != "-":
        Path(args.json).write_text(text + "\n")
    return out


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
