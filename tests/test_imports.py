"""Imports point one way: ``service`` -> ``adapters`` / ``policies``, ``migrations`` -> ``service``.

An AST walk over every module (function-level imports count): no module under ``policies/`` or
``adapters/`` imports ``service``, ``policies`` and ``adapters`` never import each other, and no
import circle exists between modules.
"""

from __future__ import annotations

import ast
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("service", "adapters", "policies", "migrations")
FORBIDDEN = {("policies", "service"), ("policies", "adapters"), ("adapters", "service"), ("adapters", "policies")}
# Moved out of adapters/ by the adapters half of issue #13 (branch adapt); delete with it.
def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def _imported(node: ast.AST, mod: str, path: Path, modules: dict[str, Path]) -> list[str]:
    """The project modules (or packages) an import statement names."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:  # relative: resolve against this module's package
        base = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    subs = [f"{target}.{a.name}" for a in node.names]
    found = [s for s in subs if s in modules]  # `from pkg import module`
    return found if len(found) == len(subs) else found + [target]


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    modules = _modules()
    edges: dict[str, set[str]] = {m: set() for m in modules}
    bad: list[str] = []
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            for name in _imported(node, mod, path, modules):
                arrow = (mod.split(".")[0], name.split(".")[0])
                if arrow in FORBIDDEN:
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {arrow[0]} -> {name}")
                if name in modules and name != mod:
                    edges[mod].add(name)
    return edges, bad


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_imports_point_one_way():
    _, bad = _graph()
    assert bad == [], "forbidden imports:\n" + "\n".join(bad)


def test_no_import_circles():
    circles = _circles(_graph()[0])
    assert circles == [], "import circles:\n" + "\n".join(" <-> ".join(c) for c in circles)


def test_the_walk_sees_what_it_must():
    """The walk is not vacuous: it finds the modules and the service's arrows into the other layers."""
    edges, _ = _graph()
    assert {"service.loop", "policies.guard", "adapters.base"} <= set(edges)
    assert "policies.guard" in edges["service.loop"] and "adapters.base" in edges["service.loop"]
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_adapters_required_zone_points_are_the_ticks():
    # adapters may not import policies, so the list is written twice: held equal here.
    from adapters.base import ZONE_READING_PLAUSIBLE, ZONE_READING_REQUIRED
    from policies.features import READING_FIELDS

    assert ZONE_READING_REQUIRED == READING_FIELDS
    assert set(ZONE_READING_PLAUSIBLE) <= set(READING_FIELDS)
