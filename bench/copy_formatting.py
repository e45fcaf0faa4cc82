"""The writer's COPY formatting of the loop's rows, per zone row: ``_records`` (row tuples, JSON
texts, packed vectors) and the binary COPY payload (psycopg), for each zone table, with the rows
as the loop hands them to the store (ColumnRows) and as one dict per row (``--rows dicts`` of
bench/fleet_ingest.py). No server work: the payload is formatted into a buffer.

    python bench/copy_formatting.py [--zones 500] [--ticks 20] [--repeats 7]

Prints, per layout and table, the minimum over ``--repeats`` rounds of ``--ticks`` ticks (each
tick's rows its own objects, made before the clock starts) of the CPU microseconds per row.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.fleet_ingest import ADMIN_URL, site_batches, template_rows  # noqa: E402
from bench.provenance import commit_label  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zones", type=int, default=500)
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    import psycopg

    from service.store.db import _copy_payload, _encoder, _records, _tick_parts

    template = template_rows(args.zones, 0)
    conn = psycopg.connect(ADMIN_URL.replace("postgresql+psycopg://", "postgresql://"))
    enc = _encoder(conn)  # (its adapters only: nothing is sent)
    out = {"args": vars(args), "commit": commit_label(), "load_average_1m_before": round(os.getloadavg()[0], 2)}
    for layout in ("dicts", "columns"):
        best: dict[str, tuple[float, float]] = {}
        for _ in range(args.repeats):
            batches = site_batches(template, 1, args.zones, args.ticks, layout)
            spent: dict[str, list[float]] = {}
            for b in batches:
                for model, rows, _ in _tick_parts(b):
                    if not rows or model.__name__ == "Tick":
                        continue
                    t0 = time.process_time()
                    records = _records(model, rows, True)
                    t1 = time.process_time()
                    _copy_payload(enc, records)
                    t2 = time.process_time()
                    acc = spent.setdefault(model.__name__, [0.0, 0.0])
                    acc[0] += t1 - t0
                    acc[1] += t2 - t1
            for table, (rec, pay) in spent.items():
                if table not in best or rec + pay < sum(best[table]):
                    best[table] = (rec, pay)
        n = args.zones * args.ticks
        out[layout] = {t: {"records_us_per_row": round(1e6 * r / n, 3), "payload_us_per_row": round(1e6 * p / n, 3)}
                       for t, (r, p) in best.items()}
    conn.close()
    out["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
