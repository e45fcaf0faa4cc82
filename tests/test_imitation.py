"""The imitation invariant (issue 15): BC trained on a controller's logged history, run closed loop
on the same period, reproduces that controller within 5 % HVAC energy and within max(10 %,
1 K.h/zone) tdis - for the building's own control (native) and for the site's rule
(rbc_min_airflow). A short history (2 weekdays) through the product's own path: closed loop with
behaviour variability -> replay store -> export -> train -> closed loop of the bundle.
The thresholds are bench/imitation.py's (the same function judges both)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.imitation import IMITATION_BC, invariant  # noqa: E402
from tests.conftest import short_site  # noqa: E402

DAYS = 2
START = (6, 5)  # Monday 2017-06-05
STEPS = 3000  # two days of history (bench/imitation.py: 20k steps on a week)


def _history(site, controller, tmp_path, comfort):
    from service.sim.behaviour import BehaviourNoise
    from service.learning.export import export_dataset
    from service.sim.simulate import Controller, run_simulation
    from service.store.db import Store

    store = Store(f"sqlite:///{tmp_path / f'{controller}.db'}")
    store.upgrade()
    run_simulation(site, Controller.parse(controller), days=DAYS, store=store, run_name=controller,
                   start_month=START[0], start_day=START[1], seed=0, comfort=comfort,
                   behaviour=BehaviourNoise(seed=0, profile="native", scale=1.0))
    out = tmp_path / f"{controller}.npz"
    export_dataset(store, out, site_id=store.site_id(controller))
    store.close()
    return out


RBC_OPEN = ("open (issue 15): the rule of algorithm 4 nudges the setpoints in force, i.e. it integrates its own "
            "past commands; they are context, not policy input (an echo of the decision), and a memoryless clone "
            "misses the integrator: measured 2 days, energy -0.2 %, tdis 3.39 vs 1.56 K.h/zone (noise 1); "
            "-9.7 %, 2.90 vs 1.56 (noise 0). Next: the residual mode (a bounded correction to the named base rule).")


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["native", pytest.param("rbc_min_airflow", marks=pytest.mark.xfail(
    strict=True, reason=RBC_OPEN))])
def test_bc_of_a_controllers_history_reproduces_it_closed_loop(controller, example_site, tmp_path):
    import torch

    from policies.comfort import IsoPmvComfort
    from policies.rl.train import train
    from service.sim.simulate import Controller, run_simulation

    torch.set_num_threads(1)
    site = short_site(example_site, days=DAYS)
    comfort = IsoPmvComfort()
    data = _history(site, controller, tmp_path, comfort)
    bundle = train("bc", data, steps=STEPS, seed=0, out_dir=tmp_path / "bc", progress=False,
                   hparams=IMITATION_BC["hparams"], sources=IMITATION_BC["sources"][controller],
                   ood_vae_steps=IMITATION_BC["ood_vae_steps"])

    def closed_loop(spec):
        return run_simulation(site, Controller.parse(spec), days=DAYS, store=None, start_month=START[0],
                              start_day=START[1], seed=0, comfort=comfort)

    reference = closed_loop(controller)
    clone = closed_loop(f"policy:{bundle}")
    verdict = invariant(reference, clone)
    detail = (f"{controller}: energy {clone['energy_kwh']:.1f} vs {reference['energy_kwh']:.1f} kWh, "
              f"tdis {clone['tdis_kh_per_zone']:.2f} vs {reference['tdis_kh_per_zone']:.2f} K.h/zone, "
              f"fallback share {clone['fallback_share']:.3f}, {verdict}")
    assert clone["safe_airflow_violations"] == 0, detail
    assert verdict["energy_ok"], detail
    assert verdict["tdis_ok"], detail
