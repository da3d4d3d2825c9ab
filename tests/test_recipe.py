"""The README's "Several PCs" recipe, run as written: one process per command, on loopback.

Also its two failure modes a lab meets on the first day: a node nobody hosts (submit says
which, within its timeout) and no J_Dist at all (submit says so at once)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import time
from pathlib import Path
from typing import Iterator

import pytest

from tests import waits
from tests.faults.harness import free_port
from tests.faults.harness import teop_argv as teop

ROOT = Path(__file__).resolve().parents[1]
SITE = str(ROOT / "configs" / "paper-warehouse-timed.toml")
JOBS = str(ROOT / "configs" / "jobs-sample.toml")

pytestmark = pytest.mark.slow
# The recipe's commands, with the robots' clock sped up for CI (run by hand without it: same result).
SCALE = ("--time-scale", "0.2")
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}  # the processes run this tree, whatever cwd they have


@contextlib.contextmanager
def daemons(tmp: Path, port: int, hosts: list[list[str]]) -> Iterator[Path]:
    """``teop jdist`` and one ``teop host`` per node group, as the recipe starts them."""
    events = tmp / "site.jsonl"
    procs = []
    try:
        procs.append(subprocess.Popen(teop("jdist", SITE, "--listen", f"tcp/127.0.0.1:{port}", "--events",
                                           str(events)), stdout=open(tmp / "jdist.out", "w"),
                                      stderr=subprocess.STDOUT, cwd=tmp, env=ENV))
        waits.started(procs[-1], f"tcp/127.0.0.1:{port}", 30.0, "teop jdist")
        for nodes in hosts:
            argv = teop("host", SITE, *[a for n in nodes for a in ("--node", n)],
                        "--connect", f"tcp/127.0.0.1:{port}", *SCALE)
            procs.append(subprocess.Popen(argv, stdout=open(tmp / f"host-{nodes[0]}.out", "w"),
                                          stderr=subprocess.STDOUT, cwd=tmp, env=ENV))
        # every daemon says what it serves once it is up
        waits.until_sync(lambda: all("hosting" in (tmp / f"host-{n[0]}.out").read_text() for n in hosts), 30.0,
                         "every host hosting", every=0.2)
        yield events
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)  # a J_Dist whose agents cannot come home would wait 30 s for them
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def submit(port: int, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(teop("submit", JOBS, "--site", SITE, "--connect", f"tcp/127.0.0.1:{port}",
                               "--wait", "--timeout", str(timeout_s)),
                          capture_output=True, text=True, timeout=timeout_s + 30, env=ENV)


def test_recipe_as_written(tmp_path: Path) -> None:
    port = free_port()
    hosts = [["gateway", "rack_node", "packing_node"], ["R1"], ["R2"], ["R3"], ["R4"]]
    with daemons(tmp_path, port, hosts) as events:
        out = submit(port, 120)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "accepted:" in out.stdout and "all 4 jobs done" in out.stdout
    said = [line for line in (tmp_path / "jdist.out").read_text().splitlines() if "nodes hosted" in line]
    assert said and said[-1] == "jdist: all 7 nodes hosted", said  # whatever it said while hosts came up
    chk = subprocess.run(teop("check", str(events)), capture_output=True, text=True, timeout=60, env=ENV)
    assert chk.returncode == 0, chk.stdout + chk.stderr


def test_unhosted_nodes_are_named(tmp_path: Path) -> None:
    port = free_port()
    with daemons(tmp_path, port, [["R1"]]):
        t0 = time.monotonic()
        out = submit(port, 15)
        took = time.monotonic() - t0
    assert out.returncode == 1
    assert "waiting:" in out.stdout and "nobody hosts" in out.stdout, out.stdout
    for node in ("gateway", "rack_node", "packing_node", "R2"):
        assert node in out.stdout.split("nobody hosts", 1)[1]
    assert "timed out after 15 s" in out.stdout and took < 15 + 10, (took, out.stdout)
    assert "nobody hosts" in (tmp_path / "jdist.out").read_text()
    assert "Traceback" not in out.stderr


def test_no_distributor_is_said_at_once(tmp_path: Path) -> None:
    t0 = time.monotonic()
    out = submit(free_port(), 30)
    assert out.returncode == 1 and time.monotonic() - t0 < 25
    assert "cannot open a Zenoh client session on tcp/127.0.0.1:" in out.stderr and "Traceback" not in out.stderr
    assert "nothing listens there (is `teop jdist`" in out.stderr
    assert out.stderr.strip().count("\n") == 0
