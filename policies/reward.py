"""Reward of eq. 2.1 with the safe-airflow term of eq. A.1.

    eq. 2.1:  R_t = -alpha * |TC_t| - beta * P_t
    eq. A.1:  R_t = -alpha * ReLU(|TC_t| - TC_c) - beta * s_sup - delta * ReLU(A_safe - s_sup)

Regula charges energy with the zone's HVAC power P_t (kW, heat-transfer estimate) as in 2.1,
takes the comfort term in the form the site selects ("abs" = 2.1, "band" = A.1), and always adds
A.1's safe-airflow penalty on the measured supply airflow. The comfort term is applied only to
occupied zones unless the site asks otherwise: nobody feels an empty room.

Optionally (``band_weight_per_k`` > 0, not in the dissertation) an occupied zone also pays per
kelvin its air is outside the seasonal band the KPIs judge (algorithm 4's band: summer 23-26 degC,
otherwise 20-23.5 degC; ``service.sim.kpi`` tdis):

    R_t += -occupied * (w_cold * ReLU(T_lo - T_zone) + w_warm * ReLU(T_zone - T_hi))

with w_cold = w_warm = ``band_weight_per_k`` unless ``band_cold_weight_per_k`` /
``band_warm_weight_per_k`` set one side apart. Why two: one weight strong enough to keep May's
mornings inside the band's top made February's policy buy comfort with heating (+9.4 % energy at
a third of the rule's tdis on the validation week, bench/README "Session 9").

Energy charged (``energy_charge``). ``"estimate"`` (the default, eq. 2.1 as written): P_t is the
zone's heat-transfer estimate (policies.power). ``"metered_share"``: the site's metered HVAC power
over the tick (electricity + gas, the meter the KPIs read) shared among the zones in proportion to
their estimates,

    P_t,i = P_est,i * (E_meter / dt) / sum_j P_est,j

so the zones' charges sum to what the building used. Why: the estimate sees each terminal, not the
air handler. On Champaign's last January week it charged native 12,002 kWh and rbc_min_airflow
8,531 (the rule 29 % cheaper) while the meters read 13,923 and 13,456 (3.4 %): under the rule's
low airflow the AHU burns more gas (6,414 kWh in occupied hours against native's 4,776), which no
zone estimate holds (correlation of the tick's estimate with the metered total
0.24 under the rule; bench/README "Session 12"). A learner ranks actions by the reward, so there
it ranked by a cost the site does not pay. A tick without a meter reading, or with no positive
estimate to share by, is charged the estimate.

Why the band term: the comfort index is a prediction of votes, and a policy can satisfy it while
the air is colder than the band: on unseen January weather a RUBICON trained on eq. A.1 alone
doubled tdis while raising the mean reward (docs/bench/control-year-s0.json, issue #15). The term
ties the learner's objective to what the site is judged on.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from policies.features import band_limits_c


class RewardConfig(BaseModel):
    """Weights of eq. 2.1 / A.1: r = -alpha*ReLU(|TC|-TC_c) - beta*P - delta*ReLU(A_safe - airflow)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    alpha: float = Field(default=1.0, ge=0)
    beta_per_kw: float = Field(default=0.1, ge=0)
    delta_per_cfm: float = Field(default=0.01, ge=0)
    comfort_threshold: float = Field(default=0.5, ge=0, le=3)
    # eq. 2.1 uses |TC| itself; eq. A.1 uses ReLU(|TC| - TC_c). "band" selects A.1.
    comfort_term: Literal["abs", "band"] = "band"
    # Penalty per kelvin of occupied zone air outside the seasonal band (0 = eq. A.1 alone).
    band_weight_per_k: float = Field(default=0.0, ge=0)
    # The same below the band's low end / above its high end, where set (None: band_weight_per_k).
    band_cold_weight_per_k: float | None = Field(default=None, ge=0)
    band_warm_weight_per_k: float | None = Field(default=None, ge=0)
    # What P_t charges: the zone's estimate (eq. 2.1) or the metered HVAC power shared by it.
    energy_charge: Literal["estimate", "metered_share"] = "estimate"

    @property
    def band_weights_per_k(self) -> tuple[float, float]:
        """(cold side, warm side) penalty per kelvin outside the band."""
        cold, warm = self.band_cold_weight_per_k, self.band_warm_weight_per_k
        return (self.band_weight_per_k if cold is None else cold, self.band_weight_per_k if warm is None else warm)


