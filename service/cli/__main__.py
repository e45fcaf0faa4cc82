"""``python -m service.cli``: the ``regula`` command line."""

from service.cli.main import app

app()
