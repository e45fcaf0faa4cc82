"""The deciding core of one control tick, in small parts the loop (:mod:`service.loop`) strings
together: reading validation (``readings``), comfort / power / state assessment (``assess``), the
decision (``decide``: modes -> policy per zone group -> RBC -> overrides -> guard), the one
actuator path to the BMS (``actuator``: post-check -> write -> last-safe / relinquish, under one
lock, shared by the tick and the API's immediate apply), transitions (``transitions``), the rows
a tick persists (``rows``), the tick's report types (``report``), the names (``names``: sources,
modes, controllers) and the small protocols through which overrides, resume state and the clock
reach the loop (``ports``); ``modes`` keeps the control modes in the store. May import
``adapters`` (the BMS interface), ``policies`` (guard, RBC, comfort, reward, features),
``service.metrics``, ``service.site`` and ``service.store`` (the tick's row type, the modes
table); never the daemon, the API, the CLI, ``service.sim`` or ``service.learning``.
"""
