"""BACnet/IP read and write latency on loopback for 15 and 500 points (prints JSON).

A server process (``--serve``) holds N analog inputs and N commandable analog values; this
process is the client, on its own port (one port per process). Measured with the adapter's own
request helpers (adapters.bacnet.client) and its batching:

* ``read_rpm``: N present values in ReadPropertyMultiple requests of 40 objects, concurrently;
* ``read_rp``: N present values, one ReadProperty each, 8 in flight (the fallback);
* ``write``: N priority arrays read (RPM), then N writes at priority 13 (what write_setpoints does for
  N changed points);
* ``relinquish``: N Null writes at priority 13.

    python bench/bacnet_latency.py [--points 15 500] [--repeat 5]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CHUNK = 40


def serve(port: int, n: int) -> None:
    from bacpypes3.app import Application
    from bacpypes3.argparse import SimpleArgumentParser
    from bacpypes3.local.analog import AnalogInputObject, AnalogValueObjectCmd

    async def main() -> None:
        app = Application.from_args(SimpleArgumentParser().parse_args(
            ["--name", "bench-device", "--instance", "2001", "--address", f"127.0.0.1/32:{port}"]))
        for i in range(1, n + 1):
            app.add_object(AnalogInputObject(objectIdentifier=("analog-input", i), objectName=f"ai{i}",
                                             presentValue=20.0 + i / 1000, units="degreesCelsius",
                                             statusFlags=[0, 0, 0, 0], covIncrement=0.1))
            app.add_object(AnalogValueObjectCmd(objectIdentifier=("analog-value", i), objectName=f"av{i}",
                                                presentValue=21.0, relinquishDefault=21.0, units="degreesCelsius",
                                                statusFlags=[0, 0, 0, 0]))
        print("ready", flush=True)
        await asyncio.Event().wait()

    asyncio.run(main())


def _free_udp_pair() -> int:
    for _ in range(100):
        p = random.randrange(20000, 60000)
        ok = True
        for k in (0, 1):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", p + k))
                except OSError:
                    ok = False
        if ok:
            return p
    raise RuntimeError("no free UDP ports")


def bench(n_points: list[int], repeat: int) -> dict:
    from adapters.bacnet.client import BACnetClient, ObjRef

    top = max(n_points)
    port = _free_udp_pair()
    srv = subprocess.Popen([sys.executable, __file__, "--serve", "--port", str(port), "--n", str(top)],
                           stdout=subprocess.PIPE, text=True)
    try:
        if "ready" not in (srv.stdout.readline() if srv.stdout else ""):
            raise RuntimeError("bench server did not start")
        c = BACnetClient("127.0.0.1", port + 1, 2002, "bench-client")
        addr = f"127.0.0.1:{port}"
        out: dict = {"device": addr, "cpu_count": os.cpu_count(), "loadavg_1m": os.getloadavg()[0], "results": {}}

        async def read_rpm(objs):
            chunks = [objs[i:i + CHUNK] for i in range(0, len(objs), CHUNK)]
            rs = await asyncio.gather(*(c.read_multiple(addr, [(o, "present-value") for o in ch], timeout_s=5)
                                        for ch in chunks))
            assert all(r.ok for r in rs), rs
            assert all(v.ok for r in rs for v in r.value.values())

        async def read_rp(objs):
            rs = await asyncio.gather(*(c.read(addr, o, timeout_s=5) for o in objs))
            assert all(r.ok for r in rs), [r for r in rs if not r.ok][:3]

        async def write(objs, value):
            chunks = [objs[i:i + CHUNK] for i in range(0, len(objs), CHUNK)]
            pas = await asyncio.gather(*(c.read_multiple(addr, [(o, "priority-array") for o in ch], timeout_s=5)
                                         for ch in chunks))
            assert all(r.ok for r in pas)
            rs = await asyncio.gather(*(c.write(addr, o, value, priority=13, timeout_s=5) for o in objs))
            assert all(r.ok for r in rs), [r for r in rs if not r.ok][:3]

        async def relinquish(objs):
            rs = await asyncio.gather(*(c.write(addr, o, None, priority=13, timeout_s=5) for o in objs))
            assert all(r.ok for r in rs)

        for n in n_points:
            ai = [ObjRef("analog-input", i) for i in range(1, n + 1)]
            av = [ObjRef("analog-value", i) for i in range(1, n + 1)]
            res = {}
            for name, fn in (("read_rpm", lambda: read_rpm(ai)), ("read_rp", lambda: read_rp(ai)),
                             ("write", lambda: write(av, 22.0 + random.random())), ("relinquish", lambda: relinquish(av))):
                c.call(fn, 120)  # warm-up
                ts = []
                for _ in range(repeat):
                    t0 = time.perf_counter()
                    c.call(fn, 120)
                    ts.append((time.perf_counter() - t0) * 1000)
                res[name] = {"median_ms": round(statistics.median(ts), 1), "max_ms": round(max(ts), 1),
                             "per_point_ms": round(statistics.median(ts) / n, 3)}
            out["results"][str(n)] = res
        c.close()
        return out
    finally:
        srv.kill()
        srv.wait()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=500, help=argparse.SUPPRESS)
    ap.add_argument("--points", type=int, nargs="+", default=[15, 500])
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    if a.serve:
        serve(a.port, a.n)
        return
    print(json.dumps(bench(a.points, a.repeat), indent=2))


if __name__ == "__main__":
    main()
