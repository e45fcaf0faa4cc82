"""The image is built and run (issue 17 item 5), without a Docker engine or an image registry.

    nice -n 19 python bench/container.py --json docs/bench/container.json [--keep-base] [--keep-image]

Needs root, buildah and mmdebstrap (it installs nothing: ``apt-get install buildah mmdebstrap``).
Steps, each timed into the JSON report (with the exact error of the one that failed):

1. base: a Debian bookworm root filesystem from Debian's packages (mmdebstrap), cached under
   ``--cache-dir`` keyed by its package list (``--keep-base`` reuses it), imported as
   localhost/regula-base:bookworm (no registry serves ``python:3.11-slim-bookworm`` here);
2. build: the repository's Dockerfile with ``buildah bud --format docker`` (the OCI format drops
   the HEALTHCHECK), BASE_IMAGE set to that base; the sandbox's TLS proxy CA and the local wheel
   folders (/opt/pypi, /opt/pypi-more, /opt/wheels) are mounted for pip where they exist;
3. inspect: the image config has the Healthcheck, User regula:regula, the entrypoint; its size;
4. run: ``buildah run --isolation chroot --network host`` (no OCI runtime, no user namespaces)
   of the image's entrypoint with ``run --accelerated`` on a free port, as the image's user;
5. healthy: the image's own Healthcheck test (read from the config, not retyped) run inside the
   container until it exits 0 (what "healthy" means to an engine);
6. ready: /readyz answers ready, then its tick count advances by ``--ticks``;
7. stop: SIGTERM to the daemon itself (found as the process of the image's uid under this
   ``buildah run``; not buildah's chroot-exec wrapper), which must exit 0 and log the relinquish.

The working container is removed at the end whatever happened; the images are kept.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.provenance import commit_label  # noqa: E402

# vfs: no overlay mounts needed (this machine's kernel/sandbox does not allow them to buildah).
BUILDAH = ["buildah", "--storage-driver", "vfs"]
SUITE, VARIANT, MIRROR = "bookworm", "minbase", "http://deb.debian.org/debian"
# What both Dockerfile stages need of the base: Debian's Python is 3.11; python-is-python3 gives
# the `python` the Dockerfile and its HEALTHCHECK call.
BASE_PACKAGES = ("python3", "python3-venv", "python-is-python3", "libgomp1", "ca-certificates")
BASE_TAG = "localhost/regula-base:bookworm"
IMAGE_TAG = "localhost/regula:dev"
WHEEL_DIRS = ("/opt/pypi", "/opt/pypi-more", "/opt/wheels")  # local indexes (simple/) or flat wheel folders
RELINQUISH_RE = re.compile(r"shutdown: relinquished .* on \d+ zones")


class StepError(RuntimeError):
    pass


class Report:
    def __init__(self, deadline: float):
        self.deadline = deadline
        self.data: dict = {"commit": commit_label(), "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                           "host": host_info(), "steps": [], "ok": False}

    def remaining(self, cap: float) -> float:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise StepError("--timeout-s reached")
        return min(cap, left)

    @contextmanager
    def step(self, name: str):
        rec: dict = {"name": name, "ok": False}
        self.data["steps"].append(rec)
        t0 = time.monotonic()
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", file=sys.stderr, flush=True)
        try:
            yield rec
            rec["ok"] = True
        except BaseException as exc:
            rec["error"] = f"{type(exc).__name__}: {exc}"
            self.data.setdefault("error", {"step": name, "message": rec["error"]})
            raise
        finally:
            rec["seconds"] = round(time.monotonic() - t0, 1)
            print(f"[{time.strftime('%H:%M:%S')}] {name}: {'ok' if rec['ok'] else 'FAILED'} in {rec['seconds']} s",
                  file=sys.stderr, flush=True)


def host_info() -> dict:
    def version(cmd: list[str]) -> str | None:
        try:
            return subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout.strip() or None
        except (OSError, subprocess.TimeoutExpired):
            return None

    return {"platform": platform.platform(), "cpus": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2),
            "buildah": version(["buildah", "--version"]), "mmdebstrap": version(["mmdebstrap", "--version"])}


def sh(cmd: list[str], timeout_s: float, log: Path | None = None) -> str:
    """Run ``cmd``; its stdout (or, with ``log``, the log's text). A non-zero exit raises with the tail."""
    try:
        if log is None:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
            out, err = p.stdout, p.stderr
        else:
            with open(log, "w") as f:
                p = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, text=True, timeout=timeout_s)
            out = err = log.read_text(errors="replace")
    except subprocess.TimeoutExpired:
        tail = log.read_text(errors="replace")[-2000:] if log is not None and log.exists() else ""
        raise StepError(f"timed out after {timeout_s:.0f} s: {' '.join(cmd[:6])} ...\n{tail}") from None
    if p.returncode != 0:
        raise StepError(f"exit {p.returncode}: {' '.join(cmd)}\n{(err or out)[-3000:]}")
    return out


