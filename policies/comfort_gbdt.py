"""The data-driven comfort index: a gradient-boosted model of RP-884 thermal-sensation votes.

Dissertation sections 2.3.2 and 2.4.2: a GBDT regressor trained on the ASHRAE RP-884 votes
(features ta, tr, rh, vel, met, clo; target the 7-point thermal sensation vote, i.e. the PMV
scale) predicts comfort better than the other regressors tried and than Fanger's PMV. This
module holds

* the training data loader (``policies/data/rp884_comfort.csv.gz``, see ATTRIBUTION.md there);
* :func:`evaluate_models`: the comparison of fig. 2.2 (10-fold CV MSE averaged over seeds, for
  linear regression, SVR, Bayesian ridge, an MLP, GradientBoosting and HistGradientBoosting,
  and Fanger's PMV scored against the same votes) and the mutual-information ranking of
  fig. 2.3, with :func:`plot_model_comparison` / :func:`plot_mutual_information`;
* the artifact: :func:`train_artifact` writes ``model.pkl`` + ``model.json`` (feature order and
  units, versions, training-data SHA-256, CV score, hyper-parameters, creation time, the model
  file's SHA-256); :func:`load_comfort_model` verifies it and returns a :class:`GbdtComfort`,
  raising :class:`ComfortArtifactError` on anything wrong;
* :func:`load_default_comfort`: what the service calls; falls back to ISO PMV with a reason.

The checksum detects corruption and truncation, not tampering (it is stored beside the model):
the model directory must be writable only by the service, since loading unpickles it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import pickle
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

from policies.comfort import ComfortModel, IsoPmvComfort, pmv_ppd

log = logging.getLogger(__name__)

__all__ = [
    "FEATURES",
    "FEATURE_NAMES",
    "DATA_PATH",
    "DEFAULT_PARAMS",
    "HGB_GRID",
    "ComfortArtifactError",
    "GbdtComfort",
    "load_training_data",
    "evaluate_models",
    "plot_model_comparison",
    "plot_mutual_information",
    "train_artifact",
    "ensure_default_artifact",
    "load_comfort_model",
    "load_default_comfort",
]

# Model input columns, in the order the estimator sees them, with units.
FEATURES: tuple[tuple[str, str], ...] = (
    ("ta", "degC"),
    ("tr", "degC"),
    ("rh", "%"),
    ("vel", "m/s"),
    ("met", "met"),
    ("clo", "clo"),
)
FEATURE_NAMES: tuple[str, ...] = tuple(n for n, _ in FEATURES)
TARGET = "thermal_sensation"
DATA_PATH = Path(__file__).resolve().parent / "data" / "rp884_comfort.csv.gz"
# Rows with the database's own PMV present (15,092 of the 18,445 complete RP-884 rows), as in the
# baselines: the database leaves it empty outside the standard's input ranges or where |PMV| > 2,
# so the coldest and warmest votes are not trained on (trees extrapolate flat beyond them).
TRAINING_SUBSET = "db_pmv_present"

ARTIFACT_FORMAT = "regula-comfort-model"
ARTIFACT_FORMAT_VERSION = 1
MODEL_FILE = "model.pkl"
META_FILE = "model.json"
COMFORT_SUBDIR = "comfort"

# The chosen default: HistGradientBoosting, few but large trees (predict cost is per tree:
# about 0.2-0.3 ms per tree for 10,000 rows here), the best of HGB_GRID by 5-fold CV (split
# seed 12345; the 60-tree configurations score within 0.001-0.005 of it but predict 50% slower).
DEFAULT_PARAMS: dict[str, Any] = {
    "max_iter": 40,
    "learning_rate": 0.15,
    "max_leaf_nodes": 63,
    "min_samples_leaf": 50,
    "l2_regularization": 1.0,
    "early_stopping": False,
}
_HGB_FIXED = {"min_samples_leaf": 50, "l2_regularization": 1.0, "early_stopping": False}
HGB_GRID: tuple[dict[str, Any], ...] = tuple(
    {"max_iter": it, "learning_rate": lr, "max_leaf_nodes": leaves, **_HGB_FIXED}
    for it in (40, 60)
    for lr in (0.1, 0.15)
    for leaves in (31, 63)
)
HGB_MAX_TREES_FOR_SPEED = 60
SVR_MAX_TRAIN = 4000  # SVR (RBF, O(n^2) kernel) is fit on a random subsample of each training fold

# Guard range of the service's inputs (for checks and the smoke prediction at load time).
GUARD_RANGE = {
    "ta": (10.0, 35.0),
    "tr": (10.0, 35.0),
    "rh": (0.0, 100.0),
    "vel": (0.0, 1.0),
    "met": (0.8, 2.0),
    "clo": (0.3, 1.5),
}


class ComfortArtifactError(RuntimeError):
    """A comfort-model artifact that cannot be used; the message says which file and why."""


# --------------------------------------------------------------------------------------------
# data


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_training_data(path: Path = DATA_PATH, subset: str = TRAINING_SUBSET):
    """(X, y, frame): X float64 (n, 6) in FEATURE_NAMES order, y the votes, the frame used.

    ``subset``: ``"db_pmv_present"`` (default, 15,092 rows) or ``"all"`` (18,445 rows).
    """
    import pandas as pd

    df = pd.read_csv(path)
    if subset == "db_pmv_present":
        df = df[df["pmv"].notna()]
    elif subset != "all":
        raise ValueError(f"unknown subset {subset!r} (use 'db_pmv_present' or 'all')")
    df = df.reset_index(drop=True)
    X = np.ascontiguousarray(df.loc[:, list(FEATURE_NAMES)].to_numpy(dtype=float))
    y = df[TARGET].to_numpy(dtype=float)
    return X, y, df


# --------------------------------------------------------------------------------------------
# the comparison (fig. 2.2) and mutual information (fig. 2.3)


def _make_model(name: str, seed: int, hgb_params: dict[str, Any] | None = None):
    from sklearn.ensemble import GradientBoostingRegressor, HistGradientBoostingRegressor
    from sklearn.linear_model import BayesianRidge, LinearRegression
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVR

    if name == "linear":
        return LinearRegression()
    if name == "svr":
        return make_pipeline(StandardScaler(), SVR(kernel="rbf", C=1.0, epsilon=0.2, gamma="scale"))
    if name == "bayesian_ridge":
        return BayesianRidge()
    if name == "mlp":
        return make_pipeline(
            StandardScaler(),
            MLPRegressor(
                hidden_layer_sizes=(64, 64), alpha=1e-3, learning_rate_init=1e-3, max_iter=300,
                early_stopping=True, n_iter_no_change=10, random_state=seed,
            ),
        )
    if name == "gbr":
        return GradientBoostingRegressor(random_state=seed)
    if name == "hgb":
        return HistGradientBoostingRegressor(**(hgb_params or DEFAULT_PARAMS), random_state=seed)
    raise ValueError(f"unknown model {name!r}")


MODEL_LABELS = {
    "linear": "Linear regression",
    "svr": "SVR (RBF)",
    "bayesian_ridge": "Bayesian ridge",
    "mlp": "MLP 64-64",
    "gbr": "GradientBoosting",
    "hgb": "HistGradientBoosting",
}
MODEL_NAMES = tuple(MODEL_LABELS)
_JSON_SCALARS = (int, float, str, bool, tuple, type(None))


def _cv_mse(name, X, y, folds, seed, hgb_params=None, progress=None) -> list[float]:
    from sklearn.model_selection import KFold

    out = []
    kf = KFold(n_splits=folds, shuffle=True, random_state=seed)
    rng = np.random.default_rng(seed)
    for k, (tr, te) in enumerate(kf.split(X)):
        if name == "svr" and len(tr) > SVR_MAX_TRAIN:
            tr = rng.choice(tr, SVR_MAX_TRAIN, replace=False)
        model = _make_model(name, seed, hgb_params)
        model.fit(X[tr], y[tr])
        err = model.predict(X[te]) - y[te]
        out.append(float(np.mean(err * err)))
        if progress is not None:
            progress(name, seed, k)
    return out


def tune_hgb(X, y, grid=HGB_GRID, folds: int = 5, seed: int = 12345, progress=None) -> list[dict]:
    """5-fold CV MSE of each HGB configuration (on a split seed not used for the report)."""
    rows = []
    for params in grid:
        scores = _cv_mse("hgb", X, y, folds, seed, hgb_params=params, progress=progress)
        rows.append({"params": dict(params), "cv_mse": float(np.mean(scores))})
    return rows


def evaluate_models(
    X: np.ndarray,
    y: np.ndarray,
    seeds: tuple[int, ...] = (0, 1, 2),
    folds: int = 10,
    models: tuple[str, ...] = MODEL_NAMES,
    tune: bool = True,
    progress: Callable[[str, int, int], None] | None = None,
    db_pmv: np.ndarray | None = None,
) -> dict[str, Any]:
    """The model comparison: k-fold CV MSE on the votes per model, averaged over seeds.

    Each seed gives one shuffled KFold split shared by all models; ``mse_mean`` is the mean of
    the per-seed CV MSEs, ``mse_std`` their standard deviation across seeds, ``fold_std`` the
    standard deviation over all folds of all seeds. HGB is first tuned on HGB_GRID (5-fold CV on
    a separate split seed, among configurations of <= 60 trees, for predict speed) and then
    scored like the others. Also: Fanger's ISO PMV (:func:`policies.comfort.pmv_ppd` on the
    same rows, no fitting) and the database's own PMV column (``db_pmv``, if given) scored
    against the votes,
    the vote variance (the MSE of predicting the mean), and mutual information of each feature
    with the vote.
    """
    import sklearn
    from sklearn.feature_selection import mutual_info_regression

    t0 = time.perf_counter()
    X = np.ascontiguousarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    result: dict[str, Any] = {
        "n_rows": int(len(y)),
        "features": list(FEATURE_NAMES),
        "target": TARGET,
        "folds": int(folds),
        "seeds": [int(s) for s in seeds],
        "sklearn_version": sklearn.__version__,
        "vote_variance": float(np.var(y)),
    }
    hgb_params = dict(DEFAULT_PARAMS)
    if "hgb" in models and tune:
        grid = tune_hgb(X, y, progress=progress)
        eligible = [g for g in grid if g["params"]["max_iter"] <= HGB_MAX_TREES_FOR_SPEED]
        hgb_params = min(eligible, key=lambda g: g["cv_mse"])["params"]
        result["hgb_grid"] = grid
    model_rows: dict[str, Any] = {}
    for name in models:
        per_seed, all_folds = [], []
        t = time.perf_counter()
        for s in seeds:
            scores = _cv_mse(name, X, y, folds, s, hgb_params=hgb_params, progress=progress)
            per_seed.append(float(np.mean(scores)))
            all_folds.extend(scores)
        est = _make_model(name, 0, hgb_params)
        params = est.get_params(deep=False) if not hasattr(est, "steps") else est.steps[-1][1].get_params()
        row = {
            "label": MODEL_LABELS[name],
            "mse_mean": float(np.mean(per_seed)),
            "mse_std": float(np.std(per_seed)),
            "fold_std": float(np.std(all_folds)),
            "per_seed": per_seed,
            "params": {k: v for k, v in params.items() if isinstance(v, _JSON_SCALARS)},
            "seconds": round(time.perf_counter() - t, 1),
        }
        if name == "svr":
            row["note"] = f"fit on a random {SVR_MAX_TRAIN}-row subsample of each training fold (time)"
        if name == "hgb":
            row["note"] = "tuned on hgb_grid (5-fold CV, split seed 12345, <= 60 trees)"
        model_rows[name] = row
    result["models"] = model_rows

    pmv, _ = pmv_ppd(X[:, 0], X[:, 1], X[:, 3], X[:, 2], X[:, 4], X[:, 5])
    ok = np.isfinite(pmv)
    result["fanger_pmv_mse"] = float(np.mean((pmv[ok] - y[ok]) ** 2))
    result["fanger_pmv_rows"] = int(ok.sum())
    if db_pmv is not None:
        dbp = np.asarray(db_pmv, dtype=float)
        ok = np.isfinite(dbp)
        result["db_pmv_mse"] = float(np.mean((dbp[ok] - y[ok]) ** 2))
        result["db_pmv_rows"] = int(ok.sum())
    result["best"] = min(model_rows, key=lambda n: model_rows[n]["mse_mean"]) if model_rows else None

    mi = mutual_info_regression(X, y, random_state=0)
    result["mutual_information"] = {n: float(v) for n, v in zip(FEATURE_NAMES, mi)}
    result["elapsed_s"] = round(time.perf_counter() - t0, 1)
    return result


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_model_comparison(result: dict[str, Any], path: Path) -> Path:
    """Bar chart of CV MSE per model with seed-std error bars, Fanger's PMV as a line (fig. 2.2)."""
    plt = _plt()
    names = list(result["models"])
    means = [result["models"][n]["mse_mean"] for n in names]
    stds = [result["models"][n]["mse_std"] for n in names]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    colors = ["tab:orange" if n == result.get("best") else "tab:blue" for n in names]
    bars = ax.bar([result["models"][n]["label"] for n in names], means, yerr=stds, capsize=4, color=colors)
    for b, m in zip(bars, means):
        ax.text(b.get_x() + b.get_width() / 2, m + 0.02, f"{m:.3f}", ha="center", va="bottom", fontsize=8)
    if "fanger_pmv_mse" in result:
        ax.axhline(result["fanger_pmv_mse"], color="tab:red", ls="--", lw=1,
                   label=f"Fanger ISO PMV {result['fanger_pmv_mse']:.3f}")
    ax.axhline(result["vote_variance"], color="gray", ls=":", lw=1,
               label=f"vote variance {result['vote_variance']:.3f}")
    ax.set_ylabel(f"{result['folds']}-fold CV MSE (mean of {len(result['seeds'])} seeds)")
    ax.set_title(f"Thermal sensation regression, ASHRAE RP-884 (n={result['n_rows']})")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_ylim(0, max(means + [result.get("fanger_pmv_mse", 0), result["vote_variance"]]) * 1.2)
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


