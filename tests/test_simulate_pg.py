"""`regula simulate` on a real PostgreSQL: one transition per zone per tick, and a run killed
with SIGKILL mid-way resumes with no gap and no duplicate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from datetime import timedelta

from sqlalchemy import create_engine, func, select

from service.store.models import Site, Tick, Transition
from tests.conftest import REPO


def regula(args, env, **kw):
    return subprocess.Popen([sys.executable, "-m", "service.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_kill_and_resume_on_postgres(pg_url, tmp_path):
    db_url = pg_url
    env = {**os.environ, "REGULA_DATABASE_URL": db_url, "REGULA_DATA_DIR": str(tmp_path)}
    common = ["simulate", "--days", "1", "--controller", "rbc", "--comfort", "iso", "--seed", "3"]

    # An uninterrupted reference run under another name.
    ref = regula([*common, "--run-name", "reference", "--json", str(tmp_path / "ref.json")], env)
    out, err = ref.communicate(timeout=300)
    assert ref.returncode == 0, err

    # The same run, killed with SIGKILL after some ticks are stored, then started again.
    engine = create_engine(db_url)
    p = regula([*common, "--run-name", "killed"], env, start_new_session=True)
    deadline = time.time() + 120
    stored = 0
    while time.time() < deadline:
        with engine.connect() as c:
            sid = c.scalar(select(Site.id).where(Site.name == "killed"))
            stored = c.scalar(select(func.count()).select_from(Tick).where(Tick.site_id == sid)) if sid else 0
        if stored >= 40:
            break
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert 40 <= stored < 160
    again = regula([*common, "--run-name", "killed", "--json", str(tmp_path / "killed.json")], env)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err

    resumed, reference = json.loads((tmp_path / "killed.json").read_text()), json.loads((tmp_path / "ref.json").read_text())
    assert resumed["resumed_ticks"] >= 40
    assert resumed["ticks"] == reference["ticks"] == 160
    assert resumed["energy_kwh"] == reference["energy_kwh"]  # the same trajectory, no gap

    with engine.connect() as c:
        for name in ("reference", "killed"):
            sid = c.scalar(select(Site.id).where(Site.name == name))
            times = list(c.scalars(select(Tick.tick_time).where(Tick.site_id == sid).order_by(Tick.tick_time)))
            assert len(times) == 160
            assert all(b - a == timedelta(minutes=9) for a, b in zip(times, times[1:]))
            n = c.scalar(select(func.count()).select_from(Transition).where(Transition.site_id == sid))
            distinct = c.scalar(select(func.count()).select_from(
                select(Transition.zone_id, Transition.tick_time).where(Transition.site_id == sid).distinct().subquery()))
            assert n == distinct == 15 * 159  # one per zone per tick after the first
    engine.dispose()
