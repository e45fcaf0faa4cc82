"""Where the tail of ``POST /api/v1/overrides`` comes from: a real daemon (wall clock, simulated
office, ISO comfort) and its uvicorn server in this process, instrumented; the open-loop load of
``bench/api_load.py`` (same generator, same request bodies) from a child process. Prints JSON.

    python bench/api_tail.py [--database-url postgresql+psycopg://...] [--rate 200] [--duration 30]

Recorded on the server side, each with its wall-clock interval:
* per request: time in the app (ASGI middleware, first byte in to last byte out);
* every garbage collection (``gc.callbacks``) with its generation and pause;
* every override-writer commit: wait for the override lock, transaction time, batch size;
* event-loop lag (a 2 ms sleeper's oversleep);
(the tick lock is not on this path: the override writer never takes it; apply_now is not used).
Then, for the slowest 1 % of requests, which of these overlapped them.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--database-url", default="", help="default: SQLite in a temp dir")
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--switch-interval-ms", type=float, default=None,
                    help="sys.setswitchinterval for the run (default: the interpreter's, 5 ms)")
    ap.add_argument("--no-freeze", action="store_true", help="leave the start-up heap to the collector (the "
                                                             "behaviour before freeze_startup_heap)")
    a = ap.parse_args()

    import httpx
    import uvicorn

    from service import api as api_pkg  # noqa: F401 - mounted by create_app
    from service.api import ops
    from service.api.app import create_app
    from service.api.auth import create_token
    from service.daemon import Daemon, freeze_startup_heap
    from service.settings import Settings
    from service.site import load_site

    tmp = Path(tempfile.mkdtemp(prefix="regula-tail-"))
    site = load_site(REPO / "sites" / "medium-office-chicago.toml")
    site = site.model_copy(update={"site": site.site.model_copy(update={"comfort_model": "iso"})})
    settings = Settings(data_dir=tmp, accelerated=False, database_url=a.database_url)
    daemon = Daemon(settings, site=site)
    daemon.start()
    deadline = time.time() + 120
    while daemon.ticks_done < 1 and time.time() < deadline:
        time.sleep(0.2)

    if a.switch_interval_ms is not None:
        sys.setswitchinterval(a.switch_interval_ms / 1000)
    heap_objects = len(gc.get_objects())
    app = create_app(daemon)
    app.openapi()
    frozen = 0 if a.no_freeze else freeze_startup_heap()

    # ---- instruments
    t0 = time.perf_counter()
    gcs: list[tuple[float, float, int]] = []
    gc_start: dict[str, float] = {}

    def on_gc(phase, info):
        if phase == "start":
            gc_start["t"] = time.perf_counter()
        else:
            s = gc_start.get("t", time.perf_counter())
            gcs.append((s - t0, time.perf_counter() - s, info["generation"]))

    gc.callbacks.append(on_gc)
    commits: list[tuple[float, float, float, int]] = []  # start, lock wait, tx time, batch
    orig_commit = ops.OverrideWriter._commit
    lock = ops._override_lock

    def timed_commit(self, batch):
        s = time.perf_counter()
        with lock:  # how long the override lock was held by someone else (cancel, another commit)
            w = time.perf_counter()
        orig = time.perf_counter()
        orig_commit(self, batch)
        e = time.perf_counter()
        commits.append((s - t0, w - s, e - orig, len(batch)))

    ops.OverrideWriter._commit = timed_commit
    store_reads: list[tuple[float, float, str]] = []  # last_tick reads: start, duration, thread
    orig_last_tick = daemon.store.last_tick

    def timed_last_tick(site_id):
        s = time.perf_counter()
        try:
            return orig_last_tick(site_id)
        finally:
            store_reads.append((s - t0, time.perf_counter() - s, threading.current_thread().name))

    daemon.store.last_tick = timed_last_tick
    reqs: list[tuple[float, float]] = []

    class Timing:
        def __init__(self, inner):
            self.inner = inner

        async def __call__(self, scope, receive, send):
            if scope["type"] != "http" or scope["method"] != "POST":
                return await self.inner(scope, receive, send)
            s = time.perf_counter()

            async def wrapped(msg):
                await send(msg)
                if msg["type"] == "http.response.body" and not msg.get("more_body"):
                    reqs.append((s - t0, time.perf_counter() - s))

            await self.inner(scope, receive, wrapped)

    lags: list[tuple[float, float]] = []

    async def lag_probe():
        while True:
            s = time.perf_counter()
            await asyncio.sleep(0.002)
            over = time.perf_counter() - s - 0.002
            if over > 0.005:
                lags.append((s - t0, over))

    class Server(uvicorn.Server):
        async def startup(self, sockets=None):
            await super().startup(sockets)
            asyncio.get_running_loop().create_task(lag_probe())

    import socket

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    server = Server(uvicorn.Config(Timing(app), host="127.0.0.1", port=port, log_level="warning", access_log=False))
    th = threading.Thread(target=server.run, daemon=True, name="uvicorn-loop")
    loop_thread = th.name
    th.start()
    base = f"http://127.0.0.1:{port}"
    while True:
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.05)
    token, _ = create_token(daemon.store, "api-tail", "operator", created_by="bench")
    out_json = tmp / "load.json"
    cmd = [sys.executable, str(REPO / "bench" / "api_load.py"), "--base-url", base, "--token", token,
           "--rate", str(a.rate), "--duration", str(a.duration), "--only", "post", "--json", str(out_json)]
    ticks_before = daemon.ticks_done
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(REPO)})
    ticks_during_load = daemon.ticks_done - ticks_before  # each one holds the tick lock and the store's write lock
    load = json.loads(out_json.read_text())["results"]["POST /api/v1/overrides"]
    server.should_exit = True
    th.join(timeout=10)
    gc.callbacks.remove(on_gc)
    daemon.stop()

    # ---- attribution: what overlapped the slowest 1 % of requests
    reqs.sort(key=lambda r: r[1])
    n = len(reqs)
    slow = reqs[int(n * 0.99):] if n else []

    def overlap(s, d, events):
        return [e for e in events if e[0] < s + d and e[0] + e[1] > s]

    gc_ev = [(s, d, g) for s, d, g in gcs]
    commit_ev = [(s, w + tx, w, tx, b) for s, w, tx, b in commits]
    att = {"gc_gen2": 0, "gc_gen01": 0, "slow_commit_gt_10ms": 0, "loop_lag_gt_10ms": 0}
    for s, d in slow:
        ov = overlap(s, d, gc_ev)
        att["gc_gen2"] += any(g == 2 and p > 0.005 for _, p, g in ov)
        att["gc_gen01"] += any(g < 2 and p > 0.005 for _, p, g in ov)
        att["slow_commit_gt_10ms"] += any(x[1] > 0.010 for x in overlap(s, d, commit_ev))
        att["loop_lag_gt_10ms"] += any(x[1] > 0.010 for x in overlap(s, d, lags))

    def stats(vals):
        vals = sorted(vals)
        if not vals:
            return None
        q = lambda p: round(vals[min(len(vals) - 1, int(len(vals) * p))] * 1000, 2)  # noqa: E731
        return {"n": len(vals), "p50_ms": q(0.5), "p99_ms": q(0.99), "max_ms": round(vals[-1] * 1000, 2),
                "sum_ms": round(sum(vals) * 1000, 1)}

    result = {
        "database": daemon.store.engine.dialect.name, "rate_rps": a.rate, "duration_s": a.duration,
        "loadavg_1m": round(os.getloadavg()[0], 2), "heap_objects_at_start": heap_objects,
        "frozen_objects": frozen, "ticks_during_load": ticks_during_load, "switch_interval_ms": sys.getswitchinterval() * 1000, "argv": sys.argv[1:], "client": load,
        "server_request": stats([d for _, d in reqs]),
        "gc_pause": {f"gen{g}": stats([p for _, p, gg in gcs if gg == g]) for g in (0, 1, 2)},
        "commit_lock_wait": stats([w for _, w, _, _ in commits]),
        "commit_tx": stats([tx for _, _, tx, _ in commits]),
        "commit_batch": stats([b / 1000 for *_, b in commits]),
        "loop_lag_over_5ms": stats([d for _, d in lags]),
        # the site clock's store read, on the event loop thread (blocks every request meanwhile) or not
        "last_tick_reads_on_loop": stats([d for _, d, th in store_reads if th == loop_thread]),
        "last_tick_reads_elsewhere": stats([d for _, d, th in store_reads if th != loop_thread]),
        "slowest_1pct": {"n": len(slow), "min_ms": round(slow[0][1] * 1000, 2) if slow else None,
                         "overlapping": att},
    }
    text = json.dumps(result, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
