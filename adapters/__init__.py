"""BMS adapters behind one small protocol (see :mod:`adapters.base`)."""
