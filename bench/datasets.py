"""Shared by the benchmarks: a short cache key, and a dataset generated on the simulated office
through the service's own path (closed loop -> replay store -> export), cached by its spec."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


def cache_key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def simulated_dataset(site, controller, *, days: float, seed: int, start: tuple[int, int], behaviour,
                      spec: dict, prefix: str, run_name: str, work: Path, comfort, kpi_keys: Iterable[str],
                      weather: str | None = None, on_tick: Callable | None = None) -> tuple[Path, dict]:
    """``<work>/data/<prefix>-<key(spec)>.npz`` and its ``.json`` metadata; generated when missing.
    ``controller``: a spec for ``Controller.parse`` or a ``Controller`` (e.g. ``Controller.explore()``)."""
    from service.learning.export import export_dataset
    from service.sim.simulate import Controller, run_simulation
    from service.store.db import Store

    d = work / "data"
    d.mkdir(parents=True, exist_ok=True)
    out = d / f"{prefix}-{cache_key(spec)}.npz"
    meta_path = out.with_suffix(".json")
    if out.is_file() and meta_path.is_file():
        return out, json.loads(meta_path.read_text())
    db = out.with_suffix(f".{os.getpid()}.db")  # a process of its own: parallel workers never share one
    db.unlink(missing_ok=True)
    store = Store(f"sqlite:///{db}")
    store.upgrade()
    t0 = time.perf_counter()
    ctl = Controller.parse(controller) if isinstance(controller, str) else controller
    kpis = run_simulation(site, ctl, days=days, store=store, run_name=run_name, weather=weather,
                          start_month=start[0], start_day=start[1], seed=seed, comfort=comfort, behaviour=behaviour,
                          on_tick=on_tick)
    gen_s = time.perf_counter() - t0
    # with the site: the export also holds the site's fallback rules' actions (residual training)
    tmp = out.with_name(out.name + f".{os.getpid()}.tmp.npz")
    info = export_dataset(store, tmp, site_id=store.site_id(run_name), site=site)
    store.close()
    db.unlink(missing_ok=True)
    os.replace(tmp, out)  # atomic: an interrupted run never leaves a truncated dataset
    info["path"] = str(out)
    meta = {"spec": spec, "dataset": info, "generation_wall_s": round(gen_s, 1),
            "kpis": {k: kpis.get(k) for k in kpi_keys if k in kpis}}
    tmp_meta = meta_path.with_name(meta_path.name + f".{os.getpid()}.tmp")
    tmp_meta.write_text(json.dumps(meta, indent=2, default=str))
    os.replace(tmp_meta, meta_path)
    return out, meta
