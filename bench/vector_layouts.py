"""PostgreSQL's CPU per transition row by the layout of the vector columns (migration 0006's choice).

    python bench/vector_layouts.py [--ticks 80] [--repeats 3] [--json docs/bench/ingest-s8/vector_layouts.json]

The rows are the control loop's own (one tick of a synthetic 500-zone building, as
bench/fleet_ingest.py makes them), ``--ticks`` ticks of them, COPYed (binary, the store's own
formatting) into a scratch table with 0006's columns and indexes (the natural key and
(site_id, tick_time), no id key); the four vector columns (state, action, action_raw, next_state) as

* ``json``: the layout before 0006 (orjson text, validated by the server);
* ``float8[]``: binary arrays (a 20-byte header, then length + value per element);
* ``real[]``: the same in float4 (every value rounded to float32);
* ``bytea``: the numbers packed as float64 (service.store.vectors: what 0006 stores).

Each layout COPYs twice into a fresh table (the second COPY, into a table with rows, is the one
measured); the layouts alternate, ``--repeats`` rounds. Prints JSON: per layout the backend's CPU
microseconds per row (min and every round, from /proc: the server must be local), the COPY payload
and the stored bytes per row. A scratch database is created and dropped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import uuid
from datetime import timedelta
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.fleet_ingest import ADMIN_URL, _backend_cpu_s, template_rows  # noqa: E402
from bench.provenance import commit_label, emit  # noqa: E402
from service.store.db import _copy_payload, _encoder, _records  # noqa: E402
from service.store.models import Transition  # noqa: E402

VECTORS = ("state", "action", "action_raw", "next_state")
LAYOUTS = {"json": "json", "float8[]": "float8[]", "real[]": "real[]", "bytea": "bytea"}
TICK = timedelta(minutes=9)


def _binary_arrays(values: list, dtype: str, oid: int) -> list[bytes]:
    """PostgreSQL's binary array form of each (equal-length) vector: header, then (length, value) per element."""
    import numpy as np

    a = np.asarray(values, dtype=dtype)
    n, d = a.shape
    out = np.empty(n, dtype=np.dtype([("head", ">i4", 5), ("items", [("len", ">i4"), ("value", dtype)], d)]))
    out["head"] = (1, 0, oid, d, 1)
    out["items"]["len"] = a.itemsize
    out["items"]["value"] = a
    buf, w = out.tobytes(), out.itemsize
    return [buf[i:i + w] for i in range(0, n * w, w)]


def payload(enc, rows: list[dict], layout: str) -> tuple[str, bytes]:
    """(column list, binary COPY data) of ``rows`` with the vectors in ``layout``."""
    recs = _records(Transition, rows, packed=layout == "bytea")
    if layout in ("float8[]", "real[]"):
        names = recs.plan[3][1]
        cols = [list(c) for c in zip(*recs)]
        for v in VECTORS:
            cols[names.index(v)] = _binary_arrays([r[v] for r in rows], *((">f8", 701) if layout == "float8[]"
                                                                          else (">f4", 700)))
        out = type(recs)(zip(*cols))
        out.plan = recs.plan
        recs = out
    return recs.plan[1], _copy_payload(enc, recs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=80, help="ticks of 500 transitions per COPY")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import psycopg
    from sqlalchemy import create_engine, text

    template = template_rows(500, 0)
    n = args.ticks * len(template.transitions)

    def rows_from(k0: int) -> list[dict]:
        return [{**r, "site_id": 1, "tick_time": r["tick_time"] + (k0 + k) * TICK}
                for k in range(args.ticks) for r in template.transitions]

    admin = create_engine(ADMIN_URL, isolation_level="AUTOCOMMIT")
    name = f"regula_bench_layouts_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    results = {k: {"server_us_per_row": []} for k in LAYOUTS}
    load_before = os.getloadavg()[0]
    try:
        conn = psycopg.connect(url.replace("postgresql+psycopg://", "postgresql://"), autocommit=True)
        pid = conn.execute("SELECT pg_backend_pid()").fetchone()[0]
        enc = _encoder(conn)
        data = {k: (payload(enc, rows_from(0), k), payload(enc, rows_from(args.ticks), k)) for k in LAYOUTS}
        for _ in range(args.repeats):
            for layout, vtype in LAYOUTS.items():
                conn.execute("DROP TABLE IF EXISTS layout_probe")
                conn.execute(f"""CREATE TABLE layout_probe (id bigserial, site_id int NOT NULL,
                    zone_id varchar(64) NOT NULL,
                    tick_time timestamp NOT NULL, next_tick_time timestamp NOT NULL, state {vtype} NOT NULL,
                    action {vtype} NOT NULL, action_raw {vtype} NOT NULL, reward float8 NOT NULL,
                    next_state {vtype} NOT NULL, done bool NOT NULL, source varchar(16) NOT NULL,
                    policy_version varchar(200), ahu_id varchar(64), ahu_sat_setpoint_c float8,
                    ahu_supply_air_temp_c float8, UNIQUE (site_id, zone_id, tick_time))""")
                conn.execute("CREATE INDEX ON layout_probe (site_id, tick_time)")
                for k, (names, body) in enumerate(data[layout]):
                    cpu0 = _backend_cpu_s(pid)
                    with conn.transaction(), conn.cursor() as cur:
                        with cur.copy(f"COPY layout_probe ({names}) FROM STDIN (FORMAT BINARY)") as copy:
                            copy.write(body)
                    if k == 1:
                        results[layout]["server_us_per_row"].append(round(1e6 * (_backend_cpu_s(pid) - cpu0) / n, 2))
                size = conn.execute("SELECT pg_total_relation_size('layout_probe')").fetchone()[0]
                results[layout]["payload_bytes_per_row"] = round(len(data[layout][0][1]) / n)
                results[layout]["stored_bytes_per_row"] = round(size / (2 * n))
        conn.close()
    finally:
        with admin.connect() as c:
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'"))
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()
    for r in results.values():
        r["server_us_per_row_min"] = min(r["server_us_per_row"])
    emit({"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
          "commit": commit_label(), "rows_per_copy": n, "load_average_1m_before": round(load_before, 2),
          "load_average_1m_after": round(os.getloadavg()[0], 2), "layouts": results}, args.json)


if __name__ == "__main__":
    main()
