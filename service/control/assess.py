"""What the readings mean: comfort (the site's model and ISO PMV), HVAC power, the state vectors,
and the reward / episode end of the step that led here."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policies.comfort import ComfortModel, comfort_inputs
from policies.features import StateBuilder, ZoneStatics
from policies.power import PowerModel
from policies.reward import RewardConfig, charged_power_w, episode_done, reward
from service.control.readings import ReadingFrame


@dataclass
class ZoneArrays:
    """Per-zone constants of the site, in the loop's zone order."""

    floor_cfm: np.ndarray
    maxflow_cfm: np.ndarray
    area_m2: np.ndarray
    height_m: np.ndarray

    @classmethod
    def of(cls, zones, zone_ids) -> "ZoneArrays":
        return cls(np.array([zones[z].safe_airflow_floor_cfm for z in zone_ids]),
                   np.array([zones[z].supply_airflow_max_cfm for z in zone_ids]),
                   np.array([zones[z].area_m2 for z in zone_ids]),
                   np.array([zones[z].height_m for z in zone_ids]))


def zone_statics(site) -> ZoneStatics:
    """The per-zone constants of the state (bounds, floor, box maximum; the guard's deadband bounds)."""
    return ZoneStatics.from_zones(list(site.zones), site.guard.min_deadband_c, site.guard.max_deadband_c)


def metered_hvac_kwh(reading) -> float | None:
    """The tick's metered HVAC energy (electricity + gas, kWh; the meters present), None without a
    meter or with a non-finite or negative reading (a meter reset is not a negative load)."""
    vals = [v for v in (reading.hvac_electricity_kwh, reading.hvac_gas_kwh) if v is not None]
    if not vals or not all(np.isfinite(v) and v >= 0 for v in vals):
        return None
    return float(sum(vals))


@dataclass
class Assessment:
    comfort_index: np.ndarray  # NaN where the reading is unusable
    iso_pmv: np.ndarray
    power_w: np.ndarray
    states: np.ndarray  # (n, STATE_DIM) raw
    rewards: np.ndarray
    dones: np.ndarray


def assess(frame: ReadingFrame, arrays: ZoneArrays, builder: StateBuilder, comfort: ComfortModel, iso: ComfortModel,
           power: PowerModel, summer_months, reward_cfg: RewardConfig, tick_hours: float) -> Assessment:
    n = len(frame.valid)
    col, v = frame.col, frame.valid
    month = frame.ts.month
    comfort_index = np.full(n, np.nan)
    iso_pmv = np.full(n, np.nan)
    if v.any():
        inputs = comfort_inputs(col["zone_air_temp_c"][v], col["zone_rh_pct"][v], col["supply_airflow_cfm"][v],
                                arrays.area_m2[v], arrays.height_m[v], month, summer_months)
        comfort_index[v] = comfort.predict(**inputs)
        iso_pmv[v] = comfort_index[v] if comfort.name == iso.name else iso.predict(**inputs)
    power_w = power.zone_power_w(col["supply_airflow_cfm"], col["zone_air_temp_c"], col["supply_air_temp_c"],
                                 frame.reheat_w)
    states = builder.build(col, frame.outdoor_air_temp_c, frame.outdoor_rh_pct, comfort_index, frame.ts)
    # reward eq. 2.1/A.1 on the outcome of the previous step
    occupied = col["occupancy_people"] > 0  # NaN compares false (as nan_to_num's 0 did)
    # P_t: the estimate, or the tick's metered HVAC energy shared by it (RewardConfig.energy_charge)
    metered = metered_hvac_kwh(frame.reading) if reward_cfg.energy_charge != "estimate" else None
    charged_w = charged_power_w(power_w, metered, tick_hours, reward_cfg)
    rewards = reward(comfort_index, charged_w, col["supply_airflow_cfm"], arrays.floor_cfm, occupied, reward_cfg,
                     zone_air_temp_c=col["zone_air_temp_c"], summer=month in summer_months)
    dones = episode_done(comfort_index, occupied, reward_cfg)
    return Assessment(comfort_index, iso_pmv, power_w, states, rewards, dones)