FEATURE_LABELS = {"ta": "Air temp.", "tr": "MRT", "rh": "RH", "vel": "Air velo.", "met": "Met", "clo": "Clo"}


def plot_mutual_information(result: dict[str, Any], path: Path) -> Path:
    """Horizontal bars of the mutual information of each feature with the vote (fig. 2.3)."""
    plt = _plt()
    mi = sorted(result["mutual_information"].items(), key=lambda kv: kv[1])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.barh([FEATURE_LABELS.get(k, k) for k, _ in mi], [v for _, v in mi], color="tab:green")
    for i, (_, v) in enumerate(mi):
        ax.text(v, i, f" {v:.3f}", va="center", fontsize=8)
    ax.set_xlabel("mutual information with the thermal sensation vote (nats)")
    ax.set_title("Feature importance, mutual information regression")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# the artifact


_THREADPOOLS = None


def _omp_limit(n_threads: int | None):
    """A context limiting OpenMP threads (HGB predict) to ``n_threads``; None: no limit."""
    global _THREADPOOLS
    if n_threads is None:
        return contextlib.nullcontext()
    if _THREADPOOLS is None:
        from threadpoolctl import ThreadpoolController

        _THREADPOOLS = ThreadpoolController()
    return _THREADPOOLS.limit(limits=int(n_threads), user_api="openmp")


