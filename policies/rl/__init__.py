"""Offline-RL policies for Regula: BCQ, BCM, TD3+BC, RUBICON, WISMAQ and VAE behaviour cloning.

Single-file algorithms (``bcq.py``, ``bcm.py``, ``td3bc.py``, ``rubicon.py``, ``bc.py``,
``wismaq.py``) on shared pieces (``common.py``: networks, data, replay; ``algorithm.py``: the
:class:`~policies.rl.algorithm.Algorithm` protocol every one satisfies and the state code they
share), registered by name in ``registry.py``; a variant overrides one loss (BCM the critic target
of BCQ, RUBICON the actor loss of TD3+BC). ``train.train`` writes a policy bundle,
``bundle.load_bundle`` reads one; ``fqe.py`` evaluates a policy offline. These modules import
torch, numpy and ``policies`` (features, RBC) only - never ``service`` or ``adapters``.

This package file imports nothing eagerly, so ``from policies.rl.bundle import load_bundle`` (the
serving path) never loads the training code; the names below resolve lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "train": ("policies.rl.train", "train"),
    "ALGORITHMS": ("policies.rl.registry", "ALGORITHMS"),
    "Algorithm": ("policies.rl.algorithm", "Algorithm"),
    "load_dataset": ("policies.rl.common", "load_dataset"),
    "DatasetError": ("policies.rl.common", "DatasetError"),
    "load_bundle": ("policies.rl.bundle", "load_bundle"),
    "PolicyBundle": ("policies.rl.bundle", "PolicyBundle"),
    "BundleError": ("policies.rl.bundle", "BundleError"),
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'policies.rl' has no attribute {name!r}")
