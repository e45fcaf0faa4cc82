"""``[site] initial_policy`` (issue #15 item 6): a site's first start registers and promotes the
named bundle, so the learned policy decides from the first tick; a later start, or a site that
already had a policy, leaves the registry alone; a bundle that fails verification is refused with
its reason and the site runs its rule."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from sqlalchemy import select

from service.settings import Settings
from service.site import SiteFileError, load_site
from service.store.models import AuditRecord, Decision, ModelRecord
from tests.conftest import EXAMPLE_SITE, short_site
from tests.test_api import make_bundle
from tests.test_daemon_learning import _iso_site


def _site_file(tmp_path: Path, initial_policy: str) -> Path:
    """The example site file with ``initial_policy`` set (and its run shortened to a day)."""
    text = EXAMPLE_SITE.read_text().replace("[site]\n", f"[site]\ninitial_policy = {json.dumps(initial_policy)}\n", 1)
    text = text.replace("days = 365", "days = 1", 1)
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


def _start(tmp_path: Path, site):
    from service.daemon import Daemon

    d = Daemon(Settings(data_dir=tmp_path / "data", explore_days=7, retrain_enabled=False), site)
    d.start(schedule=False)
    return d


def _policies(store) -> list[ModelRecord]:
    with store.sessions() as s:
        return list(s.scalars(select(ModelRecord).where(ModelRecord.kind == "policy").order_by(ModelRecord.id)))


def test_site_file_resolves_the_reference_and_refuses_one_that_names_no_bundle(tmp_path):
    make_bundle(tmp_path / "b")
    site = load_site(_site_file(tmp_path, "b"))  # relative to the site file's directory
    assert site.site.initial_policy == str((tmp_path / "b").resolve())
    with pytest.raises(SiteFileError, match=r"site.initial_policy: .*not a policy bundle"):
        load_site(_site_file(tmp_path, "nothing-here"))
    with pytest.raises(SiteFileError, match=r"no shipped bundle of that name"):
        load_site(_site_file(tmp_path, "shipped:no-such-bundle"))
    with pytest.raises(SiteFileError, match=r"one directory name"):
        load_site(_site_file(tmp_path, "shipped:../b"))


def test_first_start_promotes_the_initial_policy_and_a_restart_keeps_the_registry(tmp_path, example_site):
    bundle = make_bundle(tmp_path / "b")
    site = _iso_site(example_site).model_copy(
        update={"site": _iso_site(example_site).site.model_copy(update={"initial_policy": str(bundle)})})
    d = _start(tmp_path, site)
    try:
        (rec,) = _policies(d.store)
        assert rec.status == "promoted" and rec.zone_group is None and Path(rec.path) == Path(bundle).resolve()
        assert d.excitation is None  # started with a learned policy: nothing to commission
        assert d.tick_once()
        with d.store.sessions() as s:
            sources = set(s.scalars(select(Decision.source)))
            actors = {a.actor for a in s.scalars(select(AuditRecord)) if a.action.startswith("model.")}
        assert sources == {"policy"}  # the learned policy decided every zone of the first tick
        from service.daemon import INITIAL_POLICY_ACTOR

        assert actors == {INITIAL_POLICY_ACTOR}
        d.registry.rollback(actor="operator")  # the operator goes back to the rule ...
    finally:
        d.stop()
    d = _start(tmp_path, site)  # ... and a restart does not bring the policy back
    try:
        (rec,) = _policies(d.store)
        assert rec.status != "promoted" and not d.registry.promoted()
    finally:
        d.stop()


def test_a_tampered_initial_policy_is_refused_and_the_site_runs_its_rule(tmp_path, example_site):
    bundle = make_bundle(tmp_path / "b")
    bad = tmp_path / "tampered"
    shutil.copytree(bundle, bad)
    actor = bad / "actor.pt"
    actor.write_bytes(actor.read_bytes()[:-8] + b"\0" * 8)
    site = _iso_site(example_site)
    site = site.model_copy(update={"site": site.site.model_copy(update={"initial_policy": str(bad)})})
    d = _start(tmp_path, site)
    try:
        assert _policies(d.store) == []
        assert "initial policy refused" in d.last_error and "fails its SHA-256 check" in d.last_error
        assert d.metrics.policy_load_failures._value.get() == 1
        assert d.tick_once()
        with d.store.sessions() as s:
            assert set(s.scalars(select(Decision.source))) <= {"explore", "rbc"}
    finally:
        d.stop()


def test_the_shipped_policy_decides_the_example_site_from_its_first_tick(tmp_path):
    """The shipped bundle (policies/bundles) verifies, is promoted on the first start and decides
    the zones from the first tick, on the example site with the fallback it was trained and
    evaluated beside (rbc_min_airflow; beside G36 its states are out of distribution)."""
    from policies.bundles import resolve_bundle_ref
    from policies.rl.bundle import load_bundle

    path = resolve_bundle_ref("shipped:medium-office-chicago-rubicon-band")
    bundle = load_bundle(path, fallback_rule="rbc_min_airflow")
    assert bundle.algorithm == "rubicon" and bundle.action_mode == "absolute"
    site = short_site(load_site(EXAMPLE_SITE), days=1)  # the site's own comfort model (gbdt): the policy's inputs
    site = site.model_copy(update={"site": site.site.model_copy(
        update={"initial_policy": str(path), "fallback_controller": "rbc_min_airflow"})})
    d = _start(tmp_path, site)
    try:
        (rec,) = _policies(d.store)
        assert rec.status == "promoted" and rec.algorithm == "rubicon"
        for _ in range(8):
            assert d.tick_once()
        with d.store.sessions() as s:
            rows = list(s.scalars(select(Decision).order_by(Decision.tick_time)))
    finally:
        d.stop()
    assert len(rows) == 8 * len(site.zones)
    last = rows[-len(site.zones):]
    # The rule decides where a state is out of distribution (the first tick has no temperature
    # trend yet: every zone); an hour in, the policy decides every zone.
    assert {r.source for r in rows} == {"policy", "rbc"} and sum(r.source == "policy" for r in rows) >= 0.7 * len(rows)
    assert [r.source for r in last] == ["policy"] * len(site.zones), [(r.source, r.fallback_reason) for r in last]
