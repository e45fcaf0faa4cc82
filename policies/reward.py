"""Reward of eq. 2.1 with the safe-airflow term of eq. A.1.

    eq. 2.1:  R_t = -alpha * |TC_t| - beta * P_t
    eq. A.1:  R_t = -alpha * ReLU(|TC_t| - TC_c) - beta * s_sup - delta * ReLU(A_safe - s_sup)

Regula charges energy with the zone's HVAC power P_t (kW, heat-transfer estimate) as in 2.1,
takes the comfort term in the form the site selects ("abs" = 2.1, "band" = A.1), and always adds
A.1's safe-airflow penalty on the measured supply airflow. The comfort term is applied only to
occupied zones unless the site asks otherwise: nobody feels an empty room.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class RewardConfig(BaseModel):
    """Weights of eq. 2.1 / A.1: r = -alpha*ReLU(|TC|-TC_c) - beta*P - delta*ReLU(A_safe - airflow)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    alpha: float = Field(default=1.0, ge=0)
    beta_per_kw: float = Field(default=0.1, ge=0)
    delta_per_cfm: float = Field(default=0.01, ge=0)
    comfort_threshold: float = Field(default=0.5, ge=0, le=3)
    # eq. 2.1 uses |TC| itself; eq. A.1 uses ReLU(|TC| - TC_c). "band" selects A.1.
    comfort_term: Literal["abs", "band"] = "band"


def comfort_penalty(comfort_index: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    tc = np.abs(np.asarray(comfort_index, dtype=np.float64))
    if cfg.comfort_term == "band":
        return np.maximum(tc - cfg.comfort_threshold, 0.0)
    return tc


def reward(
    comfort_index: np.ndarray,
    power_w: np.ndarray,
    supply_airflow_cfm: np.ndarray,
    safe_airflow_floor_cfm: np.ndarray,
    occupied: np.ndarray,
    cfg: RewardConfig,
) -> np.ndarray:
    comfort = comfort_penalty(comfort_index, cfg) * np.asarray(occupied, dtype=np.float64)
    energy = np.asarray(power_w, dtype=np.float64) / 1000.0
    shortfall = np.maximum(np.asarray(safe_airflow_floor_cfm) - np.asarray(supply_airflow_cfm), 0.0)
    return -cfg.alpha * comfort - cfg.beta_per_kw * energy - cfg.delta_per_cfm * shortfall * np.asarray(occupied, dtype=np.float64)


def episode_done(comfort_index: np.ndarray, occupied: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """The dissertation ends an episode when |TC| leaves the comfort range (occupied zones)."""
    return (np.abs(np.asarray(comfort_index)) > cfg.comfort_threshold) & np.asarray(occupied, dtype=bool)
