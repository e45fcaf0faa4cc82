"""Rule baselines over whole years: native, rbc, rbc_min_airflow and g36 (Guideline 36).

Each controller runs the shipped medium-office site (service.sim.simulate, 9-minute ticks) on

* ``chicago``: the building's own weather (Chicago O'Hare TMY3; the HVAC sized with it), and
* ``champaign``: University of Illinois-Willard TMY3 with the HVAC hard-sized from the Chicago
  design (EnergyPlusOptions.sizing_weather, as bench/control.py's unseen weather): only the
  weather changes.

Reported per run: HVAC metered electricity and gas (Electricity:HVAC, NaturalGas:HVAC) and their
sum, tdis (K.h per zone outside the seasonal band while occupied), the share of occupied
zone-ticks outside the band, safe-airflow violations, AHU ticks written / degraded; per weather
the ratio of each controller's energy to ``native`` (run in the same process) and g36 against
rbc_min_airflow. A PNG plots energy against tdis, one point per controller and weather.

Every run is cached under ``--workdir`` by its settings, so an interrupted benchmark resumes.
``--period M-D:DAYS`` (repeatable) replaces the year by shorter periods whose KPIs are summed.

    nice -n 10 python bench/rules_year.py --json docs/bench/rules-year.json --png docs/bench/rules-year.png
    python bench/rules_year.py --period 1-23:14 --period 7-10:14 --json fortnights.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.datasets import cache_key  # noqa: E402

CHICAGO = "USA_IL_Chicago-OHare.Intl.AP.725300_TMY3.epw"
CHAMPAIGN = "USA_IL_University.of.Illinois-Willard.AP.725315_TMY3.epw"
WEATHERS = {"chicago": (CHICAGO, None), "champaign": (CHAMPAIGN, CHICAGO)}  # name -> (weather, sizing weather)
CONTROLLERS = ("native", "rbc", "rbc_min_airflow", "g36")
SITE_FILE = ROOT / "sites" / "medium-office-chicago.toml"
SUM_KEYS = ("energy_kwh", "energy_electricity_kwh", "energy_gas_kwh", "tdis_kh_per_zone", "tdis_cold_kh_per_zone",
            "tdis_warm_kh_per_zone", "safe_airflow_violations", "ticks", "occupied_zone_ticks", "degraded_zone_ticks",
            "ahu_ticks", "ahu_written_ticks", "ahu_degraded_ticks", "wall_s")


def _period(text: str) -> tuple[int, int, int]:
    try:
        date, days = text.split(":")
        m, d = date.split("-")
        return int(m), int(d), int(days)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--period wants M-D:DAYS (e.g. 1-23:14), got {text!r}") from None


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), transient=False)


def run_all(args) -> dict[str, dict[str, dict]]:
    from adapters.factory import with_adapter_options
    from service.sim.simulate import Controller, run_simulation, ticks_per_day
    from service.site import load_site

    site = with_adapter_options(load_site(args.site), prime_vav_minimum=True)
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    periods = args.period or [(1, 1, 365)]
    results: dict[str, dict[str, dict]] = {w: {} for w in args.weathers}
    with _progress() as prog:
        overall = prog.add_task("runs", total=len(args.weathers) * len(args.controllers) * len(periods))
        for wname in args.weathers:
            weather, sizing = WEATHERS[wname]
            wsite = with_adapter_options(site, weather=weather, sizing_weather=sizing)
            for ctl in args.controllers:
                parts = []
                for m, d, days in periods:
                    key = cache_key({"ctl": ctl, "weather": weather, "sizing": sizing, "start": [m, d], "days": days,
                                     "seed": args.seed, "adapter": wsite.adapter.options,
                                     "ahus": [a.model_dump() for a in wsite.ahus], "guard": wsite.guard.model_dump(),
                                     "v": 1})
                    path = work / f"{wname}-{ctl}-{m:02d}{d:02d}-{days}d-{key}.json"
                    if not path.is_file():
                        task = prog.add_task(f"{wname} {ctl} {m}/{d} +{days} d", total=days * ticks_per_day(site))
                        t0 = time.perf_counter()
                        k = run_simulation(wsite, Controller.parse(ctl), days=days, store=None, weather=weather,
                                           start_month=m, start_day=d, seed=args.seed,
                                           on_tick=lambda r, t=task: prog.advance(t))
                        k["wall_s"] = round(time.perf_counter() - t0, 1)
                        prog.remove_task(task)
                        path.write_text(json.dumps(k, indent=2, default=str))
                    parts.append(json.loads(path.read_text()))
                    prog.advance(overall)
                results[wname][ctl] = combine(parts)
    return results


def combine(parts: list[dict]) -> dict:
    """KPIs of several periods as one: sums, and the occupied-weighted share outside the band."""
    out = {k: round(sum(p.get(k, 0) for p in parts), 3) for k in SUM_KEYS}
    occ = sum(p["occupied_zone_ticks"] for p in parts)
    out["occupied_outside_band_pct"] = round(
        sum(p["occupied_outside_band_pct"] * p["occupied_zone_ticks"] for p in parts) / max(occ, 1), 3)
    sources: dict[str, int] = {}
    for p in parts:
        for s, n in p.get("decisions_by_source", {}).items():
            sources[s] = sources.get(s, 0) + n
    out["decisions_by_source"] = sources
    return out


def summarize(results: dict[str, dict[str, dict]]) -> dict:
    """Energy ratio to native (same process, same weather), and g36 against rbc_min_airflow."""
    out: dict[str, dict] = {}
    for w, tab in results.items():
        s: dict[str, dict] = {}
        base = tab.get("native")
        for c, k in tab.items():
            if base:
                s[c] = {"energy_ratio_to_native": round(k["energy_kwh"] / base["energy_kwh"], 4),
                        "electricity_ratio_to_native": round(k["energy_electricity_kwh"] / base["energy_electricity_kwh"], 4),
                        "gas_ratio_to_native": round(k["energy_gas_kwh"] / base["energy_gas_kwh"], 4),
                        "tdis_change_vs_native_kh_per_zone": round(k["tdis_kh_per_zone"] - base["tdis_kh_per_zone"], 3)}
        if "g36" in tab and "rbc_min_airflow" in tab:
            g, r = tab["g36"], tab["rbc_min_airflow"]
            s["g36_vs_rbc_min_airflow"] = {
                "energy_ratio": round(g["energy_kwh"] / r["energy_kwh"], 4),
                "tdis_change_kh_per_zone": round(g["tdis_kh_per_zone"] - r["tdis_kh_per_zone"], 3),
                "less_energy_at_comfort_no_worse": bool(g["energy_kwh"] < r["energy_kwh"]
                                                        and g["tdis_kh_per_zone"] <= r["tdis_kh_per_zone"] + 1e-9),
            }
        out[w] = s
    return out


def plot(results: dict[str, dict[str, dict]], path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    markers = {"chicago": "o", "champaign": "s"}
    colors = {"native": "tab:gray", "rbc": "tab:blue", "rbc_min_airflow": "tab:green", "g36": "tab:red"}
    for w, tab in results.items():
        for c, k in tab.items():
            ax.scatter(k["tdis_kh_per_zone"], k["energy_kwh"] / 1000.0, marker=markers.get(w, "x"),
                       color=colors.get(c, "black"), s=60, label=f"{c} ({w})")
            ax.annotate(c, (k["tdis_kh_per_zone"], k["energy_kwh"] / 1000.0), textcoords="offset points",
                        xytext=(5, 4), fontsize=8)
    ax.set_xlabel("tdis [K.h per zone, occupied, outside the seasonal band]")
    ax.set_ylabel("HVAC electricity + gas [MWh]")
    ax.set_title("Rule baselines, DOE medium office\n(circles: Chicago; squares: Champaign, HVAC hard-sized from Chicago)", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--weathers", nargs="+", default=list(WEATHERS), choices=list(WEATHERS))
    ap.add_argument("--period", action="append", type=_period, help="M-D:DAYS instead of the year (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--site", default=str(SITE_FILE))
    ap.add_argument("--workdir", default=str(ROOT / "out" / "bench-rules-year"), help="run cache")
    ap.add_argument("--json", help="write the result JSON here")
    ap.add_argument("--png", help="energy vs tdis plot (default: next to --json)")
    args = ap.parse_args(argv)
    commit = _git_commit()  # the code the runs start from
    t0 = time.perf_counter()
    results = run_all(args)
    png = Path(args.png) if args.png else (Path(args.json).with_suffix(".png") if args.json else
                                            Path(args.workdir) / "rules-year.png")
    out = {
        "benchmark": "bench/rules_year.py",
        "argv": sys.argv[1:] if argv is None else argv,
        "git_commit": commit,
        "settings": {"controllers": args.controllers, "weathers": {w: {"weather": WEATHERS[w][0],
                                                                     "sizing_weather": WEATHERS[w][1] or WEATHERS[w][0]}
                                                                 for w in args.weathers},
                     "periods": [f"2017-{m:02d}-{d:02d} + {n} d" for m, d, n in (args.period or [(1, 1, 365)])],
                     "seed": args.seed, "site": str(Path(args.site).relative_to(ROOT)) if Path(args.site).is_relative_to(ROOT)
                     else args.site, "prime_vav_minimum": True, "comfort_model": "iso (not used by these KPIs)"},
        "results": results,
        "summary": summarize(results),
        "png": plot(results, png),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return out


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
