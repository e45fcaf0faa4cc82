"""Latency of the operator API under load: p50/p99 of ``GET /api/v1/zones`` and
``POST /api/v1/overrides`` at a fixed open-loop rate (default 200 requests/s for 30 s each),
against a running daemon on loopback. Prints JSON.

    # against a daemon you started (operator token from `regula token create --role operator ...`)
    python bench/api_load.py --base-url http://127.0.0.1:8080 --token rgl_...

    # or let the script start one (simulated office, ISO comfort, temp data dir, its own token)
    python bench/api_load.py --spawn [--accelerated]

Open loop: request i is sent at start + i/rate whatever the earlier ones are doing (at most
``--max-in-flight`` outstanding; beyond that a request is counted as ``dropped``). Latency is
measured from the scheduled send time, so queueing in the client or server counts.
Bounded: loopback targets only, rate <= 1000/s, duration <= 120 s.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx

REPO = Path(__file__).resolve().parent.parent
LOOPBACK = {"127.0.0.1", "localhost", "::1"}


class Pool:
    """A minimal HTTP/1.1 keep-alive client on asyncio streams: the load generator must cost far
    less CPU than the server it measures (both share this machine's cores)."""

    def __init__(self, host: str, port: int, token: str, size: int):
        self.host, self.port, self.size = host, port, size
        self.idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []
        self.open = 0
        self.auth = f"Authorization: Bearer {token}\r\n".encode()

    async def _conn(self, fresh: bool = False):
        if self.idle and not fresh:
            return self.idle.pop()
        self.open += 1
        try:
            return await asyncio.open_connection(self.host, self.port)
        except OSError:
            self.open -= 1
            raise

    async def request(self, method: str, path: str, body: bytes | None = None) -> int:
        reused = bool(self.idle)
        try:
            return await self._request(method, path, body)
        except (ConnectionError, asyncio.IncompleteReadError, IndexError):
            if not reused:
                raise
            return await self._request(method, path, body, fresh=True)  # the server closed an idle keep-alive

    async def _request(self, method: str, path: str, body: bytes | None, fresh: bool = False) -> int:
        reader, writer = await self._conn(fresh)
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n".encode() + self.auth
        if body is not None:
            head += b"Content-Type: application/json\r\nContent-Length: " + str(len(body)).encode() + b"\r\n"
        try:
            writer.write(head + b"\r\n" + (body or b""))
            status = int((await reader.readline()).split(b" ", 2)[1])
            length, close = 0, False
            while True:
                line = await reader.readline()
                if line in (b"\r\n", b""):
                    break
                k, _, v = line.partition(b":")
                k = k.strip().lower()
                if k == b"content-length":
                    length = int(v)
                elif k == b"connection" and v.strip().lower() == b"close":
                    close = True
            if length:
                await reader.readexactly(length)
        except Exception:
            writer.close()
            self.open -= 1
            raise
        if close:
            writer.close()
            self.open -= 1
        else:
            self.idle.append((reader, writer))
        return status

    async def close(self) -> None:
        for _, w in self.idle:
            w.close()
        self.idle.clear()


def percentile(sorted_vals: list[float], q: float) -> float | None:
    if not sorted_vals:
        return None
    k = (len(sorted_vals) - 1) * q / 100.0
    lo, hi = int(k), min(int(k) + 1, len(sorted_vals) - 1)
    return sorted_vals[lo] + (sorted_vals[hi] - sorted_vals[lo]) * (k - lo)


async def phase(client: Pool, name: str, make_request, rate: float, duration: float,
                max_in_flight: int) -> dict:
    n = int(rate * duration)
    lat: list[float] = []
    statuses: dict[str, int] = {}
    dropped = 0
    in_flight = 0
    sem_done = asyncio.Event()
    tasks: set[asyncio.Task] = set()
    start = time.perf_counter() + 0.05

    async def one(i: int, scheduled: float) -> None:
        nonlocal in_flight
        try:
            method, url, body = make_request(i)
            code = str(await client.request(method, url, body))
        except (OSError, asyncio.IncompleteReadError, ValueError, IndexError) as exc:
            code = type(exc).__name__
        finally:
            in_flight -= 1
        lat.append((time.perf_counter() - scheduled) * 1000.0)
        statuses[code] = statuses.get(code, 0) + 1

    for i in range(n):
        scheduled = start + i / rate
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        if in_flight >= max_in_flight:
            dropped += 1
            continue
        in_flight += 1
        t = asyncio.create_task(one(i, scheduled))
        tasks.add(t)
        t.add_done_callback(tasks.discard)
    sent_end = time.perf_counter()
    if tasks:
        await asyncio.wait(tasks, timeout=30)
    sem_done.set()
    elapsed = time.perf_counter() - start
    lat.sort()
    ok = sum(v for k, v in statuses.items() if k.startswith("2"))
    return {
        "endpoint": name, "scheduled": n, "completed": len(lat), "ok": ok, "dropped": dropped,
        "statuses": statuses, "offered_rps": rate, "achieved_rps": round(len(lat) / max(elapsed, 1e-9), 1),
        "send_window_s": round(sent_end - start, 2),
        "p50_ms": _r(percentile(lat, 50)), "p90_ms": _r(percentile(lat, 90)), "p99_ms": _r(percentile(lat, 99)),
        "max_ms": _r(lat[-1] if lat else None), "mean_ms": _r(sum(lat) / len(lat) if lat else None),
    }


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 2)


