"""The golden run: the recorded 2-day simulated run (rbc resumed part-way, and a policy bundle;
one operator override, one degraded reading) replayed on today's code gives the same rows.

Compared row for row: every column but a float exactly; floats to the last bits another CPU's
vector kernels may round differently (re-run on another machine: the rule's run differed by at most
7e-13 relative, the policy's - float32 networks whose 1e-7 output differences reach EnergyPlus - by
up to 1e-5 relative in physical columns and 2e-5 absolute in near-zero features, with no discrete
difference). A behaviour change moves them by orders of magnitude more. If a change is intended,
regenerate with ``tests/golden/make_golden.py`` and say why in the commit; see that script for what
the run is.
"""

from __future__ import annotations

import math

import pytest

from tests.golden.make_golden import FIXTURE, golden_runs, read_fixture


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    return golden_runs(tmp_path_factory.mktemp("golden"))


# (relative, absolute) float tolerance per run: the rule's run is float64 arithmetic throughout.
FLOAT_TOL = {"rbc": (1e-9, 1e-12), "policy": (1e-4, 1e-4)}


def _same(g, e, tol) -> bool:
    if isinstance(g, float) and isinstance(e, float):
        return (math.isnan(g) and math.isnan(e)) or math.isclose(g, e, rel_tol=tol[0], abs_tol=tol[1])
    if isinstance(g, (list, tuple)) and isinstance(e, (list, tuple)):
        return len(g) == len(e) and all(_same(x, y, tol) for x, y in zip(g, e))
    return g == e


@pytest.mark.parametrize("run", ["rbc", "policy"])
@pytest.mark.parametrize("table", ["ticks", "observations", "decisions", "transitions"])
def test_golden_run_rows_identical(replayed, run, table):
    expected = read_fixture(FIXTURE)[run][table]
    got = replayed[run][table]
    assert len(got) == len(expected), f"{run}/{table}: {len(got)} rows, recorded {len(expected)}"
    tol = FLOAT_TOL[run]
    for k, (g, e) in enumerate(zip(got, expected)):
        if set(g) != set(e) or not all(_same(g[c], e[c], tol) for c in e):
            diff = {c: (g.get(c), e.get(c)) for c in sorted(set(g) | set(e)) if g.get(c) != e.get(c)}
            pytest.fail(f"{run}/{table} row {k} ({e.get('tick_time')}, {e.get('zone_id')}) differs "
                        f"(now, recorded): {diff}")


def test_golden_run_has_what_it_claims(replayed):
    """The fixture exercises an override, a degraded reading, the policy and its fallback."""
    for run in ("rbc", "policy"):
        sources = {d["source"] for d in replayed[run]["decisions"]}
        assert {"override", "hold"} <= sources
        assert [o["degraded_reason"] for o in replayed[run]["observations"] if not o["valid"]] == ["jump:zone_air_temp_c"]
        assert any(d["written"] for d in replayed[run]["decisions"])
    assert {"policy", "rbc"} <= {d["source"] for d in replayed["policy"]["decisions"]}
    assert any(d["clamps"] for d in replayed["rbc"]["decisions"])
    # The policy's actions live in the guard's safe box (policies.features): never clamped for
    # being out of range; only the rate limits may act.
    rate = {"temp_rate_limit", "airflow_rate_limit"}
    assert all(set(d["clamps"]) <= rate for d in replayed["policy"]["decisions"] if d["source"] == "policy")
