"""What a benchmark JSON records about where its numbers came from (issue #15 item 8): the git
commit, the code version its caches are keyed by, and the comfort model actually used."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The packages a simulation, a dataset or a training runs (bench scripts themselves excluded: editing
# how a figure is summarized does not invalidate the runs behind it).
SIM_CODE = ("adapters", "policies", "service", "bench/datasets.py")


def git_commit() -> dict:
    """``{"commit": HEAD, "dirty": uncommitted changes to tracked files}`` (None where git is absent)."""
    def run(*cmd: str) -> str | None:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    head = run("rev-parse", "HEAD")
    status = run("status", "--porcelain", "--untracked-files=no")
    return {"commit": head, "dirty": bool(status) if status is not None else None}


def commit_label() -> str:
    """HEAD as one string, ``-dirty`` appended when tracked files have uncommitted changes."""
    c = git_commit()
    return "unknown" if c["commit"] is None else c["commit"] + ("-dirty" if c["dirty"] else "")


def code_version(paths=SIM_CODE, exclude: tuple[str, ...] = ()) -> str:
    """A digest of the Python sources under ``paths`` (relative to the repository root): caches keyed
    by it are never reused by code that would compute something else."""
    h = hashlib.sha256()
    files: list[Path] = []
    for p in paths:
        q = ROOT / p
        files += [q] if q.is_file() else sorted(q.rglob("*.py"))
    for f in sorted(set(files)):
        rel = f.relative_to(ROOT).as_posix()
        if "__pycache__" in rel or any(rel.startswith(e) for e in exclude):
            continue
        h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def comfort(kind: str = "gbdt"):
    """(the comfort model the service would load, its identity for a JSON and a cache key)."""
    from policies.comfort_gbdt import load_default_comfort
    from service.settings import Settings

    model_dir = Path(Settings().model_dir)
    model, why = load_default_comfort(model_dir, kind)
    ident: dict = {"requested": kind, "used": getattr(model, "name", type(model).__name__)}
    if why:
        ident["fallback_reason"] = why
        print(f"comfort model: ISO PMV ({why})", file=sys.stderr)
    art = model_dir / "comfort"
    if ident["used"] == "gbdt" and art.is_dir():
        h = hashlib.sha256()
        for f in sorted(art.iterdir()):
            if f.suffix == ".pkl":  # the fitted estimator (model.json also holds its creation time)
                h.update(f.read_bytes())
        ident["artifact_sha256"] = h.hexdigest()[:16]
    return model, ident


def emit(summary: dict, json_path: Path | None) -> str:
    """Print a benchmark's result JSON and, with ``json_path``, write it there (folders made)."""
    import json

    text = json.dumps(summary, indent=2)
    print(text)
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(text + "\n")
    return text
