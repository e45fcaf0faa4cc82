"""Regula: supervisory HVAC control with offline-RL policies behind a safety guard."""

from importlib.metadata import PackageNotFoundError, version

try:  # one version string, the distribution's (pyproject.toml), read the same way by policies/
    __version__ = version("regula")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.1.0"
