"""Regula: supervisory HVAC control with offline-RL policies behind a safety guard."""

__version__ = "0.1.0"
