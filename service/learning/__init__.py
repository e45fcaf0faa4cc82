"""Learning on the building: the nightly retrain and the online fine-tune (``retrain``, run in a
child process by ``retrain_worker``), the promotion gate (``gate``), shadow evaluation of
candidates (``shadow``), the model registry with its audit trail (``registry``) and the export of
stored transitions as an offline-RL dataset (``export``). May import ``service.store``,
``service.site``, ``service.sim`` (for gate evaluations on the simulator), ``adapters`` and
``policies``; it never imports the daemon, the API or the CLI.
"""
