"""The README's secured two-PC recipe, run as written across two network namespaces (the
distributor's PC and the robots' PC), with a third namespace on the same network holding no
keys: the jobs finish and check clean; the rogue PC cannot connect, and over plain TCP finds
nobody to talk to."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from teop_hw.checker import check_file

from ..conftest import ROOT
from ..faults.harness import Netns, netns_unavailable
from .test_daemons_tls import JOBS

pytestmark = pytest.mark.slow

SITE = """
[site]
name = "lab"
[security]
mode = "sign"
keys = "/etc/teop/keys"   # each PC: its own key directory (TEOP_KEYS overrides)
tls = true
pcs = { pcj = ["X1"], pc1 = ["R1", "R2"] }
[[resources]]
id = "psi1"
[[resources]]
id = "psi2"
[[tasks]]
id = "T1"
resources = ["psi1"]
duration_s = 0.1
program = [{op = "sort"}]
[[tasks]]
id = "T2"
resources = ["psi2"]
duration_s = 0.1
program = [{op = "sort"}]
[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["R2"]
[[nodes]]
id = "R2"
kind = "robot"
driver = "timed"
neighbours = ["X1"]
[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]
[distributor]
neighbours = ["X1"]
"""


def test_the_secured_two_pc_recipe_across_network_namespaces(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    (tmp_path / "site.toml").write_text(SITE)
    (tmp_path / "jobs.toml").write_text(JOBS)
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))

    def teop(*args: str, keys: str | None = None, ns: str | None = None) -> list[str]:
        pre = ["ip", "netns", "exec", net.ns[ns]] if ns else []
        return [*pre, "env", f"TEOP_KEYS={keys}" if keys else "TEOP_KEYS=", sys.executable, "-m", "teop_hw", *args]

    def run(cmd: list[str], timeout: float = 60) -> subprocess.CompletedProcess[str]:
        return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout)

    # once, on the admin PC
    for cmd in (["keys", "init", "keys", "--site", "site.toml"], ["keys", "issue", "pcj", "--dir", "keys", "--nodes", "X1"],
                ["keys", "issue", "pc1", "--dir", "keys", "--nodes", "R1,R2"],
                ["keys", "issue", "operator", "--dir", "keys", "--role", "operator"]):
        done = run(teop(*cmd))
        assert done.returncode == 0, done.stderr
    net = Netns(["jdist", "pc1", "rogue"]).setup()
    procs: list[subprocess.Popen] = []
    try:
        ep = f"tls/{net.addr['jdist']}:7447"

        def start(cmd: list[str], name: str) -> subprocess.Popen:
            err = (tmp_path / f"{name}.stderr").open("wb")
            procs.append(subprocess.Popen(cmd, cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=err, start_new_session=True))
            return procs[-1]

        start(teop("jdist", "site.toml", "--listen", "tls/0.0.0.0:7447", "--events", "site.jsonl",
                   keys="keys/jdist", ns="jdist"), "jdist")
        time.sleep(1.5)
        start(teop("host", "site.toml", "--node", "X1", "--connect", "tls/127.0.0.1:7447", keys="keys/pcj",
                   ns="jdist"), "host-x1")
        start(teop("host", "site.toml", "--node", "R1", "--node", "R2", "--connect", ep, keys="keys/pc1",
                   ns="pc1"), "host-pc1")
        time.sleep(2.0)
        submit = run(teop("submit", "jobs.toml", "--site", "site.toml", "--connect", ep, "--wait", "--timeout", "60",
                          keys="keys/operator", ns="pc1"), timeout=90)
        assert submit.returncode == 0, submit.stdout + submit.stderr
        # The rogue PC on the same network, without keys: no TLS session, and no plain TCP listener.
        plain = tmp_path / "plain.toml"
        plain.write_text(SITE.split("[security]")[0] + SITE.split("pcs = { pcj = [\"X1\"], pc1 = [\"R1\", \"R2\"] }")[1])
        for target in (ep, f"tcp/{net.addr['jdist']}:7447"):
            rogue = run(teop("cancel", "order-1", "--site", str(plain), "--connect", target, ns="rogue"))
            assert rogue.returncode != 0 and "Traceback" not in rogue.stderr, rogue.stderr
        doctor = run(teop("doctor", "--keys", "keys/pc1"))
        assert "pc1: signing key matches its credential" in doctor.stdout, doctor.stdout
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(2)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        net.teardown()
    events = Path(tmp_path / "site.jsonl")
    records = [json.loads(line) for line in events.read_text().splitlines()]
    assert sorted(r["job"] for r in records if r["kind"] == "job_done") == ["order-1", "order-2", "order-3"]
    assert not [r for r in records if r["kind"] == "message_rejected"]
    report = check_file(events)
    assert report.ok, report.violations
