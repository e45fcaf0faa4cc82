"""Fleet ingest: K concurrent writer processes, each one site's tick batches, into one PostgreSQL
through the store's real write path (``Store.write_tick``: one transaction per tick, INSERT ... ON
CONFLICT below 200 rows a table, COPY above), on the partitioned schema (migration 0004).

    python bench/fleet_ingest.py [--writers 1 4 16 64] [--ticks 30] [--zones-min 15 --zones-max 500]
        [--seed 0] [--rows columns|dicts] [--revision head] [--history-ticks 0]
        [--json docs/bench/fleet_ingest.json] [--png ...] [--quick]

Rows are the control loop's own: one tick of a synthetic 500-zone building run through
``ControlLoop`` (RBC, ISO PMV) gives the observation, decision and transition rows; each writer takes
a site of its own with a zone count drawn log-uniformly in [zones-min, zones-max] (seeded) and
writes ``--ticks`` consecutive ticks of it, each tick's tables as the loop hands them to the store:
``ColumnRows`` (service.store.columns), the vector columns with the loop's arrays (``--rows dicts``:
one dict per row instead, the store's other path and this bench's before session 10). Batches are
built before a start barrier; the clock runs from the barrier to the last writer's last commit.
Every K runs in a fresh database; ``--history-ticks`` ticks of each site go in first, untimed (a
running store's indexes hold months of rows: what an insert costs depends on them).

Prints JSON: per K, rows/s (all four tables), ticks/s, p50/p99 tick persist time, the CPU seconds
of the writers and of their PostgreSQL backends (where the server is local: /proc) and rows per
CPU-second, the machine's load average, and the ratio of rows/s to K = 1 run in the same process
and to the 150k rows/s goal. Writes a PNG.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
import uuid
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.provenance import commit_label  # noqa: E402
from service.store.columns import ColumnRows, column  # noqa: E402
from service.store.db import Store, TickBatch  # noqa: E402

ADMIN_URL = os.environ.get("REGULA_BENCH_PG_ADMIN_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
GOAL_ROWS_PER_S = 150_000
TICK = timedelta(minutes=9)
T0 = datetime(2026, 1, 5, 0, 0)


class _Capture:
    """A persister that keeps the loop's batches (nothing is written anywhere)."""

    def __init__(self):
        self.batches: list[TickBatch] = []

    def begin(self, batch):
        self.batches.append(batch)

    def confirm(self, tick_time, written, failed, **ahus):
        pass

    def commit(self, batch):
        pass


def template_rows(n_zones: int, seed: int) -> TickBatch:
    """The rows one tick of the real control loop writes for ``n_zones`` zones."""
    from bench.synthetic import SyntheticBuilding, synthetic_site
    from policies.comfort import IsoPmvComfort
    from service.loop import ControlLoop

    site = synthetic_site(n_zones, name="template")
    cap = _Capture()
    loop = ControlLoop(site, SyntheticBuilding(site, seed), None, site_id=0, comfort=IsoPmvComfort(),
                       controller="auto", persister=cap)
    loop.tick()
    loop.tick()  # the second tick carries transitions
    batch = cap.batches[-1]
    assert len(batch.observations) == len(batch.decisions) == len(batch.transitions) == n_zones, \
        "the template tick must carry one row per zone in each table"
    return batch


def _zone_columns(rows: ColumnRows, n_zones: int, **set_to) -> ColumnRows:
    """The first ``n_zones`` rows of one of the template's tables as the loop makes them: a
    ColumnRows of their columns (the ``set_to`` columns one value for every row), with the 2-D arrays
    the loop keeps for the vector columns (``keep_array``) cut to those rows too. New lists and
    arrays: a tick's rows are objects of their own (the store keeps JSON texts in them)."""
    cols = {c: [set_to[c]] * n_zones if c in set_to else v[:n_zones] for c, v in rows.columns.items()}
    out = ColumnRows(cols)
    for name in cols:
        arr = rows.array(name)
        if arr is not None:
            out.keep_array(name, arr[:n_zones].copy())
    return out


def site_batches(template: TickBatch, site_id: int, n_zones: int, ticks: int,
                 rows: str = "columns", first: int = 0) -> list[TickBatch]:
    """``ticks`` consecutive ticks of a site with the template's first ``n_zones`` zones, from the
    ``first``-th tick after T0.
    ``rows="columns"``: each table as the daemon's ControlLoop hands it to the store (ColumnRows,
    read column by column, the vectors packed from the loop's arrays); ``"dicts"``: a list of one
    dict per row (the store's path for rows from tests and tools; this bench before session 10)."""
    out = []
    for k in range(first, first + ticks):
        t = T0 + k * TICK
        tick = {**template.tick, "site_id": site_id, "tick_time": t, "seq": k, "started_at": t}
        if rows == "columns":
            out.append(TickBatch(
                tick=tick,
                observations=_zone_columns(template.observations, n_zones, site_id=site_id, tick_time=t),
                decisions=_zone_columns(template.decisions, n_zones, site_id=site_id, tick_time=t),
                transitions=_zone_columns(template.transitions, n_zones, site_id=site_id, tick_time=t - TICK,
                                          next_tick_time=t),
            ))
            continue
        out.append(TickBatch(
            tick=tick,
            observations=[{**r, "site_id": site_id, "tick_time": t} for r in template.observations[:n_zones]],
            decisions=[{**r, "site_id": site_id, "tick_time": t} for r in template.decisions[:n_zones]],
            transitions=[{**r, "site_id": site_id, "tick_time": t - TICK, "next_tick_time": t}
                         for r in template.transitions[:n_zones]],
        ))
    return out


