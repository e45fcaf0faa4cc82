"""Scale of one tick: the validate -> comfort -> decide (policy) -> guard -> spool -> persist path
for 1,000 and 10,000 zones on synthetic readings, with a policy bundle in use.

    python bench/tick_scale.py --json out/tick_scale.json [--zones 1000 10000] [--ticks 20]
        [--store postgresql|sqlite] [--bundle DIR]

Prints JSON: per zone count, per-tick latency median/p99 (s), peak traced memory and RSS, and
the median time of each phase; plus the ratio of the policy path to the RBC-only path run in the
same process, and of the 10,000-zone median to the 0.5 s goal (issue #16). Writes a PNG of the phases.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.provenance import emit  # noqa: E402
from bench.synthetic import SyntheticBuilding, synthetic_site  # noqa: E402
from policies.comfort import IsoPmvComfort  # noqa: E402
from service.gc_pause import collector_paused  # noqa: E402
from service.loop import ControlLoop  # noqa: E402
from service.metrics import Metrics  # noqa: E402
from service.store.persist import SpoolPersister  # noqa: E402
from service.store.spool import Spool  # noqa: E402
from service.store.db import Store  # noqa: E402

# REGULA_BENCH_PG_URL: a database of its own (the default, `test`, is shared with whatever else runs there)
PG_URL = os.environ.get("REGULA_BENCH_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
GOAL_S_AT_10000 = 0.5  # issue #16 item 2: a 10,000-zone tick <= 0.5 s (was 1 s before)


def _git_commit() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def tiny_bundle(out: Path, seed: int = 0) -> Path:
    """A real TD3+BC bundle (default network sizes) trained briefly on synthetic transitions."""
    from policies.features import ACTION_DIM, STATE_DIM, FeatureSpec
    from policies.rl.train import train

    from service.sim.behaviour import BehaviourNoise

    rng = np.random.default_rng(seed)
    site = synthetic_site(64)
    b = SyntheticBuilding(site, seed)
    # Operator-style random episodes make the logged setpoints vary, as in a real history.
    loop = ControlLoop(site, b, None, comfort=IsoPmvComfort(), controller="native",
                       behaviour=BehaviourNoise(seed=seed, profile="random"))
    states = []
    for _ in range(60):
        loop.tick()
        states.append(np.array([p.state for p in loop.transitions.pending.values()]))
    obs = np.concatenate(states[:-1]).astype(np.float32)
    nxt = np.concatenate(states[1:]).astype(np.float32)
    n = len(obs)
    data = dict(observations=obs, actions=rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
                rewards=rng.normal(-1, 0.1, n).astype(np.float32), next_observations=nxt,
                terminals=np.zeros(n, bool), spec=json.dumps(FeatureSpec().to_dict()))
    assert obs.shape[1] == STATE_DIM
    return train("td3bc", data, steps=200, seed=seed, out_dir=out, progress=False, ood_vae_steps=200)


def run(n_zones: int, ticks: int, url: str, bundle, workdir: Path, label: str) -> dict:
    site = synthetic_site(n_zones, name=f"bench-{label}-{n_zones}-{time.time_ns()}")
    store = Store(url)
    store.upgrade()
    sid = store.ensure_site(site, controller="auto")
    metrics = Metrics()
    spool = Spool(workdir / f"spool-{label}-{n_zones}.jsonl")
    persister = SpoolPersister(store, spool, metrics, lambda: sid)
    loop = ControlLoop(site, SyntheticBuilding(site), store, site_id=sid, comfort=IsoPmvComfort(), controller="auto",
                       policies=(lambda g: bundle) if bundle is not None else None, persister=persister, metrics=metrics)
    loop.tick()  # warm-up (first tick seeds the guard, no transitions yet)
    durations, phases = [], {}
    for _ in range(ticks):
        t0 = time.perf_counter()
        with collector_paused():  # as the daemon ticks
            rep = loop.tick()
        durations.append(time.perf_counter() - t0)
        for k, v in rep.timings.items():
            phases.setdefault(k, []).append(v)
    # Memory in one more tick of its own: tracemalloc slows allocation-heavy code several-fold.
    tracemalloc.start()
    loop.tick()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    sources = {}
    for o in rep.outcomes:
        sources[o.source] = sources.get(o.source, 0) + 1
    spool.close()
    store.close()
    d = sorted(durations)
    return {
        "zones": n_zones, "ticks": ticks, "store": url.split(":")[0],
        "median_s": round(statistics.median(d), 4), "p99_s": round(d[min(len(d) - 1, int(0.99 * len(d)))], 4),
        "peak_traced_mb_per_tick": round(peak / 2**20, 1), "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "phases_median_s": {k: round(statistics.median(v), 4) for k, v in phases.items()},
        "decisions_last_tick": sources,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zones", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--store", choices=["postgresql", "sqlite"], default="postgresql")
    ap.add_argument("--bundle", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args()

    import torch
    from rich.progress import Progress

    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="regula-tick-scale-"))
    url = PG_URL if args.store == "postgresql" else f"sqlite:///{work / 'bench.db'}"
    from policies.rl.bundle import load_bundle

    bundle = load_bundle(args.bundle if args.bundle else tiny_bundle(work / "bundle"))
    results = []
    with Progress() as prog:
        task = prog.add_task("tick scale", total=2 * len(args.zones))
        for n in args.zones:
            for label, b in (("rbc", None), ("policy", bundle)):
                r = run(n, args.ticks, url, b, work, label)
                r["path"] = label
                results.append(r)
                prog.advance(task)
    by = {(r["path"], r["zones"]): r for r in results}
    summary = {
        "argv": sys.argv[1:], "git_commit": _git_commit(), "synthetic_building_seed": 0,
        "bundle": str(args.bundle) if args.bundle else "tiny_bundle(seed=0)",
        "results": results,
        "policy_vs_rbc_ratio": {n: round(by[("policy", n)]["median_s"] / by[("rbc", n)]["median_s"], 3) for n in args.zones},
        "goal_s_at_10000": GOAL_S_AT_10000,
    }
    if ("policy", 10000) in by:
        summary["ratio_to_goal_10000"] = round(by[("policy", 10000)]["median_s"] / GOAL_S_AT_10000, 3)
    emit(summary, args.json)
    png = args.png or (args.json.with_suffix(".png") if args.json else work / "tick_scale.png")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [f"{r['path']}\n{r['zones']} zones" for r in results]
    bottom = np.zeros(len(results))
    for phase in results[0]["phases_median_s"]:
        vals = np.array([r["phases_median_s"].get(phase, 0.0) for r in results])
        ax.bar(labels, vals, bottom=bottom, label=phase)
        bottom += vals
    ax.axhline(GOAL_S_AT_10000, color="red", ls="--", lw=1, label="goal (10k zones)")
    ax.set_ylabel("median seconds per tick")
    ax.set_title(f"Tick phases ({args.store})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    print(f"wrote {png}", file=sys.stderr)


if __name__ == "__main__":
    main()
