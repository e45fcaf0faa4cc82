"""Standard export of a policy's actor: ONNX (any runtime) or TorchScript, checked against the bundle.

The exported model is the bundle's actor on the policy inputs it selects from the full state (its input
normalization inside), followed by the de-normalization of :mod:`policies.features` into each zone's safe
box (read from the state's context columns), so a consumer gets setpoints in physical units:

* ONNX inputs: one 1-D float32 tensor ``[n]`` per state feature, named as in the feature spec
  (``zone_air_temp_c``, ..., ``deadband_max_c``), its unit in the input's doc string; the context columns
  (setpoints in force, the zone's bounds) only place the output in the safe box, they never reach the network.
* ONNX outputs: ``actions_unit`` ``[n, 3]`` (the policy's actions in [-1, 1], what the daemon's guard
  receives), and ``action_zone_temp_setpoint_c`` / ``action_deadband_c`` / ``action_supply_airflow_setpoint_cfm``
  ``[n]`` in degC / degC / cfm (``action_`` because ``supply_airflow_setpoint_cfm`` is also a state feature).
  The model's metadata holds the spec, the units, the bundle's algorithm, version and ``actor.pt`` SHA-256.
* TorchScript: ``forward(states_raw [n, STATE_DIM]) -> {output name: tensor}`` with the same names; the same
  metadata as the extra file ``regula_export.json``.

Every export is run again from the written file (onnxruntime / ``torch.jit.load``) on a few thousand recorded
states and compared with the bundle's own forward pass: it is refused above :data:`PARITY_TOL`.

The TorchScript-based ``torch.onnx`` exporter (``dynamo=False``) is used: the bundle's actor is a TorchScript
module, which ``torch.export`` (the dynamo exporter) cannot take, and it needs no ``onnxscript``.
This module imports neither the training code nor :mod:`policies.rl.bundle`.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Any, Dict, Tuple

import numpy as np
import torch
import torch.nn as nn

from policies.features import (
    ACTION_FEATURES,
    INPUT_INDEX,
    INPUT_NAMES,
    STATE_DIM,
    STATE_FEATURES,
    STATE_INDEX,
    action_box,
    denormalize_actions,
)

PARITY_TOL = 1e-5  # max |exported - bundle| on the actions in [-1, 1]
# Physical outputs: the action tolerance carried through the de-normalization into each zone's safe box
# (d phys = d a * half the box's width), plus float32 rounding of the value itself.
PARITY_ROUNDING = 1e-6
PARITY_STATES = 4096  # recorded states kept in a bundle and checked on export
OPSET = 17
STATES_INPUT = "states_raw"  # the inner graph's matrix input (TorchScript's argument name)
ACTIONS_OUTPUT = "actions_unit"
ACTION_OUTPUTS: tuple[tuple[str, str], ...] = tuple((f"action_{n}", u) for n, u in ACTION_FEATURES)
OUTPUT_NAMES: tuple[str, ...] = (ACTIONS_OUTPUT, *(n for n, _ in ACTION_OUTPUTS))
TORCHSCRIPT_META = "regula_export.json"


class ExportError(RuntimeError):
    """The export could not be written, or disagrees with the bundle's forward pass."""


