"""Each algorithm learns a one-step bandit with a known answer (terminals all true, so Q = r).

Bandit: states are N(0, 1) in STATE_DIM columns; the best action depends on the state,
a*(s) = 0.3 * sign(s_0) * (1, 1, 1); behaviour actions are uniform in [-1, 1]^3 and
r = 1 - ||a - a*(s)||^2, so the best in-data action is ~a*(s) (reward ~1) while the behaviour's
mean reward is about -0.27. Nets are shrunk to 64-64 to keep the suite fast; every other
hyper-parameter is the dissertation default.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from policies.features import STATE_DIM, STATE_INDEX, policy_inputs, seasonal_band_c
from policies.rbc import base_rule_config, rbc_actions_normalized
from policies.rl.common import load_dataset
from policies.rl.train import build, train

torch.set_num_threads(1)
PEAK = 0.3


def bandit(n: int = 2000, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, STATE_DIM)).astype(np.float32)
    best = PEAK * np.sign(obs[:, :1]) * np.ones((1, 3))
    act = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    rew = (1 - ((act - best) ** 2).sum(1)).astype(np.float32)
    return dict(observations=obs, actions=act, rewards=rew, next_observations=obs, terminals=np.ones(n, np.float32))


TEST_S0 = np.array([1.5, 0.8, -0.8, -1.5], np.float32)


def policy_actions(agent, buf, states: np.ndarray) -> np.ndarray:
    pol = agent.export_policy()
    s = (torch.from_numpy(policy_inputs(states)) - torch.from_numpy(buf.mean)) / torch.from_numpy(buf.std)
    with torch.no_grad():
        return pol(s).numpy()


@pytest.mark.parametrize("algo,steps,overrides", [
    ("bcq", 1000, {"hidden": (64, 64), "vae_hidden": (64, 64)}),
    ("bcm", 1000, {"hidden": (64, 64), "vae_hidden": (64, 64)}),
    ("td3bc", 1500, {"hidden": (64, 64)}),
])
def test_rl_policy_reaches_best_in_data_action(algo, steps, overrides):
    ds = load_dataset(bandit())
    agent, buf, _ = build(algo, ds, seed=0, overrides=overrides)
    for _ in range(steps):
        agent.update(buf.sample(agent.cfg.batch_size))
    states = np.zeros((4, STATE_DIM), np.float32)
    states[:, 0] = TEST_S0
    a = policy_actions(agent, buf, states)
    best = PEAK * np.sign(TEST_S0)[:, None] * np.ones((1, 3))
    reward = 1 - ((a - best) ** 2).sum(1)
    assert (np.sign(a.mean(1)) == np.sign(TEST_S0)).all(), a  # follows the state
    assert reward.min() > 0.6 and reward.mean() > 0.75, (a, reward)  # behaviour mean is -0.27


@pytest.mark.parametrize("policy", ["vae", "mlp"])
def test_bc_recovers_behaviour_mode(policy):
    rng = np.random.default_rng(1)
    n = 2000
    obs = rng.normal(size=(n, STATE_DIM)).astype(np.float32)
    mode = 0.5 * np.sign(obs[:, :1]) * np.array([[1.0, -1.0, 0.5]])
    act = np.clip(mode + rng.normal(0, 0.05, size=(n, 3)), -1, 1).astype(np.float32)
    d = dict(observations=obs, actions=act, rewards=np.zeros(n, np.float32), next_observations=obs,
             terminals=np.ones(n, np.float32))
    agent, buf, _ = build("bc", load_dataset(d), seed=0, overrides={"vae_hidden": (64, 64), "mlp_hidden": (64, 64),
                                                                      "policy": policy})
    for _ in range(1500):
        agent.update(buf.sample(agent.cfg.batch_size))
    states = np.zeros((4, STATE_DIM), np.float32)
    states[:, 0] = TEST_S0
    a = policy_actions(agent, buf, states)
    want = 0.5 * np.sign(TEST_S0)[:, None] * np.array([[1.0, -1.0, 0.5]])
    assert np.abs(a - want).max() < 0.15, (a, want)


def regula_states(n: int, rng: np.random.Generator) -> np.ndarray:
    s = np.zeros((n, STATE_DIM))
    col = STATE_INDEX
    # The pair in force is context (never a policy input): held at the model's 21/24 so the rule's
    # action is a function of what the policy sees (zone temperature, calendar).
    heat = np.full(n, 21.0)
    hour = rng.uniform(0, 24, n)
    s[:, col["zone_air_temp_c"]] = rng.uniform(18, 28, n)
    s[:, col["zone_air_temp_trend_c_per_h"]] = rng.normal(0, 1, n)
    s[:, col["zone_rh_pct"]] = rng.uniform(30, 60, n)
    s[:, col["occupied_hours"]] = rng.uniform(0, 10, n)
    s[:, col["outdoor_air_temp_c"]] = rng.uniform(-5, 35, n)
    s[:, col["outdoor_air_temp_trend_c_per_h"]] = rng.normal(0, 1, n)
    s[:, col["outdoor_rh_pct"]] = rng.uniform(20, 90, n)
    s[:, col["heating_setpoint_c"]] = heat
    s[:, col["cooling_setpoint_c"]] = heat + 3.0
    s[:, col["setpoint_min_c"]] = 15.5
    s[:, col["setpoint_max_c"]] = 28.0
    s[:, col["deadband_min_c"]] = 1.0
    s[:, col["deadband_max_c"]] = 12.0
    s[:, col["supply_airflow_setpoint_cfm"]] = rng.uniform(100, 400, n)
    s[:, col["occupancy_people"]] = rng.integers(0, 10, n)
    s[:, col["comfort_index"]] = rng.uniform(-1, 1, n)
    s[:, col["hour"]] = hour
    s[:, col["weekday"]] = rng.integers(0, 7, n)
    s[:, col["month"]] = rng.integers(1, 13, n)
    s[:, col["comfort_band_low_c"]], s[:, col["comfort_band_high_c"]] = seasonal_band_c(s[:, col["month"]])
    s[:, col["hour_sin"]] = np.sin(2 * np.pi * hour / 24)
    s[:, col["hour_cos"]] = np.cos(2 * np.pi * hour / 24)
    s[:, col["safe_airflow_floor_cfm"]] = rng.uniform(50, 150, n)
    s[:, col["supply_airflow_max_cfm"]] = rng.uniform(600, 1000, n)
    return s.astype(np.float32)


def test_rubicon_regularizes_toward_better_rbc(tmp_path):
    """Reward peaks at the RBC action; uniform behaviour. RUBICON must pick pi_rbc (eq. 4.4) and follow it."""
    rng = np.random.default_rng(2)
    n = 2000
    obs = regula_states(n, rng)
    rbc = np.clip(rbc_actions_normalized(obs, base_rule_config("rbc_min_airflow")), -1, 1)  # RUBICON's default rule
    act = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    rew = (1 - ((act - rbc) ** 2).sum(1)).astype(np.float32)
    d = dict(observations=obs, actions=act, rewards=rew, next_observations=obs, terminals=np.ones(n, np.float32))
    # 3000 steps: at 1500 the fit was marginal (reward 0.79 / 0.79 / 0.61 for seeds 0-2 before the band
    # joined the input, ~0.60 after); at 3000 it is 0.92-0.94 for each of them.
    out = train("rubicon", d, steps=3000, seed=0, out_dir=tmp_path / "b", hparams={"hidden": (64, 64)},
                progress=False, ood_vae_steps=50, log_every=100)
    with open(out / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    share = [float(r["rbc_chosen"]) for r in rows[2:] if r["rbc_chosen"]]
    assert share and np.mean(share) > 0.9
    from policies.rl.bundle import load_bundle

    b = load_bundle(out)
    a, _ = b.act(obs[:200])
    reward = 1 - ((a - rbc[:200]) ** 2).sum(1)
    assert reward.mean() > 0.75, reward.mean()  # behaviour mean is far lower
    assert reward.mean() > rew[:200].mean() + 0.5
