"""The offline protocol (issue #15 item 5): offline RL trained on what a real site has, against the
rules, closed loop on a year of weather it never saw.

1. Data (Chicago O'Hare TMY3, the building's own weather): a ``native`` year (the building's own
   schedules) with operator behaviour variability (service.sim.behaviour, profile ``native``) plus
   ``--explore-periods`` (default four weeks, one per season) of the site's rule with commissioning
   exploration (service.sim.explore, ``regula explore``, source ``explore``), each through the
   service's own path (closed loop -> replay store -> export, as ``regula dataset generate``). The
   reward is computed at tick time with the benchmark's weights. The JSON reports each source's
   share of the training transitions.
   ``--validate-periods`` (default none) are held out: their transitions are dropped from the
   training arrays, and every variant and the site's rule run closed loop on them (Chicago weather,
   the building's own) - the *validation* the variants are chosen on (``selection``: per
   algorithm, the variant with the lowest validation energy among those whose validation tdis is
   no worse than the site rule's), never the evaluation below.
2. Training: each learned variant (``--variants``; a variant is an algorithm with its training
   keyword arguments, ``--variant NAME=ALGO[:JSON]`` adds one, e.g. a residual mode) for each of
   ``--seeds``, on the concatenated arrays as a continuing task (terminals off).
3. Evaluation on Champaign IL (University of Illinois-Willard TMY3), never used in training, with
   the HVAC hard-sized from the Chicago design (EnergyPlusOptions.sizing_weather): the full year
   and the two fortnights of docs/bench/control-full.json (from Mon 2017-07-10 and Mon 2017-01-23),
   for the rules (native, rbc, rbc_min_airflow, g36) and each variant x seed (``policy:BUNDLE``,
   the daemon's serving path with fallback to the site's rule).

Per controller and period: HVAC kWh (electricity + gas), tdis, occupied share outside the band,
safe-airflow violations (delivered airflow below the floor, service.sim.kpi), fallback share,
guard clamp share; mean and std over seeds; the *best rule* (lowest energy among the rules whose
tdis is no worse than native's, computed); a normalized score (0 = native, 100 = the best rule,
on energy, reported only where tdis is no worse than the best rule's); Pareto dominance; and the
issue's targets, computed.

Every simulation, dataset and training is a job with a checkpoint under ``--workdir`` keyed by its
settings, the code version (bench.provenance.code_version) and the comfort model, so an
interrupted run resumes; ``--jobs N`` runs independent jobs in N worker processes. The JSON (and
PNG) is rewritten after every finished job: ``complete`` says whether every job finished and
``missing`` names those that did not.

    python bench/control.py --quick --jobs 2 --json quick.json        # minutes
    nohup python bench/control.py --jobs 2 --json docs/bench/control-year.json &   # hours
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.datasets import cache_key, simulated_dataset
from bench.provenance import SIM_CODE, code_version, git_commit

TRAIN_WEATHER = "USA_IL_Chicago-OHare.Intl.AP.725300_TMY3.epw"
EVAL_WEATHER = "USA_IL_University.of.Illinois-Willard.AP.725315_TMY3.epw"
SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
RULES = ("native", "rbc", "rbc_min_airflow", "g36")
PRODUCT = ("bcm", "rubicon")  # the algorithms the service ships; the others are baselines
# name -> (algorithm, train keyword arguments: hparams, sources, ood_vae_steps, steps)
VARIANTS: dict[str, tuple[str, dict]] = {"bcm": ("bcm", {}), "rubicon": ("rubicon", {}), "bc": ("bc", {}),
                                         "td3bc": ("td3bc", {}), "bcq": ("bcq", {})}
# Both fortnights start on a Monday of the simulation year (2017) and hold none of the model's
# holidays (RunPeriodControl:SpecialDays: MLK day is Jan 16, Independence Day Jul 4).
PERIODS = {"year": (1, 1, 365), "summer": (7, 10, 14), "winter": (1, 23, 14)}
# One commissioning week per season on Chicago, each from a Monday, none inside an evaluation fortnight.
EXPLORE_PERIODS = "1-9:7,4-10:7,7-31:7,10-9:7"
KPI_KEYS = ("energy_kwh", "energy_electricity_kwh", "energy_gas_kwh", "tdis_kh_per_zone", "tdis_cold_kh_per_zone",
            "tdis_warm_kh_per_zone", "occupied_outside_band_pct", "comfort_violation_pct", "safe_airflow_violations",
            "occupied_no_supply_air_zone_ticks", "airflow_commands_below_floor", "fallback_share", "guard_clamp_share",
            "mean_reward", "ticks", "occupied_zone_ticks", "decisions_by_source", "fallbacks_by_reason",
            "guard_clamps_by_reason", "comfort_model", "wall_s")
NUMERIC = ("energy_kwh", "energy_electricity_kwh", "energy_gas_kwh", "tdis_kh_per_zone", "occupied_outside_band_pct",
           "comfort_violation_pct", "safe_airflow_violations", "occupied_no_supply_air_zone_ticks",
           "airflow_commands_below_floor", "fallback_share", "guard_clamp_share", "mean_reward")
SUMMED = ("energy_kwh", "energy_electricity_kwh", "energy_gas_kwh", "tdis_kh_per_zone", "safe_airflow_violations",
          "occupied_no_supply_air_zone_ticks", "airflow_commands_below_floor")


# ---------------------------------------------------------------------------- settings shared by workers

def bench_site(s: dict):
    """The shipped site with the benchmark's reward weights and fallback rule (data and evaluation)."""
    from adapters.factory import with_adapter_options
    from service.site import RewardConfig, load_site

    site = load_site(Path(s["site"]))
    # At tick time the reward is eq. A.1 (band term 0): a variant's band_weight_per_k relabels its
    # training arrays (band_relabelled), so one dataset serves every weight.
    reward = RewardConfig(**{**site.reward.model_dump(), "alpha": s["alpha"], "beta_per_kw": s["beta"],
                             "delta_per_cfm": s["delta"], "comfort_term": s["comfort_term"], "band_weight_per_k": 0.0,
                             "energy_charge": s.get("energy_charge", "estimate")})
    # prime_vav_minimum: without it EnergyPlus keeps the model's 0.3 VAV minimum as a floor and a
    # lower airflow command has no effect (EnergyPlusOptions.prime_vav_minimum).
    site = with_adapter_options(site, prime_vav_minimum=s["prime_vav_minimum"])
    # The rule the site runs (with exploration while commissioning) and a policy falls back to.
    site = site.model_copy(update={"reward": reward, "site": site.site.model_copy(
        update={"fallback_controller": s["site_rule"], "initial_policy": None})})
    return site


_COMFORT: dict = {}


def _comfort(kind: str):
    from bench.provenance import comfort

    if kind not in _COMFORT:
        _COMFORT[kind] = comfort(kind)
    return _COMFORT[kind]


