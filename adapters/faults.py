"""Fault injection around any adapter, for soak tests and chaos drills (never on by default).

Configured in the site file as ``[adapter.options.fault_injection]``: per read, the probability
of a whole-read timeout, of a partial read (some zones missing), and of an impossible jump in one
zone's temperature; per write, the probability of a write error. Seeded: a drill replays.

Every injected fault is logged (logger ``adapters.faults``, WARNING) as a ``fault_injected``
event: its kind, the tick time of the reading it hit (a write error: the tick's reading), the
zones it touched, and the running count per kind (:attr:`FaultInjectingAdapter.injected`). In the
JSON log format (``REGULA_LOG_FORMAT=json``) these are the line's keys: what a drill's audit
(bench/soak.py) derives the ticks and transitions it expects from. Logging changes no control.

The building's own readings can be unusable too (EnergyPlus' uncapped reheat reports supply air
above the validator's published range at a morning start): before drawing any fault, each raw
reading is checked against those published ranges (adapters.base.ZONE_READING_PLAUSIBLE, the validator's too; the points
a tick needs missing or non-finite, an unusable outdoor reading) and the zones that fail are
logged as a ``building_reading_unusable`` event (tick time, zones, the failing field per zone), so
an audit knows them without reading the store or asking the daemon's validator.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from datetime import datetime
from typing import Sequence

from pydantic import BaseModel, ConfigDict, Field

from adapters.base import (
    ZONE_READING_PLAUSIBLE as PLAUSIBLE,
    ZONE_READING_REQUIRED as REQUIRED_FIELDS,
    AdapterError,
    BMSAdapter,
    SiteReading,
    WriteResult,
    ZoneCommand,
)

log = logging.getLogger(__name__)
FAULT_KINDS = ("read_timeout", "partial_read", "jump", "write_error")


def building_unusable(reading: SiteReading) -> dict[str, str]:
    """zone -> the first field of the building's own reading that no tick can use: missing
    (the zone or one of the points a tick needs), non-finite, or outside the published plausible
    range; every zone (field ``outdoor``) when the outdoor reading is missing or non-finite. The
    zones whose reading passes these checks are not listed (the validator's further checks need
    the site's configuration or the zone's history: box maxima, staleness, jumps)."""
    zone_ids = sorted(set(reading.zones) | set(reading.zone_errors))
    if not all(v is not None and math.isfinite(v) for v in (reading.outdoor_air_temp_c, reading.outdoor_rh_pct)):
        return dict.fromkeys(zone_ids, "outdoor")
    out: dict[str, str] = {}
    for zid in zone_ids:
        z = reading.zones.get(zid)
        if z is None:
            out[zid] = "missing"
            continue
        for f in REQUIRED_FIELDS:
            v = getattr(z, f)
            if v is None or not math.isfinite(v):
                out[zid] = f
                break
            if f in PLAUSIBLE and not PLAUSIBLE[f][0] <= v <= PLAUSIBLE[f][1]:
                out[zid] = f
                break
    return out


class FaultInjection(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    seed: int = 0
    read_timeout_prob: float = Field(default=0.0, ge=0, le=1)
    partial_read_prob: float = Field(default=0.0, ge=0, le=1)
    jump_prob: float = Field(default=0.0, ge=0, le=1)
    write_error_prob: float = Field(default=0.0, ge=0, le=1)


class FaultInjectingAdapter:
    def __init__(self, inner: BMSAdapter, config: FaultInjection):
        self.inner = inner
        self.config = config
        self.rng = random.Random(config.seed)
        self.injected = dict.fromkeys(FAULT_KINDS, 0)
        self.building_unusable_ticks = 0  # raw readings with at least one unusable zone (no fault of ours)
        self._tick_time: datetime | None = None  # of the last reading: the tick a write belongs to

    def _injected(self, kind: str, zones: Sequence[str]) -> None:
        self.injected[kind] += 1
        t = self._tick_time.isoformat() if self._tick_time is not None else None
        fields = {"kind": kind, "tick_time": t, "zones": list(zones), "injected": dict(self.injected)}
        log.warning("injected fault: %s at %s (%s)", kind, t, ", ".join(zones) or "all zones",
                    extra={"event": "fault_injected", "fields": fields})

    def read_zones(self) -> SiteReading:
        reading = self.inner.read_zones()  # the building moves on whether or not we hear it
        self._tick_time = reading.timestamp
        unusable = building_unusable(reading)  # before any fault: the building's own
        if unusable:
            self.building_unusable_ticks += 1
            t = reading.timestamp.isoformat()
            fields = {"tick_time": t, "zones": sorted(unusable), "fields": unusable,
                      "ticks_so_far": self.building_unusable_ticks}
            log.warning("building reading unusable at %s: %s", t, ", ".join(f"{z} ({f})" for z, f in sorted(unusable.items())),
                        extra={"event": "building_reading_unusable", "fields": fields})
        c = self.config
        if self.rng.random() < c.read_timeout_prob:
            self._injected("read_timeout", [])
            raise AdapterError("injected fault: BMS read timed out")
        zones = dict(reading.zones)
        errors = dict(reading.zone_errors)
        if zones and self.rng.random() < c.partial_read_prob:
            dropped = self.rng.sample(sorted(zones), k=max(1, len(zones) // 5))
            for zid in dropped:
                zones.pop(zid)
                errors[zid] = "injected fault: no answer"
            self._injected("partial_read", sorted(dropped))
        if zones and self.rng.random() < c.jump_prob:
            zid = self.rng.choice(sorted(zones))
            z = zones[zid]
            if z.zone_air_temp_c is not None:
                zones[zid] = dataclasses.replace(z, zone_air_temp_c=z.zone_air_temp_c + 25.0)
            # A zone with no temperature reads as missing whatever the jump; counted all the same.
            self._injected("jump", [zid])
        return dataclasses.replace(reading, zones=zones, zone_errors=errors)

    def write_setpoints(self, commands: Sequence[ZoneCommand]) -> WriteResult:
        if commands and self.rng.random() < self.config.write_error_prob:
            self._injected("write_error", sorted(c.zone_id for c in commands))
            raise AdapterError("injected fault: BMS write rejected")
        return self.inner.write_setpoints(commands)

    def relinquish(self, zone_ids: Sequence[str] | None = None) -> None:
        self.inner.relinquish(zone_ids)

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str):  # attributes of the building (e.g. terminal sizes)
        return getattr(self.inner, name)
