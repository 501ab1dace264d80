"""The whole of coff/ imports downwards only, has no import circle, and no module is too long.

Every import of every module is read from the source: at module level, inside functions and under
``if TYPE_CHECKING:`` alike, so a lazy import cannot hide a circle or a climb.  There is no list of
exceptions: what two stages share (a type, a constant) lives in the lower one.

The stage order is the one the imports follow (lowest first).  ``v2v`` (the wire) sits below
``eval``, whose byte counts and ``--message`` runs use real messages; ``train`` sits above ``eval``,
whose metrics it validates with (nothing in ``eval`` imports ``train``).  ``coff/__init__.py`` is
below every stage and ``coff/cli.py`` above them all.
"""
from __future__ import annotations

import ast
from pathlib import Path

COFF = Path(__file__).resolve().parents[2] / "coff"
STAGES = ("geometry", "data", "sim", "channel", "model", "fusion", "v2v", "eval", "train")
TOP = "cli"  # coff/cli.py gathers each stage's commands.py
MAX_LINES = 600


def module_name(root: Path, path: Path) -> str:
    """``coff/v2v/link.py`` -> ``coff.v2v.link``; a package's ``__init__.py`` -> the package."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def module_graph(root: Path) -> dict[str, set[str]]:
    """Every module under ``root`` -> the modules under ``root`` it imports, at any depth of its code.

    ``from a.b import c`` counts as an import of ``a.b.c`` when that is a module, else of ``a.b``;
    relative imports are resolved against the importing module's package.
    """
    paths = {module_name(root, p): p for p in sorted(root.rglob("*.py"))}
    top = root.name
    graph = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in paths]
                found.update(subs)
                if len(subs) < len(node.names):
                    found.add(target)
        graph[name] = {m for m in found if (m == top or m.startswith(top + ".")) and m in paths and m != name}
    return graph


def rank(module: str) -> int:
    """Where ``module`` stands: -1 for the package root, a stage's index, or above every stage for cli."""
    parts = module.split(".")
    if len(parts) == 1:
        return -1
    if parts[1] == TOP:
        return len(STAGES)
    if parts[1] not in STAGES:
        raise AssertionError(f"{module} belongs to no stage: add its folder to STAGES in its place")
    return STAGES.index(parts[1])


def climbing_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import from a lower stage into a higher one, as ``'a imports b'``."""
    return [f"{m} imports {t}" for m in sorted(graph) for t in sorted(graph[m]) if rank(t) > rank(m)]


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle through each strongly connected group of modules (Tarjan), e.g. ``[a, b, a]``."""
    index, low, stack, on_stack, groups = {}, {}, [], set(), []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for child in sorted(graph.get(node, ())):
            if child not in index:
                connect(child)
                low[node] = min(low[node], low[child])
            elif child in on_stack:
                low[node] = min(low[node], index[child])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(set(group))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return [_circle_in(group, graph) for group in groups]


def _circle_in(group: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest circle from the group's first module back to itself, through the group only."""
    start = min(group)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & group):
                if child == start:
                    return paths[node] + [start]
                if child not in paths:
                    paths[child] = paths[node] + [child]
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no circle in {group}")  # unreachable for a strongly connected group


def test_no_stage_imports_a_later_one():
    climbs = climbing_imports(module_graph(COFF))
    assert not climbs, "imports that climb to a later stage (move what they share down):\n" + "\n".join(climbs)


def test_no_import_circle_in_the_package():
    circles = import_circles(module_graph(COFF))
    assert not circles, "import circles:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_every_module_is_read(tmp_path):
    graph = module_graph(COFF)
    assert {"coff.cli", "coff.v2v.link", "coff.eval.metrics", "coff.geometry"} <= set(graph)
    assert "coff.v2v.received" in graph["coff.v2v.link"]  # a module-level import
    assert "coff.v2v.message" in graph["coff.eval.bandwidth"]  # `from coff.v2v import message` in a function


def _package(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / "coff" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for folder in [root / "coff", *(p for p in (root / "coff").rglob("*") if p.is_dir())]:
        (folder / "__init__.py").touch()
    return root / "coff"


def test_the_checker_finds_a_circle_and_a_climb(tmp_path):
    pkg = _package(tmp_path, {
        "geometry/a.py": "def f():\n    from coff.fusion import warp  # lazy, and it climbs\n",
        "fusion/warp.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from coff.fusion.base import B\n",
        "fusion/base.py": "from . import warp\nfrom coff.geometry.a import f\n",
        "eval/x.py": "import coff.fusion.base\nfrom coff.geometry import a\n",
        "cli.py": "from coff.eval import x\n",
    })
    graph = module_graph(pkg)
    assert graph["coff.fusion.base"] == {"coff.fusion.warp", "coff.geometry.a"}  # relative import resolved
    assert graph["coff.eval.x"] == {"coff.fusion.base", "coff.geometry.a"}
    assert climbing_imports(graph) == ["coff.geometry.a imports coff.fusion.warp"]
    circles = import_circles(graph)
    assert circles == [["coff.fusion.base", "coff.fusion.warp", "coff.fusion.base"]]  # the shortest one of the group


def test_the_checker_passes_a_clean_package(tmp_path):
    pkg = _package(tmp_path, {
        "geometry/a.py": "X = 1\n",
        "v2v/w.py": "from coff.geometry.a import X\n",
        "eval/b.py": "def g():\n    from coff.v2v import w\n",
        "train/t.py": "from coff.eval.b import g\n",
        "cli.py": "import coff.train.t\n",
    })
    graph = module_graph(pkg)
    assert climbing_imports(graph) == [] and import_circles(graph) == []


def test_no_module_is_too_long():
    long = {p.relative_to(COFF).as_posix(): n for p in COFF.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_detect_keeps_the_detections_eval_scores():
    from coff.eval.records import EvalConfig
    from coff.fusion.commands import CACHE_SCORE_THRESHOLD

    assert CACHE_SCORE_THRESHOLD == EvalConfig().cache_score_threshold