class _TreeSum:
    """A fitted HistGradientBoostingRegressor's predict without its per-call input checks, its
    trees walked in one native call.

    ``model.predict`` validates its input (dtype, feature names, dataframe detection) on every
    call: for one tick's 15 zones that was half its 0.8 ms, the 40 trees the other half
    (bench/sim_speed.py), and of the trees' half nearly all was the fixed cost of 40 calls into
    sklearn's tree walker (~7 us each, for 15 rows). So the trees are joined into one node table
    behind a small routing tree that sends row ``t * n + i`` to tree ``t``'s root by a split on an
    extra column holding ``t`` (thresholds ``t - 0.5``, exact in binary): one call of the same
    walker (sklearn's ``_predict_from_raw_data``) over the rows repeated once per tree gives every
    tree's leaf value for every row, and these are summed onto the baseline in the trees' order
    (``np.add.accumulate`` down the tree axis: ``((0 + baseline) + tree_0) + tree_1 ...``), as
    ``_raw_predict`` sums them: the same floats (tests/test_comfort_gbdt.py). The caller passes a
    float64, C-ordered, finite array of the fitted columns. Only for a regressor of numeric
    features (no categorical preprocessing or splits), one tree per iteration.
    """

    def __init__(self, model: Any):
        from sklearn.ensemble._hist_gradient_boosting.common import PREDICTOR_RECORD_DTYPE

        self.baseline = model._baseline_prediction
        trees = [predictors[0] for predictors in model._predictors]
        self.n_trees, self.n_features = len(trees), int(model.n_features_in_)
        self.known_cat_bitsets, self.f_idx_map = model._bin_mapper.make_known_categories_bitsets()
        self.f_idx_map = np.append(self.f_idx_map, np.uint32(0))  # the routing column (never categorical)
        self.left_cat_bitsets = trees[0].raw_left_cat_bitsets  # read by categorical splits only: none here
        self.inverse_link = model._loss.link.inverse
        n_route = self.n_trees - 1  # internal nodes of a binary tree with one leaf per tree
        offsets = np.cumsum([n_route] + [len(t.nodes) for t in trees])
        nodes = np.zeros(offsets[-1], dtype=PREDICTOR_RECORD_DTYPE)
        for tree, offset in zip(trees, offsets):
            part = tree.nodes.copy()
            inner = part["is_leaf"] == 0
            part["left"][inner] += np.uint32(offset)
            part["right"][inner] += np.uint32(offset)
            nodes[offset:offset + len(part)] = part
        route = iter(range(n_route))

        def build(lo: int, hi: int) -> int:  # the node sending tree ids lo..hi-1 to their roots
            if hi - lo == 1:
                return int(offsets[lo])
            k, mid = next(route), (lo + hi) // 2
            nodes["feature_idx"][k], nodes["num_threshold"][k] = self.n_features, mid - 0.5
            nodes["left"][k], nodes["right"][k] = build(lo, mid), build(mid, hi)
            return k

        build(0, self.n_trees)  # its root is node 0, where the walker starts
        self.nodes = nodes
        self.tree_ids = np.arange(self.n_trees, dtype=float)[:, None]

    @classmethod
    def of(cls, model: Any) -> "_TreeSum | None":
        from sklearn.ensemble import HistGradientBoostingRegressor

        if (type(model) is not HistGradientBoostingRegressor or getattr(model, "_preprocessor", True) is not None
                or getattr(model, "n_trees_per_iteration_", None) != 1 or not getattr(model, "_predictors", None)
                or any(p[0].nodes["is_categorical"].any() for p in model._predictors)):
            return None
        return cls(model)

    def predict(self, X: np.ndarray, n_threads: int) -> np.ndarray:
        from sklearn.ensemble._hist_gradient_boosting._predictor import _predict_from_raw_data

        n, n_trees = X.shape[0], self.n_trees
        rows = np.empty((n_trees, n, self.n_features + 1))  # row t * n + i: row i for tree t
        rows[:, :, :-1] = X
        rows[:, :, -1] = self.tree_ids
        leaves = np.empty(n_trees * n)
        _predict_from_raw_data(self.nodes, rows.reshape(n_trees * n, -1), self.left_cat_bitsets,
                               self.known_cat_bitsets, self.f_idx_map, n_threads, leaves)
        terms = np.empty((n_trees + 1, n), dtype=self.baseline.dtype)
        terms[0] = 0.0
        terms[:1] += self.baseline  # _raw_predict: zeros, += baseline, += each tree in order
        terms[1:] = leaves.reshape(n_trees, n)
        return self.inverse_link(np.add.accumulate(terms, axis=0)[-1])


