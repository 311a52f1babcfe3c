"""The tree shows the design: no import circle, and every import points down the layers.

docs/architecture.md has the table this test enforces. Every import counts (top level, inside
functions, under TYPE_CHECKING): a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cubelog"

BASE = {"cubelog.errors", "cubelog.jit", "cubelog.schema", "cubelog.table", "cubelog.version"}
"""Leaf modules every layer may import."""

ALLOWED: dict[str, set[str]] = {
    "parsers": set(),
    "model": set(),
    "vehicle": {"model"},
    "log": {"parsers", "vehicle", "model"},
    "sim": {"model", "vehicle", "parsers", "log"},
    "replay": {"log", "model", "vehicle", "parsers"},
    "compare": {"replay", "sim", "log", "model", "vehicle", "parsers"},
    "reports": {"compare", "replay", "log", "model", "vehicle", "parsers", "sim"},
    "batch": {"compare", "replay", "reports", "sim", "log", "model", "vehicle", "parsers"},
}
"""Layer -> the layers below it that it may import (docs/architecture.md). The top (the
package's ``__init__``, ``api``, ``cli``, ``memtune``, ``precompile``) may import anything."""

TOP = {"cubelog", "cubelog.api", "cubelog.cli", "cubelog.memtune", "cubelog.precompile"}


def _modules() -> dict[str, Path]:
    mods = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = path
    return mods


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from pkg import sub`` names ``pkg.sub``)."""
    edges: dict[str, set[str]] = defaultdict(set)
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in mods]
                targets = subs if len(subs) == len(node.names) else [mod, *subs]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            edges[name].update(t for t in targets if t in mods and t != name)
    return edges


def _layer(module: str) -> str | None:
    if module in TOP or module.startswith("cubelog.cli."):
        return "top"
    if module in BASE:
        return "base"
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ALLOWED else None


def _cycles(edges: dict[str, set[str]], nodes: list[str]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(sorted(edges.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            advanced = False
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                    advanced = True
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            if advanced:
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


def test_every_module_belongs_to_a_layer() -> None:
    unplaced = sorted(m for m in _modules() if _layer(m) is None)
    assert not unplaced, f"modules outside the architecture table: {unplaced}"


def test_no_import_circle() -> None:
    mods = _modules()
    cycles = _cycles(_imports(mods), sorted(mods))
    assert not cycles, "import circles: " + "; ".join(" <-> ".join(c) for c in cycles)


def _bad_edges(edges: dict[str, set[str]]) -> list[str]:
    """The imports the layer table does not allow."""
    bad = []
    for src, targets in sorted(edges.items()):
        ls = _layer(src)
        for dst in sorted(targets):
            ld = _layer(dst)
            if ls == "top" or ld == "base" or ls == ld:
                continue
            if ls == "base" or ld == "top" or ld not in ALLOWED.get(ls or "", set()):
                bad.append(f"{src} -> {dst}")
    return bad


def test_imports_point_down_the_layers() -> None:
    bad = _bad_edges(_imports(_modules()))
    assert not bad, "imports the architecture table does not allow: " + ", ".join(bad)


def test_the_check_sees_a_circle_and_an_upward_import() -> None:
    """The checks themselves can fail: a made-up circle and an upward import are caught."""
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(edges, ["a", "b", "c", "d"]) == [["a", "b", "c"]]
    upward = {
        "cubelog.parsers.mcap": {"cubelog.replay.run", "cubelog.errors"},
        "cubelog.replay.run": {"cubelog.log.flightlog"},
        "cubelog.model.esc": {"cubelog"},
    }
    assert _bad_edges(upward) == [
        "cubelog.model.esc -> cubelog",
        "cubelog.parsers.mcap -> cubelog.replay.run",
    ]


MAX_LINES = 600
"""About the most a reader takes in at one sitting; a longer module says why in its docstring,
in a sentence starting "Long because"."""


def test_modules_stay_readable() -> None:
    long = []
    for name, path in sorted(_modules().items()):
        text = path.read_text()
        doc = ast.get_docstring(ast.parse(text)) or ""
        if len(text.splitlines()) > MAX_LINES and "Long because" not in doc:
            long.append(f"{name} ({len(text.splitlines())} lines)")
    assert not long, f"modules over {MAX_LINES} lines without a stated reason: {long}"
