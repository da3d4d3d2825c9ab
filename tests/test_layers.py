"""The layers stay apart: drivers never import their emulators (the robot factory injects
them), the site loader reaches neither the key tools nor the doctor, the benches reach no
CLI, and these modules import the project at their top (issue 20)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

import drivers
from drivers.nxt import NxtRobot
from sim_backend.layout import paper_testbed
from sim_backend.robot import SimRobot
from sim_backend.world import World
from teop_hw.errors import DriverError
from teop_hw.robotfactory import make_driver

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("teop_hw", "drivers", "sim_backend", "tui")
LATE_FREE = ["drivers/*.py", "sim_backend/*.py", "teop_hw/cli.py", "teop_hw/cliargs.py", "teop_hw/bench*.py",
             "teop_hw/config.py", "teop_hw/keys.py", "teop_hw/doctor.py", "teop_hw/gantt.py",
             "teop_hw/robot*.py", "teop_hw/security_spec.py", "teop_hw/findings.py", "tui/console.py"]


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(module imported, inside a function) for each project import of ``path``, TYPE_CHECKING ones left out."""
    here = _module(path).split(".")
    pkg = here if path.name == "__init__.py" else here[:-1]
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, inside: bool) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        out.extend((n, inside) for n in names if n.split(".")[0] in PACKAGES)
        inside = inside or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        for child in ast.iter_child_nodes(node):
            visit(child, inside)

    visit(ast.parse(path.read_text(encoding="utf-8")), False)
    return out


@functools.cache
def _graph() -> dict[str, frozenset[str]]:
    files = [f for p in PACKAGES for f in (ROOT / p).rglob("*.py")]
    mods = {_module(f): f for f in files}
    return {m: frozenset(t for t, _ in _imports(f) if t in mods and t != m) for m, f in mods.items()}


def _reach(graph: dict[str, frozenset[str]], start: str) -> set[str]:
    seen: set[str] = set()
    todo = [start]
    while todo:
        for t in graph.get(todo.pop(), ()):
            if t not in seen:
                seen.add(t)
                todo.append(t)
    return seen


def test_drivers_never_import_the_emulators():
    graph = _graph()
    for mod in (m for m in graph if m.split(".")[0] == "drivers"):
        assert not {t for t in _reach(graph, mod) if t.startswith("sim_backend")}, mod


def test_the_site_loader_reaches_neither_the_key_tools_nor_the_doctor():
    reached = _reach(_graph(), "teop_hw.config")
    assert "teop_hw.keys" not in reached and "teop_hw.doctor" not in reached


def test_the_benches_reach_no_cli():
    graph = _graph()
    for mod in (m for m in graph if m.startswith("teop_hw.bench")):
        assert "teop_hw.cli" not in _reach(graph, mod), mod


@pytest.mark.parametrize("pattern", LATE_FREE)
def test_project_imports_are_at_the_top(pattern):
    late = [(f.relative_to(ROOT), name) for f in sorted(ROOT.glob(pattern)) for name, inside in _imports(f) if inside]
    assert not late, late


def test_the_factory_injects_the_emulator_and_builds_sim_robots():
    world = World(paper_testbed(), seed=1)
    robot = make_driver("nxt", "R1", {"emulate": True, "slot": 1}, world=world)
    assert isinstance(robot, NxtRobot) and robot.emulator is not None
    assert isinstance(make_driver("sim", "R1", {"slot": 1}, world=world), SimRobot)
    with pytest.raises(ValueError, match="robotfactory"):  # the drivers package builds no world robot
        drivers.make_driver("sim", "R1", {"slot": 1}, world=world)


async def test_a_driver_given_no_emulator_says_so_in_one_line():
    world = World(paper_testbed(), seed=1)
    robot = drivers.make_driver("nxt", "R1", {"emulate": True, "slot": 1, "call_timeout_s": 0.5}, world=world)
    with pytest.raises(DriverError, match="no emulated device") as err:
        await robot.connect()
    assert "\n" not in str(err.value)
