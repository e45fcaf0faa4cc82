"""Zone HVAC power from heat transfer, for the reward (eq. 2.1's P_t) and the estimate KPI.

The metered building energy stays the ground truth; this is what a zone can be charged with
from the points every BMS has. For a VAV-with-reheat zone, per tick:

    m_dot   = rho_air * V_dot                               [kg/s]
    Q_cool  = m_dot * cp * max(T_mixed - T_ahu_supply, 0)   cooling of the supply air at the AHU [W]
    Q_heat  = m_dot * cp * max(T_supply - T_ahu_supply, 0)  reheat at the terminal [W]
              (or the metered reheat coil power when the BMS exposes it)
    P_fan   = V_dot * dp_fan / eta_fan                      [W]
    P       = Q_cool / COP_cooling + Q_heat / eta_heat + P_fan

where V_dot is the zone supply airflow (m3/s), T_supply the zone's supply air temperature and
T_mixed is approximated by the zone air temperature (return air dominates the mix).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CFM_TO_M3S = 0.00047194745
AIR_DENSITY_KG_M3 = 1.204  # dry air, 20 degC, sea level
AIR_CP_J_KGK = 1006.0


@dataclass(frozen=True)
class PowerModel:
    ahu_supply_air_temp_c: float = 12.8  # the medium office's design supply air temperature
    cop_cooling: float = 3.0
    eta_heating: float = 1.0  # electric reheat
    fan_pressure_pa: float = 1000.0
    fan_efficiency: float = 0.6

    def zone_power_w(
        self,
        supply_airflow_cfm: np.ndarray,
        zone_air_temp_c: np.ndarray,
        supply_air_temp_c: np.ndarray,
        reheat_power_w: np.ndarray | None = None,
    ) -> np.ndarray:
        v = np.maximum(np.asarray(supply_airflow_cfm, dtype=np.float64), 0.0) * CFM_TO_M3S
        m = AIR_DENSITY_KG_M3 * v
        tz = np.asarray(zone_air_temp_c, dtype=np.float64)
        ts = np.asarray(supply_air_temp_c, dtype=np.float64)
        q_cool = m * AIR_CP_J_KGK * np.maximum(tz - self.ahu_supply_air_temp_c, 0.0)
        q_heat = m * AIR_CP_J_KGK * np.maximum(ts - self.ahu_supply_air_temp_c, 0.0)
        if reheat_power_w is not None:
            metered = np.asarray(reheat_power_w, dtype=np.float64)
            q_heat = np.where(np.isfinite(metered), metered * self.eta_heating, q_heat)
        p_fan = v * self.fan_pressure_pa / self.fan_efficiency
        return q_cool / self.cop_cooling + q_heat / self.eta_heating + p_fan
