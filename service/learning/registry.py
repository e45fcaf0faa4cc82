"""The model registry: policy bundles per zone group, promoted and rolled back atomically.

The loop takes one snapshot of the registry at the start of each tick (:meth:`snapshot`), so a
promotion takes effect at the next tick boundary and never mid-tick. A bundle that fails
verification is refused at registration and at promotion; one that fails to load later (the
file was corrupted on disk) is counted and its group runs on the RBC until it is fixed.
"""

from __future__ import annotations

import logging
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import select

from service.store.db import Store
from service.store.models import ModelRecord
from service.store.queries import audit

log = logging.getLogger(__name__)

ALL_GROUPS = "*"  # a bundle promoted for every zone group without one of its own


class RegistryError(ValueError):
    """A registry request that cannot be carried out (unknown id, bad bundle, nothing to roll back)."""


def _load(path: str):
    from policies.rl.bundle import load_bundle

    return load_bundle(path)


def bundle_digest(path: str | Path) -> str:
    """SHA-256 of the bundle's manifest, which itself lists the SHA-256 of every file."""
    import hashlib

    try:
        return hashlib.sha256((Path(path) / "manifest.json").read_bytes()).hexdigest()
    except OSError as exc:
        raise RegistryError(f"bundle {path}: {exc.strerror}") from None


def _summary(m: ModelRecord | None) -> dict | None:
    if m is None:
        return None
    return {"id": m.id, "algorithm": m.algorithm, "version": m.version, "zone_group": m.zone_group, "status": m.status}


class PolicyRegistry:
    def __init__(self, store: Store, site_id: int, *, on_load_failure: Callable[[str, str], None] | None = None,
                 loader: Callable[[str], Any] = _load):
        self.store = store
        self.site_id = site_id
        self.on_load_failure = on_load_failure or (lambda group, reason: None)
        self.loader = loader
        self._cache: dict[tuple[int, str], Any] = {}
        self._failed: dict[tuple[int, str], str] = {}
        self._last: dict[str, Any] = {}

    # ---------------------------------------------------------------- reads
    def promoted(self) -> dict[str, ModelRecord]:
        with self.store.sessions() as s:
            rows = s.scalars(select(ModelRecord).where(ModelRecord.site_id == self.site_id, ModelRecord.kind == "policy",
                                                       ModelRecord.status == "promoted"))
            return {m.zone_group or ALL_GROUPS: m for m in rows}

    def list(self) -> list[ModelRecord]:
        with self.store.sessions() as s:
            return list(s.scalars(select(ModelRecord).where(ModelRecord.site_id == self.site_id)
                                  .order_by(ModelRecord.created_at, ModelRecord.id)))

    def snapshot(self) -> Callable[[str], Any]:
        """The policy per group for one tick (loaded bundles are cached by id and checksum).

        With the store unreachable, the previous tick's policies keep serving."""
        try:
            promoted = self.promoted()
        except Exception:  # noqa: BLE001
            log.warning("registry unreachable; keeping the policies of the last tick")
            promoted = None
        if promoted is not None:
            policies: dict[str, Any] = {}
            for group, rec in promoted.items():
                key = (rec.id, rec.sha256)
                if key in self._failed:
                    continue
                if key not in self._cache:
                    try:
                        bundle = self.loader(rec.path)
                        if bundle_digest(rec.path) != rec.sha256:
                            raise RegistryError(f"bundle {rec.path} changed since it was registered")
                        self._cache[key] = bundle
                    except Exception as exc:  # noqa: BLE001 - refuse it, serve the RBC
                        reason = f"{type(exc).__name__}: {exc}"
                        self._failed[key] = reason
                        log.error("policy %s for %s refused: %s", rec.version, group, reason)
                        self.on_load_failure(group, reason)
                        continue
                policies[group] = self._cache[key]
            self._last = policies
        current = dict(self._last)
        return lambda group: current.get(group) or current.get(ALL_GROUPS)

    # ---------------------------------------------------------------- writes
    def register(self, path: str | Path, *, actor: str, zone_group: str | None = None,
                 metrics: dict | None = None) -> ModelRecord:
        path = Path(path).resolve()
        try:
            bundle = self.loader(str(path))
        except Exception as exc:  # noqa: BLE001
            raise RegistryError(f"bundle {path} refused: {exc}") from None
        now = datetime.utcnow()
        with self.store.sessions.begin() as s:
            rec = ModelRecord(site_id=self.site_id, kind="policy", algorithm=bundle.algorithm, version=bundle.version,
                              path=str(path), sha256=bundle_digest(path), zone_group=zone_group, status="registered",
                              metrics=metrics or bundle.manifest.get("training", {}).get("final_metrics", {}), created_at=now)
            s.add(rec)
            s.flush()
            audit(s, actor, "model.register", f"model:{rec.id}", None, _summary(rec), now)
        return rec

    def verified(self, model_id: int) -> tuple[str, Any]:
        """(path, loaded bundle) of a registered policy model; RegistryError if it is unknown or
        fails verification now."""
        with self.store.sessions() as s:
            rec = s.get(ModelRecord, model_id)
            if rec is None or rec.site_id != self.site_id or rec.kind != "policy":
                raise RegistryError(f"no policy model {model_id}")
            path = rec.path
        try:
            return path, self.loader(path)
        except Exception as exc:  # noqa: BLE001
            raise RegistryError(f"model {model_id} fails verification: {exc}") from None

    def promote(self, model_id: int, *, actor: str, zone_group: str | None = None) -> ModelRecord:
        """Make ``model_id`` the group's policy; the previous one becomes retired (rollback target)."""
        path, bundle = self.verified(model_id)
        now = datetime.utcnow()
        with self.store.sessions.begin() as s:
            rec = s.get(ModelRecord, model_id)
            if bundle_digest(path) != rec.sha256:
                raise RegistryError(f"model {model_id}: bundle changed since it was registered")
            group = zone_group or rec.zone_group or ALL_GROUPS
            current = s.scalars(select(ModelRecord).where(
                ModelRecord.site_id == self.site_id, ModelRecord.kind == "policy", ModelRecord.status == "promoted",
                ModelRecord.zone_group == (None if group == ALL_GROUPS else group))).all()
            before = _summary(current[0]) if current else None
            for c in current:
                c.status = "retired"
            rec.status = "promoted"
            rec.zone_group = None if group == ALL_GROUPS else group
            rec.promoted_at = now
            audit(s, actor, "model.promote", f"group:{group}", before, _summary(rec), now)
        return rec

    def rollback(self, zone_group: str | None = None, *, actor: str) -> ModelRecord | None:
        """Back to the previously promoted bundle of the group (or to the RBC if there was none)."""
        group = zone_group or ALL_GROUPS
        g = None if group == ALL_GROUPS else group
        now = datetime.utcnow()
        with self.store.sessions.begin() as s:
            current = s.scalars(select(ModelRecord).where(
                ModelRecord.site_id == self.site_id, ModelRecord.status == "promoted", ModelRecord.zone_group == g)).first()
            if current is None:
                raise RegistryError(f"nothing promoted for {group}: nothing to roll back")
            previous = s.scalars(select(ModelRecord).where(
                ModelRecord.site_id == self.site_id, ModelRecord.status == "retired", ModelRecord.zone_group == g,
                ModelRecord.promoted_at.is_not(None), ModelRecord.id != current.id)
                .order_by(ModelRecord.promoted_at.desc())).first()
            current.status = "registered"
            if previous is not None:
                previous.status = "promoted"
                previous.promoted_at = now
            audit(s, actor, "model.rollback", f"group:{group}", _summary(current), _summary(previous), now)
            return previous
