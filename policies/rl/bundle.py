"""Policy bundles: a directory a trained policy is deployed from.

Layout (every file's SHA-256 is in the manifest)::

    manifest.json   algorithm, version, hyper-parameters, feature/action spec, normalization,
                    data SHA-256, training metrics, OOD method + threshold, created time, torch
                    version, onnx status, {file: sha256}
    actor.pt        TorchScript: RAW policy inputs (N, INPUT_DIM) -> actions in [-1, 1] (N, 3);
                    the saved state normalization is applied inside. :meth:`PolicyBundle.act`
                    takes full states (N, STATE_DIM) and selects the inputs
                    (policies.features.policy_inputs)
    ood.pt          TorchScript: (RAW states, actions) -> OOD score (N,); higher = less familiar
    actor.onnx      the same actor as ONNX (named inputs/outputs with units, setpoints in physical units;
                    policies.rl.onnx_export), checked against actor.pt on parity_states.npy
    parity_states.npy  up to 4096 recorded RAW states (training data) the exports are checked on
    curves.csv/png  learning curves (written by policies.rl.train)

Action mode (policies.features): an ``absolute`` bundle's actor outputs the command in the safe
box (format ``regula-policy-bundle/1``, as every bundle before action modes: a manifest without
``action_mode`` is absolute). A ``residual`` bundle's actor outputs a bounded correction to the
rule named in ``base_rule`` (``residual_bounds`` in the manifest); it has format
``regula-policy-bundle/2``, so a Regula that predates residual bundles refuses it by its format
instead of running its corrections as commands. ``load_bundle(path, fallback_rule=...)`` refuses a
residual bundle whose base rule is not the site's fallback. A residual bundle has no ONNX actor
(its command needs the base rule's, computed outside the network).

:func:`load_bundle` needs only torch, numpy, json and :mod:`policies.features` - it never imports
the training code (the algorithms live in sibling modules that this file does not import).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from policies.features import (
    ACTION_DIM,
    ACTION_MODE_ABSOLUTE,
    ACTION_MODE_RESIDUAL,
    ACTION_MODES,
    INPUT_DIM,
    RESIDUAL_BOUNDS,
    SPEC_NAME,
    STATE_DIM,
    FeatureSpec,
    policy_inputs,
    spec_name,
)

FORMAT = "regula-policy-bundle/1"  # absolute bundles (and every bundle before action modes)
FORMAT_RESIDUAL = "regula-policy-bundle/2"  # residual bundles: an older Regula refuses them by this
# The rules a residual bundle may correct (policies.rbc.SITE_RULES; not imported: load_bundle needs
# only torch, numpy, json and policies.features).
BASE_RULE_NAMES = ("rbc", "rbc_min_airflow", "g36")
MANIFEST = "manifest.json"
ACTOR_FILE = "actor.pt"
OOD_FILE = "ood.pt"
ACT_CHUNK_ROWS = 2048  # rows per forward pass in PolicyBundle.act (cache-sized activations)
ONNX_FILE = "actor.onnx"
PARITY_FILE = "parity_states.npy"
REQUIRED_FILES = (ACTOR_FILE, OOD_FILE)
REQUIRED_KEYS = ("format", "algorithm", "version", "spec", "state_dim", "action_dim", "ood", "files",
                 "created_utc", "torch_version", "hyperparameters", "data")


class BundleError(RuntimeError):
    """A policy bundle is missing, truncated, tampered with, or built for another feature spec."""


# ----------------------------------------------------------------------------------- export wrappers


class RawPolicy(nn.Module):
    """RAW states -> actions in [-1, 1]; s_n = (s - mean) / std with the training data's statistics."""

    def __init__(self, policy: nn.Module, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.policy = policy
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(np.asarray(std), dtype=torch.float32).clone())

    def forward(self, states_raw: torch.Tensor) -> torch.Tensor:
        s = (states_raw.to(torch.float32) - self.mean) / self.std
        return self.policy(s).clamp(-1.0, 1.0)


