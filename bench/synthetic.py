"""A synthetic building for the scale benchmarks: N zones of plausible, drifting readings.

Only the readings are synthetic (there is no thermal model here): the benchmarks measure what
Regula does with a site of this size - validate, comfort, decide, guard, spool, persist -
not the physics, which the EnergyPlus office covers at its own 15-zone size.
"""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np

from adapters.base import SiteReading, WriteResult, ZoneReading
from service.site import SiteConfig, parse_site


def synthetic_site(n_zones: int, zones_per_floor: int = 100, name: str | None = None) -> SiteConfig:
    zones = [
        dict(id=f"z{i:05d}", floor=1 + i // zones_per_floor, area_m2=150.0, height_m=3.0,
             design_occupancy_people=8.0, supply_airflow_max_cfm=1500.0, points={"zone": f"Z{i}"})
        for i in range(n_zones)
    ]
    return parse_site({"site": {"name": name or f"synthetic-{n_zones}", "comfort_model": "iso"},
                       "adapter": {"kind": "energyplus", "options": {}}, "zones": zones})


class SyntheticBuilding:
    """Readings drift as a seeded random walk; written setpoints show up in the next reading."""

    def __init__(self, site: SiteConfig, seed: int = 0, start: datetime = datetime(2017, 1, 2, 8, 0)):
        self.ids = list(site.zone_ids)
        n = len(self.ids)
        self.rng = np.random.default_rng(seed)
        self.t = start
        self.period = timedelta(minutes=site.site.tick_minutes)
        self.temp = 21.0 + self.rng.normal(0, 1.0, n)
        self.heat = np.full(n, 21.0)
        self.cool = np.full(n, 24.0)
        self.vav = np.full(n, 450.0)
        self.index = {z: i for i, z in enumerate(self.ids)}
        self.writes = 0

    def read_zones(self) -> SiteReading:
        n = len(self.ids)
        self.temp += self.rng.normal(0, 0.1, n)
        rh = np.clip(35 + self.rng.normal(0, 3, n), 5, 95)
        flow = self.vav + np.abs(self.rng.normal(0, 50, n))
        zones = {
            z: ZoneReading(z, float(self.temp[i]), float(rh[i]), float(flow[i]), 14.0, 5.0, float(self.heat[i]),
                           float(self.cool[i]), float(self.vav[i]))
            for i, z in enumerate(self.ids)
        }
        reading = SiteReading(self.t, -2.0, 70.0, zones, hvac_electricity_kwh=10.0, hvac_gas_kwh=2.0)
        self.t += self.period
        return reading

    def write_setpoints(self, commands) -> WriteResult:
        for c in commands:
            i = self.index[c.zone_id]
            self.heat[i], self.cool[i], self.vav[i] = c.heating_setpoint_c, c.cooling_setpoint_c, c.supply_airflow_setpoint_cfm
        self.writes += len(commands)
        return WriteResult(written=tuple(c.zone_id for c in commands))

    def relinquish(self, zone_ids=None) -> None:
        pass

    def close(self) -> None:
        pass
