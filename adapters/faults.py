"""Fault injection around any adapter, for soak tests and chaos drills (never on by default).

Configured in the site file as ``[adapter.options.fault_injection]``: per read, the probability
of a whole-read timeout, of a partial read (some zones missing), and of an impossible jump in one
zone's temperature; per write, the probability of a write error. Seeded: a drill replays.
"""

from __future__ import annotations

import dataclasses
import random
from typing import Sequence

from pydantic import BaseModel, ConfigDict, Field

from adapters.base import AdapterError, BMSAdapter, SiteReading, WriteResult, ZoneCommand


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
        self.injected = {"read_timeout": 0, "partial_read": 0, "jump": 0, "write_error": 0}

    def read_zones(self) -> SiteReading:
        reading = self.inner.read_zones()  # the building moves on whether or not we hear it
        c = self.config
        if self.rng.random() < c.read_timeout_prob:
            self.injected["read_timeout"] += 1
            raise AdapterError("injected fault: BMS read timed out")
        zones = dict(reading.zones)
        errors = dict(reading.zone_errors)
        if zones and self.rng.random() < c.partial_read_prob:
            self.injected["partial_read"] += 1
            for zid in self.rng.sample(sorted(zones), k=max(1, len(zones) // 5)):
                zones.pop(zid)
                errors[zid] = "injected fault: no answer"
        if zones and self.rng.random() < c.jump_prob:
            self.injected["jump"] += 1
            zid = self.rng.choice(sorted(zones))
            z = zones[zid]
            if z.zone_air_temp_c is not None:
                zones[zid] = dataclasses.replace(z, zone_air_temp_c=z.zone_air_temp_c + 25.0)
        return dataclasses.replace(reading, zones=zones, zone_errors=errors)

    def write_setpoints(self, commands: Sequence[ZoneCommand]) -> WriteResult:
        if commands and self.rng.random() < self.config.write_error_prob:
            self.injected["write_error"] += 1
            raise AdapterError("injected fault: BMS write rejected")
        return self.inner.write_setpoints(commands)

    def relinquish(self, zone_ids: Sequence[str] | None = None) -> None:
        self.inner.relinquish(zone_ids)

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str):  # attributes of the building (e.g. terminal sizes)
        return getattr(self.inner, name)
