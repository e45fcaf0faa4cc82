"""The reward (policies.reward): eq. A.1's terms, and the optional band term that charges occupied
zone air outside the seasonal band the KPIs judge (service.sim.kpi's tdis)."""

from __future__ import annotations

import numpy as np
import pytest

from policies.rbc import SUMMER_BAND_C, WINTER_BAND_C
from policies.reward import RewardConfig, band_excess_k, reward


def _r(cfg, temp, summer=False, occupied=(True, True, True, False)):
    n = len(temp)
    return reward(np.zeros(n), np.full(n, 2000.0), np.full(n, 100.0), np.full(n, 50.0), np.array(occupied), cfg,
                  zone_air_temp_c=np.array(temp), summer=summer)


def test_band_excess_is_the_distance_outside_the_season_band():
    lo, hi = WINTER_BAND_C
    np.testing.assert_allclose(band_excess_k([lo - 1.5, lo, hi, hi + 0.25, np.nan], False), [1.5, 0, 0, 0.25, 0])
    lo, hi = SUMMER_BAND_C
    np.testing.assert_allclose(band_excess_k([lo - 2.0, hi + 1.0], np.array([True, True])), [2.0, 1.0])


def test_band_weight_zero_is_eq_a1_and_a_weight_charges_occupied_zones_per_kelvin():
    temps = [18.0, 21.0, 25.0, 15.0]  # winter: 2 K cold, inside, 1.5 K warm, cold but empty
    base = _r(RewardConfig(), temps)
    np.testing.assert_allclose(base, -0.1 * 2.0)  # energy only: comfort 0, airflow above the floor
    with_band = _r(RewardConfig(band_weight_per_k=1.5), temps)
    np.testing.assert_allclose(with_band - base, [-3.0, 0.0, -2.25, 0.0])
    # the same temperatures in summer (23-26 degC): 5 K and 2 K cold, inside, empty
    np.testing.assert_allclose(_r(RewardConfig(band_weight_per_k=1.0), temps, summer=True) - base, [-5.0, -2.0, 0.0, 0.0])


def test_band_weight_needs_the_zone_temperature():
    with pytest.raises(ValueError, match="zone air temperature"):
        reward(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1, bool), RewardConfig(band_weight_per_k=1.0))
    with pytest.raises(ValueError):
        RewardConfig(band_weight_per_k=-1.0)


def test_cold_and_warm_sides_of_the_band_can_be_weighted_apart():
    temps = [18.0, 21.0, 25.0, 15.0]  # winter: 2 K cold, inside, 1.5 K warm, cold but empty
    base = _r(RewardConfig(), temps)
    apart = _r(RewardConfig(band_cold_weight_per_k=0.5, band_warm_weight_per_k=2.0), temps)
    np.testing.assert_allclose(apart - base, [-1.0, 0.0, -3.0, 0.0])
    # one side set: the other keeps band_weight_per_k
    one = _r(RewardConfig(band_weight_per_k=1.5, band_warm_weight_per_k=0.0), temps)
    np.testing.assert_allclose(one - base, [-3.0, 0.0, 0.0, 0.0])
    assert RewardConfig(band_weight_per_k=1.5, band_cold_weight_per_k=0.25).band_weights_per_k == (0.25, 1.5)
    # weights equal on both sides: the symmetric term, to the last bit
    np.testing.assert_array_equal(_r(RewardConfig(band_cold_weight_per_k=1.5, band_warm_weight_per_k=1.5), temps),
                                  _r(RewardConfig(band_weight_per_k=1.5), temps))
    with pytest.raises(ValueError, match="zone air temperature"):
        reward(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1, bool), RewardConfig(band_warm_weight_per_k=1.0))
    with pytest.raises(ValueError):
        RewardConfig(band_cold_weight_per_k=-0.1)


def test_estimate_charge_is_eq_2_1_and_metered_share_sums_to_the_meter():
    from policies.reward import charged_power_w

    est = np.array([1000.0, 3000.0, np.nan, 0.0])
    assert np.array_equal(charged_power_w(est, 1.2, 0.15, RewardConfig()), est, equal_nan=True)
    cfg = RewardConfig(energy_charge="metered_share")
    got = charged_power_w(est, 1.2, 0.15, cfg)  # 1.2 kWh in 9 min = 8 kW, shared 1:3
    assert got[:2] == pytest.approx([2000.0, 6000.0])
    assert np.isnan(got[2]) and got[3] == 0.0  # no estimate: no share (as the estimate alone)
    assert np.nansum(got) == pytest.approx(8000.0)
    # no meter, a bad reading, or nothing to share by: the estimate
    for metered, e in ((None, est), (float("nan"), est), (-1.0, est), (1.2, np.array([0.0, np.nan]))):
        assert np.array_equal(charged_power_w(e, metered, 0.15, cfg), e, equal_nan=True)


def test_metered_share_changes_only_the_energy_term_of_the_reward():
    from policies.reward import charged_power_w

    est = np.array([1000.0, 3000.0])
    args = (np.array([0.2, 1.5]),)  # comfort index: one zone uncomfortable
    rest = (np.array([300.0, 100.0]), np.array([200.0, 200.0]), np.array([True, True]))
    cfg = RewardConfig(energy_charge="metered_share", beta_per_kw=0.1)
    r_est = reward(*args, est, *rest, cfg)
    r_met = reward(*args, charged_power_w(est, 1.2, 0.15, cfg), *rest, cfg)
    # beta * (charged - estimate) in kW, zone by zone: 0.1 * (1, 3)
    assert r_est - r_met == pytest.approx([0.1, 0.3])
