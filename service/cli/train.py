"""``regula train ...``: train an offline-RL policy (BCQ, BCM, TD3+BC, RUBICON, BC) into a bundle.

The lead mounts this Typer sub-app under the main CLI. Example::

    regula train train --algo rubicon --data data/export.npz --steps 200000 --seed 0 --out bundles/rubicon-0
"""

from __future__ import annotations

import ast
import json
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

app = typer.Typer(help="Offline RL: train a policy bundle from a Regula export or a D4RL-style .npz.",
                  no_args_is_help=True)
console = Console(stderr=True)


class Algo(str, Enum):
    bcq = "bcq"
    bcm = "bcm"
    td3bc = "td3bc"
    rubicon = "rubicon"
    bc = "bc"


@app.callback()
def _group() -> None:
    """Offline RL: train a policy bundle (BCQ, BCM, TD3+BC, RUBICON, BC)."""


def _parse_hp(items: list[str]) -> dict:
    out: dict = {}
    for it in items:
        if "=" not in it:
            raise typer.BadParameter(f"--hp expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = ast.literal_eval(v.strip())
        except (ValueError, SyntaxError):
            out[k.strip()] = v.strip()
    return out


@app.command()
def train(
    algo: Algo = typer.Option(..., "--algo", help="Algorithm."),
    data: Path = typer.Option(..., "--data", exists=True, dir_okay=False, help="Dataset .npz."),
    steps: int = typer.Option(..., "--steps", min=1, help="Gradient steps."),
    out: Path = typer.Option(..., "--out", help="Bundle directory to write."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1,
                                             help="Mini-batch size (default: the dissertation's)."),
    hp: List[str] = typer.Option([], "--hp", help="Hyper-parameter override KEY=VALUE (repeatable), "
                                                  "e.g. --hp alpha=2.5 --hp 'hidden=(256,256)'."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch CPU threads."),
    ood_vae_steps: Optional[int] = typer.Option(None, "--ood-vae-steps", min=1,
                                                help="TD3+BC/RUBICON: steps of the OOD-scorer VAE."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    sources: Optional[str] = typer.Option(None, "--sources",
                                          help="Comma list: train only on transitions these deciders logged "
                                               "(e.g. native; default all)."),
    residual_base: Optional[str] = typer.Option(None, "--residual-base",
                                                help="Learn a bounded correction to this rule (rbc | rbc_min_airflow "
                                                     "| g36: the site's fallback) instead of the command; the "
                                                     "bundle runs only on a site that falls back to it."),
) -> None:
    """Train ALGO on DATA for STEPS updates and write a verified policy bundle to OUT."""
    import torch

    from policies.rl.bundle import load_bundle
    from policies.rl.common import DatasetError
    from policies.rl.train import train as run_train

    from policies.rbc import SITE_RULES

    if residual_base is not None and residual_base not in SITE_RULES:
        console.print(f"[red]error:[/] --residual-base must be one of {', '.join(SITE_RULES)}, got {residual_base!r}")
        raise typer.Exit(2)
    if threads:
        torch.set_num_threads(threads)
    overrides = _parse_hp(hp)
    if batch_size is not None:
        overrides["batch_size"] = batch_size
    try:
        path = run_train(algo.value, data, steps=steps, seed=seed, out_dir=out, hparams=overrides,
                         progress=not quiet, ood_vae_steps=ood_vae_steps,
                         sources=tuple(x for x in sources.split(",") if x) if sources else None,
                         residual_base=residual_base)
    except (DatasetError, ValueError) as e:
        console.print(f"[red]error:[/] {e}")
        raise typer.Exit(2) from e
    b = load_bundle(path)  # verify what was written
    tr = b.manifest["training"]
    if b.action_mode == "residual":
        console.print(f"residual to {b.base_rule}: {b.manifest.get('residual', {})}")
    console.print(f"saved {path}  ({b.algorithm} {b.version}, {tr['steps_per_s']:.1f} steps/s, "
                  f"OOD threshold {b.ood_threshold:.4g})")
    console.print(json.dumps(tr.get("final_metrics", {}), indent=None))