def cpu_seconds(pid: int | None) -> tuple[float, float] | None:
    """(user, system) CPU seconds of a local process (Linux /proc), for server CPU per request."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tck = os.sysconf("SC_CLK_TCK")
        return int(fields[11]) / tck, int(fields[12]) / tck
    except (OSError, IndexError, ValueError):
        return None


async def run(base: str, token: str, rate: float, duration: float, max_in_flight: int, warmup: float,
              server_pid: int | None = None, only: str = "both") -> dict:
    limits = httpx.Limits(max_connections=max_in_flight, max_keepalive_connections=max_in_flight)
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, limits=limits, timeout=10.0) as client:
        r = await client.get("/api/v1/zones")
        r.raise_for_status()
        zones = r.json()
        ids = [z["zone_id"] for z in zones]
        bounds = {z["zone_id"]: z["bounds"] for z in zones}

        def get_zones(i):
            return "GET", "/api/v1/zones", None

        def post_override(i):
            zid = ids[i % len(ids)]
            b = bounds[zid]
            temp = round((b["setpoint_min_c"] + b["setpoint_max_c"]) / 2 + ((i % 5) - 2) * 0.1, 2)
            return "POST", "/api/v1/overrides", json.dumps({"zone_id": zid, "zone_temp_setpoint_c": temp,
                                                            "reason": "api_load bench", "duration_minutes": 30}).encode()

        u = urlparse(base)
        pool = Pool(u.hostname, u.port or 80, token, max_in_flight)
        try:
            if warmup > 0:  # connections, token cache, SQLite page cache
                await phase(pool, "warmup", get_zones, min(rate, 50), warmup, max_in_flight)
            out = {}
            phases = (("GET /api/v1/zones", get_zones), ("POST /api/v1/overrides", post_override))
            phases = tuple(p for p in phases if only == "both" or p[0].lower().startswith(only))
            for name, fn in phases:
                c0 = cpu_seconds(server_pid)
                out[name] = await phase(pool, name, fn, rate, duration, max_in_flight)
                c1 = cpu_seconds(server_pid)
                n = out[name]["completed"]
                if c0 is not None and c1 is not None and n:
                    user, sys_ = (c1[0] - c0[0]) * 1000 / n, (c1[1] - c0[1]) * 1000 / n
                    out[name]["server_cpu_ms_per_request"] = round(user + sys_, 3)
                    out[name]["server_cpu_ms_per_request_user_sys"] = [round(user, 3), round(sys_, 3)]
        finally:
            await pool.close()
        # leave the building as it was: cancel what the bench created
        page = (await client.get("/api/v1/overrides", params={"status": "active", "limit": 2000})).json()
        for o in page["items"]:
            if o["reason"] == "api_load bench":
                await client.post(f"/api/v1/overrides/{o['id']}/cancel")
        return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(accelerated: bool, database_url: str = ""):
    """A daemon on the simulated office in a temp dir (SQLite there unless ``database_url``),
    plus an operator token for it."""
    tmp = Path(tempfile.mkdtemp(prefix="regula-bench-"))
    site = tmp / "site.toml"
    src = (REPO / "sites" / "medium-office-chicago.toml").read_text()
    site.write_text(src.replace("[site]\n", '[site]\ncomfort_model = "iso"\n', 1))
    port = free_port()
    env = {**os.environ, "REGULA_DATA_DIR": str(tmp), "REGULA_SITE_FILE": str(site), "REGULA_API_PORT": str(port),
           "REGULA_API_HOST": "127.0.0.1", "REGULA_LOG_LEVEL": "WARNING"}
    if database_url:
        env["REGULA_DATABASE_URL"] = database_url
    args = [sys.executable, "-m", "service.cli", "run", "--accelerated" if accelerated else "--wall-clock"]
    log = open(tmp / "daemon.log", "w")  # a file, never a pipe: a full pipe would stall the server
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while time.time() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the daemon exited: {(tmp / 'daemon.log').read_text()[-2000:]}")
        try:
            if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    else:
        proc.kill()
        raise SystemExit("the daemon never became ready")
    sys.path.insert(0, str(REPO))
    from service.api.auth import create_token
    from service.store.db import Store

    store = Store(database_url or f"sqlite:///{(tmp / 'regula.db').as_posix()}")
    try:
        token, _ = create_token(store, "api-load-bench", "operator", created_by="bench")
    finally:
        store.close()
    return proc, base, token


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip() or None
    except OSError:
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base-url", default="http://127.0.0.1:8080")
    ap.add_argument("--token", default=os.environ.get("REGULA_TOKEN"), help="operator token (or REGULA_TOKEN)")
    ap.add_argument("--spawn", action="store_true", help="start a daemon on the simulated office for the run")
    ap.add_argument("--accelerated", action="store_true", help="with --spawn: ticks back to back meanwhile")
    ap.add_argument("--database-url", default="", help="with --spawn: the daemon's store (default SQLite in its temp dir)")
    ap.add_argument("--only", choices=("both", "get", "post"), default="both", help="which endpoint phases to run")
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--max-in-flight", type=int, default=256)
    ap.add_argument("--json", type=Path, help="also write the result here")
    ap.add_argument("--server-pid", type=int, help="pid of the daemon (local), to report its CPU per request")
    a = ap.parse_args()
    if not 0 < a.rate <= 1000 or not 0 < a.duration <= 120 or not 1 <= a.max_in_flight <= 1024:
        raise SystemExit("bounded: 0 < rate <= 1000, 0 < duration <= 120, 1 <= max-in-flight <= 1024")
    proc = None
    if a.spawn:
        proc, base, token = spawn(a.accelerated, a.database_url)
        print(f"daemon pid {proc.pid} at {base}", file=sys.stderr, flush=True)
        mode = "spawned, accelerated" if a.accelerated else "spawned, wall-clock"
    else:
        base, token, mode = a.base_url.rstrip("/"), a.token, "external"
        if urlparse(base).hostname not in LOOPBACK:
            raise SystemExit("loopback targets only (127.0.0.1 / localhost / ::1)")
        if not token:
            raise SystemExit("an operator token is needed: --token or REGULA_TOKEN")
    try:
        results = asyncio.run(run(base, token, a.rate, a.duration, a.max_in_flight, a.warmup,
                                  proc.pid if proc is not None else a.server_pid, a.only))
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    out = {"target": base, "daemon": mode, "argv": sys.argv[1:], "commit": _commit(),
           "database": (a.database_url.split(":", 1)[0] if a.database_url else "sqlite") if a.spawn else "external", "rate_rps": a.rate, "duration_s": a.duration, "cpus": os.cpu_count(),
           "loadavg_1m_after": round(os.getloadavg()[0], 2), "results": results}
    text = json.dumps(out, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
