"""Package boundaries: the car's code never needs hil, training or torch, nor the wall clock."""

from __future__ import annotations

import ast
import subprocess
import sys

from conftest import REPO

FORBIDDEN = ("hil", "training", "torch", "gymnasium")


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_edge_imports_neither_hil_nor_training_nor_torch():
    offenders = [(p.name, m) for p in (REPO / "edge").rglob("*.py") for m in _imports(p) if m in FORBIDDEN]
    assert offenders == []


def test_hil_does_not_import_training():
    offenders = [(p.name, m) for p in (REPO / "hil").rglob("*.py") for m in _imports(p) if m == "training"]
    assert offenders == []


def test_edge_never_reads_the_wall_clock_for_control():
    hits = [p.name for p in (REPO / "edge").rglob("*.py") if "time.time()" in p.read_text()]
    assert hits == []


def test_edge_imports_without_the_hil_extra():
    """Importing the car's modules must not pull in hil's or training's dependencies."""
    code = (
        "import sys; import edge.cli, edge.profile, edge.detections, edge.pure_pursuit, edge.racing_line;"
        "bad = [m for m in ('hil', 'training', 'torch', 'shapely', 'matplotlib', 'numba') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
