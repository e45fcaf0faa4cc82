"""The golden run: a stored 2-day simulated EnergyPlus run of the example site, as rows.

What it runs (everything seeded; EnergyPlus is deterministic):

* the example site (``sites/medium-office-chicago.toml``), 2 days from 1 January (a Sunday and a
  Monday) at 9-minute ticks = 320 ticks, ISO PMV comfort (no trained comfort model needed);
* with one operator override (zone ``perim_bot_1``, 24.0 degC, airflow left to the controller,
  Monday 2017-01-02 09:00-12:00 simulated time) stored before the run;
* with degraded readings injected by the site's own fault injection
  (``[adapter.options.fault_injection]``, :data:`FAULTS`): one impossible temperature jump in
  one zone, seeded;
* twice: controller ``rbc`` (killed after :data:`RBC_STOP_AFTER` ticks and resumed by name, so
  the replay of a stored run is part of it), and controller ``policy:tests/golden/bundle`` (a
  tiny BCQ bundle trained on the rbc run's transitions; committed, so the run does not depend
  on training).

Each run goes to a fresh SQLite store; the rows of its ``ticks`` (less the wall-clock columns),
``observations`` (validity, degraded reason, comfort, power estimate), ``decisions`` (source, clamps, proposed and guarded setpoints, written) and
``transitions`` tables are the fixture ``tests/golden/golden_runs.json.gz``. Floats are kept as
Python writes them (``repr``: exact round trip), so the test compares row for row, exactly.

Regenerate (only when behaviour is *meant* to change, and say so in the commit)::

    PYTHONPATH=$PWD python tests/golden/make_golden.py            # fixture only
    PYTHONPATH=$PWD python tests/golden/make_golden.py --bundle   # retrain the bundle first
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
import tempfile
from datetime import datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SITE_FILE = REPO / "sites" / "medium-office-chicago.toml"
BUNDLE_DIR = HERE / "bundle"
FIXTURE = HERE / "golden_runs.json.gz"

DAYS = 2
SEED = 0
RBC_STOP_AFTER = 100
# jump_prob and seed chosen so that exactly one jump lands in the 320 reads (Monday 08:42, one zone; the draws of the writes count too).
FAULTS = {"seed": 9, "jump_prob": 0.004}
OVERRIDE = dict(zone_id="perim_bot_1", zone_temp_setpoint_c=24.0, deadband_c=None, supply_airflow_setpoint_cfm=None,
                starts_at=datetime(2017, 1, 2, 9, 0), expires_at=datetime(2017, 1, 2, 12, 0),
                created_at=datetime(2017, 1, 1, 0, 0), reason="golden run: operator override", created_by="golden")
BUNDLE_SEED = 0
BUNDLE_STEPS = 300
# The bundle's OOD threshold: this percentile of its training states' scores. The policy runs on
# the days it was trained on, so at the product's 99th percentile no state of the 2 days need be
# out of distribution; at the 95th some are, and the fixture holds the fallback path too.
BUNDLE_OOD_PERCENTILE = 95.0

# Columns that are wall-clock or row ids, not behaviour.
SKIP = {"id", "site_id", "started_at", "duration_s", "created_at"}
TABLES = ("ticks", "observations", "decisions", "transitions")
# The readings themselves are in every transition's state vector; of the observations keep what
# the tick decided about them.
KEEP = {"observations": {"tick_time", "zone_id", "valid", "degraded_reason", "comfort_index", "iso_pmv",
                         "power_estimate_w"}}


def golden_site():
    from adapters.factory import with_adapter_options
    from service.site import load_site

    return with_adapter_options(load_site(SITE_FILE), fault_injection=dict(FAULTS))


def _value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)  # JSON has no NaN; keep it distinguishable from None
    if isinstance(v, datetime):
        return v.isoformat()
    if isinstance(v, (list, tuple)):
        return [_value(x) for x in v]
    return v


def dump_rows(db_path: Path) -> dict[str, list[dict]]:
    """Every behaviour row of the store, in a stable order."""
    from sqlalchemy import MetaData, create_engine, select

    engine = create_engine(f"sqlite:///{db_path}")
    meta = MetaData()
    meta.reflect(engine, only=TABLES)
    out: dict[str, list[dict]] = {}
    with engine.connect() as c:
        for name in TABLES:
            t = meta.tables[name]
            keep = KEEP.get(name)
            cols = [col for col in t.columns if col.name not in SKIP and (keep is None or col.name in keep)]
            order = [t.c.tick_time] + ([t.c.zone_id] if "zone_id" in t.c else [])
            rows = []
            for r in c.execute(select(*cols).order_by(*order)):
                d = dict(r._mapping)
                for k, v in d.items():
                    if isinstance(v, str) and k in ("clamps", "state", "next_state", "action", "action_raw"):
                        v = json.loads(v)
                    d[k] = _value(v)
                rows.append(d)
            out[name] = rows
    engine.dispose()
    return out


def run_one(controller: str, db_path: Path, *, stop_after: int | None = None) -> dict[str, list[dict]]:
    """One golden run into a fresh SQLite store; returns its rows."""
    from policies.comfort import IsoPmvComfort
    from service.sim.simulate import Controller, run_simulation
    from service.store.db import Store
    from service.store.models import Override

    site = golden_site()
    ctl = Controller.parse(controller)
    store = Store(f"sqlite:///{db_path}")
    store.upgrade()
    try:
        site_id = store.ensure_site(site, controller=str(ctl), name="golden", now=datetime(2017, 1, 1))
        with store.sessions.begin() as s:
            s.add(Override(site_id=site_id, **OVERRIDE))
        kw = dict(days=DAYS, store=store, run_name="golden", seed=SEED, comfort=IsoPmvComfort())
        if stop_after is not None:  # a run stopped part-way, then resumed by name
            run_simulation(site, ctl, stop_after_ticks=stop_after, **kw)
        run_simulation(site, ctl, **kw)
    finally:
        store.close()
    return dump_rows(db_path)


def golden_runs(workdir: Path) -> dict[str, dict[str, list[dict]]]:
    return {
        "rbc": run_one("rbc", workdir / "rbc.db", stop_after=RBC_STOP_AFTER),
        "policy": run_one(f"policy:{BUNDLE_DIR}", workdir / "policy.db"),
    }


def train_bundle(workdir: Path) -> None:
    """A tiny BCQ bundle trained on the rbc golden run's transitions (deterministic, CPU)."""
    import shutil

    import torch

    from policies.rl import train as train_mod
    from policies.rl.train import train
    from service.learning.export import export_dataset
    from service.store.db import Store

    torch.set_num_threads(1)
    db = workdir / "train.db"
    run_one("rbc", db)
    store = Store(f"sqlite:///{db}")
    export_dataset(store, workdir / "rbc.npz")
    store.close()
    out = workdir / "bundle"
    train_mod.OOD_PERCENTILE, product = BUNDLE_OOD_PERCENTILE, train_mod.OOD_PERCENTILE
    try:
        train("bcq", workdir / "rbc.npz", steps=BUNDLE_STEPS, seed=BUNDLE_SEED, out_dir=out, progress=False,
              hparams={"hidden": (32, 32), "vae_hidden": (32, 32)})
    finally:
        train_mod.OOD_PERCENTILE = product
    if BUNDLE_DIR.exists():
        shutil.rmtree(BUNDLE_DIR)
    BUNDLE_DIR.mkdir()
    for f in sorted(out.iterdir()):  # the manifest lists (and hashes) every file
        (BUNDLE_DIR / f.name).write_bytes(f.read_bytes())


def write_fixture(runs: dict, path: Path = FIXTURE) -> None:
    text = json.dumps(runs, separators=(",", ":"), sort_keys=True)
    with gzip.GzipFile(path, "wb", mtime=0) as fh:
        fh.write(text.encode())


def read_fixture(path: Path = FIXTURE) -> dict:
    with gzip.open(path, "rb") as fh:
        return json.loads(fh.read().decode())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", action="store_true", help="retrain tests/golden/bundle first")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        if args.bundle:
            train_bundle(Path(tmp))
        runs = golden_runs(Path(tmp))
    write_fixture(runs)
    for name, tables in runs.items():
        srcs: dict[str, int] = {}
        for d in tables["decisions"]:
            srcs[d["source"]] = srcs.get(d["source"], 0) + 1
        degraded = sum(1 for o in tables["observations"] if not o["valid"])
        print(name, {t: len(r) for t, r in tables.items()}, "sources", srcs, "degraded", degraded)
    print("wrote", FIXTURE, FIXTURE.stat().st_size, "bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
