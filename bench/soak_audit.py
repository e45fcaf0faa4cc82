"""The soak's expectation arithmetic (bench/soak.py), kept apart from the store and the daemon.

What a soak run *should* have stored is derived from two sources that do not read the store:

* the schedule: the simulated building's run period (adapters.energyplus.building) gives
  ``1 + days * 24 * 60 / tick_minutes`` readings, one per tick, 00:00 to 24:00 of each day.
  Every one of them is read, whatever the faults: the fault adapter reads the building *before*
  drawing a fault ("the building moves on whether or not we hear it"), so the ticks attempted are
  the schedule, in order, and a SIGKILLed run that restarts replays from the first reading.
* the faults the adapter reports it injected (``fault_injected`` events of adapters.faults in
  the daemon's JSON log: kind, the tick time of the reading it hit, the zones it touched);
* the building's own unusable readings, as the same adapter reports them before drawing any
  fault (``building_reading_unusable``: the tick time and the zones whose raw reading is missing,
  non-finite or outside the published plausible ranges, service.control.readings.PLAUSIBLE; e.g.
  EnergyPlus' uncapped reheat at a morning start).

From them, per zone and tick (the daemon's own rules, service.control.readings / transitions):

* a tick is stored unless its read timed out (nothing is known of it, nothing is written);
* a zone is valid at a stored tick unless the building's own reading of it was unusable, a
  partial read dropped it, or an impossible jump hit
  it after it had read valid once (the jump check compares with the last valid temperature; on a
  zone's first valid reading there is none, and +25 degC on a room stays inside the plausible
  range);
* the zone's action at t is known to be in force if it was valid at t (the rule commands every
  valid zone) and no write error rejected the tick's write (one error rejects the whole write);
* a transition (zone, t) is expected when its action at t was in force and the zone is valid at
  the next scheduled tick (a gap of two periods, after a timeout, completes nothing).

Nothing else may lose a tick or a transition, the SIGKILL included (see :func:`compare`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Iterable

FAULT_KINDS = ("read_timeout", "partial_read", "jump", "write_error")


def schedule(start: datetime, days: int, tick_minutes: float) -> list[datetime]:
    """The tick times of a ``days``-day run from ``start``: both midnights included."""
    n = round(days * 24 * 60 / tick_minutes)
    period = timedelta(minutes=tick_minutes)
    return [start + k * period for k in range(n + 1)]


@dataclass
class Faults:
    """The injected faults by tick time (one record per kind and tick: a restarted run that
    replays from the first reading reports the same faults again)."""

    read_timeout: set[datetime] = field(default_factory=set)
    dropped: dict[datetime, set[str]] = field(default_factory=dict)  # partial reads
    jumped: dict[datetime, set[str]] = field(default_factory=dict)
    write_error: dict[datetime, set[str]] = field(default_factory=dict)  # the zones whose write it rejected
    building: dict[datetime, set[str]] = field(default_factory=dict)  # the building's own unusable readings

    def counts(self) -> dict[str, int]:
        return {"read_timeout": len(self.read_timeout), "partial_read": len(self.dropped),
                "jump": len(self.jumped), "write_error": len(self.write_error)}


def fault_keys(events: Iterable[dict]) -> set[tuple[str, datetime, tuple[str, ...]]]:
    """(kind, tick time, zones) of each ``fault_injected`` event."""
    return {(e["kind"], datetime.fromisoformat(e["tick_time"]), tuple(e.get("zones") or ()))
            for e in events if e.get("event") == "fault_injected"}


def building_keys(events: Iterable[dict]) -> set[tuple[datetime, tuple[str, ...]]]:
    """(tick time, zones) of each ``building_reading_unusable`` event."""
    return {(datetime.fromisoformat(e["tick_time"]), tuple(e.get("zones") or ()))
            for e in events if e.get("event") == "building_reading_unusable"}


def faults_from_events(events: Iterable[dict]) -> Faults:
    events = list(events)
    f = Faults()
    for t, zones in building_keys(events):
        f.building.setdefault(t, set()).update(zones)
    for kind, t, zones in fault_keys(events):
        if kind == "read_timeout":
            f.read_timeout.add(t)
        elif kind == "partial_read":
            f.dropped.setdefault(t, set()).update(zones)
        elif kind == "jump":
            f.jumped.setdefault(t, set()).update(zones)
        elif kind == "write_error":
            f.write_error.setdefault(t, set()).update(zones)
        else:
            raise ValueError(f"unknown fault kind {kind!r}")
    return f


def _disagreements(a: set[tuple], b: set[tuple], last: datetime, at) -> int:
    """Keys of one run and not the other before ``last``; at ``last``, the first run's missing from
    the second (the killed run's last tick may have been cut short)."""
    before = {k for k in a if at(k) < last} ^ {k for k in b if at(k) < last}
    return len(before) + len({k for k in a if at(k) == last} - b)


def replay_agrees(first: Iterable[dict], second: Iterable[dict]) -> dict:
    """Whether the run restarted after the SIGKILL injected the faults the killed run did, and
    read the same unusable readings from the building, up to where the killed run got (its last
    reported tick may have been cut short: there, only its events must be among the restarted
    run's). The fault adapter is seeded and the restarted run replays the same readings and
    writes to a deterministic simulation, so the two must agree; if they did not, the audit's
    expectation (the union) would not describe either run, and the replay did not reproduce the
    building's trajectory (e.g. a stored command not re-applied)."""
    first, second = list(first), list(second)
    a, b = fault_keys(first), fault_keys(second)
    ba, bb = building_keys(first), building_keys(second)
    # The killed run's last tick: the newest reading it reported anything of.
    times = [k[1] for k in a] + [k[0] for k in ba]
    if not times:
        return {"killed_run_faults": 0, "disagreements": 0, "building_disagreements": 0}
    last = max(times)
    return {"killed_run_faults": len(a), "killed_run_last_reported_tick": last.isoformat(),
            "disagreements": _disagreements(a, b, last, lambda k: k[1]),
            "building_disagreements": _disagreements(ba, bb, last, lambda k: k[0])}


def expected(ticks: list[datetime], zone_ids: list[str],
             faults: Faults) -> tuple[set[datetime], set[tuple[str, datetime]], dict]:
    """(ticks expected stored, transitions (zone, tick time) expected stored, the expected
    counts of degraded zone readings and rejected zone writes)."""
    stored = [t for t in ticks if t not in faults.read_timeout]
    seen_valid: set[str] = set()
    valid: dict[datetime, set[str]] = {}
    degraded = 0
    for t in stored:
        bad = (set(faults.dropped.get(t, ())) | faults.building.get(t, set())
               | (faults.jumped.get(t, set()) & seen_valid))
        degraded += len(bad)
        valid[t] = set(zone_ids) - bad
        seen_valid |= valid[t]
    transitions: set[tuple[str, datetime]] = set()
    write_rejected = 0
    for t, nxt in zip(ticks, ticks[1:]):
        if t not in valid:
            continue
        in_force = valid[t]
        if t in faults.write_error:
            write_rejected += len(faults.write_error[t])
            in_force = set()
        for z in in_force & valid.get(nxt, set()):
            transitions.add((z, t))
    return set(stored), transitions, {"degraded_zone_readings": degraded, "write_errors": write_rejected}


def _iso(v):
    return v.isoformat() if isinstance(v, datetime) else v


def _first(items, n: int = 10) -> list:
    """The first few (by time) of a set of tick times or (zone, tick time) keys, for the JSON."""
    return [[_iso(v) for v in x] if isinstance(x, tuple) else _iso(x)
            for x in sorted(items, key=lambda x: x[::-1] if isinstance(x, tuple) else x)[:n]]


def compare(exp_ticks: set[datetime], exp_transitions: set[tuple[str, datetime]],
            stored_ticks: list[datetime], stored_transitions: list[tuple[str, datetime]]) -> dict:
    """The store against the expectation: lost (expected, absent), unexpected (stored, not
    expected), duplicated (stored more than once). The audit allows none of them, the tick in
    flight at the SIGKILL included: its rows reach the spool (fsync'd) before the BMS write, so
    either they were spooled, and the restart drains them into the store first (its decisions
    marked unconfirmed), or they were not, nothing of the tick reached the building, and the
    restarted run, replaying the stored ticks to the simulated building, runs that tick afresh.
    The transition out of it is formed by the restart's replay, which writes the stored action
    to the building again."""
    tick_counts = Counter(stored_ticks)
    tr_counts = Counter(stored_transitions)
    lost_tr = exp_transitions - set(tr_counts)
    unexpected_tr = set(tr_counts) - exp_transitions
    per_zone: dict[str, dict[str, int]] = {}
    for z, _ in exp_transitions | set(tr_counts):
        per_zone.setdefault(z, {"expected": 0, "stored": 0, "lost": 0, "unexpected": 0})
    for z, _ in exp_transitions:
        per_zone[z]["expected"] += 1
    for (z, _), n in tr_counts.items():
        per_zone[z]["stored"] += n
    for z, _ in lost_tr:
        per_zone[z]["lost"] += 1
    for z, _ in unexpected_tr:
        per_zone[z]["unexpected"] += 1
    return {
        "ticks": {"expected": len(exp_ticks), "stored": len(stored_ticks),
                  "lost": len(exp_ticks - set(tick_counts)), "unexpected": len(set(tick_counts) - exp_ticks),
                  "duplicates": len(stored_ticks) - len(tick_counts),
                  "lost_first": _first(exp_ticks - set(tick_counts)),
                  "unexpected_first": _first(set(tick_counts) - exp_ticks)},
        "transitions": {"expected": len(exp_transitions), "stored": len(stored_transitions),
                        "lost": len(lost_tr), "unexpected": len(unexpected_tr),
                        "duplicates": len(stored_transitions) - len(tr_counts),
                        "lost_first": _first(lost_tr), "unexpected_first": _first(unexpected_tr),
                        "per_zone": dict(sorted(per_zone.items()))},
    }
