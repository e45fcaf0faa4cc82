"""The BMS-side heartbeat watchdog, as a BMS program would run it (``regula bms-sim --watchdog-*``).

Regula writes a counter to its heartbeat point (``heartbeat_point``, at its command priority) every
``heartbeat_interval_s``. If the daemon dies without relinquishing (``kill -9``, power loss, a
hung host), its last setpoints stay at that priority for ever; only the BMS can notice. The program:

* every ``interval_s`` seconds, read the heartbeat's present value;
* armed once the heartbeat has been written at least once (a fresh BMS with no supervisor yet
  clears nothing);
* if the value is unchanged for ``intervals`` consecutive scans: trip: write Null at ``priority``
  on every supervised point (the zones' commandable setpoints), log it once;
* while tripped, clear the slot again on every scan (a half-alive supervisor that still writes
  setpoints but no heartbeat is not in control);
* when the heartbeat moves again, re-arm (and log it): the supervisor is back.

Set ``interval_s`` to Regula's ``heartbeat_interval_s`` (or a multiple) and ``intervals`` to 3 or more
so that a slow scan, a retry or a busy network never trips it: the timeout is ``intervals *
interval_s`` seconds. The priority is the one Regula writes at (adapter option ``priority``, 13 by
default); the slots above it (operators, life safety) are never touched.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Sequence

log = logging.getLogger(__name__)


def _active(pv: Any) -> bool:
    return getattr(pv, "_choice", "null") != "null"


@dataclass
class HeartbeatWatchdog:
    heartbeat: Any  # a local commandable object (bacpypes3)
    supervised: Sequence[tuple[str, Any]]  # (name, local commandable object)
    intervals: int = 3
    interval_s: float = 15.0
    priority: int = 13
    armed: bool = False
    tripped: bool = False
    unchanged: int = 0
    trips: int = 0
    _last: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.intervals < 1 or not self.interval_s > 0 or not 1 <= self.priority <= 16:
            raise ValueError("watchdog: intervals >= 1, interval_s > 0, 1 <= priority <= 16")

    @property
    def timeout_s(self) -> float:
        return self.intervals * self.interval_s

    def scan(self) -> int:
        """One scan of the program; returns the number of slots it cleared."""
        value = float(self.heartbeat.presentValue)
        written = any(_active(pv) for pv in self.heartbeat.priorityArray)
        if not self.armed:
            if written:
                self.armed, self._last, self.unchanged = True, value, 0
            return 0
        if value != self._last:
            self._last, self.unchanged = value, 0
            if self.tripped:
                self.tripped = False
                log.warning("watchdog: heartbeat moving again (%g): supervision resumed", value)
            return 0
        self.unchanged += 1
        if self.unchanged < self.intervals:
            return 0
        cleared = self._clear()
        if not self.tripped:
            self.tripped = True
            self.trips += 1
            log.warning("watchdog: heartbeat unchanged at %g for %d intervals of %g s (%g s): cleared priority %d "
                        "on %d of %d supervised points", value, self.unchanged, self.interval_s, self.timeout_s,
                        self.priority, cleared, len(self.supervised))
        elif cleared:
            log.warning("watchdog: still tripped: cleared priority %d again on %d points", self.priority, cleared)
        return cleared

    def _clear(self) -> int:
        from bacpypes3.basetypes import PriorityValue

        n = 0
        for _name, obj in self.supervised:
            if _active(obj.priorityArray[self.priority - 1]):
                obj.priorityArray[self.priority - 1] = PriorityValue(null=())  # recalculates presentValue
                n += 1
        return n