def check_tools() -> None:
    missing = [t for t in ("buildah", "mmdebstrap") if shutil.which(t) is None]
    if missing:
        raise StepError(f"missing {', '.join(missing)}: apt-get install buildah mmdebstrap (as root, Debian 12)")
    if os.geteuid() != 0:
        raise StepError("needs root: rootful buildah with chroot isolation (no user namespaces here)")


# ---------------------------------------------------------------- base
def base_key() -> str:
    spec = json.dumps({"suite": SUITE, "variant": VARIANT, "mirror": MIRROR, "packages": sorted(BASE_PACKAGES)})
    return hashlib.sha256(spec.encode()).hexdigest()[:12]


def build_base(rep: Report, cache_dir: Path, keep: bool) -> None:
    tar = cache_dir / f"base-{SUITE}-{base_key()}.tar"
    with rep.step("base_rootfs") as rec:
        rec.update(tarball=str(tar), packages=list(BASE_PACKAGES))
        if keep and tar.exists():
            rec["cached"] = True
        else:
            rec["cached"] = False
            tmp = tar.with_name(tar.stem + ".part.tar")  # mmdebstrap picks the format by the extension
            sh(["mmdebstrap", f"--variant={VARIANT}", "--include=" + ",".join(BASE_PACKAGES), SUITE, str(tmp), MIRROR],
               rep.remaining(3600), log=cache_dir / "mmdebstrap.log")
            tmp.rename(tar)
        rec["tarball_bytes"] = tar.stat().st_size
    with rep.step("base_import") as rec:
        old_id = image_id(BASE_TAG)
        ctr = sh([*BUILDAH, "from", "scratch"], rep.remaining(120)).strip()
        try:
            sh([*BUILDAH, "add", ctr, str(tar), "/"], rep.remaining(1800))
            sh([*BUILDAH, "config", "--cmd", '["/bin/bash"]', ctr], rep.remaining(120))
            sh([*BUILDAH, "commit", ctr, BASE_TAG], rep.remaining(1800))
        finally:
            subprocess.run([*BUILDAH, "rm", ctr], capture_output=True)
        drop_superseded(old_id, BASE_TAG)
        rec["tag"] = BASE_TAG


# ---------------------------------------------------------------- image
def pip_setup(work: Path) -> tuple[list[str], list[str], dict]:
    """(build args, volume args, what was found): pip in the build stage reaches PyPI through the
    sandbox's TLS-intercepting proxy (so the host's CA bundle goes in) and the local wheel folders."""
    vols: list[str] = []
    indexes = [f"file://{d}/simple" for d in WHEEL_DIRS if Path(d, "simple").is_dir()]
    flat = [d for d in WHEEL_DIRS if Path(d).is_dir() and not Path(d, "simple").is_dir()]
    for d in WHEEL_DIRS:
        if Path(d).is_dir():
            vols += ["-v", f"{d}:{d}:ro"]
    ca = next((c for c in (os.environ.get("SSL_CERT_FILE"), "/etc/ssl/certs/ca-certificates.crt") if c and Path(c).is_file()), None)
    conf = ["[global]"] + ([f"find-links = {' '.join(flat)}"] if flat else [])
    if ca:
        vols += ["-v", f"{ca}:/etc/ssl/certs/host-ca.crt:ro"]
        conf.append("cert = /etc/ssl/certs/host-ca.crt")
    (work / "pip.conf").write_text("\n".join(conf) + "\n")
    vols += ["-v", f"{work / 'pip.conf'}:/etc/pip.conf:ro"]
    args = ["--build-arg", "PIP_EXTRA_INDEX_URL=" + " ".join(indexes)] if indexes else []
    return args, vols, {"indexes": indexes, "find_links": flat, "host_ca": ca}


def image_id(tag: str) -> str | None:
    p = subprocess.run([*BUILDAH, "inspect", "--type", "image", "--format", "{{.FromImageID}}", tag], capture_output=True, text=True)
    return p.stdout.strip() or None if p.returncode == 0 else None


