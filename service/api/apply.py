"""``apply_now``: write an accepted override to its zone at once, between ticks.

Under the daemon's tick lock (never concurrently with a tick), through the same guard the loop
uses (with its per-tick rate limit) and the same final :meth:`SafetyGuard.is_safe` check: nothing
reaches the adapter that the guard did not return. Setpoints the override leaves open keep the
zone's last safe values.
"""

from __future__ import annotations

from datetime import datetime

from adapters.base import AdapterError, ZoneCommand
from policies.guard import default_command
from service.registry import audit


def apply_override_now(daemon, override, actor: str) -> dict:
    """Returns {written, command, clamps, error} (the AppliedOut schema)."""
    with daemon._tick_lock:
        loop, adapter = daemon.loop, daemon.adapter
        if loop is None or adapter is None:
            return dict(written=False, command=None, clamps=[], error="the daemon is not running")
        guard = loop.guard
        zone = loop.zones[override.zone_id]
        last = guard.last_safe.get(zone.id) or default_command(zone, guard.default_deadband_c)
        proposed = ZoneCommand(
            zone.id,
            override.zone_temp_setpoint_c if override.zone_temp_setpoint_c is not None else last.zone_temp_setpoint_c,
            override.deadband_c if override.deadband_c is not None else last.deadband_c,
            override.supply_airflow_setpoint_cfm if override.supply_airflow_setpoint_cfm is not None
            else last.supply_airflow_setpoint_cfm,
        )
        res = guard.check(proposed)
        cmd = res.command
        out = dict(written=False, clamps=list(res.clamps), error=None,
                   command=dict(zone_temp_setpoint_c=cmd.zone_temp_setpoint_c, deadband_c=cmd.deadband_c,
                                supply_airflow_setpoint_cfm=cmd.supply_airflow_setpoint_cfm,
                                heating_setpoint_c=cmd.heating_setpoint_c, cooling_setpoint_c=cmd.cooling_setpoint_c))
        if not guard.is_safe(cmd):  # only a broken guard gets here; write nothing then
            out["error"] = "guard post-check failed: nothing written"
        else:
            try:
                result = adapter.write_setpoints([cmd])
                err = result.failed.get(zone.id) or (
                    f"outranked:{result.outranked[zone.id]}" if zone.id in result.outranked else None)
            except AdapterError as exc:
                err = f"write_error:{exc}"
            if err:
                out["error"] = err[:300]
            else:
                out["written"] = True
                guard.last_safe[zone.id] = cmd
                loop.relinquished.discard(zone.id)
    with daemon.store.sessions.begin() as s:
        audit(s, actor, "override.apply", f"override:{override.id}",
              {"zone_id": zone.id, "last_safe": dict(zone_temp_setpoint_c=last.zone_temp_setpoint_c,
                                                     deadband_c=last.deadband_c,
                                                     supply_airflow_setpoint_cfm=last.supply_airflow_setpoint_cfm)},
              {"zone_id": zone.id, **out}, datetime.utcnow())
    from service.api.ops import bump

    bump(daemon)
    return out
