"""The replay store: SQLAlchemy 2.0 models (``models``, ``auth_models``), the Alembic-managed schema
and batched idempotent tick writes (``db``), the query functions the API and the audit trail use
(``queries``), the tick's persisters and the local spool (``persist``, ``spool``) and the store
behind the control loop's protocols (``ports``). All SQL lives here. May import ``service.site``,
``service.metrics``, ``service.control.names`` / ``ports`` (plain types) and ``policies.features``;
never the daemon, the API, the CLI, ``service.sim`` or ``service.learning``.
"""