# ---------------------------------------------------------------------------- jobs (run in workers)

def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)  # atomic: a killed run never leaves a truncated checkpoint


def job_dataset(spec: dict, work: str) -> dict:
    from adapters.factory import with_adapter_options
    from service.sim.behaviour import BehaviourNoise
    from service.sim.explore import Excitation
    from service.sim.simulate import Controller

    s = spec["settings"]
    site = with_adapter_options(bench_site(s), weather=TRAIN_WEATHER)
    comfort, _ = _comfort(s["comfort"])
    m, d, days = spec["period"]
    if spec["source"] == "native":
        ctl, behaviour = "native", BehaviourNoise(seed=spec["seed"], profile="native", scale=spec["noise"])
    else:  # the site's rule with commissioning exploration (regula explore)
        ctl, behaviour = Controller.explore(), Excitation(seed=spec["seed"], hold_ticks=spec["hold_ticks"],
                                                          **spec.get("spans", {}))
    path, meta = simulated_dataset(site, ctl, days=days, seed=spec["seed"], start=(m, d), weather=TRAIN_WEATHER,
                                   comfort=comfort, behaviour=behaviour, spec=spec, prefix=spec["name"],
                                   run_name=f"bench control {spec['name']}", work=Path(work), kpi_keys=KPI_KEYS)
    return {"path": str(path), **meta}


def job_merge(spec: dict, work: str, inputs: list[dict]) -> dict:
    """The training arrays: every dataset concatenated, terminals off (a continuing task).

    The export marks a transition terminal when |comfort| leaves the band while occupied. With
    rewards that are all negative a terminal *stops* the penalties, so a bootstrapped critic would
    learn that discomfort is good; the building never resets.
    """
    out = Path(work) / "data" / f"train-{spec['key']}.npz"
    parts = []
    for inp in inputs:
        with np.load(inp["path"], allow_pickle=False) as z:
            parts.append({k: z[k] for k in z.files})
    spec_json = parts[0]["spec"]
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "spec"}
    held_out = 0
    if spec.get("holdout"):  # the validation periods: never trained on
        keep = ~in_periods(d["tick_times"], spec["holdout"])
        held_out = int((~keep).sum())
        d = {k: v[keep] for k, v in d.items()}
    terminal_share = float(d["terminals"].mean()) if len(d["terminals"]) else 0.0
    if spec["episode_ends"] == "none":
        d["terminals"] = np.zeros_like(d["terminals"])
    d["spec"] = spec_json
    if not out.is_file():
        tmp = out.with_name(out.name + f".{os.getpid()}.tmp.npz")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **d)
        os.replace(tmp, out)
    src, n = np.unique(d["sources"], return_counts=True)
    total = int(n.sum())
    return {"path": str(out), "transitions": total, "held_out_transitions": held_out,
            "held_out_periods": [_date(p) for p in spec.get("holdout", [])],
            "terminal_share_in_export": round(terminal_share, 4),
            "episode_ends": spec["episode_ends"],
            "transitions_by_source": {str(a): int(b) for a, b in zip(src, n)},
            "source_share": {str(a): round(int(b) / total, 5) for a, b in zip(src, n)} if total else {},
            "summary": dataset_summary(d)}


def in_periods(tick_times: np.ndarray, periods: list) -> np.ndarray:
    """Rows whose tick time (ISO text, the simulation year) falls in any ``[M, D, DAYS]`` period."""
    t = np.array([str(x).replace(" ", "T") for x in tick_times], dtype="datetime64[s]")
    out = np.zeros(len(t), dtype=bool)
    for year in np.unique(t.astype("datetime64[Y]")).astype(int) + 1970:
        for m, d, n in periods:
            start = np.datetime64(f"{year:04d}-{m:02d}-{d:02d}T00:00:00", "s")
            out |= (t >= start) & (t < start + np.timedelta64(int(round(float(n) * 86400)), "s"))
    return out


def dataset_summary(d: dict) -> dict:
    from policies.features import STATE_INDEX as I

    s, a = d["observations"], d["actions_raw"]
    if not len(s):
        return {}
    frac = a[:, 2] / np.maximum(s[:, I["supply_airflow_max_cfm"]], 1e-9)
    floor = s[:, I["safe_airflow_floor_cfm"]] / np.maximum(s[:, I["supply_airflow_max_cfm"]], 1e-9)
    return {"airflow_fraction_pct_5_50_95": [round(float(x), 3) for x in np.percentile(frac, [5, 50, 95])],
            "share_airflow_within_0.02_of_floor": round(float((frac - floor < 0.02).mean()), 4),
            "deadband_c_pct_5_50_95": [round(float(x), 2) for x in np.percentile(a[:, 1], [5, 50, 95])],
            "reward_mean": round(float(d["rewards"].mean()), 4)}


def job_train(spec: dict, work: str, data: dict) -> dict:
    import torch

    from policies.rl import train as train_mod
    from policies.rl.bundle import load_bundle

    torch.set_num_threads(spec["threads"])
    train_mod.OOD_PERCENTILE = spec["ood_percentile"]
    bdir = Path(work) / "bundles" / f"{spec['variant']}-s{spec['seed']}-{spec['key']}"
    shutil.rmtree(bdir, ignore_errors=True)
    kw = dict(spec["kwargs"])
    steps = int(kw.pop("steps", spec["steps"]))
    path = data["path"]
    band = {k: kw.pop(k) for k in BAND_KWARGS if k in kw}
    if band:  # the reward with the band term (policies.reward), relabelled
        path = band_relabelled(path, band, Path(work) / "data" / f"band-{spec['key']}.npz")
    t0 = time.perf_counter()
    train_mod.train(spec["algo"], path, steps=steps, seed=spec["seed"], out_dir=bdir,
                    eval_every=max(steps, 1), progress=False,
                    ood_vae_steps=kw.pop("ood_vae_steps", spec["ood_vae_steps"]), **kw)
    wall = time.perf_counter() - t0
    b = load_bundle(bdir)  # verifies the checksum; the loop loads it the same way
    man = json.loads((bdir / "manifest.json").read_text()) if (bdir / "manifest.json").is_file() else {}
    training = man.get("training", {})
    return {"bundle": str(bdir), "wall_s": round(wall, 1), "steps": steps, "steps_per_s": training.get("steps_per_s"),
            "ood_threshold": float(b.ood_threshold), "final_metrics": training.get("final_metrics")}


# A variant's reward band weights (policies.reward.RewardConfig): its training rewards are relabelled.
BAND_KWARGS = ("band_weight_per_k", "band_cold_weight_per_k", "band_warm_weight_per_k")


