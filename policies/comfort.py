"""Thermal comfort: Fanger's PMV/PPD (ISO 7730), the comfort-model interface, and zone inputs.

The reward and the guard need a comfort index on the PMV scale (-3 cold .. +3 hot, |PMV| <= 0.5
comfortable) for every zone at every tick. Two models provide it behind one interface,
:class:`ComfortModel`:

* :class:`IsoPmvComfort` (``name == "iso_pmv"``): the ISO 7730 heat-balance PMV, computed by
  :func:`pmv_ppd`. Needs no data and no artifact; it is also the fallback when a trained model
  cannot be loaded.
* ``policies.comfort_gbdt.GbdtComfort`` (``name == "gbdt"``): a gradient-boosted regressor of the
  occupants' thermal-sensation votes in ASHRAE RP-884 (dissertation section 2.3.2 / 2.4.2).

Both take the six PMV inputs in the same units and order; :func:`comfort_inputs` derives them
from what the building system measures (dissertation section 2.4.2: MRT approximated by the air
temperature, "typing" metabolic rate, seasonal clothing, air velocity from the supply airflow).

Everything here is vectorised over numpy arrays and never raises on bad numbers: a non-finite
(or physically meaningless) input yields NaN in that element only.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "ComfortModel",
    "IsoPmvComfort",
    "pmv_ppd",
    "comfort_inputs",
    "COMFORT_INPUT_NAMES",
    "CFM_TO_M3_S",
    "STILL_AIR_M_S",
    "MAX_AIR_M_S",
    "MET_TYPING",
    "CLO_SUMMER",
    "CLO_WINTER",
]

# Argument names of ComfortModel.predict, in order (also the keys of comfort_inputs()).
COMFORT_INPUT_NAMES: tuple[str, ...] = ("ta_c", "tr_c", "vel_m_s", "rh_pct", "met", "clo")

CFM_TO_M3_S = 0.00047194745  # 1 ft^3/min in m^3/s
STILL_AIR_M_S = 0.1  # air speed of an occupied, mechanically ventilated room with no draught
MAX_AIR_M_S = 1.0  # the upper end of PMV's validity range (ISO 7730: 0 - 1 m/s)
MET_TYPING = 1.1  # ASHRAE 55 table 5.2.1.2: typing, seated
CLO_SUMMER = 0.5  # typical summer indoor clothing
CLO_WINTER = 1.0  # typical winter indoor clothing

_MAX_ITER = 150  # the clothing-temperature fixed point converges in < 20 steps in practice
_EPS = 0.00015  # ISO 7730 annex D code: stop when successive tcl/100 differ by less than this


def pmv_ppd(ta, tr, vel, rh, met, clo, wme=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Fanger's PMV and PPD per ISO 7730 (the standard's annex D algorithm), vectorised.

    Parameters (scalars or arrays, broadcast together):
        ta: air temperature, degC;  tr: mean radiant temperature, degC;
        vel: relative air velocity, m/s;  rh: relative humidity, %;
        met: metabolic rate, met (1 met = 58.15 W/m^2);  clo: clothing insulation, clo
        (1 clo = 0.155 m^2K/W);  wme: external work, met (0 for office work).

    Returns ``(pmv, ppd)`` as float arrays of the broadcast shape (0-d for scalar inputs);
    PPD in %. The clothing surface temperature is solved by the standard's damped fixed-point
    iteration, run on all elements together with a cap of 150 iterations; an element that has
    not converged by then, or that had a non-finite or impossible input (negative speed, met or
    clo; RH outside 0..100), is NaN in both outputs. Nothing is raised. Inputs are used as
    given: clip to the standard's range (ta 10-30, tr 10-40, vel 0-1, met 0.8-4, clo 0-2) before
    calling if extrapolation is not wanted.
    """
    ta, tr, vel, rh, met, clo, wme = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (ta, tr, vel, rh, met, clo, wme))
    )
    shape = ta.shape
    ta, tr, vel, rh, met, clo, wme = (v.ravel() for v in (ta, tr, vel, rh, met, clo, wme))

    valid = (
        np.isfinite(ta) & np.isfinite(tr) & np.isfinite(vel) & np.isfinite(rh)
        & np.isfinite(met) & np.isfinite(clo) & np.isfinite(wme)
        & (vel >= 0) & (met > 0) & (clo >= 0) & (rh >= 0) & (rh <= 100) & (ta > -200)
    )
    # Compute on harmless placeholders where invalid, then mask: keeps numpy warnings away.
    ta = np.where(valid, ta, 20.0)
    tr = np.where(valid, tr, 20.0)
    vel = np.where(valid, vel, 0.1)
    rh = np.where(valid, rh, 50.0)
    met = np.where(valid, met, 1.0)
    clo = np.where(valid, clo, 0.5)
    wme = np.where(valid, wme, 0.0)

    with np.errstate(all="ignore"):  # extreme finite inputs may overflow: NaN/inf, masked below
        pa = rh * 10.0 * np.exp(16.6536 - 4030.183 / (ta + 235.0))  # water vapour pressure, Pa
        icl = 0.155 * clo  # m^2K/W
        m = met * 58.15  # W/m^2
        w = wme * 58.15
        mw = m - w
        fcl = np.where(icl <= 0.078, 1.0 + 1.29 * icl, 1.05 + 0.645 * icl)
        hcf = 12.1 * np.sqrt(vel)  # forced convection
        taa = ta + 273.0
        tra = tr + 273.0
        tcla = taa + (35.5 - ta) / (3.5 * icl + 0.1)  # first guess of the clothing temperature, K

        p1 = icl * fcl
        p2 = p1 * 3.96
        p3 = p1 * 100.0
        p4 = p1 * taa
        p5 = 308.7 - 0.028 * mw + p2 * (tra / 100.0) ** 4

    xn = tcla / 100.0
    xf = tcla / 50.0
    hc = hcf.copy()
    # The iteration runs on the still-active elements only, packed into arrays of their own: the
    # constants are gathered again only when some element stops, not at every step (at a tick's
    # 15 zones each numpy call's fixed cost is the price, and all converge within a few steps of
    # each other). Every element sees the same operations, in the same order, on arrays of the
    # same length and order as an element-by-element masked update would: the same floats.
    idx = np.flatnonzero(valid)
    xf_a, xn_a = xf[idx], xn[idx]
    taa_a, hcf_a, p2_a, p3_a, p4_a, p5_a = taa[idx], hcf[idx], p2[idx], p3[idx], p4[idx], p5[idx]
    hc_a = hcf_a
    with np.errstate(all="ignore"):
        for _ in range(_MAX_ITER):
            if idx.size == 0:
                break
            xf_a = (xf_a + xn_a) / 2.0
            hcn = 2.38 * np.abs(100.0 * xf_a - taa_a) ** 0.25  # natural convection
            hc_a = np.maximum(hcf_a, hcn)
            xn_a = (p5_a + p4_a * hc_a - p2_a * xf_a**4) / (100.0 + p3_a * hc_a)
            stop = (np.abs(xn_a - xf_a) <= _EPS) | ~np.isfinite(xn_a)  # converged, or diverged
            if stop.any():
                xf[idx], xn[idx], hc[idx] = xf_a, xn_a, hc_a
                keep = ~stop
                idx, xf_a, xn_a, hc_a = idx[keep], xf_a[keep], xn_a[keep], hc_a[keep]
                taa_a, hcf_a, p2_a, p3_a, p4_a, p5_a = (taa_a[keep], hcf_a[keep], p2_a[keep], p3_a[keep],
                                                        p4_a[keep], p5_a[keep])
        xf[idx], xn[idx], hc[idx] = xf_a, xn_a, hc_a  # not converged within _MAX_ITER: NaN below
        active = np.zeros(valid.shape, dtype=bool)
        active[idx] = True
        converged = valid & ~active & np.isfinite(xn)

        tcl = 100.0 * xn - 273.0
        hl1 = 3.05e-3 * (5733.0 - 6.99 * mw - pa)  # skin diffusion
        hl2 = np.where(mw > 58.15, 0.42 * (mw - 58.15), 0.0)  # sweating
        hl3 = 1.7e-5 * m * (5867.0 - pa)  # latent respiration
        hl4 = 0.0014 * m * (34.0 - ta)  # dry respiration
        hl5 = 3.96 * fcl * (xn**4 - (tra / 100.0) ** 4)  # radiation
        hl6 = fcl * hc * (tcl - ta)  # convection
        ts = 0.303 * np.exp(-0.036 * m) + 0.028
        pmv = ts * (mw - hl1 - hl2 - hl3 - hl4 - hl5 - hl6)
        ppd = 100.0 - 95.0 * np.exp(-0.03353 * pmv**4 - 0.2179 * pmv**2)

    ok = converged & np.isfinite(pmv)
    pmv = np.where(ok, pmv, np.nan).reshape(shape)
    ppd = np.where(ok, ppd, np.nan).reshape(shape)
    return pmv, ppd


