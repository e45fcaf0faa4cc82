"""The replay store: SQLAlchemy 2.0 models, Alembic-managed schema, batched idempotent writes."""
