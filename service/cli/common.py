"""What every ``regula`` subcommand shares: settings, the error exit, JSON output, progress bars.

Subcommand modules import from here (never from :mod:`service.cli.main`), so the command line
has no import circle.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from service.settings import Settings
from service.site import SiteFileError, load_site

console = Console(stderr=True)


def _settings(site_file: Optional[Path]) -> Settings:
    s = Settings()
    if site_file is not None:
        s.site_file = site_file
    return s


def fail(message: str, code: int = 2) -> None:
    """Print an error (no markup: messages carry brackets) and exit."""
    console.print(message, style="red", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def print_json(obj, json_out: Optional[Path] = None, *, sort_keys: bool = False) -> None:
    """Print a report as JSON and, with ``--json FILE``, write it there too."""
    text = json.dumps(obj, indent=2, sort_keys=sort_keys, default=str)
    print(text)
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(text + "\n")


def _load_site_or_exit(path: Path):
    try:
        return load_site(path)
    except SiteFileError as exc:
        fail(str(exc))


def progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console)
