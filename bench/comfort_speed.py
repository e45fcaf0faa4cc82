#!/usr/bin/env python
"""Comfort-model predict speed: 10,000 random zones, GBDT vs ISO PMV.

    python bench/comfort_speed.py [--json [FILE]] [--zones 10000] [--repeats 30] [--model-dir DIR]

Inputs are drawn uniformly over the guard's range (ta 10-35 degC, tr = ta +- 2, rh 0-100 %,
vel 0-1 m/s, met 0.8-2, clo 0.3-1.5). Reports the median (and min) wall time of ``predict``
over the repeats, after 3 warm-up calls, for the GBDT (one OpenMP thread, the service
default, and all threads) and for ISO PMV, and the ratio GBDT/ISO. The GBDT artifact is read
from ``--model-dir``/comfort (trained there first if absent; default a temporary directory).
Prints JSON to stdout with ``--json``, or writes it to FILE with ``--json FILE``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.comfort import IsoPmvComfort  # noqa: E402
from policies.comfort_gbdt import ensure_default_artifact, load_comfort_model  # noqa: E402


def _time(fn, repeats: int) -> dict[str, float]:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_ms": 1000 * statistics.median(ts), "min_ms": 1000 * min(ts)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE")
    ap.add_argument("--zones", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--model-dir", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    n = args.zones
    ta = rng.uniform(10, 35, n)
    x = dict(ta_c=ta, tr_c=ta + rng.uniform(-2, 2, n), vel_m_s=rng.uniform(0, 1, n),
             rh_pct=rng.uniform(0, 100, n), met=rng.uniform(0.8, 2, n), clo=rng.uniform(0.3, 1.5, n))

    with tempfile.TemporaryDirectory() as tmp:
        model_dir = args.model_dir or Path(tmp)
        gbdt = load_comfort_model(ensure_default_artifact(model_dir, cv_folds=0))
        iso = IsoPmvComfort()
        assert np.isfinite(gbdt.predict(**x)).all()
        gbdt.n_threads = 1
        g1 = _time(lambda: gbdt.predict(**x), args.repeats)
        gbdt.n_threads = None
        gall = _time(lambda: gbdt.predict(**x), args.repeats)
        gbdt.n_threads = 1
        iso_t = _time(lambda: iso.predict(**x), args.repeats)
        hp = gbdt.metadata["hyperparameters"]

    out = {
        "zones": n,
        "repeats": args.repeats,
        "cpu_count": os.cpu_count(),
        "loadavg_1m": os.getloadavg()[0],
        "gbdt": {**g1, "n_threads": 1, "max_iter": hp.get("max_iter"),
                 "max_leaf_nodes": hp.get("max_leaf_nodes")},
        "gbdt_all_threads": {**gall, "n_threads": None},
        "iso_pmv": iso_t,
        "ratio_gbdt_to_iso": g1["median_ms"] / iso_t["median_ms"],
        "target_ms": 20.0,
        "gbdt_meets_target": g1["median_ms"] <= 20.0,
    }
    text = json.dumps(out, indent=2)
    if args.json in (None, "-"):
        print(text)
    else:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
