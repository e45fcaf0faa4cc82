"""pyenergyplus, loaded once per process: the API object and the packaged data directory."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from adapters.base import AdapterError

_api_lock = threading.Lock()
_api_instance: Any = None


def _api() -> Any:
    global _api_instance
    with _api_lock:
        if _api_instance is None:
            try:
                from pyenergyplus.api import EnergyPlusAPI
            except ImportError as exc:  # pragma: no cover - depends on the install
                raise AdapterError(f"pyenergyplus is not installed: {exc}") from exc
            _api_instance = EnergyPlusAPI()
        return _api_instance


def _data_dir() -> Path:
    import pyenergyplus

    return Path(pyenergyplus.__file__).resolve().parent / "data"