class ExportedActor(nn.Module):
    """RAW full states (n, STATE_DIM) -> (actions in [-1, 1] (n, 3), setpoint degC, deadband degC, airflow cfm (n,)).

    The actor sees the policy inputs only; the de-normalization into the safe box is
    :func:`policies.features.denormalize_actions`, written in torch.
    """

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor
        self.register_buffer("inputs", torch.as_tensor(INPUT_INDEX, dtype=torch.long), persistent=False)
        self.i_sp_min, self.i_sp_max = int(STATE_INDEX["setpoint_min_c"]), int(STATE_INDEX["setpoint_max_c"])
        self.i_db_min, self.i_db_max = int(STATE_INDEX["deadband_min_c"]), int(STATE_INDEX["deadband_max_c"])
        self.i_flow_min = int(STATE_INDEX["safe_airflow_floor_cfm"])
        self.i_flow_max = int(STATE_INDEX["supply_airflow_max_cfm"])

    def forward(self, states_raw: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = states_raw.to(torch.float32)
        a = self.actor(x.index_select(1, self.inputs)).clamp(-1.0, 1.0)
        u = (a + 1.0) * 0.5
        db_lo, db_hi = x[:, self.i_db_min], x[:, self.i_db_max]
        deadband_c = db_lo + u[:, 1] * (db_hi - db_lo)
        t_lo, t_hi = x[:, self.i_sp_min] + deadband_c / 2.0, x[:, self.i_sp_max] - deadband_c / 2.0
        temp_c = t_lo + u[:, 0] * (t_hi - t_lo)
        f_lo, f_hi = x[:, self.i_flow_min], x[:, self.i_flow_max]
        airflow_cfm = f_lo + u[:, 2] * (f_hi - f_lo)
        return a, temp_c, deadband_c, airflow_cfm


class NamedActor(nn.Module):
    """TorchScript export: the same outputs as a dict keyed by :data:`OUTPUT_NAMES`."""

    def __init__(self, inner: ExportedActor):
        super().__init__()
        self.inner = inner

    def forward(self, states_raw: torch.Tensor) -> Dict[str, torch.Tensor]:
        a, temp_c, deadband_c, airflow_cfm = self.inner(states_raw)
        return {"actions_unit": a, "action_zone_temp_setpoint_c": temp_c, "action_deadband_c": deadband_c,
                "action_supply_airflow_setpoint_cfm": airflow_cfm}


def metadata(info: dict[str, Any]) -> dict[str, str]:
    """What an exported model says about itself (string values: ONNX metadata_props)."""
    return {
        "regula.format": "regula-actor-export/1",
        "regula.inputs": json.dumps([{"name": n, "unit": u, "role": "policy input" if n in INPUT_NAMES else "context"}
                                     for n, u in STATE_FEATURES]),
        "regula.outputs": json.dumps([{"name": ACTIONS_OUTPUT, "unit": "1 (policy action in [-1, 1])",
                                       "columns": [n for n, _ in ACTION_FEATURES]}]
                                     + [{"name": n, "unit": u} for n, u in ACTION_OUTPUTS]),
        **{f"regula.{k}": v if isinstance(v, str) else json.dumps(v) for k, v in info.items()},
    }


def _scripted(actor: nn.Module) -> torch.jit.ScriptModule:
    m = ExportedActor(actor).eval()
    for p in m.parameters():
        p.requires_grad_(False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(m)


def _onnx_bytes(actor: nn.Module) -> bytes:
    import onnx
    from onnx import TensorProto, helper

    buf = io.BytesIO()
    with warnings.catch_warnings():  # the TorchScript-based exporter is deprecated, not removed, in torch 2.13
        warnings.simplefilter("ignore")
        torch.onnx.export(_scripted(actor), (torch.zeros(2, STATE_DIM),), buf, input_names=[STATES_INPUT],
                          output_names=list(OUTPUT_NAMES), opset_version=OPSET, dynamo=False,
                          dynamic_axes={STATES_INPUT: {0: "n"}, **{n: {0: "n"} for n in OUTPUT_NAMES}})
    core = onnx.load_from_string(buf.getvalue())
    # One named 1-D input per state feature, packed into the core graph's (n, 18) matrix.
    nodes, cols = [], []
    axes = helper.make_tensor("pack_axes", TensorProto.INT64, [1], [1])
    for name, _ in STATE_FEATURES:
        nodes.append(helper.make_node("Unsqueeze", [name, "pack_axes"], [f"pack_{name}"]))
        cols.append(f"pack_{name}")
    nodes.append(helper.make_node("Concat", cols, [STATES_INPUT], axis=1))
    pack = helper.make_graph(
        nodes, "pack_states",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n"]) for n, _ in STATE_FEATURES],
        [helper.make_tensor_value_info(STATES_INPUT, TensorProto.FLOAT, ["n", STATE_DIM])], initializer=[axes])
    pack_model = helper.make_model(pack, opset_imports=list(core.opset_import), ir_version=core.ir_version)
    merged = onnx.compose.merge_models(pack_model, core, io_map=[(STATES_INPUT, STATES_INPUT)])
    units = dict(STATE_FEATURES) | dict(ACTION_OUTPUTS) | {ACTIONS_OUTPUT: "1 (policy actions in [-1, 1]: "
                                                            + ", ".join(n for n, _ in ACTION_FEATURES) + ")"}
    for vi in (*merged.graph.input, *merged.graph.output):
        vi.doc_string = f"unit: {units[vi.name]}"
    merged.graph.name = "regula_actor"
    merged.doc_string = ("Regula policy actor: RAW zone state features -> setpoints (input normalization and "
                         "action de-normalization inside). Inputs/outputs carry their unit in doc_string.")
    onnx.checker.check_model(merged, full_check=True)
    return merged.SerializeToString()


def _with_metadata(model_bytes: bytes, info: dict[str, Any]) -> bytes:
    import onnx

    model = onnx.load_from_string(model_bytes)
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, metadata(info))
    model.producer_name = "regula"
    return model.SerializeToString()


def reference_outputs(actions_unit: np.ndarray, states_raw: np.ndarray) -> dict[str, np.ndarray]:
    """The outputs an export must reproduce, from the bundle's actions and the daemon's de-normalization."""
    phys = denormalize_actions(actions_unit, states_raw)
    return {ACTIONS_OUTPUT: np.asarray(actions_unit, np.float64),
            **{name: phys[:, i] for i, (name, _) in enumerate(ACTION_OUTPUTS)}}


def tolerances(states_raw: np.ndarray, reference: dict[str, np.ndarray]) -> dict[str, np.ndarray | float]:
    """Allowed |exported - bundle| per output: PARITY_TOL on the actions, carried through to physical units
    (the setpoint's box moves with the deadband by half its change)."""
    b = action_box(states_raw)
    half_db = 0.5 * np.abs(b["db_max"] - b["db_min"])
    rounding = {n: PARITY_ROUNDING * np.maximum(1.0, np.abs(reference[n])) for n, _ in ACTION_OUTPUTS}
    tol_db = PARITY_TOL * half_db + rounding["action_deadband_c"]
    half_sp = 0.5 * np.abs(b["sp_max"] - b["sp_min"] - reference["action_deadband_c"])
    return {ACTIONS_OUTPUT: PARITY_TOL,
            "action_deadband_c": tol_db,
            "action_zone_temp_setpoint_c": PARITY_TOL * half_sp + 0.5 * tol_db + rounding["action_zone_temp_setpoint_c"],
            "action_supply_airflow_setpoint_cfm": PARITY_TOL * 0.5 * np.abs(b["flow_max"] - b["flow_min"])
            + rounding["action_supply_airflow_setpoint_cfm"]}


def parity(candidate: dict[str, np.ndarray], reference: dict[str, np.ndarray],
           tolerance: dict[str, np.ndarray | float]) -> dict[str, Any]:
    """Max abs differences per output and whether every one is within its tolerance."""
    out: dict[str, Any] = {}
    ok = True
    for name in OUTPUT_NAMES:
        c = np.asarray(candidate[name], np.float64)
        r = np.asarray(reference[name], np.float64)
        if c.shape != r.shape:
            raise ExportError(f"exported output {name} has shape {c.shape}, the bundle's {r.shape}")
        d = np.abs(c - r)
        ok &= bool(np.all(np.isfinite(c)) and np.all(d <= tolerance[name]))  # scalar, or one per state
        out[name] = float(d.max()) if d.size else 0.0
    return {"max_abs_diff": out, "max_abs_diff_actions_unit": out[ACTIONS_OUTPUT], "tolerance": PARITY_TOL,
            "ok": bool(ok)}


def run_onnx(model_bytes: bytes, states_raw: np.ndarray) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model_bytes, sess_options=so, providers=["CPUExecutionProvider"])
    s = np.ascontiguousarray(states_raw, dtype=np.float32)
    feeds = {name: np.ascontiguousarray(s[:, i]) for i, (name, _) in enumerate(STATE_FEATURES)}
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, feeds)))