def comfort_penalty(comfort_index: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    tc = np.abs(np.asarray(comfort_index, dtype=np.float64))
    if cfg.comfort_term == "band":
        return np.maximum(tc - cfg.comfort_threshold, 0.0)
    return tc


def band_deviation_k(zone_air_temp_c: np.ndarray, summer: np.ndarray | bool) -> tuple[np.ndarray, np.ndarray]:
    """(kelvin below the seasonal band's low end, kelvin above its high end); 0 inside it, and
    for NaN readings."""
    t = np.asarray(zone_air_temp_c, dtype=np.float64)
    lo, hi = band_limits_c(summer)
    return np.nan_to_num(np.maximum(lo - t, 0.0)), np.nan_to_num(np.maximum(t - hi, 0.0))


def band_excess_k(zone_air_temp_c: np.ndarray, summer: np.ndarray | bool) -> np.ndarray:
    """Kelvin of zone air outside the seasonal band (0 inside it; NaN readings give 0)."""
    cold, warm = band_deviation_k(zone_air_temp_c, summer)
    return cold + warm


def band_term(zone_air_temp_c: np.ndarray, summer: np.ndarray | bool, occupied: np.ndarray,
              cfg: RewardConfig) -> np.ndarray:
    """The (negative) band part of the reward: -occupied * (w_cold * below + w_warm * above)."""
    w_cold, w_warm = cfg.band_weights_per_k
    if w_cold == 0.0 and w_warm == 0.0:
        return np.zeros(np.shape(zone_air_temp_c))
    cold, warm = band_deviation_k(zone_air_temp_c, summer)
    return -(w_cold * cold + w_warm * warm) * np.asarray(occupied, dtype=np.float64)


def charged_power_w(power_w: np.ndarray, metered_kwh: float | None, tick_hours: float,
                    cfg: RewardConfig) -> np.ndarray:
    """P_t per zone (W) as ``cfg.energy_charge`` says: the estimate, or the tick's metered HVAC
    energy (kWh over ``tick_hours``) shared in proportion to the finite, non-negative estimates
    (a zone without an estimate is charged nothing of it, as with the estimate alone)."""
    est = np.asarray(power_w, dtype=np.float64)
    if (cfg.energy_charge == "estimate" or metered_kwh is None or not np.isfinite(metered_kwh) or metered_kwh < 0
            or tick_hours <= 0):
        return est
    share_by = np.where(np.isfinite(est), np.maximum(est, 0.0), 0.0)
    total = float(share_by.sum())
    if total <= 0.0:
        return est
    metered_w = float(metered_kwh) * 1000.0 / float(tick_hours)
    return np.where(np.isfinite(est), share_by * (metered_w / total), est)


def reward(
    comfort_index: np.ndarray,
    power_w: np.ndarray,
    supply_airflow_cfm: np.ndarray,
    safe_airflow_floor_cfm: np.ndarray,
    occupied: np.ndarray,
    cfg: RewardConfig,
    zone_air_temp_c: np.ndarray | None = None,
    summer: np.ndarray | bool = False,
) -> np.ndarray:
    comfort = comfort_penalty(comfort_index, cfg) * np.asarray(occupied, dtype=np.float64)
    energy = np.asarray(power_w, dtype=np.float64) / 1000.0
    shortfall = np.maximum(np.asarray(safe_airflow_floor_cfm) - np.asarray(supply_airflow_cfm), 0.0)
    r = -cfg.alpha * comfort - cfg.beta_per_kw * energy - cfg.delta_per_cfm * shortfall * np.asarray(occupied, dtype=np.float64)
    if any(cfg.band_weights_per_k):
        if zone_air_temp_c is None:
            raise ValueError("a band weight > 0 needs the zone air temperature")
        r = r + band_term(zone_air_temp_c, summer, occupied, cfg)
    return r


def episode_done(comfort_index: np.ndarray, occupied: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """The dissertation ends an episode when |TC| leaves the comfort range (occupied zones)."""
    return (np.abs(np.asarray(comfort_index)) > cfg.comfort_threshold) & np.asarray(occupied, dtype=bool)
