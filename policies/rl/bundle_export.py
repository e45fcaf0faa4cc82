"""``regula model export``: a verified policy bundle's actor as ONNX or TorchScript (:mod:`policies.rl.onnx_export`).

The bundle is loaded with :func:`policies.rl.bundle.load_bundle` first, so a tampered (any file failing its
SHA-256), truncated or foreign (another bundle format or feature spec) bundle is refused before anything is
written. The export is checked on the bundle's recorded states (``parity_states.npy``, checksummed) or on the
observations of a dataset the caller names; a bundle with neither is refused rather than checked on made-up
states.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from policies.rl.bundle import PARITY_FILE, BundleError, load_bundle
from policies.rl.onnx_export import ExportError, export_actor, sample_states

FORMATS = ("onnx", "torchscript")


def export_bundle(bundle_dir: str | Path, fmt: str, out: str | Path, *,
                  states_raw: np.ndarray | None = None, states_source: str | None = None) -> dict[str, Any]:
    """Export ``bundle_dir``'s actor to ``out``; return the report (parity figures included).

    Raises :class:`BundleError` for a bundle that fails verification, :class:`ExportError` otherwise.
    """
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}: one of {', '.join(FORMATS)}")
    b = load_bundle(bundle_dir)
    if b.action_mode != "absolute":
        raise ExportError(f"bundle {b.path} is {b.action_mode} to the rule {b.base_rule!r}: its command is that "
                          "rule's plus the actor's bounded correction, and the rule runs outside the network - "
                          "there is no standalone actor to export")
    if states_raw is None:
        if PARITY_FILE not in b.manifest["files"]:
            raise ExportError(f"bundle {b.path} has no recorded states ({PARITY_FILE}; bundles before the "
                              "standard export): pass a dataset of recorded states (--states)")
        states_raw = np.load(b.path / PARITY_FILE, allow_pickle=False)
        states_source = f"the bundle's {PARITY_FILE} ({b.manifest['onnx'].get('states', 'recorded')})"
    states = sample_states(states_raw)
    actions, _ = b.act(states)
    report = export_actor(b.actor_module, states, actions, out, fmt=fmt,
                          info={"algorithm": b.algorithm, "bundle_version": b.version,
                                "actor_sha256": b.manifest["files"]["actor.pt"]})
    return {"bundle": str(b.path), "bundle_version": b.version, "algorithm": b.algorithm,
            "states": states_source or "given", **report}


__all__ = ["FORMATS", "BundleError", "ExportError", "export_bundle"]
