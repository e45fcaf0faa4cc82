"""Which guard clamps commissioning exploration gets (issue #15 item 3): ``regula explore``'s run
(``service.sim.simulate.run_simulation`` with ``Controller.explore()`` and
``service.sim.explore.Excitation``, no store) on the example site, one day per season by default,
and each explore decision's clamps counted by kind.

* ``out_of_range``: decisions with a range clamp (deadband / setpoint bounds, airflow max / floor,
  non-finite): exploration must cause none.
* ``rate_only``: decisions the guard only ramped (temperature / airflow rate limit).
* ``setpoint_bounds_after_rate_limit``: setpoint bounds met together with the temperature rate limit
  (the ramped centre, not the proposal, left the range), counted within ``out_of_range`` as well.
* ``proposals_out_of_range``: proposals the guard's range checks alone (``check_many(...,
  rate_limit=False)``, a fresh guard of the same zones and config) would change.
* ``rate_limited_at_hold_end``: decisions on the last tick of a hold still ramped (the held level
  not reached within the hold).

    nice -n 19 python bench/explore_clamps.py [--rules g36,rbc_min_airflow,rbc] --json out/explore-clamps.json

ISO PMV comfort (no model to load). About 15 s per rule.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.provenance import commit_label  # noqa: E402
from policies import guard as g  # noqa: E402

RATE = {g.TEMP_RATE_LIMIT, g.AIRFLOW_RATE_LIMIT}
PERIODS = ((1, 9), (4, 10), (7, 31), (10, 9))  # bench/control.py's explore periods (month, day)


def measure(site, *, days: float, month: int, day: int, seed: int, hold_ticks: int) -> dict:
    from policies.comfort import IsoPmvComfort
    from service.control.names import Source
    from service.sim.explore import Excitation
    from service.sim.simulate import Controller, run_simulation

    by_kind: Counter = Counter()
    n = {"decisions": 0, "clamped": 0, "out_of_range": 0, "rate_only": 0,
         "setpoint_bounds_after_rate_limit": 0,
         "proposals_out_of_range": 0, "rate_limited_at_hold_end": 0}
    excitation = Excitation(seed=seed, hold_ticks=hold_ticks)
    ranges = g.SafetyGuard({z.id: z for z in site.zones}, site.guard, site.site.deadband_c)

    def on_tick(report) -> None:
        explored = [o for o in report.outcomes if o.source == Source.EXPLORE]
        if explored:
            _, range_clamps = ranges.check_many([o.zone_id for o in explored], [o.proposed for o in explored],
                                                rate_limit=False)
            n["proposals_out_of_range"] += sum(bool(c) for c in range_clamps)
        hold_end = (excitation._ticks - 1) % hold_ticks == hold_ticks - 1
        for o in explored:
            kinds = {c.split(":")[0] for c in o.clamps}
            if hold_end and kinds & RATE:
                n["rate_limited_at_hold_end"] += 1
            n["decisions"] += 1
            by_kind.update(kinds)
            if kinds:
                n["clamped"] += 1
            if kinds - RATE:
                n["out_of_range"] += 1
            elif kinds:
                n["rate_only"] += 1
            if {g.SETPOINT_BOUNDS, g.TEMP_RATE_LIMIT} <= kinds:
                n["setpoint_bounds_after_rate_limit"] += 1

    run_simulation(site, Controller.explore(), days=days, store=None, comfort=IsoPmvComfort(),
                   start_month=month, start_day=day, seed=seed, behaviour=excitation, on_tick=on_tick)
    return {"start": f"{month:02d}-{day:02d}", **n, "clamps_by_kind": dict(sorted(by_kind.items()))}


def around(site, rule: str, args) -> dict:
    """Every period of exploration around ``rule``, and their totals."""
    site = site.model_copy(update={"site": site.site.model_copy(update={"fallback_controller": rule})})
    runs = [measure(site, days=args.days, month=m, day=d, seed=args.seed, hold_ticks=args.hold_ticks)
            for m, d in PERIODS]
    total: Counter = Counter()
    kinds: Counter = Counter()
    for r in runs:
        total.update({k: v for k, v in r.items() if isinstance(v, int)})
        kinds.update(r["clamps_by_kind"])
    dec = total["decisions"]
    return {"periods": runs,
            "total": {**dict(total), "clamps_by_kind": dict(sorted(kinds.items())),
                      "clamped_share": round(total["clamped"] / dec, 4) if dec else 0.0,
                      "out_of_range_share": round(total["out_of_range"] / dec, 4) if dec else 0.0}}


def main() -> None:
    from service.site import load_site

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--site", default=str(ROOT / "sites" / "medium-office-chicago.toml"))
    ap.add_argument("--days", type=float, default=1.0, help="Simulated days per period")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hold-ticks", type=int, default=4)
    ap.add_argument("--rules", default="g36,rbc_min_airflow,rbc",
                    help="Rules to explore around (fallback_controller)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    site = load_site(args.site)
    out = {"argv": sys.argv[1:], "commit": commit_label(), "comfort_model": "iso", "site": site.site.name,
           "days_per_period": args.days, "seed": args.seed, "hold_ticks": args.hold_ticks,
           "rules": {rule: around(site, rule, args) for rule in args.rules.split(",")}}
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
