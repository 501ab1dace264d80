"""The stages import downwards only, evaluation has no import circle, and no module of coff/ is too long.

Every import is read from the source (module level and inside functions alike), so a lazy import
cannot hide a circle.  The few imports that still go up a stage are listed with their reason.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

COFF = Path(__file__).resolve().parents[2] / "coff"
# The journey of the data: a stage may import itself and the stages before it.
STAGES = ("geometry", "data", "sim", "channel", "model", "fusion", "train", "eval", "v2v")
UPWARD = {  # (module, imported) -> why it is still there
    ("fusion/commands.py", "coff.eval.predictions"): "grid_record, the prediction file's grid fields",
    ("train/loop.py", "coff.eval.metrics"): "validation scores as coff eval does",
    ("eval/bandwidth.py", "coff.v2v"): "the size of a real signed V2V message, when coff.v2v is present",
    ("eval/encoding.py", "coff.v2v"): "coff eval --message fuses what a receiver decodes from real messages",
    ("eval/commands.py", "coff.v2v"): "--message names a coff.v2v.share.MessageConfig spec, --link-* a LinkModel",
    ("eval/received.py", "coff.v2v.link"): "with a link model, the real messages that make the deadline are fused",
}
MAX_LINES = 600


def imports_of(path: Path) -> set[str]:
    """Every ``coff.*`` module ``path`` imports, at any depth of its code."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("coff"):
            out.add(node.module)
            if node.module in ("coff.eval", "coff.geometry", "coff.data", "coff.fusion"):
                out.update(f"{node.module}.{a.name}" for a in node.names)  # from coff.eval import metrics
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("coff"))
    return out


def _stage(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in STAGES else None


def test_no_stage_imports_a_later_one():
    upward = []
    for path in sorted(COFF.rglob("*.py")):
        rel = path.relative_to(COFF).as_posix()
        own = rel.split("/")[0]
        if own not in STAGES:
            continue
        for module in imports_of(path):
            stage = _stage(module)
            if stage and STAGES.index(stage) > STAGES.index(own) \
                    and not any(rel == m and module.startswith(t) for m, t in UPWARD):
                upward.append(f"{rel} imports {module}")
    assert not upward, upward


def test_evaluation_has_no_import_circle():
    graph = {p.stem: {m.split(".")[2] for m in imports_of(p) if m.startswith("coff.eval.")}
             for p in (COFF / "eval").glob("*.py")}
    done, path = set(), []

    def visit(node: str) -> None:
        if node in path:
            pytest.fail("import circle: " + " -> ".join(path[path.index(node):] + [node]))
        if node in done or node not in graph:
            return
        path.append(node)
        for child in sorted(graph[node]):
            visit(child)
        path.pop()
        done.add(node)

    for node in sorted(graph):
        visit(node)


def test_no_module_is_too_long():
    long = {p.relative_to(COFF).as_posix(): n for p in COFF.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_detect_keeps_the_detections_eval_scores():
    from coff.eval.records import EvalConfig
    from coff.fusion.commands import CACHE_SCORE_THRESHOLD

    assert CACHE_SCORE_THRESHOLD == EvalConfig().cache_score_threshold
