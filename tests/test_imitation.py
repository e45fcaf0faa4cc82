"""The imitation invariant (issue 15): BC trained on a controller's logged history, run closed loop
on the same period, reproduces that controller within 5 % HVAC energy and within max(10 %,
1 K.h/zone) tdis - for the building's own control (native, BC of the commands) and for the rules a
site falls back to (g36 here, rbc_min_airflow too in bench/imitation.py: BC of the bounded
correction to the rule, residual mode, on a site that falls back to that rule). A short history (2 weekdays) through the product's
own path: closed loop with behaviour variability -> replay store -> export (with the site: the
rules' actions) -> train -> closed loop of the bundle. The thresholds and recipes are
bench/imitation.py's (the same functions judge both)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.imitation import imitation_recipe, invariant, site_for  # noqa: E402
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
    export_dataset(store, out, site_id=store.site_id(controller), site=site)
    store.close()
    return out


# (controller, variant): a rule is imitated in residual mode. Absolute BC of rbc_min_airflow stays
# off the invariant (measured 2 days: energy -0.2 %, tdis 3.39 vs 1.56 K.h/zone): the rule nudges
# the setpoints in force, i.e. it integrates its own past commands, and those are context, not
# policy input (an echo of the decision) - a memoryless clone of the commands misses the integrator.
# The suite checks the two the issue names - the building's own control and the site's rule (g36:
# the example site has AHUs); rbc_min_airflow's residual clone is bench/imitation.py's (the same
# recipe, measured there), which keeps the suite's time for the rest.
CASES = [("native", "absolute"), ("g36", "residual")]


@pytest.mark.slow
@pytest.mark.parametrize("controller,variant", CASES)
def test_bc_of_a_controllers_history_reproduces_it_closed_loop(controller, variant, example_site, tmp_path):
    import torch

    from policies.comfort import IsoPmvComfort
    from policies.rl.train import train
    from service.sim.simulate import Controller, run_simulation

    torch.set_num_threads(1)
    site = short_site(example_site, days=DAYS)
    comfort = IsoPmvComfort()
    data = _history(site, controller, tmp_path, comfort)
    bundle = train("bc", data, steps=STEPS, seed=0, out_dir=tmp_path / "bc", progress=False,
                   **imitation_recipe(controller, variant))

    def closed_loop(spec, run_site):
        return run_simulation(run_site, Controller.parse(spec), days=DAYS, store=None, start_month=START[0],
                              start_day=START[1], seed=0, comfort=comfort)

    reference = closed_loop(controller, site)
    clone = closed_loop(f"policy:{bundle}", site_for(site, controller))  # falls back to the rule it imitates
    verdict = invariant(reference, clone)
    detail = (f"{controller} ({variant}): energy {clone['energy_kwh']:.1f} vs {reference['energy_kwh']:.1f} kWh, "
              f"tdis {clone['tdis_kh_per_zone']:.2f} vs {reference['tdis_kh_per_zone']:.2f} K.h/zone, "
              f"fallback share {clone['fallback_share']:.3f}, {verdict}")
    assert clone["safe_airflow_violations"] == 0, detail
    assert verdict["energy_ok"], detail
    assert verdict["tdis_ok"], detail
