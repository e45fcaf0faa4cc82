"""Control modes per scope ("site" or a zone group such as "floor-2"), kept in the store so the
mode in force survives a restart.

* ``auto``: the group's policy, with the RBC as fallback
* ``rbc``: rules only
* ``hold``: keep the last safe setpoints (write nothing)
* ``relinquish``: stop writing and hand control back to the BMS's own logic
"""

from __future__ import annotations

import logging
from datetime import datetime

from sqlalchemy import select

from service.control.names import Mode
from service.store.queries import audit
from service.store.db import Store
from service.store.models import ControlMode

log = logging.getLogger(__name__)

MODES = tuple(Mode)


class ModeStore:
    def __init__(self, store: Store, site_id: int):
        self.store = store
        self.site_id = site_id
        self._last: dict[str, str] = {}

    def current(self) -> dict[str, str]:
        """scope -> mode; with the store unreachable, the last modes read stay in force."""
        try:
            with self.store.sessions() as s:
                rows = s.scalars(select(ControlMode).where(ControlMode.site_id == self.site_id))
                self._last = {r.scope: r.mode for r in rows}
        except Exception:  # noqa: BLE001
            log.warning("control modes unreadable; keeping the last ones")
        return dict(self._last)

    def set(self, scope: str, mode: str, *, actor: str, now: datetime | None = None) -> tuple[str | None, str]:
        if mode not in MODES:
            raise ValueError(f"unknown control mode {mode!r}; one of {', '.join(MODES)}")
        now = now or datetime.utcnow()
        with self.store.sessions.begin() as s:
            row = s.scalar(select(ControlMode).where(ControlMode.site_id == self.site_id, ControlMode.scope == scope))
            before = row.mode if row else None
            if row is None:
                s.add(ControlMode(site_id=self.site_id, scope=scope, mode=mode, updated_at=now, updated_by=actor))
            else:
                row.mode, row.updated_at, row.updated_by = mode, now, actor
            audit(s, actor, "mode.set", f"scope:{scope}", {"mode": before}, {"mode": mode}, now)
        return before, mode
