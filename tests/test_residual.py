"""Residual action mode (issue 15): a policy's output is a bounded correction to the site's rule.

The arithmetic (inside the safe box, the targets invert the command), the base rule that does not
integrate corrections, training (targets, RUBICON's pi_rbc = correction 0) and the bundle (format,
action mode, base rule; refused on a site with another fallback, and by a warm start of another
mode). The closed-loop invariant is tests/test_imitation.py."""

from __future__ import annotations

import json
from datetime import datetime, timedelta

import numpy as np
import pytest
import torch

from policies.features import (
    RESIDUAL_BOUNDS,
    STATE_DIM,
    STATE_INDEX,
    FeatureSpec,
    action_box,
    normalize_actions,
    residual_half_widths,
    residual_targets,
    residual_to_physical,
)
from policies.rbc import RuleTrack, base_rule_config, rbc_actions

torch.set_num_threads(1)


def states(n: int = 400, seed: int = 0) -> np.ndarray:
    """Plausible full regula-state/2 states of one summer weekday (context columns included)."""
    rng = np.random.default_rng(seed)
    s = np.zeros((n, STATE_DIM))
    col = lambda name, v: s.__setitem__((slice(None), STATE_INDEX[name]), v)
    col("zone_air_temp_c", rng.uniform(21.0, 27.0, n))
    col("zone_rh_pct", rng.uniform(30, 60, n))
    col("comfort_index", rng.normal(0, 0.5, n))
    col("occupancy_people", rng.integers(0, 10, n))
    col("outdoor_air_temp_c", rng.uniform(15, 32, n))
    col("outdoor_rh_pct", rng.uniform(30, 80, n))
    hour = rng.uniform(6.5, 21.5, n)
    col("hour", hour)
    col("hour_sin", np.sin(2 * np.pi * hour / 24))
    col("hour_cos", np.cos(2 * np.pi * hour / 24))
    col("weekday", 2.0)
    col("month", 7.0)
    col("safe_airflow_floor_cfm", 120.0)
    col("supply_airflow_max_cfm", 1200.0)
    heat = rng.uniform(19.0, 23.0, n)
    col("heating_setpoint_c", heat)
    col("cooling_setpoint_c", heat + 3.0)
    col("supply_airflow_setpoint_cfm", 120.0)
    col("setpoint_min_c", 15.0)
    col("setpoint_max_c", 28.0)
    col("deadband_min_c", 1.0)
    col("deadband_max_c", 12.0)
    return s


def dataset(n: int = 400, noise: float = 0.0, seed: int = 0) -> dict:
    """A Regula export of the rbc_min_airflow rule (plus ``noise`` degC on the centre) with its base actions."""
    rng = np.random.default_rng(seed)
    s = states(n, seed)
    base = rbc_actions(s, base_rule_config("rbc_min_airflow"))
    logged = base.copy()
    logged[:, 0] += rng.normal(0, noise, n) if noise else 0.0
    return dict(observations=s.astype(np.float32), actions=np.clip(normalize_actions(logged, s), -1, 1).astype(np.float32),
                rewards=np.zeros(n, np.float32), next_observations=s.astype(np.float32),
                terminals=np.zeros(n, np.float32), sources=np.array(["rbc"] * n),
                spec=np.asarray(json.dumps(FeatureSpec().to_dict())),
                base_actions_raw_rbc_min_airflow=base.astype(np.float32))


