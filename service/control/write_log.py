"""The process log of the BMS's answer to our writes: a zone outranked by a higher BACnet priority
(and released again), and the relinquish at shutdown, each logged once per change with the zone
and the priority concerned. The decision log and the counters have the per-tick detail; this is
what an operator reading the daemon's log needs to see."""

from __future__ import annotations

import logging
import re
from typing import Iterable, Mapping

log = logging.getLogger("service.loop")

_PRIORITY = re.compile(r"priority (\d+)")


def holding_priorities(reason: str) -> tuple[int, ...]:
    """"heating_setpoint held at priority 8 (30); ..." -> (8,)"""
    return tuple(sorted({int(p) for p in _PRIORITY.findall(reason)}))


class OutrankLog:
    """Per zone (or AHU: ``noun="ahu"``), the priorities holding it above ours; a line when that changes."""

    def __init__(self, noun: str = "zone") -> None:
        self.noun = noun
        self.held: dict[str, tuple] = {}

    def update(self, written: Iterable[str], outranked: Mapping[str, str], our_priority: int | None = None) -> None:
        ours = f" (Regula writes at {our_priority})" if our_priority is not None else ""
        for zid, why in outranked.items():
            key = holding_priorities(why) or (why,)
            if self.held.get(zid) != key:
                self.held[zid] = key
                prio = ", ".join(map(str, key)) if holding_priorities(why) else "a higher priority"
                log.warning("%s %s outranked: held at priority %s%s; not written until released: %s",
                            self.noun, zid, prio, ours, why)
        for zid in written:
            key = self.held.pop(zid, None)
            if key is not None:
                log.warning("%s %s no longer outranked (was held at priority %s): written again%s", self.noun,
                            zid, ", ".join(map(str, key)), ours)


def log_relinquish(zone_ids: Iterable[str], our_priority: int | None, why: str,
                   still_held: Mapping[str, tuple] | None = None, what_plural: str = "zones") -> None:
    """One line: which zones (or ``what_plural="AHUs"``) were handed back, at which priority, and which stay
    held above."""
    ids = sorted(zone_ids)
    what = f"priority {our_priority}" if our_priority is not None else "Regula's setpoints"
    above = ""
    if still_held:
        above = "; held above by others: " + ", ".join(
            f"{z} at priority {', '.join(map(str, k))}" for z, k in sorted(still_held.items()))
    log.warning("%s: relinquished %s on %d %s (%s)%s", why, what, len(ids), what_plural, ", ".join(ids), above)
