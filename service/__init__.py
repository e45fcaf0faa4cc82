"""Regula: supervisory HVAC control with offline-RL policies behind a safety guard.

The service layer: it composes the BMS adapters (``adapters``) and the deciding parts
(``policies``) into the daemon. ``daemon`` (scheduler, HTTP server, lifecycle), ``loop`` (the tick's
orchestration), ``settings`` (environment), ``site`` (the site file, composed of the layers' own
configs) and ``metrics`` (Prometheus) sit here; the rest is in packages: ``control`` (the tick's
parts), ``store`` (database, spool, query functions), ``api`` (HTTP), ``learning`` (retrain,
gate, shadow, registry, export), ``sim`` (simulation and experiments) and ``cli``. It may import
``adapters`` and ``policies``; they never import it (tests/test_imports.py).
"""

from importlib.metadata import PackageNotFoundError, version

try:  # one version string, the distribution's (pyproject.toml), read the same way by policies/
    __version__ = version("regula")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.1.0"