@runtime_checkable
class ComfortModel(Protocol):
    """A comfort index on the PMV scale for many zones at once.

    ``name`` is ``"iso_pmv"`` or ``"gbdt"``. ``predict`` takes arrays (or scalars) that broadcast
    together, in degC, degC, m/s, %, met, clo, and returns a float array of the broadcast shape;
    non-finite input gives NaN in that element, never an exception.
    """

    name: str

    def predict(self, ta_c, tr_c, vel_m_s, rh_pct, met, clo) -> np.ndarray: ...


class IsoPmvComfort:
    """ISO 7730 PMV as a :class:`ComfortModel` (no data, no artifact, never fails to load)."""

    name = "iso_pmv"

    def predict(self, ta_c, tr_c, vel_m_s, rh_pct, met, clo) -> np.ndarray:
        pmv, _ = pmv_ppd(ta_c, tr_c, vel_m_s, rh_pct, met, clo)
        return pmv

    def __repr__(self) -> str:
        return "IsoPmvComfort()"


def comfort_inputs(
    zone_air_temp_c,
    zone_rh_pct,
    supply_airflow_cfm,
    area_m2,
    height_m,
    month,
    summer_months: tuple[int, ...] = (6, 7, 8, 9),
) -> dict[str, np.ndarray]:
    """The six comfort-model inputs for zones, from what the building system measures.

    Per the dissertation (section 2.4.2):

    * ``tr_c = ta_c``: the mean radiant temperature is approximated by the air temperature;
    * ``met = 1.1`` ("typing", seated office/lab work);
    * ``clo = 0.5`` (typical summer indoor clothing) when ``month`` is in ``summer_months``,
      else ``1.0`` (typical winter indoor clothing);
    * air velocity from the supply airflow and the zone geometry. The zone is taken as a box
      with a square floor plan (side ``sqrt(area_m2)``) and the supply air is assumed to sweep
      through its vertical cross-section, so the mean room air speed is

          vel_m_s = clip(Q / (height_m * sqrt(area_m2)), 0.1, 1.0),   Q = cfm * 0.000471947 m^3/s

      floored at 0.1 m/s, the still-air speed of an occupied, mechanically ventilated room (and
      the value of most ISO 7730 annex D cases), and capped at 1 m/s, PMV's validity limit.
      Typical VAV flows give 0.01-0.1 m/s by the formula, so the floor usually holds; only
      large flows in small, low zones raise the speed, which is the cooling-by-airflow effect
      the reward can then see.

    All arguments broadcast together (one zone or many); ``month`` is 1..12. Returns a dict
    with keys :data:`COMFORT_INPUT_NAMES` (``ta_c, tr_c, vel_m_s, rh_pct, met, clo``) of float
    arrays, so ``model.predict(**comfort_inputs(...))`` works. Non-finite temperatures, RH or
    airflow, and non-positive area/height, propagate as NaN (in the velocity for the latter).
    """
    ta, rh, q_cfm, area, height, mon = np.broadcast_arrays(
        *(
            np.asarray(v, dtype=float)
            for v in (zone_air_temp_c, zone_rh_pct, supply_airflow_cfm, area_m2, height_m, month)
        )
    )
    with np.errstate(all="ignore"):
        geom_ok = (area > 0) & (height > 0) & np.isfinite(area) & np.isfinite(height)
        cross_section = np.where(geom_ok, height * np.sqrt(np.where(geom_ok, area, 1.0)), np.nan)
        q = np.abs(q_cfm) * CFM_TO_M3_S  # a reversed sign from a sensor still means flow
        vel = np.clip(q / cross_section, STILL_AIR_M_S, MAX_AIR_M_S)  # NaN stays NaN
        vel = np.where(np.isfinite(q) & geom_ok, vel, np.nan)
    summer = (mon[..., None] == np.asarray(summer_months, dtype=float)).any(axis=-1)  # np.isin, at a third of its cost
    clo = np.where(np.isfinite(mon), np.where(summer, CLO_SUMMER, CLO_WINTER), np.nan)
    return {
        "ta_c": ta.astype(float, copy=True),
        "tr_c": ta.astype(float, copy=True),
        "vel_m_s": vel.astype(float),
        "rh_pct": rh.astype(float, copy=True),
        "met": np.full(ta.shape, MET_TYPING),
        "clo": clo.astype(float),
    }
