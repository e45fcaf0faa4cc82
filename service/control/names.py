"""The names a tick decides with, defined once: who decided a zone (:class:`Source`), the control
mode of a scope (:class:`Mode`), and the controller a loop runs (:class:`Controller`). They are
``StrEnum``s: each member *is* its string, so the store, the API and the metrics see the same
values as before (``Source.RBC == "rbc"``)."""

from __future__ import annotations

from enum import StrEnum


class Source(StrEnum):
    POLICY = "policy"  # the zone group's learned policy
    RBC = "rbc"  # the rule (algorithm 4), also the policy's fallback
    OVERRIDE = "override"  # an operator's override
    HOLD = "hold"  # nothing written: degraded reading or mode "hold"
    NATIVE = "native"  # the BMS's own control (controller "native": observe only)
    RELINQUISH = "relinquish"  # handed back to the BMS (mode "relinquish")
    EXPLORE = "explore"  # the rule with bounded commissioning excitation (service.sim.explore)


# Sources whose decision writes nothing to the BMS.
NOT_WRITTEN = frozenset({Source.HOLD, Source.NATIVE, Source.RELINQUISH})
# Sources whose action is the BMS's own (taken from the next reading).
BMS_OWN = frozenset({Source.NATIVE, Source.RELINQUISH})


class Mode(StrEnum):
    AUTO = "auto"  # the group's policy, with the RBC as fallback
    RBC = "rbc"  # rules only
    HOLD = "hold"  # keep the last safe setpoints (write nothing)
    RELINQUISH = "relinquish"  # stop writing and hand control back to the BMS's own logic


class Controller(StrEnum):
    AUTO = "auto"  # modes decide (the daemon)
    RBC = "rbc"
    RBC_MIN_AIRFLOW = "rbc_min_airflow"  # the RBC with the airflow at the safe floor
    G36 = "g36"  # ASHRAE Guideline 36 (policies.g36): zones and AHU supply air
    NATIVE = "native"  # observe the BMS's own control
    POLICY = "policy"  # a policy for every group, the RBC as fallback