@dataclass
class GbdtComfort:
    """A trained regressor of RP-884 votes as a :class:`~policies.comfort.ComfortModel`.

    ``n_threads`` (default 1) caps the OpenMP threads of HistGradientBoosting's predict: with
    the daemon's other work (torch) on the same cores, multi-threaded predict collapses under
    contention (measured 3-4x slower on 2 busy cores), one thread does not. None: sklearn's
    default (all cores), the fastest on an otherwise idle machine.
    """

    model: Any
    metadata: dict[str, Any]
    name: str = "gbdt"
    n_threads: int | None = 1
    _trees: _TreeSum | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.n_threads is not None:  # an explicit thread count: no OpenMP limit to set per call
            self._trees = _TreeSum.of(self.model)

    def _predict_rows(self, X: np.ndarray) -> np.ndarray:
        if self._trees is not None:
            return self._trees.predict(X, int(self.n_threads))
        with _omp_limit(self.n_threads):
            return self.model.predict(X)

    def predict(self, ta_c, tr_c, vel_m_s, rh_pct, met, clo) -> np.ndarray:
        ta, tr, vel, rh, met_, clo_ = np.broadcast_arrays(
            *(np.asarray(v, dtype=float) for v in (ta_c, tr_c, vel_m_s, rh_pct, met, clo))
        )
        shape = ta.shape
        X = np.empty((ta.size, 6), dtype=float)  # FEATURE_NAMES order: ta, tr, rh, vel, met, clo
        for j, col in enumerate((ta, tr, rh, vel, met_, clo_)):
            X[:, j] = col.ravel()
        if X.shape[0] == 0:
            return np.empty(shape, dtype=float)
        finite = np.isfinite(X).all(axis=1)
        if finite.all():
            out = self._predict_rows(X)
        else:
            out = np.full(X.shape[0], np.nan)
            if finite.any():
                out[finite] = self._predict_rows(X[finite])
        return np.asarray(out, dtype=float).reshape(shape)

    def __repr__(self) -> str:
        cv = (self.metadata.get("cv") or {}).get("mse_mean")
        return f"GbdtComfort(cv_mse={cv}, created={self.metadata.get('created_utc')})"


