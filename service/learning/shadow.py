"""Shadow mode: a candidate decides every tick beside the live policy; its decisions are logged,
never written. ``regula shadow report`` compares them with what ran (and, on a simulator, what
each would have scored over the shadow period)."""

from __future__ import annotations

import logging
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Callable

import numpy as np
from sqlalchemy import func, select

from service.learning.registry import PolicyRegistry, RegistryError, _load
from service.store.queries import audit
from service.store.db import Store
from service.store.models import ModelRecord, ShadowDecision, ShadowRun, Tick

log = logging.getLogger(__name__)


class ShadowBoard:
    def __init__(self, store: Store, site_id: int, loader: Callable[[str], Any] = _load):
        self.store = store
        self.site_id = site_id
        self.loader = loader
        self._cache: dict[int, Any] = {}
        self._last: list = []

    def _now(self) -> datetime:
        with self.store.sessions() as s:
            t = s.scalar(select(func.max(Tick.tick_time)).where(Tick.site_id == self.site_id))
        return t or datetime.utcnow()

    def start(self, model_id: int, *, days: float, actor: str, zone_group: str | None = None) -> ShadowRun:
        PolicyRegistry(self.store, self.site_id, loader=self.loader).verified(model_id)
        now = self._now()
        with self.store.sessions.begin() as s:
            run = ShadowRun(site_id=self.site_id, model_id=model_id, zone_group=zone_group, started_at=now,
                            ends_at=now + timedelta(days=days), created_by=actor)
            s.add(run)
            s.flush()
            audit(s, actor, "shadow.start", f"model:{model_id}", None,
                  {"run": run.id, "group": zone_group, "ends_at": run.ends_at.isoformat()})
        return run

    def stop(self, run_id: int, *, actor: str) -> None:
        with self.store.sessions.begin() as s:
            run = s.get(ShadowRun, run_id)
            if run is None or run.site_id != self.site_id:
                raise RegistryError(f"no shadow run {run_id}")
            run.stopped_at = self._now()
            audit(s, actor, "shadow.stop", f"shadow:{run_id}", None, {"stopped_at": run.stopped_at.isoformat()})

    def snapshot(self, now: datetime) -> list[tuple[int, str | None, Any]]:
        """(model id, zone group or None, bundle) of every shadow run active at ``now``."""
        try:
            with self.store.sessions() as s:
                runs = list(s.execute(select(ShadowRun.model_id, ShadowRun.zone_group, ModelRecord.path)
                                      .join(ModelRecord, ModelRecord.id == ShadowRun.model_id)
                                      .where(ShadowRun.site_id == self.site_id, ShadowRun.stopped_at.is_(None),
                                             ShadowRun.started_at <= now, ShadowRun.ends_at > now)))
        except Exception:  # noqa: BLE001 - the store being down only pauses the shadow log
            return self._last
        out = []
        for model_id, group, path in runs:
            if model_id not in self._cache:
                try:
                    self._cache[model_id] = self.loader(path)
                except Exception as exc:  # noqa: BLE001
                    log.error("shadow model %s refused: %s", model_id, exc)
                    continue
            out.append((model_id, group, self._cache[model_id]))
        self._last = out
        return out


def shadow_report(store: Store, site_id: int, model_id: int, *, simulate: Callable[[Path, datetime, float], dict] | None = None) -> dict:
    """Shadow vs live over the shadow period: action differences, would-be fallbacks, and (on a
    simulator) the candidate's closed-loop KPIs beside the live run's metered energy."""
    with store.sessions() as s:
        rows = list(s.scalars(select(ShadowDecision).where(ShadowDecision.site_id == site_id,
                                                            ShadowDecision.model_id == model_id)))
        rec = s.get(ModelRecord, model_id)
        if rec is None:
            raise RegistryError(f"no model {model_id}")
        path = rec.path
        if not rows:
            return {"model_id": model_id, "decisions": 0}
        t0 = min(r.tick_time for r in rows)
        t1 = max(r.tick_time for r in rows)
        live_kwh = s.scalar(select(func.sum(func.coalesce(Tick.hvac_electricity_kwh, 0) + func.coalesce(Tick.hvac_gas_kwh, 0)))
                            .where(Tick.site_id == site_id, Tick.tick_time >= t0, Tick.tick_time <= t1))
    shadow = np.array([[r.temp_setpoint_c, r.deadband_c, r.airflow_setpoint_cfm] for r in rows])
    live = np.array([[np.nan if v is None else v for v in (r.live_temp_setpoint_c, r.live_deadband_c,
                                                          r.live_airflow_setpoint_cfm)] for r in rows])
    both = np.isfinite(live).all(axis=1)
    diff = np.abs(shadow[both] - live[both])
    report = {
        "model_id": model_id, "decisions": len(rows), "from": t0.isoformat(), "to": t1.isoformat(),
        "compared_with_live": int(both.sum()),
        "mean_abs_difference": {"zone_temp_setpoint_c": float(diff[:, 0].mean()) if len(diff) else None,
                                "deadband_c": float(diff[:, 1].mean()) if len(diff) else None,
                                "supply_airflow_setpoint_cfm": float(diff[:, 2].mean()) if len(diff) else None},
        "would_fall_back_share": float(np.mean([r.would_fall_back for r in rows])),
        "guard_would_clamp_share": float(np.mean([bool(r.clamps) for r in rows])),
        "live_sources": {k: sum(r.live_source == k for r in rows) for k in sorted({r.live_source for r in rows})},
        "live_energy_kwh": float(live_kwh or 0.0),
    }
    if simulate is not None:
        days = max((t1 - t0).total_seconds() / 86400.0, 1.0)
        report["simulated"] = simulate(Path(path), t0, days)
    return report