def band_relabelled(path: str, weights: dict | float, out: Path) -> str:
    """The training arrays with the reward's band term (``RewardConfig``'s ``band_weight_per_k``,
    ``band_cold_weight_per_k``, ``band_warm_weight_per_k``: ``weights``, or one symmetric weight) added:
    the term the daemon computes at tick time, here from each transition's next state (its zone
    air temperature, occupancy and month), as the tick that measured it would have."""
    from policies.features import STATE_INDEX as I
    from policies.reward import RewardConfig, band_term
    from service.site import load_site

    summer_months = load_site(SITE_FILE).site.summer_months
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    nxt = d["next_observations"].astype(np.float64)
    summer = np.isin(np.rint(nxt[:, I["month"]]).astype(int), summer_months)
    occupied = np.nan_to_num(nxt[:, I["occupancy_people"]]) > 0
    cfg = RewardConfig(**(weights if isinstance(weights, dict) else {"band_weight_per_k": float(weights)}))
    term = band_term(nxt[:, I["zone_air_temp_c"]], summer, occupied, cfg)
    d["rewards"] = (d["rewards"].astype(np.float64) + term).astype(d["rewards"].dtype)
    tmp = out.with_name(out.name + f".{os.getpid()}.tmp.npz")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **d)
    os.replace(tmp, out)
    return str(out)


def job_eval(spec: dict, work: str, bundle: dict | None = None) -> dict:
    import torch

    from adapters.factory import with_adapter_options
    from service.sim.simulate import Controller, run_simulation

    torch.set_num_threads(spec["threads"])
    s = spec["settings"]
    site = with_adapter_options(bench_site(s), weather=spec["weather"], sizing_weather=TRAIN_WEATHER)
    if spec.get("policy_months"):  # a variant's serving months (EVAL_KWARGS)
        site = site.model_copy(update={"site": site.site.model_copy(update={"policy_months": tuple(spec["policy_months"])})})
    comfort, _ = _comfort(s["comfort"])
    ctl = spec["controller"] if bundle is None else f"policy:{bundle['bundle']}"
    m, d, days = spec["period"]
    t0 = time.perf_counter()
    k = run_simulation(site, Controller.parse(ctl), days=days, store=None, weather=spec["weather"], start_month=m,
                       start_day=d, seed=spec["seed_sim"], comfort=comfort)
    k["wall_s"] = round(time.perf_counter() - t0, 1)
    return {x: k[x] for x in KPI_KEYS if x in k}


KINDS = {"dataset": job_dataset, "merge": job_merge, "train": job_train, "eval": job_eval}