def _major_minor(version: str) -> str:
    return ".".join(version.split(".")[:2])


def train_artifact(
    out_dir: Path,
    params: dict[str, Any] | None = None,
    seed: int = 0,
    cv_folds: int = 10,
    data_path: Path = DATA_PATH,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Train HGB with ``params`` (default DEFAULT_PARAMS) on the RP-884 data and save it.

    Writes ``out_dir/model.pkl`` and ``out_dir/model.json`` atomically (a sibling temp dir
    renamed into place; an existing artifact there is replaced). ``cv_folds >= 2`` also scores
    the configuration by k-fold CV (stored in the metadata); 0 skips that. Returns ``out_dir``.
    """
    import sklearn
    from sklearn.ensemble import HistGradientBoostingRegressor

    say = progress or (lambda msg: None)
    params = dict(DEFAULT_PARAMS if params is None else params)
    out_dir = Path(out_dir)
    say(f"loading {data_path}")
    X, y, _ = load_training_data(data_path)
    cv = None
    if cv_folds and cv_folds >= 2:
        say(f"{cv_folds}-fold CV")
        scores = _cv_mse("hgb", X, y, cv_folds, seed, hgb_params=params)
        cv = {"folds": int(cv_folds), "split_seed": int(seed), "mse_mean": float(np.mean(scores)),
              "mse_std": float(np.std(scores))}
    say("fitting on all rows")
    model = HistGradientBoostingRegressor(**params, random_state=seed).fit(X, y)
    blob = pickle.dumps(model, protocol=pickle.HIGHEST_PROTOCOL)
    meta = {
        "format": ARTIFACT_FORMAT,
        "format_version": ARTIFACT_FORMAT_VERSION,
        "kind": "gbdt",
        "estimator": f"{type(model).__module__}.{type(model).__qualname__}",
        "features": [{"name": n, "unit": u} for n, u in FEATURES],
        "target": f"{TARGET} (ASHRAE 7-point vote, PMV scale -3..+3)",
        "sklearn_version": sklearn.__version__,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "training_data": {
            "file": data_path.name,
            "sha256": sha256_file(data_path),
            "subset": TRAINING_SUBSET,
            "n_rows": int(len(y)),
        },
        "cv": cv,
        "hyperparameters": {**params, "random_state": int(seed)},
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "model_file": MODEL_FILE,
        "model_bytes": len(blob),
        "model_sha256": hashlib.sha256(blob).hexdigest(),
    }
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        (tmp / MODEL_FILE).write_bytes(blob)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        old = None
        if out_dir.exists():
            old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}-{time.monotonic_ns()}"
            os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    say(f"saved {out_dir}")
    return out_dir


def ensure_default_artifact(model_dir: Path, seed: int = 0, cv_folds: int = 10,
                            progress: Callable[[str], None] | None = None) -> Path:
    """``model_dir/comfort``, training the default model into it first if it has none.

    Raises :class:`ComfortArtifactError` if training is needed and fails (e.g. no data file).
    Does not validate an existing artifact: :func:`load_comfort_model` does.
    """
    target = Path(model_dir) / COMFORT_SUBDIR
    if (target / META_FILE).exists() or (target / MODEL_FILE).exists():
        return target
    log.info("no comfort model in %s: training the default one", target)
    try:
        return train_artifact(target, seed=seed, cv_folds=cv_folds, progress=progress)
    except Exception as e:  # noqa: BLE001 - any training failure becomes a fallback reason
        raise ComfortArtifactError(f"could not train the default comfort model into {target}: {e}") from e


_PROBE = np.array([[22.0, 22.0, 50.0, 0.1, 1.1, 0.5], [30.0, 32.0, 80.0, 0.5, 1.6, 1.0]])


def load_comfort_model(path: Path) -> GbdtComfort:
    """Load and verify an artifact (its directory, or its ``model.json``).

    Checks, in order: the metadata parses and is this format; the feature order and units are
    FEATURES; the scikit-learn major.minor it was saved with is the installed one; the model file
    has the recorded size and SHA-256; it unpickles to a regressor of 6 features whose
    predictions on a probe are finite. Anything else raises :class:`ComfortArtifactError`
    naming the file and the problem.
    """
    import sklearn

    path = Path(path)
    meta_path = path if path.suffix == ".json" else path / META_FILE
    art_dir = meta_path.parent
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ComfortArtifactError(f"{meta_path}: no comfort-model metadata there") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ComfortArtifactError(f"{meta_path}: unreadable metadata ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != ARTIFACT_FORMAT:
        raise ComfortArtifactError(f"{meta_path}: not a {ARTIFACT_FORMAT} metadata file")
    if meta.get("format_version") != ARTIFACT_FORMAT_VERSION:
        raise ComfortArtifactError(
            f"{meta_path}: format version {meta.get('format_version')!r}, "
            f"this code reads {ARTIFACT_FORMAT_VERSION}")
    feats = meta.get("features")
    expected = [{"name": n, "unit": u} for n, u in FEATURES]
    if feats != expected:
        got = feats
        if isinstance(feats, list):
            got = [f.get("name") if isinstance(f, dict) else f for f in feats]
        raise ComfortArtifactError(
            f"{meta_path}: feature order/units {got!r} differ from the expected {list(FEATURE_NAMES)!r} "
            f"({', '.join(u for _, u in FEATURES)})")
    saved = str(meta.get("sklearn_version", ""))
    if _major_minor(saved) != _major_minor(sklearn.__version__):
        raise ComfortArtifactError(
            f"{meta_path}: saved with scikit-learn {saved or '?'}, installed is {sklearn.__version__} "
            f"(major.minor must match); retrain with `regula comfort train`")
    model_path = art_dir / str(meta.get("model_file", MODEL_FILE))
    try:
        blob = model_path.read_bytes()
    except OSError as e:
        raise ComfortArtifactError(f"{model_path}: cannot read the model file ({e})") from None
    if "model_bytes" in meta and len(blob) != meta["model_bytes"]:
        raise ComfortArtifactError(
            f"{model_path}: {len(blob)} bytes, the metadata says {meta['model_bytes']} "
            "(truncated or replaced)")
    digest = hashlib.sha256(blob).hexdigest()
    if digest != meta.get("model_sha256"):
        raise ComfortArtifactError(
            f"{model_path}: SHA-256 {digest[:16]}... does not match the metadata's "
            f"{str(meta.get('model_sha256'))[:16]}... (corrupt or replaced)")
    try:
        model = pickle.loads(blob)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad artifact
        raise ComfortArtifactError(
            f"{model_path}: cannot unpickle the model ({type(e).__name__}: {e})") from None
    n_in = getattr(model, "n_features_in_", None)
    if not callable(getattr(model, "predict", None)) or n_in != len(FEATURES):
        raise ComfortArtifactError(f"{model_path}: not a fitted regressor of {len(FEATURES)} features")
    try:
        probe = np.asarray(model.predict(_PROBE), dtype=float)
    except Exception as e:  # noqa: BLE001
        raise ComfortArtifactError(
            f"{model_path}: the model fails to predict ({type(e).__name__}: {e})") from None
    if probe.shape != (len(_PROBE),) or not np.isfinite(probe).all():
        raise ComfortArtifactError(f"{model_path}: the model predicts non-finite values on a probe")
    return GbdtComfort(model=model, metadata=meta)


def load_default_comfort(
    model_dir: Path, kind: Literal["gbdt", "iso"] = "gbdt"
) -> tuple[ComfortModel, str | None]:
    """The service's comfort model and, when it had to fall back to ISO PMV, why.

    ``kind="iso"``: ``(IsoPmvComfort(), None)``. ``kind="gbdt"``: loads ``model_dir/comfort``,
    training the default artifact first if there is none; on any :class:`ComfortArtifactError`
    returns ``(IsoPmvComfort(), reason)`` (and logs a warning) so the service keeps running and
    can count the fallback. Any other ``kind`` raises ValueError (a configuration error).
    """
    if kind == "iso":
        return IsoPmvComfort(), None
    if kind != "gbdt":
        raise ValueError(f"unknown comfort model kind {kind!r} (use 'gbdt' or 'iso')")
    try:
        target = ensure_default_artifact(Path(model_dir))
        return load_comfort_model(target), None
    except ComfortArtifactError as e:
        reason = str(e)
        log.warning("comfort model falls back to ISO PMV: %s", reason)
        return IsoPmvComfort(), reason
