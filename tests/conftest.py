"""Shared fixtures: a real PostgreSQL database per test session, the example site, stores; and the one rule
for tests that need a tool outside Python's reach (a Debian binary, a test dependency): outside CI its absence
skips, under ``CI=true`` it fails, so CI never passes green with a part of the suite silently left out."""

from __future__ import annotations

import importlib
import os
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLE_SITE = REPO / "sites" / "medium-office-chicago.toml"
PG_ADMIN_URL = os.environ.get("REGULA_TEST_PG_ADMIN_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def in_ci() -> bool:
    """``CI=true`` (or 1/yes), as CI services and ``.ci/run`` set it."""
    return os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}


def missing_tool(reason: str, *, allow_module_level: bool = False):
    """A tool a test needs is absent: skip here, fail under CI (never returns)."""
    if in_ci():
        pytest.fail(f"CI=true and a required tool is missing: {reason}", pytrace=False)
    pytest.skip(reason, allow_module_level=allow_module_level)


def require_module(name: str, hint: str | None = None, *, allow_module_level: bool = True) -> ModuleType:
    """``pytest.importorskip`` with the CI rule: the module, or a skip (a failure under CI)."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        missing_tool(f"the Python module {name!r} is not installed ({hint or exc})",
                     allow_module_level=allow_module_level)


def require_executable(*names: str, hint: str, allow_module_level: bool = False) -> str:
    """The path of the first of ``names`` on PATH, or a skip (a failure under CI)."""
    for n in names:
        if path := shutil.which(n):
            return path
    missing_tool(f"{' / '.join(names)} not installed ({hint})", allow_module_level=allow_module_level)


def pytest_configure(config):
    config.addinivalue_line("markers", "needs_tool(*names, hint=...): executables the test needs on PATH "
                                       "(skipped when absent, failed under CI=true)")


def pytest_runtest_setup(item):
    for mark in item.iter_markers("needs_tool"):
        require_executable(*mark.args, hint=mark.kwargs.get("hint", "see the test module"))


@contextmanager
def fresh_pg_database(prefix: str = "regula_test"):
    """The URL of a new, empty PostgreSQL database (a skip, or a failure under CI, when the server
    is not reachable); dropped afterwards, its connections ended first."""
    from sqlalchemy import create_engine, text

    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    try:
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # noqa: BLE001
        missing_tool(f"PostgreSQL not reachable at {PG_ADMIN_URL}: {exc}")
    try:
        yield PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with admin.connect() as c:
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'"))
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()


@pytest.fixture(scope="session")
def pg_server_url():
    """A fresh PostgreSQL database for this test session (dropped afterwards)."""
    with fresh_pg_database() as url:
        yield url


@pytest.fixture
def pg_url(pg_server_url):
    """The session's PostgreSQL database with a clean, empty schema."""
    from sqlalchemy import create_engine, text

    eng = create_engine(pg_server_url, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(text("DROP SCHEMA public CASCADE"))
        c.execute(text("CREATE SCHEMA public"))
    eng.dispose()
    return pg_server_url


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """Each store test runs on both backends."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'regula.db'}"
    return request.getfixturevalue("pg_url")


@pytest.fixture(scope="session")
def example_site():
    """The example site as the tests drive it: without its shipped initial policy, so a daemon
    started on it runs its rule (tests/test_initial_policy.py covers the shipped one)."""
    from service.site import load_site

    site = load_site(EXAMPLE_SITE)
    return site.model_copy(update={"site": site.site.model_copy(update={"initial_policy": None})})


def short_site(site, days: int = 1, **options):
    """The example site with a shorter run period (and other adapter options)."""
    from adapters.factory import with_adapter_options

    return with_adapter_options(site, days=days, **options)