def run_job(kind: str, spec: dict, work: str, dep_results: list[dict], checkpoint: str) -> dict:
    """A job in a worker process: its result is checkpointed before it is handed back."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    fn = KINDS[kind]
    if kind == "merge":
        res = fn(spec, work, dep_results)
    elif dep_results:  # a training (its data) or a policy's run (its bundle)
        res = fn(spec, work, dep_results[0])
    else:
        res = fn(spec, work)
    _write_json(Path(checkpoint), {"spec": spec, "result": res})
    return res


# ---------------------------------------------------------------------------- the job graph

@dataclass
class Job:
    name: str
    kind: str
    spec: dict
    deps: list[str] = field(default_factory=list)
    priority: int = 0

    @property
    def key(self) -> str:
        return cache_key(self.spec)

    def checkpoint(self, work: Path) -> Path:
        return work / "jobs" / f"{self.name.replace(':', '_').replace('/', '_')}-{self.key}.json"


# Among the jobs ready to run, the lowest first: the exploration weeks and the rules' fortnights (short,
# the first comparison), then the native year and the product's first seed on the fortnights and the
# year; the baselines and the other seeds after (so a partial run says the most).
PRIORITY = {"explore": 0, "rule_fortnight": 1, "native": 2, "merge": 2, "rule_year": 5}
VALIDATION = "validation"  # the held-out Chicago periods, combined (tables(); period names val1, val2, ...)


def _prio(what: str, variant: str, seed_index: int) -> int:
    product = variant in PRODUCT or variant.split("_")[0] in PRODUCT
    if product and seed_index == 0:
        return {"train": 3, "val": 3, "fortnight": 4, "year": 6}[what]
    return (7 if seed_index == 0 else 10) + {"train": 0, "val": 0, "fortnight": 1, "year": 2}[what]


def chunks(m: int, d: int, days: float, chunk_days: float) -> list[tuple[int, int, float]]:
    """A period as consecutive runs of at most ``chunk_days`` (each a job with its own checkpoint: a
    killed year loses one chunk, and chunks run in parallel). 91 days = 13 weeks: every chunk of a
    year from Sunday Jan 1 starts on a Sunday. The KPIs of the chunks are summed (:func:`combine`)."""
    from datetime import date, timedelta

    out, t, left = [], date(2017, m, d), float(days)
    while left > 1e-9:
        n = chunk_days if left - chunk_days > 1.0 + 1e-9 else left  # no stub of one day at the end
        out.append((t.month, t.day, n))
        t += timedelta(days=n)
        left -= n
    return out


def build_jobs(args, settings: dict, versions: dict, comfort_id: dict, selected: list[str] | None = None) -> list[Job]:
    """The job graph. ``selected``: with ``--year-for selected``, the variants the validation chose
    (:func:`chosen_from_checkpoints`); the others run no year."""
    jobs: list[Job] = []
    base = {"settings": settings, "comfort": comfort_id, "v": 2}
    data_jobs = []
    parts = chunks(*args.train_period, args.chunk_days)
    for k, (m, d, n) in enumerate(parts):
        name = "native" if len(parts) == 1 else f"native-{m:02d}{d:02d}"
        j = Job(f"data:{name}", "dataset", {**base, "name": name, "source": "native", "period": [m, d, n],
                                            "noise": args.noise, "seed": args.data_seed + k, "code": versions["sim"]},
                priority=PRIORITY["native"])
        jobs.append(j)
        data_jobs.append(j)
    for i, (m, d, n) in enumerate(args.explore_periods):
        j = Job(f"data:explore:{m:02d}{d:02d}", "dataset",
                {**base, "name": f"explore-{m:02d}{d:02d}", "source": "explore", "period": [m, d, n],
                 "seed": args.data_seed + 100 + i, "hold_ticks": args.hold_ticks, "spans": args.explore_spans,
                 "code": versions["sim"]},
                priority=PRIORITY["explore"])
        jobs.append(j)
        data_jobs.append(j)
    merge_spec = {"inputs": [x.key for x in data_jobs], "episode_ends": args.episode_ends, "v": 2}
    if args.validate_periods:  # keyed only when set: runs without a hold-out keep their cache
        merge_spec["holdout"] = [list(p) for p in args.validate_periods]
    merge_spec["key"] = cache_key(merge_spec)
    merge = Job("data:train", "merge", merge_spec, deps=[x.name for x in data_jobs], priority=PRIORITY["merge"])
    jobs.append(merge)
    periods = [(p, PERIODS[p] if p != "year" or args.year_days is None else (1, 1, args.year_days), args.eval_weather)
               for p in args.periods]
    # The validation periods run on the training weather (Chicago), with the site's rule and native only.
    periods += [(f"val{i + 1}", per, TRAIN_WEATHER) for i, per in enumerate(args.validate_periods)]
    for pname, (m, d, n), weather in periods:
        val = pname.startswith("val")
        n = args.days if (pname != "year" and not val and args.days is not None) else n
        ev = {**base, "weather": weather, "seed_sim": args.data_seed, "threads": args.threads}
        long = n > 60
        parts = chunks(m, d, n, args.chunk_days)

        def suffix(k: int, parts=parts) -> str:
            return "" if len(parts) == 1 else f":c{k + 1}of{len(parts)}"

        for rule in (validation_rules(args) if val else args.rules):
            for k, per in enumerate(parts):
                jobs.append(Job(f"eval:{pname}:{rule}{suffix(k)}", "eval",
                                {**ev, "period": list(per), "controller": rule, "code": versions["sim"]},
                                priority=PRIORITY["rule_year" if long else "rule_fortnight"]))
        for v in args.variants:
            tv = training_variant(args, v)
            algo, kw = args.variant_specs[tv][0], split_serving(args.variant_specs[tv][1])[0]
            serving = split_serving(args.variant_specs[v][1])[1]
            for si, seed in enumerate(args.seeds):
                tname = f"train:{tv}:s{seed}"
                if not any(x.name == tname for x in jobs):
                    tspec = {"variant": tv, "algo": algo, "kwargs": kw, "seed": seed, "steps": args.steps,
                             "ood_percentile": args.ood_percentile, "ood_vae_steps": args.ood_vae_steps,
                             "data": merge.key, "threads": args.threads, "code": versions["full"], "v": 2}
                    tspec["key"] = cache_key(tspec)
                    jobs.append(Job(tname, "train", tspec, deps=[merge.name], priority=_prio("train", v, si)))
                tj = next(x for x in jobs if x.name == tname)
                if pname == "year" and args.year_for == "selected" and v not in (selected or ()):
                    continue  # only the variants chosen on the validation periods run the year
                for k, per in enumerate(parts):
                    jobs.append(Job(f"eval:{pname}:{v}:s{seed}{suffix(k)}", "eval",
                                    {**ev, "period": list(per), "controller": f"policy:{v}:s{seed}", "bundle": tj.key,
                                     "code": versions["full"], **serving},
                                    deps=[tname], priority=_prio("val" if val else "year" if long else "fortnight", v, si)))
    return jobs


def chosen_from_checkpoints(args, jobs: list[Job], work: Path) -> list[str]:
    """The variants :func:`selection` picks from the validation runs already checkpointed ([] before)."""
    by_name = {j.name: j for j in jobs}
    results = {n: json.loads(j.checkpoint(work).read_text())["result"] for n, j in by_name.items()
               if n.startswith("eval:val") and j.checkpoint(work).is_file()}
    picked = selection(tables(results, args, by_name), args)
    return [s["picked"] for s in picked.values() if s.get("picked")]


def validation_rules(args) -> list[str]:
    return ["native", *([args.site_rule] if args.site_rule != "native" else [])]


class Scheduler:
    """Runs the job graph in ``n`` worker processes (each job in a fresh process: EnergyPlus and torch
    state never leak between jobs); ``on_change`` after every finished job."""

    def __init__(self, jobs: list[Job], work: Path, n: int, on_change, log=print):
        self.jobs = {j.name: j for j in jobs}
        self.work, self.n, self.on_change, self.log = work, n, on_change, log
        self.done: dict[str, dict] = {}
        self.failed: dict[str, str] = {}
        self.wall: dict[str, float] = {}
        (work / "jobs").mkdir(parents=True, exist_ok=True)
        for j in jobs:  # checkpoints of earlier runs: resume
            p = j.checkpoint(work)
            if p.is_file():
                self.done[j.name] = json.loads(p.read_text())["result"]

    def blocked(self, j: Job) -> bool:
        return any(d in self.failed or (d in self.jobs and self.blocked(self.jobs[d])) for d in j.deps)

    def run(self) -> None:
        pending = [j for j in self.jobs.values() if j.name not in self.done]
        running: dict[cf.Future, tuple[Job, float]] = {}
        pool = None
        if self.n > 1 and pending:
            pool = cf.ProcessPoolExecutor(self.n, mp_context=mp.get_context("spawn"), max_tasks_per_child=1)
        try:
            while pending or running:
                pending = [j for j in pending if not self.blocked(j)]
                ready = sorted((j for j in pending if all(d in self.done for d in j.deps)),
                               key=lambda j: (j.priority, list(self.jobs).index(j.name)))
                while ready and len(running) < max(self.n, 1):
                    j = ready.pop(0)
                    pending.remove(j)
                    deps = [self.done[d] for d in j.deps]
                    call = (j.kind, j.spec, str(self.work), deps, str(j.checkpoint(self.work)))
                    self.log(f"[{time.strftime('%H:%M:%S')}] start {j.name}")
                    if pool is None:
                        fut: cf.Future = cf.Future()
                        t0 = time.perf_counter()
                        try:
                            fut.set_result(run_job(*call))
                        except Exception as e:  # noqa: BLE001 - recorded in the JSON, the rest goes on
                            fut.set_exception(e)
                        running[fut] = (j, t0)
                        break
                    running[pool.submit(run_job, *call)] = (j, time.perf_counter())
                if not running:
                    break
                finished, _ = cf.wait(list(running), return_when=cf.FIRST_COMPLETED)
                for fut in finished:
                    j, t0 = running.pop(fut)
                    self.wall[j.name] = round(time.perf_counter() - t0, 1)
                    try:
                        self.done[j.name] = fut.result()
                        self.log(f"[{time.strftime('%H:%M:%S')}] done  {j.name} ({self.wall[j.name]:.0f} s)")
                    except Exception as e:  # noqa: BLE001
                        self.failed[j.name] = "".join(traceback.format_exception_only(type(e), e)).strip()
                        self.log(f"[{time.strftime('%H:%M:%S')}] FAILED {j.name}: {self.failed[j.name]}")
                self.on_change(self)
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------------- summary

def _stats(runs: dict[str, dict]) -> dict:
    """mean and std (ddof 1 where > 1 run) of the numeric KPIs over seeds."""
    vals = list(runs.values())
    mean = {k: round(float(np.mean([r[k] for r in vals])), 4) for k in NUMERIC if all(k in r for r in vals)}
    std = {k: (round(float(np.std([r[k] for r in vals], ddof=1)), 4) if len(vals) > 1 else 0.0) for k in mean}
    return {"n": len(vals), "mean": mean, "std": std}


def combine(parts: list[dict]) -> dict:
    """The KPIs of consecutive runs (a year's chunks, or both fortnights) as one run's."""
    out = {k: round(sum(p[k] for p in parts), 3) for k in SUMMED if all(k in p for p in parts)}
    occ = [p.get("occupied_zone_ticks", 0) for p in parts]
    for k in ("occupied_outside_band_pct", "comfort_violation_pct"):
        if all(k in p for p in parts):
            out[k] = round(sum(p[k] * o for p, o in zip(parts, occ)) / max(sum(occ), 1), 3)
    # shares of the decided zone-ticks (native decides nothing: 0), weighted by each part's decisions
    decided = [sum(n for src, n in p.get("decisions_by_source", {}).items() if src != "native") for p in parts]
    for k in ("fallback_share", "guard_clamp_share"):
        if all(k in p for p in parts):
            out[k] = round(sum(p[k] * n for p, n in zip(parts, decided)) / sum(decided), 5) if sum(decided) else 0.0
    ticks = [p.get("ticks", 0) for p in parts]
    if all("mean_reward" in p for p in parts):
        out["mean_reward"] = round(sum(p["mean_reward"] * t for p, t in zip(parts, ticks)) / max(sum(ticks), 1), 5)
    out["occupied_zone_ticks"], out["ticks"] = sum(occ), sum(ticks)
    for k in ("decisions_by_source", "fallbacks_by_reason", "guard_clamps_by_reason"):
        acc: dict[str, int] = {}
        for p in parts:
            for a, n in p.get(k, {}).items():
                acc[a] = acc.get(a, 0) + n
        out[k] = acc
    out["wall_s"] = round(sum(p.get("wall_s", 0.0) for p in parts), 1)
    out["runs_combined"] = len(parts)
    return out


def tables(results: dict[str, dict], args, jobs: dict[str, Job]) -> dict[str, dict[str, dict]]:
    """period -> controller -> {"runs": {seed|"-": kpis}, n, mean, std}, plus "both_fortnights";
    a run enters only when all its chunks have finished (the JSON's ``missing`` names those that have not)."""
    out: dict[str, dict[str, dict]] = {}

    def run(p: str, c: str, seed: str) -> dict | None:
        stem = f"eval:{p}:{c}" if c in RULES else f"eval:{p}:{c}:{seed}"
        names = [n for n in jobs if n == stem or n.startswith(stem + ":c")]
        if not names or any(n not in results for n in names):
            return None
        return results[names[0]] if names == [stem] else combine([results[n] for n in names])

    vals = [f"val{i + 1}" for i in range(len(args.validate_periods))]
    for pname in [*args.periods, "both_fortnights", *([VALIDATION] if vals else [])]:
        tab: dict[str, dict] = {}
        for c in [*(validation_rules(args) if pname == VALIDATION else args.rules), *args.variants]:
            runs: dict[str, dict] = {}
            for seed in (["-"] if c in RULES else [f"s{s}" for s in args.seeds]):
                if pname in ("both_fortnights", VALIDATION):
                    got = [run(p, c, seed) for p in (("summer", "winter") if pname == "both_fortnights" else vals)]
                    if all(r is not None for r in got):
                        runs[seed] = combine(got)
                elif (r := run(pname, c, seed)) is not None:
                    runs[seed] = r
            if runs:
                tab[c] = {"runs": runs, **_stats(runs)}
        if tab:
            out[pname] = tab
    return out


def _dominates(a: dict, b: dict) -> bool:
    """Less energy and no more discomfort (tdis) than ``b``."""
    return a["energy_kwh"] < b["energy_kwh"] and a["tdis_kh_per_zone"] <= b["tdis_kh_per_zone"] + 1e-9


def best_rule(tab: dict[str, dict]) -> str | None:
    """The rule with the lowest energy among those whose tdis is no worse than native's."""
    if "native" not in tab:
        return None
    nat = tab["native"]["mean"]
    ok = [r for r in RULES if r != "native" and r in tab
          and tab[r]["mean"]["tdis_kh_per_zone"] <= nat["tdis_kh_per_zone"] + 1e-9]
    return min(ok, key=lambda r: tab[r]["mean"]["energy_kwh"]) if ok else None


def score_table(tab: dict[str, dict], rules_expected: list[str]) -> dict:
    """Per controller: energy change vs native, the normalized score, Pareto dominance of each rule."""
    best = best_rule(tab)
    rules_present = [r for r in RULES if r in tab]
    nat = tab.get("native", {}).get("mean")
    b = tab[best]["mean"] if best else None
    scores: dict[str, dict] = {}
    for c, row in tab.items():
        m = row["mean"]
        e: dict = {}
        if nat:
            e["energy_change_vs_native_pct"] = round(100.0 * (m["energy_kwh"] - nat["energy_kwh"]) / nat["energy_kwh"], 2)
        if b:
            e["energy_change_vs_best_rule_pct"] = round(100.0 * (m["energy_kwh"] - b["energy_kwh"]) / b["energy_kwh"], 2)
            tdis_ok = m["tdis_kh_per_zone"] <= b["tdis_kh_per_zone"] + 1e-9
            span = nat["energy_kwh"] - b["energy_kwh"]
            e["tdis_no_worse_than_best_rule"] = bool(tdis_ok)
            e["score"] = round(100.0 * (nat["energy_kwh"] - m["energy_kwh"]) / span, 1) + 0.0 if tdis_ok and span else None
            if not tdis_ok:
                e["score_withheld"] = "tdis worse than the best rule's"
        e["pareto_dominates"] = {r: _dominates(m, tab[r]["mean"]) for r in rules_present if r != c}
        scores[c] = e
    return {"best_rule": best, "best_rule_candidates": [r for r in rules_expected if r != "native"],
            "rules_missing": [r for r in rules_expected if r not in tab], "controllers": scores}


def targets(tab: dict[str, dict], sc: dict, variants: list[str], chosen: list[str] | None = None) -> dict:
    """The issue's offline targets on one period, for each product variant and for the best of them
    (with a validation hold-out: the best of the variants it chose, ``chosen``)."""
    best = sc["best_rule"]
    out: dict[str, dict] = {}
    if not best or "native" not in tab:
        return {"evaluable": False, "why": "native or a qualifying rule is missing"}
    b, nat = tab[best]["mean"], tab["native"]["mean"]
    rules_present = [r for r in RULES if r in tab]
    for v in variants:
        if v not in tab:
            continue
        m, runs = tab[v]["mean"], tab[v]["runs"]
        checks = {
            "energy_at_least_10pct_below_best_rule": m["energy_kwh"] <= 0.9 * b["energy_kwh"],
            "tdis_no_worse_than_best_rule": m["tdis_kh_per_zone"] <= b["tdis_kh_per_zone"] + 1e-9,
            "zero_safe_airflow_violations": all(r["safe_airflow_violations"] == 0 for r in runs.values()),
            "pareto_dominates_every_rule": all(_dominates(m, tab[r]["mean"]) for r in rules_present),
            "energy_at_least_25pct_below_native": m["energy_kwh"] <= 0.75 * nat["energy_kwh"],
        }
        out[v] = {**{k: bool(x) for k, x in checks.items()}, "met": bool(all(checks.values())),
                  "seeds": len(runs), "energy_vs_best_rule_pct": sc["controllers"][v].get("energy_change_vs_best_rule_pct")}
    product = [v for v in out if v in PRODUCT or v.split("_")[0] in PRODUCT]
    if chosen is not None:  # chosen on the validation periods: the evaluation only reports them
        product = [v for v in product if v in chosen]
    if product:
        pick = min(product, key=lambda v: (not out[v]["met"], tab[v]["mean"]["energy_kwh"]))
        out["best_of_bcm_rubicon"] = {"variant": pick, "met": out[pick]["met"],
                                      "chosen_on": "validation" if chosen is not None else "this period"}
    return {"evaluable": True, "best_rule": best, **out}


def _algo(v: str, args) -> str:
    return args.variant_specs[v][0]


def selection(tabs: dict, args) -> dict:
    """Per product algorithm, the variant chosen on the validation periods (never on the evaluation):
    the lowest validation energy among its variants whose validation tdis is no worse than the site
    rule's; when none is, the lowest validation tdis. Means over seeds."""
    tab = tabs.get(VALIDATION, {})
    rule = tab.get(args.site_rule, {}).get("mean")
    out: dict = {}
    for algo in PRODUCT:
        cands = [v for v in args.variants if _algo(v, args) == algo]
        if not cands:
            continue
        if rule is None or not all(v in tab for v in cands):
            out[algo] = {"picked": None, "why": "validation runs missing", "candidates": cands}
            continue
        ok = [v for v in cands if tab[v]["mean"]["tdis_kh_per_zone"] <= rule["tdis_kh_per_zone"] + 1e-9]
        pick = (min(ok, key=lambda v: tab[v]["mean"]["energy_kwh"]) if ok
                else min(cands, key=lambda v: tab[v]["mean"]["tdis_kh_per_zone"]))
        out[algo] = {"picked": pick, "by": "lowest energy at tdis <= the site rule's" if ok else
                     "none at the site rule's tdis: the lowest tdis", "candidates": cands,
                     "site_rule": args.site_rule, "site_rule_validation": {k: rule[k] for k in ("energy_kwh", "tdis_kh_per_zone")},
                     "validation": {v: {k: tab[v]["mean"][k] for k in ("energy_kwh", "tdis_kh_per_zone")} for v in cands}}
    return out


def summarize(results: dict[str, dict], args, jobs: dict[str, Job]) -> dict:
    tabs = tables(results, args, jobs)
    scores = {p: score_table(t, args.rules) for p, t in tabs.items() if p != VALIDATION}
    picked = selection(tabs, args) if args.validate_periods else {}
    chosen = [s["picked"] for s in picked.values() if s.get("picked")] or None
    tgt = {p: targets(tabs[p], scores[p], args.variants, chosen) for p in tabs if p != VALIDATION}
    return {"results": tabs, "scores": scores, "selection": picked, "targets": tgt}


# ---------------------------------------------------------------------------- plot

def plot(summary: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tabs = summary["results"]
    names = [p for p in ("year", "summer", "winter", "both_fortnights", VALIDATION) if p in tabs] or ["none"]
    fig, axes = plt.subplots(1, len(names), figsize=(5.2 * len(names), 4.4), squeeze=False)
    for ax, p in zip(axes.flat, names):
        for c, row in tabs.get(p, {}).items():
            m, s = row["mean"], row["std"]
            rule = c in RULES
            ax.errorbar(m["energy_kwh"] / 1000.0, m["tdis_kh_per_zone"], xerr=s["energy_kwh"] / 1000.0,
                        yerr=s["tdis_kh_per_zone"], fmt="s" if rule else "o", ms=6, capsize=3,
                        color="tab:gray" if rule else None, zorder=3)
            label = c if rule else f"{c} (n={row['n']})"
            ax.annotate(label, (m["energy_kwh"] / 1000.0, m["tdis_kh_per_zone"]), fontsize=8, xytext=(4, 3),
                        textcoords="offset points")
        best = summary["scores"].get(p, {}).get("best_rule")
        ax.set_xlabel("HVAC electricity + gas [MWh]")
        ax.set_ylabel("tdis [K.h / zone]")
        where = "Chicago, held out of training" if p == VALIDATION else "Champaign, unseen"
        ax.set_title(f"{p} ({where}){' - best rule ' + best if best else ''}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle("offline protocol: trained on Chicago (native year + exploration weeks); squares = rules, "
                 "circles = learned (mean ± std over seeds)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + f".{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
    return str(path)


# ---------------------------------------------------------------------------- main

def _date(p) -> str:
    m, d, n = p
    return f"2017-{m:02d}-{d:02d} + {n:g} d"


def _period(text: str) -> tuple[int, int, float]:
    try:
        date, days = text.split(":")
        m, d = date.split("-")
        return int(m), int(d), float(days)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a period is M-D:DAYS (e.g. 1-9:7), got {text!r}") from None


def _variant(text: str) -> tuple[str, tuple[str, dict]]:
    try:
        name, rest = text.split("=", 1)
        algo, _, kw = rest.partition(":")
        kwargs = json.loads(kw) if kw else {}
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--variant wants NAME=ALGO[:JSON kwargs], got {text!r} ({e})") from None
    allowed = _train_kwargs()
    if not name or not isinstance(kwargs, dict) or set(kwargs) - allowed:
        raise argparse.ArgumentTypeError(f"--variant {text!r}: kwargs are among {sorted(allowed)}")
    if "policy_months" in kwargs:
        from service.site import SiteSection

        try:
            SiteSection(name="-", policy_months=kwargs["policy_months"])
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"--variant {text!r}: {e}") from None
    return name, (algo, kwargs)


def _train_kwargs() -> set[str]:
    """The keyword arguments of policies.rl.train.train a variant may set (e.g. ``residual_base`` where
    that build has it), plus ``steps`` and the band weights (``BAND_KWARGS``: the reward's band
    term, :func:`band_relabelled`); the benchmark sets the rest (data, seed, output, evaluation)."""
    import inspect

    from policies.rl import train as train_mod

    params = set(inspect.signature(train_mod.train).parameters)
    return ((params - {"algo", "dataset", "seed", "out_dir", "eval_fn", "eval_every", "log_every", "progress"})
            | {"steps", *BAND_KWARGS, *EVAL_KWARGS})  # band weights: job_train relabels; EVAL_KWARGS: the runs


# A variant's serving settings (not training's): ``policy_months`` = service.site's [site] policy_months
# in its runs. A variant that differs from another only by these runs that one's trained bundles.
EVAL_KWARGS = ("policy_months",)


def split_serving(kw: dict) -> tuple[dict, dict]:
    """A variant's keyword arguments as (training's, serving's: EVAL_KWARGS)."""
    return ({k: x for k, x in kw.items() if k not in EVAL_KWARGS}, {k: x for k, x in kw.items() if k in EVAL_KWARGS})


def training_variant(args, v: str) -> str:
    """The variant whose training ``v`` serves: the first of ``--variants`` with the same algorithm
    and training keyword arguments (``v`` itself unless it differs from one only in EVAL_KWARGS)."""
    algo, kw = args.variant_specs[v]
    own = split_serving(kw)[0]
    return next((u for u in args.variants
                 if args.variant_specs[u][0] == algo and split_serving(args.variant_specs[u][1])[0] == own), v)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default="-", help="write the result JSON here (also printed at the end)")
    ap.add_argument("--png", type=Path, default=None, help="PNG path (default: next to --json)")
    ap.add_argument("--quick", action="store_true",
                    help="2 native days + 1 explore day, 1-day fortnights, no year, bcm/rubicon/bc, 300 steps, 2 seeds")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes for independent jobs")
    ap.add_argument("--train-period", type=_period, default=None, help="native history M-D:DAYS (default 1-1:365)")
    ap.add_argument("--explore-periods", default=None, help=f"comma list of M-D:DAYS (default {EXPLORE_PERIODS})")
    ap.add_argument("--hold-ticks", type=int, default=4, help="ticks each exploration step is held")
    ap.add_argument("--explore-span", default="1,1", metavar="SETPOINT_K,DEADBAND_K",
                    help="largest move of the rule's centre and deadband by the exploration (K, each in (0, 3])")
    ap.add_argument("--validate-periods", default="",
                    help="comma list of M-D:DAYS on Chicago held out of training; variants are chosen on them")
    ap.add_argument("--year-for", choices=("all", "selected"), default="all",
                    help="selected: the 'year' period only for the variants chosen on --validate-periods (run after them)")
    ap.add_argument("--periods", default=None, help="evaluation periods among year,summer,winter (default all)")
    ap.add_argument("--days", type=float, default=None, help="days of each fortnight loop (default 14)")
    ap.add_argument("--year-days", type=float, default=None, help="days of the 'year' loop (default 365)")
    ap.add_argument("--chunk-days", type=float, default=91.0,
                    help="longer periods (the native year, the evaluation year) run as chunks of this many days")
    ap.add_argument("--steps", type=int, default=None, help="training steps per variant (default 20000; quick 300)")
    ap.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; quick 0,1)")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the histories and the simulations")
    ap.add_argument("--noise", type=float, default=3.0, help="BehaviourNoise scale of the native history")
    ap.add_argument("--site-rule", default="rbc_min_airflow", choices=("rbc", "rbc_min_airflow", "g36"),
                    help="the rule the site runs while exploring and a policy falls back to")
    ap.add_argument("--alpha", type=float, default=2.0, help="reward: comfort weight")
    ap.add_argument("--beta", type=float, default=0.1, help="reward: energy weight per kW")
    ap.add_argument("--delta", type=float, default=0.01, help="reward: safe-airflow shortfall weight per cfm")
    ap.add_argument("--comfort-term", choices=("band", "abs"), default="band")
    ap.add_argument("--energy-charge", choices=("estimate", "metered_share"), default="estimate",
                    help="reward: P_t is the zones' estimate (eq. 2.1) or the metered HVAC power shared by it "
                         "(policies.reward.RewardConfig.energy_charge)")
    ap.add_argument("--comfort", choices=("gbdt", "iso"), default="gbdt", help="comfort model (state and reward)")
    ap.add_argument("--episode-ends", choices=("none", "comfort"), default="none",
                    help="none: continuing task (terminals off); comfort: the export's comfort terminals")
    ap.add_argument("--ood-percentile", type=float, default=99.0, help="OOD threshold percentile of training scores")
    ap.add_argument("--ood-vae-steps", type=int, default=None, help="steps of the OOD scorer's VAE (default: train's)")
    ap.add_argument("--variants", default=None, help=f"learned variants (default {','.join(VARIANTS)})")
    ap.add_argument("--variant", action="append", type=_variant, default=[],
                    help='add a variant NAME=ALGO[:JSON train kwargs], e.g. bcm_res=bcm:\'{"residual_base": '
                         '"rbc_min_airflow"}\' where train() has a residual mode (repeatable)')
    ap.add_argument("--residual", action="store_true",
                    help="add bcm_res and rubicon_res: the residual action mode, a bounded correction to the site's "
                         "rule (needs a build whose train() has residual_base)")
    ap.add_argument("--rules", default=",".join(RULES), help="rule baselines")
    ap.add_argument("--eval-weather", default=EVAL_WEATHER)
    ap.add_argument("--site", type=Path, default=SITE_FILE)
    ap.add_argument("--no-prime", action="store_true",
                    help="do not prime the VAV-minimum floor (airflow commands below 0.3 then do nothing)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per job")
    ap.add_argument("--workdir", type=Path, default=None, help="cache (default out/bench-control[-quick])")
    args = ap.parse_args(argv)
    q = args.quick
    try:
        sp, db = (float(x) for x in args.explore_span.split(","))
    except ValueError:
        ap.error("--explore-span: two numbers, SETPOINT_K,DEADBAND_K")
    args.explore_spans = {"setpoint_span_c": sp, "deadband_span_c": db}
    args.train_period = args.train_period or ((1, 23, 2.0) if q else (1, 1, 365.0))
    args.explore_periods = [_period(p) for p in (args.explore_periods or ("1-30:1" if q else EXPLORE_PERIODS)).split(",")
                            if p]
    args.validate_periods = [_period(p) for p in args.validate_periods.split(",") if p]
    if args.year_for == "selected" and not args.validate_periods:
        ap.error("--year-for selected needs --validate-periods")
    args.periods = [p for p in (args.periods or ("summer,winter" if q else "year,summer,winter")).split(",") if p]
    args.days = args.days if args.days is not None else (1.0 if q else None)
    args.steps = args.steps if args.steps is not None else (300 if q else 20_000)
    args.seeds = [int(s) for s in (args.seeds or ("0,1" if q else "0,1,2")).split(",") if s]
    if args.residual:
        if "residual_base" not in _train_kwargs():
            ap.error("--residual: this build's policies.rl.train.train has no residual_base (residual action mode)")
        args.variant += [(f"{a}_res", (a, {"residual_base": args.site_rule})) for a in PRODUCT]
    args.variant_specs = {**VARIANTS, **dict(args.variant)}
    # RUBICON regularizes toward the rule the site falls back to (issue #15 item 4), where it is a base
    # rule of policies.rbc (g36 is not one yet: then its default, recorded in the bundle).
    from policies.rbc import BASE_RULES

    algo, kw = args.variant_specs["rubicon"]
    if args.site_rule in BASE_RULES and "base_rule" not in kw.get("hparams", {}):
        args.variant_specs["rubicon"] = (algo, {**kw, "hparams": {**kw.get("hparams", {}), "base_rule": args.site_rule}})
    default_variants = ["bcm", "rubicon", "bc"] if q else list(VARIANTS)
    args.variants = [v for v in (args.variants or ",".join([*default_variants, *dict(args.variant)])).split(",") if v]
    args.rules = [r for r in args.rules.split(",") if r]
    bad = ([v for v in args.variants if v not in args.variant_specs] + [r for r in args.rules if r not in RULES]
           + [p for p in args.periods if p not in PERIODS])
    if bad:
        ap.error(f"unknown variant / rule / period: {bad}")
    if "native" not in args.rules:
        ap.error("native is the baseline: keep it in --rules")
    if args.jobs < 1 or not args.seeds:
        ap.error("--jobs >= 1 and at least one seed")
    args.workdir = args.workdir or ROOT / "out" / ("bench-control-quick" if q else "bench-control")
    return args


def job_settings(args) -> dict:
    """The settings every data and evaluation job is keyed by (and bench_site reads)."""
    return {"site": str(args.site), "alpha": args.alpha, "beta": args.beta, "delta": args.delta,
            "comfort_term": args.comfort_term, "comfort": args.comfort, "prime_vav_minimum": not args.no_prime,
            "site_rule": args.site_rule,
            # only where set: the estimate's jobs keep the keys they had
            **({} if args.energy_charge == "estimate" else {"energy_charge": args.energy_charge})}


def main(argv=None) -> dict:
    args = parse_args(argv)
    argv_list = sys.argv[1:] if argv is None else list(argv)
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    # Datasets and rule runs depend on the simulation code; trainings and policy runs on all of it.
    versions = {"sim": code_version(exclude=("policies/rl",)), "full": code_version()}
    _, comfort_id = _comfort(args.comfort)
    settings = job_settings(args)
    jobs = build_jobs(args, settings, versions, comfort_id)
    selected: list[str] = []
    if args.year_for == "selected":
        selected = chosen_from_checkpoints(args, jobs, work)
        jobs = build_jobs(args, settings, versions, comfort_id, selected)
    png = args.png or (Path(args.json).with_suffix(".png") if args.json != "-" else work / "control.png")
    t0 = time.perf_counter()
    state: dict = {}

    def report(sched: Scheduler) -> dict:
        done = sched.done
        evals = {n: r for n, r in done.items() if n.startswith("eval:")}
        summary = summarize(evals, args, sched.jobs)
        missing = [n for n in sched.jobs if n not in done]
        data = {n: {k: v for k, v in r.items() if k != "spec"} for n, r in done.items() if n.startswith("data:")}
        trained = {n: r for n, r in done.items() if n.startswith("train:")}
        out = {
            "benchmark": "bench/control.py",
            "protocol": "offline (issue #15 item 5)",
            "complete": not missing and not sched.failed,
            "missing": missing,
            "failed": sched.failed,
            "jobs_finished": f"{len(done)}/{len(sched.jobs)}",
            "argv": argv_list,
            "git": commit,
            "code_version": versions,
            "code_version_covers": {"sim": [p for p in SIM_CODE] + ["(without policies/rl)"], "full": list(SIM_CODE)},
            "comfort_model": comfort_id,
            "seeds": {"training": args.seeds, "evaluation_simulations": args.data_seed,
                      "native_history_chunks": [j.spec["seed"] for j in sched.jobs.values()
                                                if j.spec.get("source") == "native"],
                      "exploration": [j.spec["seed"] for j in sched.jobs.values() if j.spec.get("source") == "explore"]},
            "settings": {**settings, "quick": args.quick, "jobs": args.jobs, "steps": args.steps,
                         "noise": args.noise, "episode_ends": args.episode_ends, "ood_percentile": args.ood_percentile,
                         "ood_vae_steps": args.ood_vae_steps, "hold_ticks": args.hold_ticks, "explore_spans": args.explore_spans,
                         "train_weather": TRAIN_WEATHER, "eval_weather": args.eval_weather,
                         "sizing_weather": TRAIN_WEATHER,
                         "train_period": _date(args.train_period),
                         "train_chunks": [_date(j.spec["period"]) for j in sched.jobs.values()
                                          if j.spec.get("source") == "native"],
                         "explore_periods": [_date(p) for p in args.explore_periods],
                         "validate_periods": [_date(p) for p in args.validate_periods],
                         "year_for": args.year_for,
                         "eval_periods": {p: [_date(j.spec["period"]) for j in sched.jobs.values()
                                              if j.name.startswith(f"eval:{p}:native")] for p in args.periods},
                         "chunk_days": args.chunk_days,
                         "variants": {v: {"algo": args.variant_specs[v][0], "kwargs": args.variant_specs[v][1],
                                          "product": v in PRODUCT} for v in args.variants},
                         "rules": args.rules, "torch_threads": args.threads},
            "data": {"sources": {n: {"transitions": r.get("dataset", {}).get("transitions"),
                                     "decisions_by_source": r.get("kpis", {}).get("decisions_by_source"),
                                     "generation_wall_s": r.get("generation_wall_s"), "kpis": r.get("kpis")}
                                 for n, r in data.items() if n != "data:train"},
                     "training": data.get("data:train")},
            "training": trained,
            **summary,
            "timings_s": {"this_call": round(time.perf_counter() - t0, 1), "jobs_this_call": dict(sched.wall)},
        }
        out["png"] = plot(summary, png)
        text = json.dumps(out, indent=2, default=str)
        if args.json and args.json != "-":
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(args.json).with_name(Path(args.json).name + f".{os.getpid()}.tmp")
            tmp.write_text(text + "\n")
            os.replace(tmp, args.json)
        state["out"] = out
        return out

    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    sched = Scheduler(jobs, work, args.jobs, report, log=log)
    sched.run()
    while args.year_for == "selected":  # pass 2: the year for the variants the validation chose
        now = chosen_from_checkpoints(args, jobs, work)
        if now == selected:
            break
        selected = now
        log(f"[{time.strftime('%H:%M:%S')}] chosen on validation: {selected}; their year runs next")
        jobs = build_jobs(args, settings, versions, comfort_id, selected)
        sched = Scheduler(jobs, work, args.jobs, report, log=log)
        sched.run()
    out = report(sched)
    print(json.dumps(out, indent=2, default=str))
    return out


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
