"""``regula model export --format onnx|torchscript BUNDLE --out FILE``: a thin command over
:func:`policies.rl.bundle_export.export_bundle`."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from service.cli.common import fail



class ExportFormat(str, Enum):
    onnx = "onnx"
    torchscript = "torchscript"


def export(
    bundle: Path = typer.Argument(..., help="Policy bundle directory (verified: checksums, format, feature spec)."),
    out: Path = typer.Option(..., "--out", dir_okay=False, help="File to write (.onnx / .pt)."),
    fmt: ExportFormat = typer.Option(ExportFormat.onnx, "--format", help="onnx | torchscript"),
    states: Optional[Path] = typer.Option(None, "--states", exists=True, dir_okay=False,
                                          help="Dataset .npz (regula export) whose recorded states the export is "
                                               "checked on (default: the bundle's parity_states.npy)."),
) -> None:
    """Export a bundle's actor (input normalization inside, named inputs and outputs with units), checked
    against the bundle's own forward pass (max abs difference <= 1e-5)."""
    from policies.rl.bundle_export import BundleError, ExportError, export_bundle
    from policies.rl.common import DatasetError, load_dataset

    states_raw = source = None
    try:
        if states is not None:
            ds = load_dataset(states)
            if not ds.is_regula:
                raise DatasetError(f"{states} does not hold Regula's state features")
            states_raw, source = ds.full_observations, f"observations of {states}"  # full states: the box is context
        report = export_bundle(bundle, fmt.value, out, states_raw=states_raw, states_source=source)
    except (BundleError, ExportError, DatasetError) as e:
        fail(f"refused: {e}")
    print(json.dumps(report, indent=2))