class RawScorer(nn.Module):
    """(RAW states, actions in [-1, 1]) -> OOD score (N,); normalization inside."""

    def __init__(self, scorer: nn.Module, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.scorer = scorer
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(np.asarray(std), dtype=torch.float32).clone())

    def forward(self, states_raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        s = (states_raw.to(torch.float32) - self.mean) / self.std
        return self.scorer(s, actions.to(torch.float32))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _canon(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, torch.Tensor):
        return _jsonable(obj.detach().cpu().tolist())
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def script_modules(policy: nn.Module, scorer: nn.Module, mean: np.ndarray, std: np.ndarray):
    """TorchScript copies (eval mode, no grad) of the RAW-state actor and OOD scorer."""
    pol = RawPolicy(copy.deepcopy(policy), mean, std).eval()
    sco = RawScorer(copy.deepcopy(scorer), mean, std).eval()
    for m in (pol, sco):
        for p in m.parameters():
            p.requires_grad_(False)
    with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.13 but still the portable format
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(pol), torch.jit.script(sco)


def save_bundle(out_dir: str | Path, *, algorithm: str, policy: nn.Module, scorer: nn.Module,
                mean: np.ndarray, std: np.ndarray, ood_threshold: float, ood_info: dict,
                hyperparameters: dict, data: dict, training: dict, extra_files: tuple[str, ...] = (),
                state_dim: int = INPUT_DIM, action_dim: int = ACTION_DIM,
                spec: dict | None = None, parity_states: np.ndarray | None = None,
                action_mode: str = ACTION_MODE_ABSOLUTE, base_rule: str | None = None,
                residual_info: dict | None = None) -> Path:
    """Write a bundle. ``policy`` maps normalized states -> [-1, 1]; ``scorer`` (normalized s, a) -> (N,).

    ``extra_files`` are names of files already in ``out_dir`` to checksum (e.g. learning curves).
    ``parity_states``: recorded RAW states (e.g. the training data's); a sample is kept in the bundle and the
    ONNX actor is checked on it (without them: states drawn from N(mean, std), recorded as such).
    """
    if action_mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
    residual = action_mode == ACTION_MODE_RESIDUAL
    if residual and base_rule not in BASE_RULE_NAMES:
        raise ValueError(f"a residual bundle needs its base rule, one of {BASE_RULE_NAMES}; got {base_rule!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    actor_ts, ood_ts = script_modules(policy, scorer, mean, std)
    actor_ts.save(str(out / ACTOR_FILE))
    ood_ts.save(str(out / OOD_FILE))
    onnx_status: dict[str, Any]
    full_states = parity_states is not None and np.ndim(parity_states) == 2 and np.shape(parity_states)[1] == STATE_DIM
    if residual:
        onnx_status = {"exported": False, "reason": f"residual bundle: its command is the {base_rule} rule's plus "
                                                    "the actor's bounded correction, and the rule runs outside the "
                                                    "network"}
    elif state_dim == INPUT_DIM and action_dim == ACTION_DIM and full_states:
        from policies.rl import onnx_export  # here, not at the top: load_bundle never needs onnx

        states, source = onnx_export.sample_states(parity_states), "recorded (training data sample)"
        np.save(out / PARITY_FILE, states, allow_pickle=False)
        with torch.inference_mode():
            actions = actor_ts(torch.from_numpy(np.ascontiguousarray(policy_inputs(states)))).numpy()
        try:
            report = onnx_export.export_actor(actor_ts, states, actions, out / ONNX_FILE,
                                              info={"algorithm": algorithm, "actor_sha256": _sha256(out / ACTOR_FILE)})
            onnx_status = {"exported": True, "file": ONNX_FILE, "states": source,
                           **{k: v for k, v in report.items() if k not in ("file", "format")}}
        except onnx_export.ExportError as e:
            # A policy that picks the best of sampled candidates (BCQ, BCM) can pick another on a near-tie
            # of its critic in another runtime: the bundle stands, without an ONNX file that disagrees.
            onnx_status = {"exported": False, "states": source, "reason": str(e)}
        extra_files = (PARITY_FILE, *extra_files)
    elif state_dim == INPUT_DIM and action_dim == ACTION_DIM:
        onnx_status = {"exported": False, "reason": "no recorded full states to check the export on (the safe "
                                                    "box comes from their context): `regula model export "
                                                    "--states DATASET` exports it later"}
    else:
        onnx_status = {"exported": False, "reason": f"({state_dim}, {action_dim}) states/actions are not "
                                                    "Regula's feature spec: no named ONNX export"}
    names = [ACTOR_FILE, OOD_FILE] + ([ONNX_FILE] if onnx_status["exported"] else []) + list(extra_files)
    files = {n: _sha256(out / n) for n in names}
    created = datetime.now(timezone.utc)
    version = f"{algorithm}-{created:%Y%m%dT%H%M%SZ}-{files[ACTOR_FILE][:8]}"
    regula_version = _regula_version()
    manifest = {
        "format": FORMAT_RESIDUAL if residual else FORMAT,
        "algorithm": algorithm,
        "action_mode": action_mode,
        "base_rule": base_rule if residual else None,
        "version": version,
        "regula_version": regula_version,
        "hyperparameters": _jsonable(hyperparameters),
        "spec": spec if spec is not None else FeatureSpec().to_dict(),
        "state_dim": int(state_dim),
        "action_dim": int(action_dim),
        "normalization": {"mean": _jsonable(np.asarray(mean)), "std": _jsonable(np.asarray(std)),
                          "formula": "(s - mean) / std, std = data std + 1e-3"},
        "data": _jsonable(data),
        "training": _jsonable(training),
        "ood": _jsonable({**ood_info, "threshold": float(ood_threshold)}),
        "onnx": onnx_status,
        "created_utc": created.isoformat(),
        "torch_version": torch.__version__,
        "files": files,
    }
    if residual:
        manifest["residual_bounds"] = dict(RESIDUAL_BOUNDS)
        manifest["residual"] = _jsonable(residual_info or {})
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return out


# ----------------------------------------------------------------------------------- loading


class PolicyBundle:
    """A verified bundle. ``act`` is deterministic: one batched forward pass of actor and scorer."""

    def __init__(self, path: Path, manifest: dict, actor: torch.jit.ScriptModule, ood: torch.jit.ScriptModule):
        self.path = path
        self.manifest = manifest
        self.algorithm: str = manifest["algorithm"]
        self.version: str = manifest["version"]
        self.ood_threshold: float = float(manifest["ood"]["threshold"])
        self.state_dim: int = int(manifest["state_dim"])
        # absolute: actions are commands in the safe box; residual: corrections to base_rule
        self.action_mode: str = manifest.get("action_mode") or ACTION_MODE_ABSOLUTE
        self.base_rule: str | None = manifest.get("base_rule")
        self.residual_bounds: dict | None = manifest.get("residual_bounds")
        self._actor = actor
        self._ood = ood

    def act(self, states_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RAW full states (N, STATE_DIM) or policy inputs (N, INPUT_DIM) -> (actions in [-1, 1]
        (N, 3) float64, OOD score (N,) float64)."""
        s = np.asarray(states_raw, dtype=np.float32)
        if s.ndim == 1:
            s = s[None, :]
        if s.ndim == 2 and s.shape[1] == STATE_DIM:
            s = policy_inputs(s)
        if s.ndim != 2 or s.shape[1] != self.state_dim:
            raise ValueError(f"states must be (N, {STATE_DIM}) or (N, {self.state_dim}), got {tuple(np.shape(states_raw))}")
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(s))
            # Rows are independent: in chunks a layer's activations stay in the CPU's cache (a
            # 10,000-zone tick: 103 -> 58 ms on one thread, the same numbers to the last bit).
            parts = [(self._actor(xc), xc) for xc in torch.split(x, ACT_CHUNK_ROWS)]
            a = torch.cat([ac for ac, _ in parts])
            score = torch.cat([self._ood(xc, ac).reshape(-1) for ac, xc in parts])
        return a.to(torch.float64).numpy().copy(), score.to(torch.float64).numpy().reshape(-1).copy()

    @property
    def actor_module(self) -> torch.jit.ScriptModule:
        """The RAW-state actor (``actor.pt``): what :meth:`act` runs, and what exports start from."""
        return self._actor

    def is_ood(self, scores: np.ndarray) -> np.ndarray:
        return np.asarray(scores) > self.ood_threshold

    def __repr__(self) -> str:
        return f"PolicyBundle({self.algorithm!r}, version={self.version!r}, path='{self.path}')"


def check_action_mode(manifest: dict, where: str = "bundle") -> None:
    """Refuse a manifest whose format and action mode disagree, or a residual one without its rule."""
    fmt, mode = manifest.get("format"), manifest.get("action_mode") or ACTION_MODE_ABSOLUTE
    if mode not in ACTION_MODES:
        raise BundleError(f"{where} has action_mode {mode!r}; this build knows {list(ACTION_MODES)}")
    if fmt == FORMAT and mode != ACTION_MODE_ABSOLUTE:
        raise BundleError(f"{where} has format {FORMAT!r} but action_mode {mode!r} (a residual bundle is "
                          f"{FORMAT_RESIDUAL!r})")
    if fmt == FORMAT_RESIDUAL:
        if mode != ACTION_MODE_RESIDUAL:
            raise BundleError(f"{where} has format {FORMAT_RESIDUAL!r} but action_mode {mode!r}")
        rule = manifest.get("base_rule")
        if rule not in BASE_RULE_NAMES:
            raise BundleError(f"residual {where} names no known base rule (base_rule {rule!r}; one of "
                              f"{list(BASE_RULE_NAMES)}): it cannot say what its corrections correct")
        bounds = manifest.get("residual_bounds")
        if not isinstance(bounds, dict) or set(bounds) != set(RESIDUAL_BOUNDS) or not all(
                isinstance(v, (int, float)) and math.isfinite(float(v)) and float(v) >= 0 for v in bounds.values()):
            raise BundleError(f"residual {where} lacks valid residual_bounds for {sorted(RESIDUAL_BOUNDS)}")


def check_base_rule(bundle: PolicyBundle, fallback_rule: str | None) -> None:
    """A residual bundle runs only on a site that falls back to its base rule."""
    if bundle.action_mode == ACTION_MODE_RESIDUAL and fallback_rule is not None and bundle.base_rule != str(fallback_rule):
        raise BundleError(f"bundle {bundle.path} is residual to the rule {bundle.base_rule!r}, but this site falls back "
                          f"to {str(fallback_rule)!r}: its corrections would be added to another rule's commands. "
                          f"Retrain it with --residual-base {str(fallback_rule)} (or set the site's "
                          f"fallback_controller to {bundle.base_rule!r})")


def load_bundle(path: str | Path, *, fallback_rule: str | None = None) -> PolicyBundle:
    """Load and verify a bundle; raise :class:`BundleError` on any mismatch, tamper or truncation.
    ``fallback_rule``: the rule the site falls back to; a residual bundle of another base rule is refused."""
    p = Path(path)
    if not p.is_dir():
        raise BundleError(f"policy bundle {p} is not a directory")
    mpath = p / MANIFEST
    if not mpath.is_file():
        raise BundleError(f"policy bundle {p} has no {MANIFEST}")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{mpath} is truncated or not valid JSON: {e}") from e
    if not isinstance(manifest, dict):
        raise BundleError(f"{mpath} is not a JSON object")
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise BundleError(f"{mpath} lacks required keys {missing}")
    if manifest["format"] not in (FORMAT, FORMAT_RESIDUAL):
        raise BundleError(f"bundle format {manifest['format']!r} is not {FORMAT!r} or {FORMAT_RESIDUAL!r}")
    check_action_mode(manifest, f"bundle {p}")
    files = manifest["files"]
    if not isinstance(files, dict):
        raise BundleError("manifest 'files' must map file name -> sha256")
    for req in REQUIRED_FILES:
        if req not in files:
            raise BundleError(f"manifest lists no {req} (required)")
    for name, digest in files.items():
        fp = p / name
        if Path(name).name != name:
            raise BundleError(f"manifest file name {name!r} is not a plain file name")
        if not fp.is_file():
            raise BundleError(f"bundle file {name} is missing")
        actual = _sha256(fp)
        if actual != digest:
            raise BundleError(f"bundle file {name} fails its SHA-256 check (tampered or truncated): "
                              f"expected {digest[:12]}..., got {actual[:12]}...")
    current = FeatureSpec().to_dict()
    if _canon(manifest["spec"]) != _canon(current):
        raise BundleError(f"bundle {p} was built with feature spec {spec_name(manifest['spec'])!r}; this build uses "
                          f"{SPEC_NAME!r} (policies.features.FeatureSpec): retrain it on data of this spec, "
                          "or use a matching Regula version")
    if int(manifest["state_dim"]) != INPUT_DIM or int(manifest["action_dim"]) != ACTION_DIM:
        raise BundleError(f"bundle dims ({manifest['state_dim']}, {manifest['action_dim']}) != "
                          f"({INPUT_DIM}, {ACTION_DIM})")
    thr = manifest["ood"].get("threshold") if isinstance(manifest["ood"], dict) else None
    if not isinstance(thr, (int, float)) or not math.isfinite(float(thr)):
        raise BundleError("manifest ood.threshold is missing or not finite")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            actor = torch.jit.load(str(p / ACTOR_FILE), map_location="cpu")
            ood = torch.jit.load(str(p / OOD_FILE), map_location="cpu")
    except Exception as e:  # noqa: BLE001
        raise BundleError(f"bundle TorchScript files do not load: {type(e).__name__}: {e}") from e
    actor.eval()
    ood.eval()
    bundle = PolicyBundle(p, manifest, actor, ood)
    try:  # smoke test: shapes and finiteness on one state
        a, sc = bundle.act(np.zeros((1, INPUT_DIM)))
    except Exception as e:  # noqa: BLE001
        raise BundleError(f"bundle modules fail on a test state: {type(e).__name__}: {e}") from e
    if a.shape != (1, ACTION_DIM) or sc.shape != (1,):
        raise BundleError(f"bundle actor/scorer return shapes {a.shape}, {sc.shape}; expected (1, 3), (1,)")
    check_base_rule(bundle, fallback_rule)
    return bundle


def _regula_version() -> str:
    """The installed distribution's version (package metadata: no import of the service)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("regula")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"
