"""The store's read queries and write cost on the transitions' time-first natural key (migration 0007)
vs the zone-first one (0006).

    python bench/zone_key_queries.py [--ticks 3000] [--zones 100] [--repeats 5] [--insert-ticks 200]
        [--insert-rounds 2] [--json out.json]

One PostgreSQL database (fresh, dropped after): a site of ``--zones`` zones with ``--ticks``
consecutive 9-minute ticks of the control loop's rows (bench/fleet_ingest.py's template, written
through ``Store.write_tick``), beside a small second site, at revision
0006. Every query the daemon, the API (a zone's history, the decision pages), the export and the
retrain windows make is captured as SQLAlchemy sends it and timed by ``EXPLAIN (ANALYZE)``
(server execution time, median of ``--repeats``, warm cache) with the indexes its plan reads;
then the store is upgraded to 0007 (timed) and the same statements are timed again. The write
cost on that history: ``--insert-ticks`` more ticks of the big site on one connection, its
backend's CPU seconds per row (and the writer's), at 0006 and at 0007, alternated
``--insert-rounds`` times (downgrade and upgrade timed). Prints JSON. (The JSONs of session 10 in
docs/bench/ingest-s10/ from 195a105 measured a 0007 that rekeyed observations and decisions too,
and that 0007 with a zone-first index added on those two: why 0007 now leaves them zone-first.)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import uuid
from datetime import timedelta
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.fleet_ingest import ADMIN_URL, T0, TICK, _backend_cpu_s, rows_of, site_batches, template_rows  # noqa: E402
from bench.provenance import commit_label  # noqa: E402


def _indexes(plan: dict) -> list[str]:
    out = [f'{plan["Node Type"]}:{plan["Index Name"]}'] if "Index Name" in plan else []
    if plan["Node Type"] == "Seq Scan":
        out.append(f'Seq Scan:{plan["Relation Name"]}')
    elif plan["Node Type"] in ("Sort", "Incremental Sort"):
        out.append(plan["Node Type"])
    for p in plan.get("Plans", []):
        out += _indexes(p)
    return out


def _shape(names: list[str]) -> list[str]:
    """Index and table names with the partitions' own parts cut (transitions_s1_m202601_... -> transitions_s*_m*_...)."""
    import re

    return sorted({re.sub(r"_s\d+_m\d{6}", "_s*_m*", n) for n in names})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--zones", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--insert-ticks", type=int, default=200, help="Ticks a phase of the insert cost")
    ap.add_argument("--insert-rounds", type=int, default=2, help="Insert phases at each revision (alternated)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from sqlalchemy import create_engine, event, func, select, text

    from service.learning.export import export_dataset  # noqa: F401 - the export's query is store.transitions
    from service.site import load_site
    from service.store import queries
    from service.store.db import Store
    from service.store.models import Transition

    admin = create_engine(ADMIN_URL, isolation_level="AUTOCOMMIT")
    name = f"regula_bench_keys_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    out: dict = {"args": vars(args) | {"json": str(args.json) if args.json else None}, "commit": commit_label(),
                 "load_average_1m_before": round(os.getloadavg()[0], 2)}
    try:
        store = Store(url)
        store.upgrade("0006")
        example = load_site(Path(__file__).resolve().parent.parent / "sites" / "medium-office-chicago.toml")
        sid = store.ensure_site(example, controller="auto", name="big")
        small = store.ensure_site(example, controller="auto", name="small")
        template = template_rows(max(args.zones, 5), 0)
        t_write = time.perf_counter()
        # Ticks 0..ticks in chunks (a whole history's batches at once would be large).
        for start in range(0, args.ticks + 1, 250):
            for b in site_batches(template, sid, args.zones, min(250, args.ticks + 1 - start), first=start):
                store.write_tick(b)
        for b in site_batches(template, small, 5, 20):  # another site: its partitions must not be read
            store.write_tick(b)
        out["write_s"] = round(time.perf_counter() - t_write, 1)
        with store.engine.connect() as c:
            c.execute(text("COMMIT"))
            for t in ("ticks", "observations", "decisions", "transitions"):
                c.execute(text(f"ANALYZE {t}"))
            out["rows"] = {t: c.execute(text(f"SELECT count(*) FROM {t}")).scalar()
                           for t in ("observations", "decisions", "transitions")}
        zones = list(template.observations.columns["zone_id"][:args.zones])
        t_last = T0 + args.ticks * TICK
        t_mid = T0 + (args.ticks // 2) * TICK
        group = zones[: len(zones) // 2]
        z = zones[len(zones) // 2]

        captured: list[tuple[str, str, object]] = []
        label = {"now": ""}

        @event.listens_for(store.engine, "before_cursor_execute")
        def _capture(conn, cursor, statement, parameters, context, executemany):
            if label["now"] and not statement.lstrip().upper().startswith("EXPLAIN"):
                captured.append((label["now"], statement, parameters))
                label["now"] = ""

        def run(lbl, fn):
            label["now"] = lbl
            fn()

        run("daemon: decisions_at (site, tick)", lambda: store.decisions_at(sid, t_mid))
        run("daemon: observations_at (site, tick)", lambda: store.observations_at(sid, t_mid))
        run("daemon: observations_between 2 h (state history)",
            lambda: store.observations_between(sid, t_mid - timedelta(hours=2), t_mid))
        run("api: zone history, last 24 h (limit 501)",
            lambda: queries.zone_history(store, sid, z, t_last - timedelta(hours=24), t_last, after=False, limit=501))
        run("api: zone history, whole range, first page (limit 501)",
            lambda: queries.zone_history(store, sid, z, T0, t_last, after=False, limit=501))
        run("api: zone history, whole range, last page (limit 501)",
            lambda: queries.zone_history(store, sid, z, t_last - 500 * TICK, t_last, after=True, limit=501))
        run("api: decisions of a zone, newest first (limit 501)",
            lambda: queries.decision_page(store, sid, zone_id=z, source=None, since=None, until=None, cursor=None,
                                          limit=501))
        run("api: decisions of the site, newest first (limit 501)",
            lambda: queries.decision_page(store, sid, zone_id=None, source=None, since=None, until=None, cursor=None,
                                          limit=501))
        run("export: a site's transitions, ordered by zone then time (all)",
            lambda: next(iter(store.transitions(site_id=sid)), None))
        run("export: the last 7 days, ordered by zone then time",
            lambda: next(iter(store.transitions(site_id=sid, since=t_last - timedelta(days=7), until=t_last)), None))

        def _retrain(q):
            with store.sessions() as s:
                s.execute(q).all()

        run("retrain: min/max tick_time of a site",
            lambda: _retrain(select(func.min(Transition.tick_time), func.max(Transition.tick_time))
                             .where(Transition.site_id == sid)))
        run("retrain: max tick_time of a zone group (half the zones)",
            lambda: _retrain(select(func.max(Transition.tick_time)).where(Transition.site_id == sid,
                                                                          Transition.zone_id.in_(group))))
        run("retrain: min tick_time of a group's own policy (none: scans all)",
            lambda: _retrain(select(func.min(Transition.tick_time)).where(
                Transition.site_id == sid, Transition.zone_id.in_(group),
                Transition.policy_version.in_(["nope", "rl:nope"]))))
        event.remove(store.engine, "before_cursor_execute", _capture)

        def measure() -> dict:
            res = {}
            raw = store.engine.raw_connection()
            try:
                cur = raw.cursor()
                for lbl, statement, params in captured:
                    times, plan = [], None
                    for _ in range(args.repeats + 1):  # the first: warms the cache
                        cur.execute("EXPLAIN (ANALYZE, FORMAT JSON) " + statement, params)
                        doc = cur.fetchone()[0][0]
                        times.append(doc["Execution Time"])
                        plan = doc["Plan"]
                    res[lbl] = {"execution_ms_median": round(statistics.median(times[1:]), 3),
                                "execution_ms_min": round(min(times[1:]), 3), "rows": plan.get("Actual Rows"),
                                "reads": _shape(_indexes(plan))}
                raw.rollback()
            finally:
                raw.close()
            return res

        next_tick = [args.ticks + 1]

        def insert_cost() -> dict:
            """The CPU seconds per row of ``--insert-ticks`` more ticks of the big site, written on
            one connection (its backend's CPU from /proc, as bench/fleet_ingest.py reads it)."""
            store.engine.dispose()  # one connection from here: the pool hands back the same one
            batches = site_batches(template, sid, args.zones, args.insert_ticks, first=next_tick[0])
            next_tick[0] += args.insert_ticks
            store.write_tick(batches[0])  # warm: connection, partition cache
            with store.engine.connect() as c:
                pid = c.execute(text("SELECT pg_backend_pid()")).scalar()
            cpu0, srv0 = time.process_time(), _backend_cpu_s(pid)
            for b in batches[1:]:
                store.write_tick(b)
            cpu1, srv1 = time.process_time(), _backend_cpu_s(pid)
            with store.engine.connect() as c:
                if c.execute(text("SELECT pg_backend_pid()")).scalar() != pid:
                    raise RuntimeError("the writes changed connections: the backend's CPU is not theirs")
            rows = sum(rows_of(b) for b in batches[1:])
            return {"rows": rows, "server_cpu_us_per_row": round(1e6 * (srv1 - srv0) / rows, 3),
                    "client_cpu_us_per_row": round(1e6 * (cpu1 - cpu0) / rows, 3)}

        from alembic import command

        from service.store.db import alembic_config

        def migrate(revision: str, key: str) -> None:
            t = time.perf_counter()
            if revision == "0007":
                store.upgrade("0007")
            else:
                command.downgrade(alembic_config(url), revision)
            out.setdefault(key, []).append(round(time.perf_counter() - t, 2))

        # Queries, then inserts at 0006; the same at 0007; the inserts once more each way (alternated:
        # the history grows by --insert-ticks a phase).
        out["zone_first_0006"] = measure()
        inserts = out["insert_cost"] = {"0006": [insert_cost()]}
        migrate("0007", "upgrade_s")
        out["time_first_0007"] = measure()
        inserts["0007"] = [insert_cost()]
        for _ in range(args.insert_rounds - 1):
            migrate("0006", "downgrade_s")
            inserts["0006"].append(insert_cost())
            migrate("0007", "upgrade_s")
            inserts["0007"].append(insert_cost())
        migrate("0006", "downgrade_s")
        out["load_average_1m_after"] = round(os.getloadavg()[0], 2)
        store.close()
    finally:
        with admin.connect() as c:
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'"))
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()
    text_ = json.dumps(out, indent=2)
    print(text_)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text_ + "\n")


if __name__ == "__main__":
    main()
