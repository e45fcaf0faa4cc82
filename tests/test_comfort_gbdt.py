"""The GBDT comfort model: derived data, artifact integrity, fallback, predictions, CLI."""

from __future__ import annotations

import gzip
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies import comfort_gbdt as cg
from policies.comfort import ComfortModel, IsoPmvComfort
from policies.comfort_gbdt import (
    ComfortArtifactError,
    GbdtComfort,
    ensure_default_artifact,
    load_comfort_model,
    load_default_comfort,
    train_artifact,
)

REPO = Path(__file__).resolve().parents[1]
SHARED_DB = REPO / ".." / "shared" / "data" / "ashrae-db-II"
GUARD = cg.GUARD_RANGE


@pytest.fixture(scope="module", autouse=True)
def _one_openmp_thread():
    """HGB's OpenMP threads collapse when the 2 shared cores are busy: use one here."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="openmp"):
        yield


@pytest.fixture(scope="module")
def artifact(tmp_path_factory) -> Path:
    """One trained artifact (no CV, to keep the file fast), copied per test that mutates it."""
    return train_artifact(tmp_path_factory.mktemp("models") / "comfort", cv_folds=0)


@pytest.fixture(scope="module")
def model(artifact) -> GbdtComfort:
    return load_comfort_model(artifact)


@pytest.fixture()
def art_copy(artifact, tmp_path) -> Path:
    dst = tmp_path / "models" / "comfort"
    shutil.copytree(artifact, dst)
    return dst


def _edit_meta(art: Path, **changes) -> None:
    meta = json.loads((art / cg.META_FILE).read_text())
    meta.update(changes)
    (art / cg.META_FILE).write_text(json.dumps(meta))


# ---------------------------------------------------------------------------- derived data


def test_committed_training_file_shape():
    import pandas as pd

    df = pd.read_csv(cg.DATA_PATH)
    assert tuple(df.columns) == (
        "record_id", "building_id", "ta", "tr", "rh", "vel", "met", "clo", "thermal_sensation", "pmv")
    assert len(df) == 18445
    assert df["pmv"].notna().sum() == 15092
    assert df["record_id"].is_monotonic_increasing and df["record_id"].is_unique
    X, y, _ = cg.load_training_data()
    assert X.shape == (15092, 6) and np.isfinite(X).all() and np.isfinite(y).all()
    with gzip.open(cg.DATA_PATH, "rb") as f:
        f.read(1)
    assert cg.DATA_PATH.read_bytes()[4:8] == b"\0\0\0\0"  # gzip mtime 0
    attribution = (cg.DATA_PATH.parent / "ATTRIBUTION.md").read_text(encoding="utf-8")
    assert "CC0" in attribution and "10.6078/D1F671" in attribution
    assert hashlib.sha256(cg.DATA_PATH.read_bytes()).hexdigest() in attribution


def test_regenerating_from_shared_gives_identical_bytes(tmp_path):
    if not (SHARED_DB / "db_measurements_v2.1.0.csv.gz").is_file():
        pytest.skip("../shared/data/ashrae-db-II is not present")
    import importlib.util

    spec = importlib.util.spec_from_file_location("derive_rp884", REPO / "scripts" / "derive_rp884.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(SHARED_DB), "--out-dir", str(tmp_path)]) == 0
    new = (tmp_path / "rp884_comfort.csv.gz").read_bytes()
    assert hashlib.sha256(new).hexdigest() == hashlib.sha256(cg.DATA_PATH.read_bytes()).hexdigest()
    assert (tmp_path / "ATTRIBUTION.md").read_text() == (cg.DATA_PATH.parent / "ATTRIBUTION.md").read_text()


# ---------------------------------------------------------------------------- artifact


def test_artifact_metadata(artifact, model):
    import sklearn

    meta = json.loads((artifact / cg.META_FILE).read_text())
    assert [f["name"] for f in meta["features"]] == ["ta", "tr", "rh", "vel", "met", "clo"]
    assert [f["unit"] for f in meta["features"]] == ["degC", "degC", "%", "m/s", "met", "clo"]
    assert meta["sklearn_version"] == sklearn.__version__
    assert meta["training_data"]["sha256"] == hashlib.sha256(cg.DATA_PATH.read_bytes()).hexdigest()
    assert meta["training_data"]["n_rows"] == 15092
    assert meta["model_sha256"] == hashlib.sha256((artifact / cg.MODEL_FILE).read_bytes()).hexdigest()
    assert meta["hyperparameters"]["max_iter"] == cg.DEFAULT_PARAMS["max_iter"]
    assert meta["created_utc"].endswith("Z")
    assert "cv" in meta
    assert model.metadata == meta
    assert isinstance(model, ComfortModel) and model.name == "gbdt"


def test_flipped_byte_is_rejected(art_copy):
    p = art_copy / cg.MODEL_FILE
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(ComfortArtifactError, match="SHA-256"):
        load_comfort_model(art_copy)


def test_truncated_model_is_rejected(art_copy):
    p = art_copy / cg.MODEL_FILE
    p.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(ComfortArtifactError, match="truncated"):
        load_comfort_model(art_copy)


def test_truncated_with_matching_checksum_fails_unpickling(art_copy):
    # someone "fixed" the metadata: the checksum passes, unpickling must still fail cleanly
    p = art_copy / cg.MODEL_FILE
    blob = p.read_bytes()[:1000]
    p.write_bytes(blob)
    _edit_meta(art_copy, model_bytes=len(blob), model_sha256=hashlib.sha256(blob).hexdigest())
    with pytest.raises(ComfortArtifactError, match="unpickle"):
        load_comfort_model(art_copy)


def test_sklearn_version_mismatch_is_rejected(art_copy):
    _edit_meta(art_copy, sklearn_version="0.24.2")
    with pytest.raises(ComfortArtifactError, match="scikit-learn 0.24.2"):
        load_comfort_model(art_copy)


def test_feature_order_mismatch_is_rejected(art_copy):
    meta = json.loads((art_copy / cg.META_FILE).read_text())
    f = meta["features"]
    f[2], f[3] = f[3], f[2]
    _edit_meta(art_copy, features=f)
    with pytest.raises(ComfortArtifactError, match="feature order"):
        load_comfort_model(art_copy)


@pytest.mark.parametrize(
    "damage", ["missing_meta", "bad_json", "missing_model", "wrong_format", "wrong_version"]
)
def test_other_damage_is_rejected(art_copy, damage):
    if damage == "missing_meta":
        (art_copy / cg.META_FILE).unlink()
    elif damage == "bad_json":
        (art_copy / cg.META_FILE).write_text('{"format": "regula-comf')
    elif damage == "missing_model":
        (art_copy / cg.MODEL_FILE).unlink()
    elif damage == "wrong_format":
        _edit_meta(art_copy, format="something-else")
    else:
        _edit_meta(art_copy, format_version=99)
    with pytest.raises(ComfortArtifactError) as ei:
        load_comfort_model(art_copy)
    assert str(art_copy) in str(ei.value)


def test_load_accepts_the_json_path(artifact):
    assert isinstance(load_comfort_model(artifact / cg.META_FILE), GbdtComfort)


# ---------------------------------------------------------------------------- default / fallback


def test_default_loads_existing_artifact(art_copy):
    m, reason = load_default_comfort(art_copy.parent, "gbdt")
    assert reason is None and m.name == "gbdt"


def test_default_falls_back_on_corrupt_artifact(art_copy):
    (art_copy / cg.MODEL_FILE).write_bytes(b"not a model")
    m, reason = load_default_comfort(art_copy.parent, "gbdt")
    assert isinstance(m, IsoPmvComfort) and m.name == "iso_pmv"
    assert reason and "model.pkl" in reason


def test_default_iso_and_bad_kind(tmp_path):
    m, reason = load_default_comfort(tmp_path, "iso")
    assert isinstance(m, IsoPmvComfort) and reason is None
    assert not (tmp_path / "comfort").exists()
    with pytest.raises(ValueError):
        load_default_comfort(tmp_path, "fanger")


def test_default_trains_when_absent(tmp_path, monkeypatch):
    real = cg.train_artifact
    monkeypatch.setattr(cg, "train_artifact", lambda target, **kw: real(target, **{**kw, "cv_folds": 0}))
    m, reason = load_default_comfort(tmp_path / "models", "gbdt")
    assert reason is None and m.name == "gbdt"
    assert (tmp_path / "models" / "comfort" / cg.META_FILE).is_file()
    assert ensure_default_artifact(tmp_path / "models") == tmp_path / "models" / "comfort"
    assert not [p for p in (tmp_path / "models").iterdir() if p.name.startswith(".")]  # no temp dirs left


def test_default_falls_back_when_training_fails(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise FileNotFoundError("rp884_comfort.csv.gz")

    monkeypatch.setattr(cg, "train_artifact", boom)
    m, reason = load_default_comfort(tmp_path, "gbdt")
    assert isinstance(m, IsoPmvComfort)
    assert "could not train" in reason and "rp884_comfort.csv.gz" in reason


# ---------------------------------------------------------------------------- predictions


def test_predictions_finite_over_guard_grid(model):
    axes = [np.linspace(*GUARD[k], 5) for k in ("ta", "tr", "vel", "rh", "met", "clo")]
    grid = np.meshgrid(*axes, indexing="ij")
    out = model.predict(*grid)
    assert out.shape == (5,) * 6
    assert np.isfinite(out).all()
    assert out.min() >= -3.5 and out.max() <= 3.5
    # sanity: on average, hot is warmer than cold
    assert out[-1].mean() > out[0].mean() + 0.5


@settings(max_examples=50, deadline=None)
@given(
    ta=st.floats(*GUARD["ta"]), dtr=st.floats(-5, 5), vel=st.floats(*GUARD["vel"]),
    rh=st.floats(*GUARD["rh"]), met=st.floats(*GUARD["met"]), clo=st.floats(*GUARD["clo"]),
)
def test_predictions_finite_hypothesis(model, ta, dtr, vel, rh, met, clo):
    out = model.predict(ta, ta + dtr, vel, rh, met, clo)
    assert out.shape == () and np.isfinite(out)


def test_non_finite_rows_give_nan(model):
    ta = np.array([22.0, np.nan, 24.0, np.inf])
    out = model.predict(ta, 22.0, 0.1, 50.0, 1.1, 0.5)
    assert np.isfinite(out[[0, 2]]).all() and np.isnan(out[[1, 3]]).all()
    assert model.predict(np.array([]), 22.0, 0.1, 50.0, 1.1, 0.5).shape == (0,)
    assert np.isnan(model.predict(np.nan, 22.0, 0.1, 50.0, 1.1, 0.5))


def test_threads_do_not_change_predictions(model):
    rng = np.random.default_rng(1)
    x = [rng.uniform(*GUARD[k], 500) for k in ("ta", "tr", "vel", "rh", "met", "clo")]
    one = model.predict(*x)
    m2 = GbdtComfort(model.model, model.metadata, n_threads=None)
    np.testing.assert_array_equal(one, m2.predict(*x))


def test_tree_sum_gives_sklearns_predictions(model):
    """The per-tick path (sklearn's trees summed without its input checks) = ``model.predict``, bit for bit."""
    assert model._trees is not None  # the shipped estimator takes it
    rng = np.random.default_rng(2)
    x = [rng.uniform(*GUARD[k], 2000) for k in ("ta", "tr", "vel", "rh", "met", "clo")]
    x[0][::7] = np.nan  # rows that are not finite are left out of the trees, as before
    X = np.column_stack([x[0], x[1], x[3], x[2], x[4], x[5]])  # FEATURE_NAMES order
    finite = np.isfinite(X).all(axis=1)
    expected = np.full(len(X), np.nan)
    expected[finite] = model.model.predict(X[finite])
    np.testing.assert_array_equal(model.predict(*x), expected)
    for n in (1, 15):  # a tick's sizes
        np.testing.assert_array_equal(model.predict(*(v[1:n + 1] for v in x)), expected[1:n + 1])


@pytest.mark.parametrize("n_trees, max_leaf_nodes", [(1, 2), (2, 5), (7, 31), (40, 63)])
def test_joined_trees_give_sklearns_predictions_on_random_models(n_trees, max_leaf_nodes):
    """The trees joined behind the routing tree (one walker call) = ``model.predict``, bit for bit,
    for tree counts that are and are not powers of two, on random inputs of many sizes."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    rng = np.random.default_rng(n_trees)
    X = rng.normal(size=(3000, 6)) * [5, 5, 20, 0.3, 0.5, 0.4] + [22, 22, 50, 0.2, 1.2, 0.7]
    y = np.sin(X[:, 0]) + X[:, 2] / 30 - X[:, 5] + rng.normal(scale=0.3, size=len(X))
    est = HistGradientBoostingRegressor(max_iter=n_trees, max_leaf_nodes=max_leaf_nodes, early_stopping=False,
                                        random_state=0).fit(X, y)
    trees = cg._TreeSum.of(est)
    assert trees is not None and trees.n_trees == n_trees
    for n in (1, 2, 15, 16, 257):
        Xq = np.ascontiguousarray(rng.normal(size=(n, 6)) * [8, 8, 30, 0.5, 0.8, 0.6] + [22, 22, 50, 0.2, 1.2, 0.7])
        Xq[::3, 1] = Xq[::3, 0]  # ties with the training rows' thresholds are as likely as any value
        np.testing.assert_array_equal(trees.predict(Xq, 1), est.predict(Xq))


def test_tree_sum_refuses_categorical_models():
    """Categorical splits read per-tree bitsets the joined table does not carry: sklearn's own predict."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    rng = np.random.default_rng(0)
    X = np.column_stack([rng.integers(0, 4, 500).astype(float), rng.normal(size=500)])
    est = HistGradientBoostingRegressor(max_iter=3, categorical_features=[0], random_state=0).fit(X, X[:, 0] + X[:, 1])
    assert cg._TreeSum.of(est) is None


# ---------------------------------------------------------------------------- CLI


def test_cli_train_and_eval(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from service.cli.comfort import app

    runner = CliRunner()
    monkeypatch.setenv("REGULA_MODEL_DIR", str(tmp_path / "env_models"))
    r = runner.invoke(app, ["train", "--cv-folds", "0", "--seed", "3"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "env_models" / "comfort" / cg.META_FILE).read_text())
    assert meta["hyperparameters"]["random_state"] == 3

    out = tmp_path / "eval.json"
    r = runner.invoke(app, ["eval", "--json", str(out), "--plots-dir", str(tmp_path / "plots"),
                            "--seeds", "1", "--folds", "2", "--models", "linear,bayesian_ridge"])
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["n_rows"] == 15092 and res["best"] in ("linear", "bayesian_ridge")
    for name in ("linear", "bayesian_ridge"):
        assert 0.9 < res["models"][name]["mse_mean"] < 1.3 and "mse_std" in res["models"][name]
    assert 1.3 < res["fanger_pmv_mse"] < 1.8 and "db_pmv_mse" in res
    assert set(res["mutual_information"]) == set(cg.FEATURE_NAMES)
    for png in ("model_comparison.png", "mutual_information.png"):
        assert (tmp_path / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    r = runner.invoke(app, ["eval", "--json", str(out), "--models", "nope"])
    assert r.exit_code != 0
