"""Simulation and experiments, kept out of the production tick: closed-loop runs of the simulated
building (``simulate``) with KPIs (``kpi``), the resume of a stored run (``replay``), behaviour
variability for dataset generation (``behaviour``), exploration noise and the online fine-tuning
harness (``finetune``), and the BACnet building simulator (``bms_sim``). Everything here wraps the
deciding parts of :mod:`service.control` from outside; none of it is a flag inside the tick. May
import ``service`` (control, loop, store, site), ``adapters`` and ``policies``; production modules
(daemon, api, control) never import it.
"""