def drop_superseded(old_id: str | None, tag: str) -> None:
    """A rebuild moves ``tag``; the image it leaves untagged (2 GB under vfs) is removed, so reruns do
    not fill the disk. Refused by buildah while a container or image still uses it: then kept."""
    if old_id is not None and old_id != image_id(tag):
        subprocess.run([*BUILDAH, "rmi", old_id], capture_output=True)


def image_exists(tag: str) -> bool:
    return subprocess.run([*BUILDAH, "inspect", "--type", "image", tag], capture_output=True).returncode == 0


def build_image(rep: Report, work: Path, keep: bool) -> None:
    with rep.step("build") as rec:
        if keep and image_exists(IMAGE_TAG):
            rec["cached"] = True
            return
        rec["cached"] = False
        args, vols, rec["pip"] = pip_setup(work)
        log = work / "build.log"
        rec["log"] = str(log)
        old_id = image_id(IMAGE_TAG)
        sh([*BUILDAH, "bud", "--format", "docker", "--isolation", "chroot", "--network", "host", "--layers=false",
            "--build-arg", f"BASE_IMAGE={BASE_TAG}", *args, *vols, "-t", IMAGE_TAG, "-f", str(ROOT / "Dockerfile"), str(ROOT)],
           rep.remaining(5400), log=log)
        text = log.read_text(errors="replace")
        rec["warnings"] = sorted({ln.strip() for ln in text.splitlines() if "WARN" in ln and "HEALTHCHECK" in ln})
        drop_superseded(old_id, IMAGE_TAG)


def inspect_image(rep: Report) -> dict:
    with rep.step("inspect") as rec:
        info = json.loads(sh([*BUILDAH, "inspect", "--type", "image", IMAGE_TAG], rep.remaining(120)))
        docker_cfg = (info.get("Docker") or {}).get("config") or {}
        oci_cfg = (info.get("OCIv1") or {}).get("config") or {}
        hc = docker_cfg.get("Healthcheck") or {}
        cfg = {"User": docker_cfg.get("User") or oci_cfg.get("User"),
               "Entrypoint": docker_cfg.get("Entrypoint") or oci_cfg.get("Entrypoint"),
               "Cmd": docker_cfg.get("Cmd") or oci_cfg.get("Cmd"),
               "Healthcheck": hc or None,
               "ExposedPorts": sorted((docker_cfg.get("ExposedPorts") or oci_cfg.get("ExposedPorts") or {}))}
        images = json.loads(sh([*BUILDAH, "images", "--json"], rep.remaining(120)) or "[]")
        size = next((im.get("size") for im in images if IMAGE_TAG in (im.get("names") or [])), None)
        layers = json.loads(info.get("Manifest") or "{}").get("layers") or []  # uncompressed in local storage
        rep.data["image"] = {"tag": IMAGE_TAG, "id": info.get("FromImageID"), "size": size,
                             "size_bytes": sum(layer["size"] for layer in layers), "layers_bytes": [layer["size"] for layer in layers],
                             "manifest_type": json.loads(info.get("Manifest") or "{}").get("mediaType"), "config": cfg}
        checks = {"healthcheck_present": bool(hc.get("Test")) and hc["Test"][0] != "NONE",
                  "user_regula": cfg["User"] == "regula:regula",
                  "entrypoint_regula": cfg["Entrypoint"] == ["regula"]}
        rep.data["image"]["checks"] = checks
        rec.update(checks)
        bad = [k for k, v in checks.items() if not v]
        if bad:
            raise StepError(f"image config checks failed: {bad}: {cfg}")
        return cfg


# ---------------------------------------------------------------- run
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def healthcheck_argv(hc: dict) -> list[str]:
    test = hc["Test"]
    if test[0] == "CMD":
        return list(test[1:])
    if test[0] == "CMD-SHELL":
        return ["/bin/sh", "-c", test[1]]
    raise StepError(f"unsupported Healthcheck test {test!r}")


def ns(v) -> float:
    return (v or 0) / 1e9  # the Docker config's durations are nanoseconds


