"""Shared fixtures: small sites built in code, and the real-hardware opt-in."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

from teop_hw.config import site_from_dict
from teop_hw.memory_transport import MemoryNetwork
from teop_hw.model import Site
from teop_hw.runner import SiteRun

# The same examples every run (the suite must not pass or fail by luck); `--hypothesis-profile
# explore` draws new ones, as to look for bugs.
settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore")
settings.load_profile("ci")

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-hardware", action="store_true", default=False,
                     help="run tests that need a real robot attached")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    hardware = pytest.mark.skip(reason="needs real hardware: pass --run-hardware")
    # The issues' full lengths (a 20 s freeze, two minutes idle): make test keeps one length of each.
    full = pytest.mark.skip(reason="a full-length variant: TEOP_FULL_LENGTH=1 runs it")
    for item in items:
        if "hardware" in item.keywords and not config.getoption("--run-hardware"):
            item.add_marker(hardware)
        if "full_length" in item.keywords and not os.environ.get("TEOP_FULL_LENGTH"):
            item.add_marker(full)


def chain_site(*, robots: int = 2, jobs: int = 2, tasks: int = 3, seconds: float = 0.05,
               relays: int = 1, extra: dict[str, Any] | None = None, physical: bool = True) -> Site:
    """Robots and relays on a ring; tasks T1..Tn on resources psi1..psin; jobs J1..Jm
    (``physical=False``: the psi are data locks, given back when their robot is lost)."""
    ring = [f"R{i}" for i in range(1, robots + 1)] + [f"X{i}" for i in range(1, relays + 1)]
    nodes = []
    for i, nid in enumerate(ring):
        node: dict[str, Any] = {"id": nid, "kind": "robot" if nid[0] == "R" else "relay",
                                "neighbours": [ring[(i + 1) % len(ring)]]}
        if nid[0] == "R":
            node["driver"] = "timed"
            node["options"] = {"data_size": 200}
        nodes.append(node)
    data: dict[str, Any] = {
        "site": {"name": "t"},
        "distributor": {"neighbours": [ring[0]]},
        "resources": [{"id": f"psi{i}", "physical": physical} for i in range(1, tasks + 1)],
        "tasks": [{"id": f"T{i}", "resources": [f"psi{i}"], "duration_s": seconds,
                   "program": [{"op": "sort"}]} for i in range(1, tasks + 1)],
        "nodes": nodes,
        "jobs": [{"id": f"J{j}", "sequences": [[f"T{i}" for i in range(1, tasks + 1)]]}
                 for j in range(1, jobs + 1)],
    }
    # These small rings test the paper's walk (roaming, back-off, hop filters): conscientious
    # unless a test asks for another policy.
    data["migration"] = {"policy": "conscientious"}
    for key, value in (extra or {}).items():
        data[key] = {**data["migration"], **value} if key == "migration" else value
    return site_from_dict(data, "<test site>")


def kinds(records: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [r for r in records if r["kind"] == kind]


def memory_run(site: Site, **kw: Any) -> SiteRun:
    """A :class:`SiteRun` on an in-memory wire (no router): for tests of what the job book,
    the distributor and the hosts decide, not of how Zenoh carries it."""
    return SiteRun(site, network=MemoryNetwork(seed=0), **kw)
