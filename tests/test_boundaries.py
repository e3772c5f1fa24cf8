"""Service boundaries, from the import graph (an AST walk of every module under services/, imports inside
functions included): a product service imports only schemas, the runtime, common, the recorder's file format
and its own package (and its libraries); the runtime and common stay below the services; nothing imports tests/.

The simulator, the benchmarks, the CLI, the offline pipeline, the viewers and the exporters may compose the
services (they sit above them).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SERVICES = Path(__file__).resolve().parents[1] / "services"
PRODUCT = ("gateway", "ins", "lidar", "estimator", "slam", "planner", "control")
ALLOWED: dict[str, set[str]] = {
    **{p: {p, "runtime", "common", "recorder"} for p in PRODUCT},
    "runtime": {"runtime", "common"},
    "common": {"common"},
    "recorder": {"recorder", "runtime", "common"},
}
# the warm spare is the process `fsd service NAME` would be: it re-enters the CLI for its one-line errors
EXEMPT = {("services/runtime/standby.py", "cli")}


def _imports(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return out


def _package(path: Path) -> str:
    rel = path.relative_to(SERVICES)
    return rel.parts[0] if len(rel.parts) > 1 else ""


MODULES = sorted(SERVICES.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(SERVICES.parent)))
def test_imports_stay_inside_the_boundaries(path: Path) -> None:
    pkg, rel = _package(path), str(path.relative_to(SERVICES.parent))
    bad = []
    for name in _imports(path):
        parts = name.split(".")
        outside = (parts[0] == "services" and len(parts) > 1 and pkg in ALLOWED and parts[1] not in ALLOWED[pkg]
                   and (rel, parts[1]) not in EXEMPT)
        if parts[0] == "tests" or outside:
            bad.append(name)
    assert bad == [], f"{rel} ({pkg}) may import only {sorted(ALLOWED.get(pkg, {'anything but tests'}))}"


def test_the_check_sees_a_forbidden_import(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from services.sim.track import Track\n    import tests.conftest\n")
    assert _imports(f) == ["services.sim.track", "tests.conftest"]
