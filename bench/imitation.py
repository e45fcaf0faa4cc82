"""The imitation invariant: behaviour cloning of a controller's logged history, run closed loop on
the same period, reproduces that controller.

For each controller (``native``: the building's own schedules; ``rbc_min_airflow``: the rule of
algorithm 4 with the VAV minimum at the safe floor; ``g36``: ASHRAE Guideline 36, zones and AHU
supply air) and each variant (``absolute``: BC of the commands; ``residual``: BC of the bounded
correction to the controller's own rule, the site's fallback set to that rule - policies.features;
only for a rule: native is no rule a site can fall back to):

1. its history over the period, logged through the service's own path (closed loop -> replay
   store -> export, as ``regula dataset generate``) with operator behaviour variability
   (service.sim.behaviour, ``--noise``);
2. the controller itself, closed loop on the same period without behaviour noise: the reference;
3. ``bc`` trained on that history (policies.rl.train, ``--steps``) for each of ``--seeds``, and
   run closed loop on the same period (``policy:BUNDLE``, service.sim.simulate).

The invariant holds for a controller when the clones' mean HVAC energy is within
``ENERGY_TOL`` (5 %) of the reference and their mean tdis within max(10 %, 1 K.h/zone). The result
JSON records every run, the spread over seeds, the arguments, the git commit and the seeds;
a PNG shows energy and tdis per controller, reference vs clones.

    python bench/imitation.py --json docs/bench/imitation-short.json --png docs/bench/imitation-short.png
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.datasets import cache_key, simulated_dataset  # noqa: E402

SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
CONTROLLERS = ("native", "rbc_min_airflow", "g36")
RULES = ("rbc", "rbc_min_airflow", "g36")  # controllers a site can fall back to: residual bases
VARIANTS = ("absolute", "residual")
ENERGY_TOL = 0.05  # clone energy within 5 % of the controller's
TDIS_TOL_REL, TDIS_TOL_ABS = 0.10, 1.0  # clone tdis within max(10 %, 1 K.h/zone)
# How BC learns a controller (the test in tests/test_imitation.py uses the same recipe): the
# deterministic MLP policy (D(s, z=0) of the VAE is not the data's conditional action), on the
# transitions the controller itself decided (operator episodes are not the controller).
# 20k steps: at 5k the fit error alone moved the native clone's tdis by +14 % (7 June days:
# 35.5 vs 31.2 K.h/zone), at 20k +5 % (32.7).
IMITATION_BC = {"steps": 20_000, "hparams": {"policy": "mlp"}, "ood_vae_steps": 2000,
                "sources": {"native": ("native",), "rbc": ("rbc",), "rbc_min_airflow": ("rbc",), "g36": ("rbc",)}}
# Residual: the correction to the controller's own rule (0 for its own noise-free decisions), fitted
# by absolute error: the logged residuals of a noisy rule history are its noise, which the guard
# truncates where the rule sits (VAV minimum at the safe floor: half of them exactly 0), so their
# median, not their mean, is the rule (policies.rl.bc, mlp_loss).
IMITATION_RESIDUAL = {"hparams": {"policy": "mlp", "mlp_loss": "l1"}}


def imitation_recipe(controller: str, variant: str) -> dict:
    """train() kwargs (besides data, steps, seed, out_dir) of BC for one controller and variant."""
    if variant == "residual":
        if controller not in RULES:
            raise ValueError(f"residual imitation needs a rule (one of {RULES}), not {controller!r}")
        return {"hparams": dict(IMITATION_RESIDUAL["hparams"]), "sources": IMITATION_BC["sources"][controller],
                "ood_vae_steps": IMITATION_BC["ood_vae_steps"], "residual_base": controller}
    return {"hparams": dict(IMITATION_BC["hparams"]), "sources": IMITATION_BC["sources"][controller],
            "ood_vae_steps": IMITATION_BC["ood_vae_steps"]}


def site_for(site, controller: str):
    """The site a clone runs on. A clone of a rule falls back to that rule (a residual clone corrects
    it). The native clone falls back to algorithm 4 (``rbc``), which decides zones only: the AHUs stay
    on the building's own schedule as in the native history (the site's default G36 would reset them)."""
    rule = controller if controller in RULES else "rbc"
    return site.model_copy(update={"site": site.site.model_copy(update={"fallback_controller": rule})})

KPI_KEYS = ("energy_kwh", "energy_electricity_kwh", "energy_gas_kwh", "tdis_kh_per_zone", "tdis_cold_kh_per_zone",
            "tdis_warm_kh_per_zone", "comfort_violation_pct", "safe_airflow_violations", "fallback_share",
            "fallbacks_by_reason", "decisions_by_source", "ticks")


def invariant(reference: dict, clone: dict) -> dict:
    """The thresholds of the invariant for one (reference, clone) pair of KPI dicts."""
    e_ref, e = reference["energy_kwh"], clone["energy_kwh"]
    t_ref, t = reference["tdis_kh_per_zone"], clone["tdis_kh_per_zone"]
    tdis_tol = max(TDIS_TOL_REL * t_ref, TDIS_TOL_ABS)
    energy_dev = (e - e_ref) / e_ref if e_ref > 0 else float("inf")
    return {"energy_deviation": round(energy_dev, 5), "energy_ok": abs(energy_dev) <= ENERGY_TOL,
            "tdis_deviation_kh_per_zone": round(t - t_ref, 4), "tdis_tolerance_kh_per_zone": round(tdis_tol, 4),
            "tdis_ok": abs(t - t_ref) <= tdis_tol}


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())


def comfort_model(kind: str):
    from policies.comfort_gbdt import load_default_comfort
    from service.settings import Settings

    model, _reason = load_default_comfort(Settings().model_dir, kind)
    return model


def run(args) -> dict:
    import torch

    from policies.rl import train as train_mod
    from policies.rl.bundle import load_bundle
    from service.sim.behaviour import BehaviourNoise
    from service.sim.simulate import Controller, run_simulation, ticks_per_day
    from service.site import load_site

    torch.set_num_threads(args.threads)
    site = load_site(args.site)
    comfort = comfort_model(args.comfort)
    work = args.workdir
    (work / "runs").mkdir(parents=True, exist_ok=True)
    (work / "bundles").mkdir(parents=True, exist_ok=True)
    start = (args.start_month, args.start_day)
    tpd = ticks_per_day(site)
    results: dict[str, dict] = {}
    t0 = time.perf_counter()

    def closed_loop(spec: str, label: str, prog, run_site=None) -> dict:
        run_site = run_site or site
        key = cache_key({"spec": spec, "start": start, "days": args.days, "seed": args.data_seed,
                         "comfort": args.comfort, "adapter": site.adapter.options,
                         "fallback": run_site.site.fallback_controller, "v": 2})
        path = work / "runs" / f"{label}-{key}.json"
        if not path.is_file():
            task = prog.add_task(label, total=int(args.days * tpd))
            t1 = time.perf_counter()
            k = run_simulation(run_site, Controller.parse(spec), days=args.days, store=None, start_month=start[0],
                               start_day=start[1], seed=args.data_seed, comfort=comfort,
                               on_tick=lambda r, t=task: prog.advance(t))
            k["wall_s"] = round(time.perf_counter() - t1, 1)
            prog.remove_task(task)
            path.write_text(json.dumps(k, indent=2, default=str))
        k = json.loads(path.read_text())
        return {x: k[x] for x in (*KPI_KEYS, "wall_s") if x in k}

    with _progress() as prog:
        for ctl in args.controllers:
            # v 2: the export holds the site rules' actions; stored g36 runs decide their zones by g36
            spec = {"controller": ctl, "days": args.days, "start": start, "noise": args.noise, "seed": args.data_seed,
                    "comfort": args.comfort, "adapter": site.adapter.options, "v": 2}
            behaviour = BehaviourNoise(seed=args.data_seed, profile="native", scale=args.noise) if args.noise > 0 else None
            task = prog.add_task(f"{ctl} history", total=int(args.days * tpd))
            data, meta = simulated_dataset(site, ctl, days=args.days, seed=args.data_seed, start=start,
                                           behaviour=behaviour, spec=spec, prefix=f"history-{ctl}",
                                           run_name=f"imitation {ctl}", work=work, comfort=comfort,
                                           kpi_keys=KPI_KEYS, on_tick=lambda r, t=task: prog.advance(t))
            prog.remove_task(task)
            reference = closed_loop(ctl, f"{ctl}-reference", prog)
            digest = hashlib.sha256(data.read_bytes()).hexdigest()[:12]
            for variant in args.variants:
                if variant == "residual" and ctl not in RULES:
                    continue
                name = ctl if variant == "absolute" else f"{ctl} residual"
                recipe = imitation_recipe(ctl, variant)
                if variant == "absolute":
                    recipe["hparams"]["policy"] = args.bc_policy
                if args.all_sources:
                    recipe["sources"] = None
                recipe["ood_vae_steps"] = args.ood_vae_steps
                run_site = site_for(site, ctl)
                clones = []
                for seed in args.seeds:
                    key = cache_key({"algo": "bc", "steps": args.steps, "seed": seed, "data": digest, **recipe,
                                     "v": 2})
                    bdir = work / "bundles" / f"bc-{ctl}-{variant}-{key}"
                    if not (bdir / "manifest.json").is_file():
                        shutil.rmtree(bdir, ignore_errors=True)
                        train_mod.train("bc", data, steps=args.steps, seed=seed, out_dir=bdir, progress=True,
                                        eval_every=max(args.steps, 1), **recipe)
                    b = load_bundle(bdir)
                    k = closed_loop(f"policy:{bdir}", f"{ctl}-{variant}-bc-seed{seed}-{key}", prog, run_site)
                    clones.append({"seed": seed, "bundle": str(bdir), "bundle_version": b.version,
                                   "action_mode": b.action_mode, "base_rule": b.base_rule,
                                   "residual": b.manifest.get("residual"),
                                   "training_wall_s": b.manifest["training"]["wall_s"], "kpis": k,
                                   "invariant": invariant(reference, k)})
                results[name] = _summary(ctl, variant, recipe, meta, reference, clones)
    return {"results": results, "wall_s": round(time.perf_counter() - t0, 1)}


def _summary(ctl: str, variant: str, recipe: dict, meta: dict, reference: dict, clones: list[dict]) -> dict:
    """The invariant of one (controller, variant): every clone and the mean over seeds."""
    e = np.array([c["kpis"]["energy_kwh"] for c in clones])
    t = np.array([c["kpis"]["tdis_kh_per_zone"] for c in clones])
    mean_clone = {"energy_kwh": float(e.mean()), "tdis_kh_per_zone": float(t.mean())}
    inv = invariant(reference, mean_clone)
    return {
        "controller": ctl, "variant": variant,
        "recipe": {k: (list(v) if isinstance(v, tuple) else v) for k, v in recipe.items()},
        "history": {"dataset": meta["dataset"], "kpis": meta["kpis"]},
        "reference": reference,
        "clones": clones,
        "clone_energy_kwh": {"mean": round(float(e.mean()), 3), "std": round(float(e.std(ddof=1)), 3)
                             if len(e) > 1 else 0.0},
        "clone_tdis_kh_per_zone": {"mean": round(float(t.mean()), 4), "std": round(float(t.std(ddof=1)), 4)
                                   if len(t) > 1 else 0.0},
        "invariant": {**inv, "holds": bool(inv["energy_ok"] and inv["tdis_ok"]),
                      "holds_for_every_seed": all(c["invariant"]["energy_ok"] and c["invariant"]["tdis_ok"]
                                                  for c in clones)},
    }


def plot(out: dict, png: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = out["results"]
    fig, axes = plt.subplots(1, 2, figsize=(max(9.5, 2.2 * len(res)), 4.2))
    for ax, key, unit, ctl_key in ((axes[0], "energy_kwh", "HVAC energy [kWh]", "clone_energy_kwh"),
                                   (axes[1], "tdis_kh_per_zone", "tdis [K.h / zone]", "clone_tdis_kh_per_zone")):
        names = list(res)
        x = np.arange(len(names))
        ref = [res[n]["reference"][key] for n in names]
        mean = [res[n][ctl_key]["mean"] for n in names]
        std = [res[n][ctl_key]["std"] for n in names]
        ax.bar(x - 0.2, ref, 0.4, label="controller", color="tab:gray")
        ax.bar(x + 0.2, mean, 0.4, yerr=std, capsize=4, label="BC clone (mean ± std)", color="tab:blue")
        for i, n in enumerate(names):
            for c in res[n]["clones"]:
                ax.plot(x[i] + 0.2, c["kpis"][key], "k.", ms=4)
        ax.set_xticks(x, [n.replace(" ", "\n") for n in names], fontsize=8)
        ax.set_ylabel(unit)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("imitation invariant: BC of a controller's history, closed loop on the same period", fontsize=10)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return str(png)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default="-", help="write the result JSON here (also printed)")
    ap.add_argument("--png", type=Path, default=None, help="PNG path (default <workdir>/imitation.png)")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="absolute (BC of the commands) and/or residual (BC of the correction to the rule)")
    ap.add_argument("--days", type=float, default=7.0, help="days of the period (history and closed loops)")
    ap.add_argument("--start-month", type=int, default=6)
    ap.add_argument("--start-day", type=int, default=5, help="2017-06-05 is a Monday")
    ap.add_argument("--noise", type=float, default=1.0, help="behaviour variability of the logged history")
    ap.add_argument("--steps", type=int, default=IMITATION_BC["steps"], help="BC training steps")
    ap.add_argument("--bc-policy", choices=("mlp", "vae"), default=IMITATION_BC["hparams"]["policy"],
                    help="BC's deterministic policy (vae: the dissertation's D(s, z=0))")
    ap.add_argument("--all-sources", action="store_true",
                    help="train on every logged transition (operator episodes included)")
    ap.add_argument("--ood-vae-steps", type=int, default=IMITATION_BC["ood_vae_steps"],
                    help="steps of the OOD scorer's VAE (policy mlp)")
    ap.add_argument("--seeds", default="0,1,2", help="BC training seeds")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the history's behaviour noise and the runs")
    ap.add_argument("--comfort", choices=("gbdt", "iso"), default="gbdt")
    ap.add_argument("--site", type=Path, default=SITE_FILE)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--workdir", type=Path, default=ROOT / "out" / "bench-imitation")
    args = ap.parse_args(argv)
    args.controllers = [c for c in args.controllers.split(",") if c]
    args.variants = [v for v in args.variants.split(",") if v]
    if not args.variants or any(v not in VARIANTS for v in args.variants):
        ap.error(f"--variants: one or more of {VARIANTS}")
    args.seeds = [int(s) for s in args.seeds.split(",") if s]
    bad = [c for c in args.controllers if c not in ("native", *RULES)]
    if bad:
        ap.error(f"unknown controller(s) {bad}")
    if len(args.seeds) < 1:
        ap.error("at least one seed")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    res = run(args)
    out = {
        "benchmark": "bench/imitation.py",
        "argv": sys.argv[1:] if argv is None else list(argv),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "git_commit": _git_commit(),
        "thresholds": {"energy_rel": ENERGY_TOL, "tdis_rel": TDIS_TOL_REL, "tdis_abs_kh_per_zone": TDIS_TOL_ABS},
        "comfort_model": args.comfort,
        "seeds": {"bc_training": args.seeds, "history_and_runs": args.data_seed},
        **res,
    }
    out["png"] = plot(out, args.png or args.workdir / "imitation.png")
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json and args.json != "-":
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return out


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
