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
        "import sys; import edge.cli, edge.profile, edge.sensors.detections, edge.planning.pure_pursuit, edge.planning.racing_line;"
        "bad = [m for m in ('hil', 'training', 'torch', 'shapely', 'matplotlib', 'numba') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


ROLES = ("can", "sensors", "slam", "planning", "policy", "runtime", "log")


def test_edge_is_in_role_subpackages_each_saying_what_it_holds():
    """edge/ keeps only its face at the top (CLI, errors, profiles); the rest lives by role."""
    top = sorted(p.stem for p in (REPO / "edge").glob("*.py"))
    assert [m for m in top if m not in ("__init__", "__main__", "cli", "errors", "profile")] == []
    subs = sorted(p.parent.name for p in (REPO / "edge").glob("*/__init__.py"))
    assert subs == sorted(ROLES)
    for role in ROLES:
        doc = ast.get_docstring(ast.parse((REPO / "edge" / role / "__init__.py").read_text()))
        assert doc and len(doc) > 80, role


def _calls(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and isinstance(node.func.value, ast.Name):
            yield f"{node.func.value.id}.{node.func.attr}"


def test_only_edge_runtime_opens_sockets():
    """Sessions, sockets and CAN buses are opened in edge/runtime; the rest of the car asks it."""
    opens = {"zenoh.open", "socket.socket", "can.Bus", "can.ThreadSafeBus"}
    offenders = [(str(p.relative_to(REPO)), c) for p in (REPO / "edge").rglob("*.py")
                 if "runtime" not in p.relative_to(REPO / "edge").parts for c in _calls(p) if c in opens]
    assert offenders == []
    # and the check sees them where they are
    assert any(c == "zenoh.open" for p in (REPO / "edge" / "runtime").rglob("*.py") for c in _calls(p))


def test_every_command_is_registered_from_its_packages_cli_module():
    """One CLI convention: each package's commands live in `<package>/cli.py`."""
    import tomllib

    eps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["entry-points"]["coneracer.commands"]
    assert len(eps) >= 10
    assert sorted(name for name, target in eps.items() if target.split(":")[0].split(".")[1:] != ["cli"]) == []
    registrars = [(str(p.relative_to(REPO)), n.name) for pkg in ("edge", "hil", "training") for p in (REPO / pkg).rglob("*.py")
                  for n in ast.parse(p.read_text()).body if isinstance(n, ast.FunctionDef) and n.name.startswith("register_")]
    assert [r for r in registrars if not r[0].endswith("/cli.py")] == []
    assert {f"{p[:-len('/cli.py')].replace('/', '.')}.cli:{n}" for p, n in registrars} == set(eps.values())


def _undocumented(pkg: str, methods: bool):
    for p in sorted((REPO / pkg).rglob("*.py")):
        for node in ast.parse(p.read_text()).body:
            if not isinstance(node, (ast.FunctionDef, ast.ClassDef)) or node.name.startswith("_"):
                continue
            if not ast.get_docstring(node):
                yield f"{p.relative_to(REPO)}:{node.name}"
            if methods and isinstance(node, ast.ClassDef):
                yield from (f"{p.relative_to(REPO)}:{node.name}.{m.name}" for m in node.body
                            if isinstance(m, ast.FunctionDef) and not m.name.startswith("_") and not ast.get_docstring(m))


def test_every_public_name_says_what_it_is():
    """A one-line docstring on every public function and class (and, on the car, public method)."""
    assert list(_undocumented("edge", methods=True)) == []
    assert list(_undocumented("hil", methods=False)) == []
    assert list(_undocumented("training", methods=False)) == []
