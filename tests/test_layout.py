"""The layout shows the pipeline: a stage imports only the stages before it (and common/)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mfsgen"
# data-flow order (evaluation consumes the data, after the loaders); runner and cli compose
# everything, so they may import any stage
ORDER = ("common", "onnx", "sources", "images", "depth", "synthesis", "shards", "loaders", "evaluation")


def imported_stages(path: Path) -> set[str]:
    stages = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = (
            [node.module or ""]
            if isinstance(node, ast.ImportFrom)
            else [a.name for a in getattr(node, "names", [])]
            if isinstance(node, ast.Import)
            else []
        )
        for name in names:
            parts = name.split(".")
            if parts[0] == "mfsgen" and len(parts) > 1 and parts[1] in ORDER:
                stages.add(parts[1])
    return stages


def test_no_stage_imports_a_later_stage():
    upward = []
    for stage in ORDER:
        for path in sorted((PACKAGE / stage).rglob("*.py")):
            for other in imported_stages(path):
                if ORDER.index(other) > ORDER.index(stage):
                    upward.append(f"{path.relative_to(PACKAGE)} imports mfsgen.{other}")
    assert not upward, upward


def test_every_stage_folder_is_in_the_order():
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert folders - {"runner"} == set(ORDER), folders


# Functions short enough to read at once (the project's style); ruff caps statements and branches.
MAX_FUNCTION_LINES = 60


def test_no_function_is_longer_than_the_cap():
    long = [
        f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for path in sorted(PACKAGE.rglob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, long