def test_residual_command_is_base_plus_bounded_correction_inside_the_safe_box():
    s = states()
    base = rbc_actions(s, base_rule_config("rbc_min_airflow"))
    np.testing.assert_allclose(residual_to_physical(np.zeros((len(s), 3)), base, s), base)  # 0 = the rule
    half = residual_half_widths(s)
    assert np.allclose(half[:, 0], RESIDUAL_BOUNDS["zone_temp_setpoint_c"])
    assert np.allclose(half[:, 2], RESIDUAL_BOUNDS["supply_airflow_setpoint_cfm"] * (1200.0 - 120.0))
    rng = np.random.default_rng(1)
    for u in (np.ones((len(s), 3)), -np.ones((len(s), 3)), rng.uniform(-3, 3, (len(s), 3))):
        cmd = residual_to_physical(u, base, s)
        b = action_box(s)
        assert np.all(cmd[:, 1] >= b["db_min"] - 1e-9) and np.all(cmd[:, 1] <= b["db_max"] + 1e-9)
        assert np.all(cmd[:, 0] - cmd[:, 1] / 2 >= b["sp_min"] - 1e-9)
        assert np.all(cmd[:, 0] + cmd[:, 1] / 2 <= b["sp_max"] + 1e-9)
        assert np.all(cmd[:, 2] >= b["flow_min"] - 1e-9) and np.all(cmd[:, 2] <= b["flow_max"] + 1e-9)
        assert np.all(np.abs(cmd - base) <= half + 1e-9)  # never more than the bound from the rule
    u = rng.uniform(-0.3, 0.3, (len(s), 3))  # small corrections stay inside the box: the targets invert them
    u[:, 2] = np.abs(u[:, 2])  # (the rule's VAV minimum is the safe floor: only upward corrections stay inside)
    targets, clipped = residual_targets(residual_to_physical(u, base, s), base, s)
    np.testing.assert_allclose(targets, u, atol=1e-9)
    assert not clipped.any()
    far = base + np.array([5.0, 0.0, 0.0])
    t, c = residual_targets(far, base, s)
    assert np.all(t[:, 0] == 1.0) and c.all()


def test_rule_track_does_not_integrate_the_corrections():
    """Algorithm 4 from the pair in force adds each correction to every later base; tracked, the base
    under a constant correction is the rule's own trajectory."""
    cfg = base_rule_config("rbc_min_airflow")
    track = RuleTrack(cfg, 540.0)
    s0 = states(3, seed=4)
    s0[:, STATE_INDEX["zone_air_temp_c"]] = 24.0  # inside the summer band: the rule holds its pair
    t0 = datetime(2017, 7, 5, 10, 0)
    def write(state, cmd):
        state[:, STATE_INDEX["heating_setpoint_c"]] = cmd[:, 0] - cmd[:, 1] / 2
        state[:, STATE_INDEX["cooling_setpoint_c"]] = cmd[:, 0] + cmd[:, 1] / 2

    correction = np.array([0.2, 0.0, 0.0])  # the policy's constant correction
    s, s_if, alone, tracked, in_force = s0.copy(), s0.copy(), s0.copy(), [], []
    for k in range(10):
        ts = t0 + timedelta(minutes=9 * k)
        base = track.actions(ts, ["a", "b", "c"], s)
        tracked.append(base)
        write(s, base + correction)
        base_if = rbc_actions(s_if, cfg)  # the rule on the pair in force
        in_force.append(base_if)
        write(s_if, base_if + correction)
        ref = rbc_actions(alone, cfg)  # the rule alone, in charge
        np.testing.assert_allclose(base, ref)
        write(alone, ref)
    np.testing.assert_allclose(in_force[-1][:, 0] - in_force[0][:, 0], 9 * 0.2)  # integrated: 0.2 K per tick
    np.testing.assert_allclose(tracked[-1][:, 0], tracked[0][:, 0])
    # a gap (restart): the track starts again from the setpoints in force
    late = track.actions(t0 + timedelta(hours=3), ["a", "b", "c"], s)
    np.testing.assert_allclose(late, rbc_actions(s, cfg))


def test_residual_training_targets_and_rubicon_regularizes_toward_correction_zero(tmp_path):
    from policies.rl.common import load_dataset
    from policies.rl.train import build, residual_dataset

    ds, info = residual_dataset(load_dataset(dataset(noise=0.0)), "rbc_min_airflow")
    assert np.abs(ds.actions).max() < 1e-5  # the rule's own history: nothing to correct
    assert info["base_rule"] == "rbc_min_airflow" and info["targets_clipped_share_in_file"] == 0.0
    noisy, _ = residual_dataset(load_dataset(dataset(noise=0.3)), "rbc_min_airflow")
    assert 0.1 < float(np.abs(noisy.actions[:, 0]).mean()) < 0.3  # 0.3 K of centre noise over a 1.5 K bound
    _, buf, _ = build("rubicon", noisy, 0, {"hidden": (16, 16), "base_rule": "rbc_min_airflow"},
                      residual_base="rbc_min_airflow")
    assert torch.equal(buf.rbc, torch.zeros_like(buf.act))  # eq. 4.4's pi_rbc: the base rule = correction 0
    with pytest.raises(ValueError, match="same rule"):
        build("rubicon", noisy, 0, {"hidden": (16, 16), "base_rule": "rbc"}, residual_base="rbc_min_airflow")
    from policies.rl.common import DatasetError

    with pytest.raises(DatasetError, match="base_actions_raw_g36"):
        residual_dataset(load_dataset(dataset()), "g36")  # g36 needs the export's replay


