"""``apply_now``: write an accepted override to its zone at once, between ticks.

Through the loop's actuator (:meth:`service.control.actuator.Actuator.apply_one`): under the
tick's lock (never concurrently with a tick), the same guard with its per-tick rate limit, the
same post-check and write path: nothing reaches the adapter that the guard did not return.
Setpoints the override leaves open keep the zone's last safe values.
"""

from __future__ import annotations

from datetime import datetime

from policies.guard import Setpoints, default_command
from service.store import queries


def apply_override_now(daemon, override, actor: str) -> dict:
    """Returns {written, command, clamps, error} (the AppliedOut schema)."""
    not_running = dict(written=False, command=None, clamps=[], error="the daemon is not running")
    loop = daemon.loop
    if loop is None:
        return not_running
    actuator = loop.actuator
    with actuator.lock:  # the daemon's tick lock
        if daemon.adapter is None:  # stopped meanwhile
            return not_running
        guard = actuator.guard
        zone = loop.zones[override.zone_id]
        last = guard.last_safe.get(zone.id) or default_command(zone, guard.default_deadband_c)
        proposed = Setpoints(
            zone.id,
            override.zone_temp_setpoint_c if override.zone_temp_setpoint_c is not None else last.zone_temp_setpoint_c,
            override.deadband_c if override.deadband_c is not None else last.deadband_c,
            override.supply_airflow_setpoint_cfm if override.supply_airflow_setpoint_cfm is not None
            else last.supply_airflow_setpoint_cfm,
        )
        out = actuator.apply_one(proposed)
    queries.record_audit(daemon.store, actor, "override.apply", f"override:{override.id}",
                         {"zone_id": zone.id, "last_safe": dict(zone_temp_setpoint_c=last.zone_temp_setpoint_c,
                                                                deadband_c=last.deadband_c,
                                                                supply_airflow_setpoint_cfm=last.supply_airflow_setpoint_cfm)},
                         {"zone_id": zone.id, **out}, datetime.utcnow())
    from service.api.ops import bump

    bump(daemon)
    return out
