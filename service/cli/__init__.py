"""The ``regula`` command line (typer): one module per group of subcommands, the shared helpers in
:mod:`service.cli.common`, the app in :mod:`service.cli.main`. It may import everything in
``service`` (it is the outermost layer), ``adapters`` and ``policies``; nothing imports it.
"""


def __getattr__(name: str):
    # ``service.cli:app`` (the console script) without importing every subcommand on
    # ``python -m service.cli.<module>``.
    if name == "app":
        from service.cli.main import app

        return app
    raise AttributeError(f"module 'service.cli' has no attribute {name!r}")