@pytest.fixture(scope="module")
def residual_bundle(tmp_path_factory):
    from policies.rl.train import train

    out = tmp_path_factory.mktemp("residual") / "bc"
    return train("bc", dataset(noise=0.2), steps=40, seed=0, out_dir=out, progress=False,
                 hparams={"policy": "mlp", "mlp_hidden": (16, 16), "mlp_loss": "l1"}, ood_vae_steps=20,
                 residual_base="rbc_min_airflow")


def test_residual_bundle_records_its_base_and_is_refused_on_another_fallback(residual_bundle, tmp_path):
    from policies.rl.bundle import FORMAT_RESIDUAL, BundleError, load_bundle

    b = load_bundle(residual_bundle, fallback_rule="rbc_min_airflow")
    m = b.manifest
    assert m["format"] == FORMAT_RESIDUAL and m["action_mode"] == "residual" and m["base_rule"] == "rbc_min_airflow"
    assert m["residual_bounds"] == RESIDUAL_BOUNDS and m["onnx"]["exported"] is False
    assert b.action_mode == "residual" and b.base_rule == "rbc_min_airflow"
    with pytest.raises(BundleError, match="falls back to 'g36'.*--residual-base g36"):
        load_bundle(residual_bundle, fallback_rule="g36")
    # a manifest that says residual without its rule, or residual under the absolute format, is refused
    for patch, msg in (({"base_rule": None}, "names no known base rule"),
                       ({"format": "regula-policy-bundle/1"}, "a residual bundle is")):
        bad = tmp_path / f"bad{len(msg)}"
        bad.mkdir()
        for f in residual_bundle.iterdir():
            (bad / f.name).write_bytes(f.read_bytes())
        mf = json.loads((bad / "manifest.json").read_text())
        mf.update(patch)
        (bad / "manifest.json").write_text(json.dumps(mf))
        with pytest.raises(BundleError, match=msg):
            load_bundle(bad)


def test_absolute_bundles_load_on_any_fallback_and_warm_starts_keep_the_mode(residual_bundle, tmp_path):
    from pathlib import Path

    from policies.rl.bundle import load_bundle
    from policies.rl.train import train

    golden = Path(__file__).parent / "golden" / "bundle"  # written before action modes: absolute
    for rule in ("rbc", "rbc_min_airflow", "g36"):
        assert load_bundle(golden, fallback_rule=rule).action_mode == "absolute"
    with pytest.raises(ValueError, match="cannot warm-start a policy in absolute mode"):
        train("bc", dataset(), steps=2, seed=0, out_dir=tmp_path / "w", progress=False,
              hparams={"policy": "mlp", "mlp_hidden": (16, 16)}, ood_vae_steps=5, warm_start=residual_bundle)


@pytest.mark.parametrize("algo,hp", [("bcm", {"hidden": (16, 16), "vae_hidden": (16, 16)}),
                                     ("rubicon", {"hidden": (16, 16)})])
def test_bcm_and_rubicon_train_residual_bundles(algo, hp, tmp_path):
    from policies.rl.bundle import load_bundle
    from policies.rl.train import train

    path = train(algo, dataset(noise=0.2), steps=20, seed=0, out_dir=tmp_path / algo, progress=False, hparams=hp,
                 ood_vae_steps=10, residual_base="rbc_min_airflow")
    b = load_bundle(path, fallback_rule="rbc_min_airflow")
    assert b.action_mode == "residual" and b.base_rule == "rbc_min_airflow"
    if algo == "rubicon":  # RUBICON's pi_rbc is the base rule, recorded with it
        assert b.manifest["hyperparameters"]["base_rule"] == "rbc_min_airflow"
    a, score = b.act(states(8))
    assert a.shape == (8, 3) and np.all(np.abs(a) <= 1) and np.isfinite(score).all()
