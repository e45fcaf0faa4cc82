"""The resume of a stored run on the (deterministic) simulated building: up to the last stored
tick, the stored decisions are re-applied instead of deciding again (the zones' commands, the AHUs'
SAT setpoints, the hand-back of failing zones), so the building's trajectory is the stored run's,
and nothing is stored twice.
A wrapper around the tick's decision (:class:`ReplayingDecider`), installed by
:func:`resume_by_replay`."""

from __future__ import annotations

from datetime import datetime

import numpy as np

from adapters.base import ZoneCommand
from service.control.decide import Decision
from service.control.names import Source
from service.control.ports import StoredAhuDecision, StoredDecision
from service.control.report import ZoneOutcome


class ReplayingDecider:
    _OWN = frozenset({"inner", "stored", "zone_ids", "stored_ahus"})

    def __init__(self, inner, stored: dict[datetime, dict[str, StoredDecision]], zone_ids: list[str],
                 stored_ahus: dict[datetime, dict[str, StoredAhuDecision]] | None = None):
        self.inner, self.stored, self.zone_ids = inner, stored, zone_ids
        self.stored_ahus = stored_ahus or {}

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def __setattr__(self, name: str, value) -> None:
        # What the loop sets on its decider reaches the one deciding: the g36 rule's actions of the
        # tick (else the inner decider kept None and every zone of a stored g36 run was decided by
        # algorithm 4, only the AHUs by g36), a reloaded site's RBC settings.
        if name in self._OWN:
            object.__setattr__(self, name, value)
        else:
            setattr(self.inner, name, value)

    def decide(self, ts: datetime, states: np.ndarray, valid: np.ndarray, reasons: list[str | None],
               maxflow_cfm: np.ndarray) -> Decision:
        replay = self.stored.get(ts)
        if replay is None:
            return self.inner.decide(ts, states, valid, reasons, maxflow_cfm)
        # What the stored run did to the building besides its commands: the zones invalid N ticks
        # in a row handed back to the BMS (the same validity, so the same zones at the same tick).
        self.inner.hand_back_failing(valid)
        out, versions = [], {}
        for i, zid in enumerate(self.zone_ids):
            d = replay.get(zid)
            if d is None or not valid[i]:
                out.append(ZoneOutcome(zid, bool(valid[i]), reasons[i], Source.HOLD, None))
                continue
            cmd = None
            if d.temp_setpoint_c is not None:
                cmd = ZoneCommand(zid, d.temp_setpoint_c, d.deadband_c, d.airflow_setpoint_cfm)
            versions[zid] = d.policy_version
            out.append(ZoneOutcome(zid, True, d.fallback_reason, d.source, cmd, tuple(d.clamps)))
        # The AHUs' stored SATs go to the building again too (the loop writes them in place of the
        # rule's): without them the replayed building ran on its own SAT schedule and drifted from
        # the stored run (a restarted soak degraded other zones than the killed run at the same time).
        return Decision(out, versions, persist=False, replayed_ahus=self.stored_ahus.get(ts, {}))


def resume_by_replay(loop) -> int:
    """Install the replay of this run's stored decisions on ``loop`` (a ControlLoop with a store
    and a site id); the number of stored ticks."""
    if loop.resume is None:
        return 0
    stored = loop.resume.decisions_by_tick()
    loop.decider = ReplayingDecider(loop.decider, stored, loop.zone_ids, loop.resume.ahu_decisions_by_tick())
    return len(stored)