def descendants(root_pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root_pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def proc_uid(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Uid:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def proc_argv(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
    except OSError:
        return []


def find_daemon(run_pid: int, uid: int, argv_tail: list[str]) -> int | None:
    """The daemon under this ``buildah run``: the topmost descendant running as the image's uid with
    the entrypoint's arguments that is not buildah's own. (buildah-chroot-runtime forks
    buildah-chroot-exec, which takes the image's uid, keeps the command line and forks the command:
    a SIGTERM to it kills it, not the daemon, and ``buildah run`` exits 1 "subprocess exited on killed".)"""
    found = [p for p in descendants(run_pid)
             if proc_uid(p) == uid and (a := proc_argv(p)) and not a[0].startswith("buildah") and a[-len(argv_tail):] == argv_tail]
    parents = {p: int(Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[1]) for p in found if Path(f"/proc/{p}").exists()}
    top = [p for p in found if parents.get(p) not in found]
    return top[0] if top else None


def get_json(url: str, timeout_s: float = 5.0) -> tuple[int, dict | None]:
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        try:
            return e.code, json.loads(e.read())
        except ValueError:
            return e.code, None
    except (OSError, ValueError):
        return 0, None


def run_container(rep: Report, cfg: dict, work: Path, ticks: int) -> None:
    run: dict = {}
    rep.data["run"] = run
    ctr = None
    daemon = None
    daemon_pid = None
    log = work / "daemon.log"
    try:
        with rep.step("container_from") as rec:
            ctr = sh([*BUILDAH, "from", "--name", f"regula-bench-{os.getpid()}", IMAGE_TAG], rep.remaining(1800)).strip()
            rec["container"] = ctr
            root = Path(sh([*BUILDAH, "mount", ctr], rep.remaining(120)).strip())
            user = cfg["User"]
            name = user.split(":")[0]
            uid = next((int(f[2]) for f in (ln.split(":") for ln in (root / "etc/passwd").read_text().splitlines())
                        if f[0] == name), None)
            sh([*BUILDAH, "umount", ctr], rep.remaining(120))
            if uid is None:
                raise StepError(f"user {name!r} not in the image's /etc/passwd")
            run.update(user=user, uid_expected=uid)
        port = free_port()
        env = ["--env", f"REGULA_API_PORT={port}"]
        base_run = [*BUILDAH, "run", "--isolation", "chroot", "--network", "host", "--user", user, *env]
        argv = [*cfg["Entrypoint"], "run", "--accelerated"]
        run.update(port=port, argv=argv)
        with rep.step("start") as rec:
            f = open(log, "w")
            daemon = subprocess.Popen([*base_run, "--env", "REGULA_LOG_FORMAT=json", ctr, "--", *argv],
                                      stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
            f.close()
            t_start = time.monotonic()
            while daemon_pid is None:
                if daemon.poll() is not None:
                    raise StepError(f"buildah run exited {daemon.returncode}:\n{log.read_text(errors='replace')[-3000:]}")
                if time.monotonic() - t_start > rep.remaining(120):
                    raise StepError("no daemon process of the image's uid under buildah run after 120 s")
                time.sleep(0.5)
                daemon_pid = find_daemon(daemon.pid, uid, argv[1:])
            run.update(buildah_pid=daemon.pid, daemon_pid=daemon_pid, daemon_uid=proc_uid(daemon_pid),
                       daemon_cmdline=proc_argv(daemon_pid))
            rec.update(daemon_pid=daemon_pid, daemon_uid=run["daemon_uid"])

        hc = cfg["Healthcheck"]
        hc_argv = healthcheck_argv(hc)
        # What an engine allows: failures in the start period do not count, then `retries` failures
        # `interval` apart make it unhealthy. Polled faster here (2 s) to time the moment.
        budget_s = ns(hc.get("StartPeriod")) + ns(hc.get("Interval")) * (hc.get("Retries") or 3)
        with rep.step("healthy") as rec:
            rec.update(argv=hc_argv, engine_budget_s=budget_s, attempts=0)
            while True:
                if daemon.poll() is not None:
                    raise StepError(f"daemon exited {daemon.returncode} before healthy:\n{log.read_text(errors='replace')[-3000:]}")
                rec["attempts"] += 1
                t0 = time.monotonic()
                try:
                    # the check's own timeout, plus buildah run's start of a chroot (seconds on vfs)
                    p = subprocess.run([*base_run, ctr, "--", *hc_argv], capture_output=True, text=True,
                                       timeout=rep.remaining(ns(hc.get("Timeout")) + 60))
                    rc, err = p.returncode, p.stderr.strip()[-300:]
                except subprocess.TimeoutExpired:
                    rc, err = None, "timed out"
                rec["last_attempt_s"] = round(time.monotonic() - t0, 1)
                if rc == 0:
                    break
                rec["last_failure"] = {"rc": rc, "stderr": err}
                if time.monotonic() - t_start > rep.remaining(budget_s):
                    raise StepError(f"Healthcheck not passing after the engine's budget {budget_s:.0f} s: {rec['last_failure']}")
                time.sleep(2)
            rec["since_start_s"] = round(time.monotonic() - t_start, 1)
            rec["within_engine_budget"] = rec["since_start_s"] <= budget_s
            run["healthy"] = True

        url = f"http://127.0.0.1:{port}/readyz"
        with rep.step("ready") as rec:
            while True:
                status, body = get_json(url)
                if status == 200 and body and body.get("ready"):
                    break
                if daemon.poll() is not None:
                    raise StepError(f"daemon exited {daemon.returncode} before ready")
                if time.monotonic() - t_start > rep.remaining(300):
                    raise StepError(f"/readyz not ready 300 s after start: {status} {body}")
                time.sleep(1)
            rec["since_start_s"] = round(time.monotonic() - t_start, 1)
            rec["checks"] = body["checks"]
            run["ready"] = True
        with rep.step("ticks") as rec:
            first = body["checks"]["ticks"]["done"]
            t0 = time.monotonic()
            while True:
                status, body = get_json(url)
                done = (body or {}).get("checks", {}).get("ticks", {}).get("done")
                if status == 200 and done is not None and done >= first + ticks:
                    break
                if time.monotonic() - t0 > rep.remaining(120):
                    raise StepError(f"ticks did not advance by {ticks} in 120 s: {first} -> {done} ({status})")
                time.sleep(1)
            rec.update(first=first, last=done, wanted=ticks)
            run["ticks_advanced"] = done - first

        with rep.step("stop") as rec:
            os.kill(daemon_pid, signal.SIGTERM)
            try:
                rc = daemon.wait(timeout=rep.remaining(120))
            except subprocess.TimeoutExpired:
                raise StepError("daemon still running 120 s after SIGTERM") from None
            text = log.read_text(errors="replace")
            m = RELINQUISH_RE.search(text)
            rec.update(exit_code=rc, relinquish_line=m.group(0) if m else None)
            run.update(exit_code=rc, relinquished=bool(m))
            if rc != 0 or not m:
                raise StepError(f"exit {rc}, relinquish logged: {bool(m)}:\n{text[-2000:]}")
            run["clean_exit"] = True
    finally:
        if daemon is not None and daemon.poll() is None:
            if daemon_pid is not None and Path(f"/proc/{daemon_pid}").exists():
                os.kill(daemon_pid, signal.SIGTERM)
            try:
                daemon.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(daemon.pid, signal.SIGKILL)
                daemon.wait()
        if log.exists():
            run["log_tail"] = log.read_text(errors="replace").splitlines()[-8:]
        if ctr is not None:
            p = subprocess.run([*BUILDAH, "rm", ctr], capture_output=True, text=True)
            run["container_removed"] = p.returncode == 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, required=True, help="report path, e.g. docs/bench/container.json")
    ap.add_argument("--cache-dir", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "regula-container",
                    help="base tarballs and build logs")
    ap.add_argument("--keep-base", action="store_true", help="reuse the cached base tarball of the same package list")
    ap.add_argument("--keep-image", action="store_true", help=f"reuse an existing {IMAGE_TAG} (checks only the run)")
    ap.add_argument("--ticks", type=int, default=5, help="ticks /readyz must advance by")
    ap.add_argument("--timeout-s", type=float, default=5400.0, help="for the whole run")
    a = ap.parse_args(argv)

    rep = Report(time.monotonic() + a.timeout_s)
    a.cache_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    try:
        with rep.step("tools"):
            check_tools()
        if a.keep_image and image_exists(IMAGE_TAG):
            rep.data["steps"].append({"name": "base_rootfs", "ok": True, "skipped": "--keep-image", "seconds": 0.0})
        else:
            build_base(rep, a.cache_dir, a.keep_base)
        build_image(rep, a.cache_dir, a.keep_image)
        cfg = inspect_image(rep)
        run_container(rep, cfg, a.cache_dir, a.ticks)
        rep.data["ok"] = True
    except Exception as exc:  # recorded in its step, or here; the report is written either way
        rep.data.setdefault("error", {"step": None, "message": f"{type(exc).__name__}: {exc}"})
    finally:
        rep.data["total_s"] = round(time.monotonic() - t0, 1)
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rep.data, indent=2) + "\n")
        print(json.dumps({k: rep.data.get(k) for k in ("ok", "error", "total_s")}), flush=True)
    return 0 if rep.data["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