def rows_of(b: TickBatch) -> int:
    return 1 + len(b.observations) + len(b.decisions) + len(b.transitions)


def _backend_cpu_s(pid: int) -> float | None:
    """CPU seconds of a PostgreSQL backend, where the server runs on this machine."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _writer(url: str, site_id: int, batches: list[TickBatch], barrier, results, history: int = 0) -> None:
    from sqlalchemy import text

    store = Store(url)
    # (column(), not transitions[0]: indexing a ColumnRows turns it into dicts for good)
    store.ensure_partitions(site_id, {b.tick["tick_time"] for b in batches}
                            | {t for b in batches if b.transitions for t in column(b.transitions, "tick_time")})
    # The site's history (untimed): the indexes a running store's ticks go into are not empty.
    for b in batches[:history]:
        store.write_tick(b)
    batches = batches[history:]
    store.write_tick(batches[0])  # warm: connection, prepared plans, partition cache
    with store.engine.connect() as c:  # the pool's one connection: the backend every write uses
        pid = c.execute(text("SELECT pg_backend_pid()")).scalar()
    barrier.wait()
    durations = []
    cpu0, srv0 = time.process_time(), _backend_cpu_s(pid)
    for b in batches[1:]:
        t0 = time.perf_counter()
        store.write_tick(b)
        durations.append(time.perf_counter() - t0)
    end = time.monotonic()
    srv1 = _backend_cpu_s(pid)
    # The store read the loop's rows column-wise: none of them was turned into dicts on the way.
    if any(isinstance(rows, ColumnRows) and rows.columns is None
           for b in batches for rows in (b.observations, b.decisions, b.transitions)):
        raise RuntimeError("the store turned a tick's ColumnRows into dicts: not the daemon's write path")
    with store.engine.connect() as c:
        same_backend = pid == c.execute(text("SELECT pg_backend_pid()")).scalar()
    results.put({"site_id": site_id, "durations": durations, "rows": sum(rows_of(b) for b in batches[1:]),
                 "end": end, "client_cpu_s": time.process_time() - cpu0,
                 "server_cpu_s": srv1 - srv0 if srv0 is not None and srv1 is not None and same_backend else None})
    store.close()


def run_k(k: int, template: TickBatch, ticks: int, zones: list[int], example_site, rows: str = "columns",
          revision: str = "head", history: int = 0) -> dict:
    from sqlalchemy import create_engine, text

    admin = create_engine(ADMIN_URL, isolation_level="AUTOCOMMIT")
    name = f"regula_bench_ingest_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    try:
        store = Store(url)
        store.upgrade(revision)
        site_ids = [store.ensure_site(example_site, controller="auto", name=f"site-{i}") for i in range(k)]
        store.close()
        ctx = mp.get_context("fork")
        barrier, results = ctx.Barrier(k + 1), ctx.Queue()
        procs = []
        for i, sid in enumerate(site_ids):
            batches = site_batches(template, sid, zones[i], history + ticks + 1, rows)
            p = ctx.Process(target=_writer, args=(url, sid, batches, barrier, results, history))
            p.start()
            procs.append(p)
        barrier.wait(timeout=600)
        start = time.monotonic()
        out = [results.get(timeout=1800) for _ in procs]
        for p in procs:
            p.join()
            if p.exitcode != 0:
                raise RuntimeError(f"a writer failed (exit {p.exitcode})")
        wall = max(r["end"] for r in out) - start
        durations = sorted(d for r in out for d in r["durations"])
        rows = sum(r["rows"] for r in out)
        client_cpu = sum(r["client_cpu_s"] for r in out)
        server_cpu = None if any(r["server_cpu_s"] is None for r in out) else sum(r["server_cpu_s"] for r in out)
        # Everything written is there, once.
        with create_engine(url).connect() as c:
            stored = sum(c.execute(text(f"SELECT count(*) FROM {t}")).scalar()
                         for t in ("ticks", "observations", "decisions", "transitions"))
        expected = rows + (history + 1) * sum(1 + 3 * z for z in zones[:k])  # + history, warm-up tick
        if stored != expected:
            raise RuntimeError(f"{stored} rows stored, {expected} written")
        return {
            "writers": k, "ticks_per_writer": ticks, "zones_total": int(sum(zones[:k])),
            "rows": rows, "wall_s": round(wall, 3), "rows_per_s": round(rows / wall),
            "ticks_per_s": round(k * ticks / wall, 1),
            "tick_persist_p50_s": round(statistics.median(durations), 4),
            "tick_persist_p99_s": round(durations[min(len(durations) - 1, int(0.99 * len(durations)))], 4),
            "tick_persist_max_s": round(durations[-1], 4),
            # CPU seconds spent on the writes, by the writers and by their PostgreSQL backends: what
            # the rows cost, whatever else the machine runs (wall figures depend on that).
            "client_cpu_s": round(client_cpu, 3),
            "server_cpu_s": round(server_cpu, 3) if server_cpu is not None else None,
            "rows_per_cpu_s": round(rows / (client_cpu + server_cpu)) if server_cpu else None,
            "load_average_1m_after": round(os.getloadavg()[0], 2),
        }
    finally:
        with admin.connect() as c:
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'"))
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--writers", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--ticks", type=int, default=30, help="Ticks per writer (after one warm-up tick)")
    ap.add_argument("--zones-min", type=int, default=15)
    ap.add_argument("--zones-max", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", choices=("columns", "dicts"), default="columns",
                    help="columns: the loop's ColumnRows (the daemon's write path); dicts: one dict per row "
                         "(the store's path for other callers, and this bench before session 10)")
    ap.add_argument("--history-ticks", type=int, default=0,
                    help="Ticks each writer writes first, untimed (a store with history: indexes not empty)")
    ap.add_argument("--revision", default="head",
                    help="the schema revision of the databases (e.g. 0006: the indexes before 0007)")
    ap.add_argument("--quick", action="store_true", help="A fresh clone's smoke run: writers 1 4, 5 ticks")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args()
    if args.quick:
        args.writers, args.ticks = [1, 4], 5
    if not 1 <= args.zones_min <= args.zones_max:
        ap.error("need 1 <= --zones-min <= --zones-max")
    if 1 not in args.writers:
        ap.error("--writers must include 1 (the baseline of the ratios)")
    from rich.progress import Progress

    from service.site import load_site

    example_site = load_site(Path(__file__).resolve().parent.parent / "sites" / "medium-office-chicago.toml")
    rng = np.random.default_rng(args.seed)
    zones = np.exp(rng.uniform(np.log(args.zones_min), np.log(args.zones_max + 1), max(args.writers)))
    zones = [int(min(args.zones_max, z)) for z in zones]
    template = template_rows(args.zones_max, args.seed)
    load_before = os.getloadavg()[0]
    results = []
    with Progress(transient=True) as prog:
        task = prog.add_task("fleet ingest", total=len(args.writers))
        for k in args.writers:
            results.append(run_k(k, template, args.ticks, zones, example_site, args.rows, args.revision,
                                 args.history_ticks))
            prog.advance(task)
    base = next(r for r in results if r["writers"] == 1)["rows_per_s"]
    for r in results:
        r["rows_per_s_ratio_to_1_writer"] = round(r["rows_per_s"] / base, 3)
        r["rows_per_s_ratio_to_goal"] = round(r["rows_per_s"] / GOAL_ROWS_PER_S, 3)
    summary = {"args": vars(args) | {"json": str(args.json) if args.json else None,
                                     "png": str(args.png) if args.png else None},
               "commit": commit_label(), "cpu_count": os.cpu_count(), "goal_rows_per_s": GOAL_ROWS_PER_S,
               "load_average_1m_before": round(load_before, 2),
               "zones_per_writer": zones[:max(args.writers)], "results": results}
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    png = args.png or (args.json.with_suffix(".png") if args.json else None)
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ks = [r["writers"] for r in results]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
        a1.plot(ks, [r["rows_per_s"] for r in results], "o-")
        a1.axhline(GOAL_ROWS_PER_S, color="red", ls="--", lw=1, label="goal")
        a1.set_xscale("log", base=2)
        a1.set_xlabel("concurrent writers (sites)")
        a1.set_ylabel("rows / s")
        a1.legend(fontsize=7)
        a2.plot(ks, [r["tick_persist_p99_s"] for r in results], "o-", label="p99")
        a2.plot(ks, [r["tick_persist_p50_s"] for r in results], "o--", label="p50")
        a2.set_xscale("log", base=2)
        a2.set_xlabel("concurrent writers (sites)")
        a2.set_ylabel("tick persist time (s)")
        a2.legend(fontsize=7)
        fig.suptitle(f"Fleet ingest into one PostgreSQL ({os.cpu_count()} CPUs, {args.ticks} ticks/writer)")
        fig.tight_layout()
        fig.savefig(png, dpi=110)
        print(f"wrote {png}", file=sys.stderr)


if __name__ == "__main__":
    main()
