"""``python -m service.cli_bacnet bms-sim ...``: kept as an entry point (scripts and tests spawn it);
the commands live in :mod:`service.cli.bacnet`."""

if __name__ == "__main__":  # pragma: no cover
    import runpy

    runpy.run_module("service.cli.bacnet", run_name="__main__", alter_sys=True)
