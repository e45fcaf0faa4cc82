"""ISO 7730 PMV/PPD (policies.comfort): annex D cases, a pythermalcomfort cross-check, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import missing_tool, require_module

from policies.comfort import (
    CFM_TO_M3_S,
    COMFORT_INPUT_NAMES,
    ComfortModel,
    IsoPmvComfort,
    comfort_inputs,
    pmv_ppd,
)

REPO = Path(__file__).resolve().parents[1]
ANNEX_D = REPO / ".." / "shared" / "data" / "comfort-validation" / "iso7730_annex_d.csv"

# ISO 7730:2005 table D.1 (also in shared/data/comfort-validation/iso7730_annex_d.csv):
# ta, tr, vel, rh, met, clo, PMV, PPD
ANNEX_D_CASES = [
    (22, 22, 0.1, 60, 1.2, 0.5, -0.8, 16.9),
    (27, 27, 0.1, 60, 1.2, 0.5, 0.8, 17.3),
    (27, 27, 0.3, 60, 1.2, 0.5, 0.4, 8.9),
    (23.5, 25.5, 0.1, 60, 1.2, 0.5, 0.0, 5.0),
    (23.5, 25.5, 0.3, 60, 1.2, 0.5, -0.6, 11.4),
    (19, 19, 0.1, 40, 1.2, 1.0, -0.6, 12.5),
    (23.5, 23.5, 0.3, 40, 1.2, 1.0, 0.1, 5.3),
    (23, 21, 0.1, 40, 1.2, 1.0, 0.1, 5.1),
    (23, 21, 0.3, 40, 1.2, 1.0, -0.2, 5.6),
    (22, 22, 0.1, 60, 1.6, 0.5, 0.1, 5.0),
    (27, 27, 0.1, 60, 1.6, 0.5, 1.2, 33.9),
    (27, 27, 0.3, 60, 1.6, 0.5, 0.9, 24.1),
]


@pytest.mark.parametrize("case", ANNEX_D_CASES)
def test_annex_d_case(case):
    ta, tr, vel, rh, met, clo, pmv_ref, ppd_ref = case
    pmv, ppd = pmv_ppd(ta, tr, vel, rh, met, clo)
    assert abs(float(pmv) - pmv_ref) <= 0.1
    assert abs(float(ppd) - ppd_ref) <= 1.0


def test_annex_d_file_vectorised():
    if not ANNEX_D.is_file():
        pytest.skip("../shared/data/comfort-validation is not present")
    import pandas as pd

    a = pd.read_csv(ANNEX_D)
    pmv, ppd = pmv_ppd(a.ta_c, a.tr_c, a.vel_m_s, a.rh_pct, a.met, a.clo)
    assert pmv.shape == (len(a),)
    np.testing.assert_allclose(pmv, a.pmv, atol=0.1)
    np.testing.assert_allclose(ppd, a.ppd_pct, atol=1.0)


def test_cross_check_pythermalcomfort_random():
    ptc = require_module("pythermalcomfort.models", allow_module_level=False)
    rng = np.random.default_rng(7)
    n = 2000
    x = dict(
        tdb=rng.uniform(10, 30, n), tr=rng.uniform(10, 40, n), vr=rng.uniform(0, 1, n),
        rh=rng.uniform(0, 100, n), met=rng.uniform(0.8, 4, n), clo=rng.uniform(0, 2, n),
    )
    if not hasattr(ptc, "pmv_ppd_iso"):
        missing_tool("this pythermalcomfort has no pmv_ppd_iso (pythermalcomfort>=2.10 is declared)")
    try:
        ref = ptc.pmv_ppd_iso(**x, model="7730-2005", limit_inputs=False, round_output=False)
    except TypeError:  # releases before the `model` argument
        ref = ptc.pmv_ppd_iso(**x, limit_inputs=False, round_output=False)
    pmv, ppd = pmv_ppd(x["tdb"], x["tr"], x["vr"], x["rh"], x["met"], x["clo"])
    assert np.isfinite(pmv).all()
    np.testing.assert_allclose(pmv, ref.pmv, atol=0.02)
    np.testing.assert_allclose(ppd, ref.ppd, atol=0.5)


def test_shapes_scalars_and_broadcasting():
    pmv, ppd = pmv_ppd(24, 24, 0.1, 50, 1.1, 0.5)
    assert isinstance(pmv, np.ndarray) and pmv.shape == () and np.isfinite(pmv)
    ta = np.array([[20.0], [24.0], [28.0]])
    pmv, ppd = pmv_ppd(ta, ta, np.array([0.05, 0.1, 0.3, 0.8]), 50, 1.1, 0.5)
    assert pmv.shape == ppd.shape == (3, 4)
    assert np.all(np.diff(pmv, axis=0) > 0)  # warmer is warmer
    # more air speed is never warmer (at low speed natural convection dominates: equal)
    assert np.all(np.diff(pmv, axis=1) <= 1e-12) and np.all(np.diff(pmv[:, 1:], axis=1) < 0)
    assert np.all((ppd >= 5.0 - 1e-9) & (ppd <= 100.0))


def test_non_finite_and_impossible_inputs_give_nan_elementwise():
    ta = np.array([22.0, np.nan, np.inf, 22.0, 22.0, 22.0, 22.0, 22.0])
    vel = np.array([0.1, 0.1, 0.1, -0.5, 0.1, 0.1, 0.1, 0.1])
    rh = np.array([50, 50, 50, 50, 150, 50, 50, 50], dtype=float)
    met = np.array([1.1, 1.1, 1.1, 1.1, 1.1, 0.0, 1.1, 1.1])
    clo = np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -1.0, np.nan])
    with np.errstate(all="raise"):  # no floating-point warnings escape either
        pmv, ppd = pmv_ppd(ta, ta, vel, rh, met, clo)
    assert np.isfinite(pmv[0]) and np.isfinite(ppd[0])
    assert np.isnan(pmv[1:]).all() and np.isnan(ppd[1:]).all()


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=6, max_size=6))
def test_never_raises(vals):
    pmv, ppd = pmv_ppd(*vals)
    assert pmv.shape == ()
    assert np.isnan(pmv) == np.isnan(ppd)
    assert np.isnan(pmv) or np.isfinite(pmv)


def test_iso_model_is_a_comfort_model():
    m = IsoPmvComfort()
    assert isinstance(m, ComfortModel)
    assert m.name == "iso_pmv"
    out = m.predict(np.array([22.0, 27.0]), np.array([22.0, 27.0]), 0.1, 60, 1.2, 0.5)
    np.testing.assert_allclose(out, [-0.8, 0.8], atol=0.1)


def test_comfort_inputs_rules():
    area, height = 30.0, 3.0
    x = comfort_inputs(
        zone_air_temp_c=[22.0, 24.0, 25.0, np.nan],
        zone_rh_pct=[50.0, 40.0, 45.0, 50.0],
        supply_airflow_cfm=[300.0, 20_000.0, 1e7, 300.0],
        area_m2=area, height_m=height, month=[7, 1, 9, 12],
    )
    assert tuple(x) == COMFORT_INPUT_NAMES
    np.testing.assert_array_equal(x["tr_c"][:3], x["ta_c"][:3])
    np.testing.assert_array_equal(x["met"], 1.1)
    np.testing.assert_array_equal(x["clo"], [0.5, 1.0, 0.5, 1.0])
    # 300 cfm through a 3 m x sqrt(30) m section is ~0.009 m/s: the still-air floor holds
    assert x["vel_m_s"][0] == pytest.approx(0.1)
    expected = 20_000 * CFM_TO_M3_S / (height * np.sqrt(area))
    assert x["vel_m_s"][1] == pytest.approx(expected)
    assert 0.1 < expected < 1.0
    assert x["vel_m_s"][2] == pytest.approx(1.0)  # capped
    assert np.isnan(x["ta_c"][3])
    pmv = IsoPmvComfort().predict(**x)
    assert np.isfinite(pmv[:3]).all() and np.isnan(pmv[3])


def test_comfort_inputs_bad_geometry_and_custom_summer():
    x = comfort_inputs(22.0, 50.0, 500.0, [0.0, -1.0, 20.0], 3.0, 3, summer_months=(3,))
    assert np.isnan(x["vel_m_s"][:2]).all() and np.isfinite(x["vel_m_s"][2])
    np.testing.assert_array_equal(x["clo"], 0.5)
