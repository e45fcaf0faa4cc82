"""Wall time of a simulated year: ``regula simulate``'s code path (service.sim.simulate.run_simulation)
on the example site (sites/medium-office-chicago.toml, 15 zones, 9-minute ticks of 3 EnergyPlus
timesteps) under ``rbc``, without a store and with SQLite (issue #16 item 2: a year in <= 3 min
without a store, <= 4 min with SQLite).

    nice -n 10 python bench/sim_speed.py --json docs/bench/sim_speed.json [--days 365 | --quick]
        [--stores none sqlite] [--floor] [--controller rbc]

Per run, each tick is split into

* ``eplus_wait``: time in the adapter's ``_Simulation.step`` (the caller blocked while EnergyPlus
  applies the actions and runs the tick's timesteps, callbacks and queue hand-offs included), of
  which ``eplus_thread_cpu`` is the EnergyPlus thread's CPU time (the rest is hand-off latency or
  the thread waiting for a core);
* ``loop_work``: everything else between one tick and the next (the loop's phases, the KPIs,
  persisting), with the loop's own phase medians (TickReport.timings; ``read`` holds the wait).

``wall_s_per_year`` = set-up (sizing, warmup) + mean tick wall x ticks of 365 days; ``scaled``
says whether that was measured over a full year or scaled from ``--days``. ``--floor`` adds
EnergyPlus alone on the same edited model: stepped through the adapter with no writes (its
callbacks and hand-offs, no loop), and run straight through without callbacks.

``behaviour_sha256`` digests every tick's comfort, ISO PMV, power estimate, validity and guarded
commands: two code versions with equal digests behaved the same.

Prints JSON (argv, git commit, seed, load average before/after, the comfort model) and writes a PNG
of where a tick's time goes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.provenance import commit_label, emit  # noqa: E402

SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
TARGET_S = {"none": 180.0, "sqlite": 240.0}  # issue #16 item 2: a simulated year's wall time
YEAR_DAYS = 365


class _StepClock:
    """Wraps ``_Simulation.send`` / ``receive`` (``step`` is the two in a row) for the process: the
    seconds the caller spent in them (waiting for EnergyPlus), and the EnergyPlus thread's CPU
    seconds from a tick's send to its observation (its POSIX thread CPU clock). With the adapter's
    ``step_ahead`` the loop's post-write work runs between the two: the wait is then what
    EnergyPlus took beyond that work."""

    def __init__(self) -> None:
        from adapters.energyplus import simulation

        self.cls = simulation._Simulation
        self.original = (self.cls.send, self.cls.receive)
        self.waits: list[float] = []
        self.cpu: list[float] = []

    def __enter__(self) -> "_StepClock":
        send, receive = self.original
        waits, cpu = self.waits, self.cpu
        sent: dict[int, tuple[float, float, object]] = {}  # id(sim) -> (seconds in send, thread CPU at send, clock)

        def _thread_cpu(sim):
            thread = sim._thread
            clock = time.pthread_getcpuclockid(thread.ident) if thread is not None and thread.is_alive() else None
            return clock, (time.clock_gettime(clock) if clock is not None else 0.0)

        def timed_send(sim, actions):
            clock, c0 = _thread_cpu(sim)
            t0 = time.perf_counter()
            try:
                return send(sim, actions)
            finally:
                sent[id(sim)] = (time.perf_counter() - t0, c0, clock)

        def timed_receive(sim):
            in_send, c0, clock = sent.pop(id(sim), (0.0, 0.0, None))
            t0 = time.perf_counter()
            try:
                return receive(sim)
            finally:
                waits.append(in_send + time.perf_counter() - t0)
                try:
                    cpu.append(time.clock_gettime(clock) - c0 if clock is not None else float("nan"))
                except OSError:  # the thread ended inside the call (the run period's end)
                    cpu.append(float("nan"))

        self.cls.send, self.cls.receive = timed_send, timed_receive
        return self

    def __exit__(self, *exc) -> None:
        self.cls.send, self.cls.receive = self.original

    def reset(self) -> None:
        self.waits.clear()
        self.cpu.clear()


def _ms(x: float) -> float:
    return round(1000.0 * x, 3)


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def run_once(site, controller: str, days: float, store_kind: str, comfort, workdir: Path,
             sync_commits: bool = False, step_ahead: bool | None = None) -> dict:
    """One ``run_simulation`` as ``regula simulate`` calls it; per-tick timings."""
    from service.sim.simulate import Controller, run_simulation, ticks_per_day
    from service.store.db import Store

    store = None
    if store_kind == "sqlite":  # regula simulate's store has sync_commits=False (service/cli/main.py)
        store = Store(f"sqlite:///{workdir / f'sim-{time.time_ns()}.db'}", sync_commits=sync_commits)
        store.upgrade()
    ticks_wall: list[float] = []
    phases: dict[str, list[float]] = {}
    cpu_main: list[float] = []
    marks = {"t": None, "c": None, "p0": None, "n": 0}
    digest = hashlib.sha256()  # what the run decided and assessed: equal digests, equal behaviour

    def on_tick(report) -> None:
        now, c = time.perf_counter(), time.thread_time()
        for a in (report.comfort_index, report.iso_pmv, report.power_estimate_w, report.valid):
            digest.update(a.tobytes())
        digest.update(repr([(o.source, o.clamps, o.command and (o.command.zone_temp_setpoint_c, o.command.deadband_c,
                                                                o.command.supply_airflow_setpoint_cfm))
                            for o in report.outcomes]).encode())
        if marks["t"] is not None:
            ticks_wall.append(now - marks["t"])
            cpu_main.append(c - marks["c"])
        else:
            marks["p0"] = time.process_time()
        marks["t"], marks["c"] = now, c
        marks["p1"], marks["n"] = time.process_time(), marks["n"] + 1
        for k, v in report.timings.items():
            phases.setdefault(k, []).append(v)

    load_before = _load()
    t0 = time.perf_counter()
    with _StepClock() as clock:
        kpis = run_simulation(site, Controller.parse(controller), days=days, store=store, comfort=comfort,
                              run_name=f"sim-speed {controller} {time.time_ns()}", on_tick=on_tick,
                              step_ahead=step_ahead)
        total_s = time.perf_counter() - t0
        waits, eplus_cpu = list(clock.waits), list(clock.cpu)
    if store is not None:
        store.close()
    # Tick k's wall (k >= 1) runs from report k-1 to report k and holds step call k (the first
    # reading comes from set-up, without a step call).
    n = min(len(ticks_wall), len(waits))
    ticks_wall, waits, eplus_cpu, cpu_main = ticks_wall[:n], waits[:n], eplus_cpu[:n], cpu_main[:n]
    tick_s = statistics.fmean(ticks_wall)
    ticking_s = sum(ticks_wall)
    setup_s = total_s - ticking_s
    per_year_ticks = YEAR_DAYS * ticks_per_day(site)
    wait_s = statistics.fmean(waits)
    cpu_ok = [c for c in eplus_cpu if c == c]
    per_year = setup_s + tick_s * per_year_ticks
    return {
        "store": store_kind, "controller": controller, "days": days, "ticks": kpis["ticks"],
        "step_ahead": kpis["step_ahead"],  # as run_simulation decided it (None: on with a store)
        "scaled": days < YEAR_DAYS, "wall_s": round(total_s, 2), "setup_s": round(setup_s, 2),
        "wall_s_per_year": round(per_year, 1), "ratio_to_target": round(per_year / TARGET_S[store_kind], 3),
        "target_s_per_year": TARGET_S[store_kind],
        "per_tick_ms": {
            "wall_mean": _ms(tick_s), "wall_median": _ms(statistics.median(ticks_wall)),
            "eplus_wait_mean": _ms(wait_s), "eplus_wait_median": _ms(statistics.median(waits)),
            "eplus_thread_cpu_mean": _ms(statistics.fmean(cpu_ok)) if cpu_ok else None,
            "loop_work_mean": _ms(tick_s - wait_s),
            "main_thread_cpu_mean": _ms(statistics.fmean(cpu_main)),
            # every thread's CPU (loop, EnergyPlus, store writer): what a busy machine's cores pay
            "process_cpu_mean": _ms((marks["p1"] - marks["p0"]) / max(1, marks["n"] - 1)),
        },
        "loop_phases_median_ms": {k: _ms(statistics.median(v)) for k, v in phases.items()},
        "load_before": load_before, "load_after": _load(),
        "kpi": {k: kpis[k] for k in ("energy_kwh", "tdis_kh_per_zone", "ticks") if k in kpis},
        "behaviour_sha256": digest.hexdigest()[:16],
    }


def floor_runs(site, days: float) -> dict:
    """EnergyPlus alone on the run's edited model: (a) stepped through the adapter with no writes,
    (b) straight through, no callbacks."""
    from adapters.energyplus.options import EnergyPlusOptions
    from adapters.energyplus.simulation import _Simulation
    from adapters.energyplus.runtime import _api
    from adapters.factory import with_adapter_options
    from service.sim.simulate import ticks_per_day
    import math
    import shutil

    site = with_adapter_options(site, days=max(1, math.ceil(days)))
    opts = EnergyPlusOptions.parse(site.adapter.options)
    zones = {z.id: z.points["zone"] for z in site.zones}
    t0 = time.perf_counter()
    sim = _Simulation(opts, zones)
    setup_s = time.perf_counter() - t0
    keep = Path(tempfile.mkdtemp(prefix="regula-sim-speed-"))
    model_copy = keep / "in.epJSON"
    shutil.copy(sim.model_file, model_copy)
    weather = opts.weather_path()
    from adapters.base import SimulationFinished

    waits = []
    try:
        while True:
            t = time.perf_counter()
            try:
                sim.step([])
            except SimulationFinished:
                break
            waits.append(time.perf_counter() - t)
    finally:
        sim.close()
    stepped_s = time.perf_counter() - t0
    api = _api()
    st = api.state_manager.new_state()
    api.runtime.set_console_output_status(st, False)
    t1 = time.perf_counter()
    rc = api.runtime.run_energyplus(st, ["-d", str(keep / "out"), "-w", str(weather), str(model_copy)])
    plain_s = time.perf_counter() - t1
    api.state_manager.delete_state(st)
    shutil.rmtree(keep, ignore_errors=True)
    n_days = max(1, math.ceil(days))
    per_year_ticks = YEAR_DAYS * ticks_per_day(site)
    return {
        "days": n_days, "scaled": n_days < YEAR_DAYS,
        "stepped_no_writes": {"wall_s": round(stepped_s, 2), "setup_s": round(setup_s, 2),
                              "per_tick_ms": _ms(statistics.fmean(waits)),
                              "wall_s_per_year": round(setup_s + statistics.fmean(waits) * per_year_ticks, 1)},
        # Sizing and warmup are not separable without callbacks: the year takes the stepped run's
        # set-up as theirs (it also holds the model's conversion: an upper bound on them).
        "plain_run": {"rc": rc, "wall_s": round(plain_s, 2),
                      "wall_s_per_year_approx": round(plain_s + max(0.0, plain_s - setup_s) * (YEAR_DAYS / n_days - 1), 1)},
    }


def plot(results: list[dict], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [f"{r['store']}{' ahead' if r.get('step_ahead') else ''}\n{r.get('label', '')}" for r in results]
    wait = [r["per_tick_ms"]["eplus_wait_mean"] for r in results]
    cpu = [min(r["per_tick_ms"]["eplus_thread_cpu_mean"] or 0.0, w) for r, w in zip(results, wait)]
    loop = [r["per_tick_ms"]["loop_work_mean"] for r in results]
    ax.bar(labels, cpu, label="EnergyPlus thread CPU")
    ax.bar(labels, [w - c for w, c in zip(wait, cpu)], bottom=cpu, label="EnergyPlus wait, not its CPU")
    ax.bar(labels, loop, bottom=wait, label="loop work")
    for kind, target in TARGET_S.items():
        ax.axhline(1000.0 * target / (YEAR_DAYS * 160), ls="--", lw=1, color="red" if kind == "none" else "purple",
                   label=f"target ({kind}: {target / 60:.0f} min/year)")
    ax.set_ylabel("ms per 9-min tick (mean)")
    ax.set_title("Where a simulated tick's time goes (rbc, 15 zones)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--days", type=float, default=YEAR_DAYS)
    ap.add_argument("--quick", action="store_true", help="3 days (scaled to a year)")
    ap.add_argument("--stores", nargs="+", choices=["none", "sqlite"], default=["none", "sqlite"])
    ap.add_argument("--controller", default="rbc")
    ap.add_argument("--site", type=Path, default=SITE_FILE)
    ap.add_argument("--seed", type=int, default=0, help="the simulation's seed (sensor noise)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per store, interleaved")
    ap.add_argument("--floor", action="store_true", help="also EnergyPlus alone (no loop, no writes)")
    ap.add_argument("--label", default="", help="a name for this code version in the JSON and PNG")
    ap.add_argument("--sync-commits", action="store_true", help="SQLite: fsync every tick's commit (the daemon's store)")
    ap.add_argument("--step-ahead", nargs="+", choices=["auto", "on", "off"], default=["auto"],
                    help="the EnergyPlus adapter's step_ahead (auto, as regula simulate: on with a store); "
                         "several: an A/B in this process")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args()
    days = 3.0 if args.quick else args.days
    commit = commit_label()  # of the code this process loaded (a year's run outlasts edits)

    from adapters.factory import with_adapter_options
    from policies.comfort_gbdt import load_default_comfort
    from service.settings import Settings
    from service.site import load_site

    site = with_adapter_options(load_site(args.site), seed=args.seed)
    settings = Settings(site_file=args.site)
    comfort, why = load_default_comfort(settings.model_dir, site.site.comfort_model)  # as regula simulate
    work = Path(tempfile.mkdtemp(prefix="regula-sim-speed-"))
    results = []
    for _ in range(args.repeat):
        for kind in args.stores:
            for ahead in args.step_ahead:
                r = run_once(site, args.controller, days, kind, comfort, work, sync_commits=args.sync_commits,
                             step_ahead=None if ahead == "auto" else ahead == "on")
                r["label"] = args.label
                results.append(r)
                print(json.dumps({k: r[k] for k in ("store", "step_ahead", "wall_s_per_year", "per_tick_ms",
                                                    "load_after")}), file=sys.stderr)
    summary = {
        "argv": sys.argv[1:], "git_commit": commit, "seed": args.seed, "site": str(args.site),
        "comfort_model": getattr(comfort, "name", type(comfort).__name__), "comfort_fallback_reason": why,
        "cpus": os.cpu_count(), "label": args.label, "sqlite_sync_commits": args.sync_commits, "results": results,
    }
    if args.floor:
        summary["floor"] = floor_runs(site, days)
    emit(summary, args.json)
    png = args.png or (args.json.with_suffix(".png") if args.json else work / "sim_speed.png")
    plot(results, png)
    print(f"wrote {png}", file=sys.stderr)


if __name__ == "__main__":
    main()