def run_torchscript(path: Path, states_raw: np.ndarray) -> dict[str, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        m = torch.jit.load(str(path), map_location="cpu").eval()
    with torch.inference_mode():
        out = m(torch.from_numpy(np.ascontiguousarray(states_raw, dtype=np.float32)))
    return {k: v.numpy() for k, v in out.items()}


def _checked(cand: dict[str, np.ndarray], actions_unit: np.ndarray, states: np.ndarray, fmt: str) -> dict:
    ref = reference_outputs(actions_unit, states)
    report = parity(cand, ref, tolerances(states, ref))
    if not report["ok"]:
        raise ExportError(f"the {fmt} export disagrees with the bundle's forward pass on {len(states)} states: "
                          f"max abs diff {report['max_abs_diff']} (tolerance {PARITY_TOL:g} on {ACTIONS_OUTPUT})")
    return report


def export_actor(actor: nn.Module, states_raw: np.ndarray, actions_unit: np.ndarray, out: str | Path, *,
                 fmt: str = "onnx", info: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``actor`` (RAW policy inputs -> actions in [-1, 1], e.g. a bundle's ``actor.pt``) as ``fmt`` to
    ``out``; the export takes full RAW states (``states_raw``, (N, STATE_DIM)).

    ``actions_unit`` are the bundle's own actions on ``states_raw``; the written file is loaded again and must
    reproduce them (and their physical values) or :class:`ExportError` is raised and nothing is left at ``out``.
    """
    states = np.asarray(states_raw, dtype=np.float32)
    if states.ndim != 2 or states.shape[1] != STATE_DIM or len(states) == 0:
        raise ExportError(f"parity states must be (N>0, {STATE_DIM}), got {states.shape}")
    out = Path(out)
    info = dict(info or {})
    tmp = out.with_name(out.name + ".partial")
    try:
        if fmt == "onnx":
            try:
                import onnx  # noqa: F401
                import onnxruntime  # noqa: F401
            except ImportError as e:
                raise ExportError(f"ONNX export needs the declared dependencies onnx and onnxruntime: {e}") from e
            info.update({"opset": OPSET, "exporter": f"torch.onnx TorchScript-based, torch {torch.__version__}"})
            model = _with_metadata(_onnx_bytes(actor), info)
            report = _checked(run_onnx(model, states), actions_unit, states, fmt)
            tmp.write_bytes(model)
            report["runtime"] = f"onnxruntime {onnxruntime.__version__}"
        elif fmt == "torchscript":
            named = NamedActor(ExportedActor(actor)).eval()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                scripted = torch.jit.script(named)
                scripted.save(str(tmp), _extra_files={TORCHSCRIPT_META: json.dumps(metadata(info), indent=1)})
            report = _checked(run_torchscript(tmp, states), actions_unit, states, fmt)
            report["runtime"] = f"torch.jit {torch.__version__}"
        else:
            raise ExportError(f"unknown export format {fmt!r} (onnx or torchscript)")
        tmp.replace(out)
    except Exception as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, ExportError):
            raise
        raise ExportError(f"{fmt} export failed: {type(e).__name__}: {e}") from e
    return {"format": fmt, "file": str(out), "n_states": int(len(states)),
            "inputs": [n for n, _ in STATE_FEATURES] if fmt == "onnx" else [STATES_INPUT],
            "outputs": list(OUTPUT_NAMES), **report}


def sample_states(states_raw: np.ndarray, n: int = PARITY_STATES, seed: int = 0) -> np.ndarray:
    """A fixed-seed sample (without replacement) of recorded states for the parity check."""
    s = np.asarray(states_raw, dtype=np.float32)
    if len(s) <= n:
        return s.copy()
    idx = np.sort(np.random.default_rng(seed).choice(len(s), n, replace=False))
    return s[idx]
