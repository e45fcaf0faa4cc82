"""Alembic migrations for the Regula store (``regula db upgrade``)."""
