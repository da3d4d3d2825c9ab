"""The daemons as a lab runs them, each with its own key directory from ``teop keys``, over
TLS on loopback: ``teop jdist`` (router), ``teop host`` (the robots' PC) and ``teop submit
--wait`` (an operator); the log checks clean, and a session without keys gets nowhere."""

from __future__ import annotations

import json
import subprocess
import sys

from teop_hw.checker import check_file
from teop_hw.keys import init, issue
from teop_hw.runner import free_port

from .. import waits
from ..conftest import ROOT

SITE = """
[site]
name = "tlslab"
[security]
mode = "sign"
keys = "{keys}"
tls = true
pcs = {{ pc1 = ["R1", "R2", "X1"] }}
[[resources]]
id = "psi1"
[[resources]]
id = "psi2"
[[tasks]]
id = "T1"
resources = ["psi1"]
duration_s = 0.1
program = [{{op = "sort"}}]
[[tasks]]
id = "T2"
resources = ["psi2"]
duration_s = 0.1
program = [{{op = "sort"}}]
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
neighbours = ["R1"]
"""

JOBS = """
[[jobs]]
id = "order"
count = 3
sequences = [["T1", "T2"]]
"""


def _teop(*args: str) -> subprocess.Popen:
    # Nobody reads their output: a pipe left full would block the daemon.
    return waits.teop(*args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_jdist_host_and_submit_over_tls_with_their_own_keys(tmp_path):
    keys = tmp_path / "ca"
    init(keys, "teop/tlslab")
    issue(keys, "pc1", nodes=["R1", "R2", "X1"])
    issue(keys, "operator", roles=["operator"])
    sites = {}
    for pc in ("jdist", "pc1", "operator"):  # each PC's copy of the site file names its own keys
        sites[pc] = tmp_path / f"site-{pc}.toml"
        sites[pc].write_text(SITE.format(keys=keys / pc))
    (tmp_path / "jobs.toml").write_text(JOBS)
    ep = f"tls/127.0.0.1:{free_port()}"
    events = tmp_path / "ev.jsonl"
    with waits.daemons() as procs:
        procs.append(_teop("jdist", str(sites["jdist"]), "--listen", ep, "--events", str(events)))
        waits.started(procs[-1], ep, 30.0, "teop jdist")
        procs.append(_teop("host", str(sites["pc1"]), "--connect", ep, "--node", "R1", "--node", "R2", "--node", "X1"))
        submit = subprocess.run([sys.executable, "-m", "teop_hw", "submit", str(tmp_path / "jobs.toml"),
                                 "--site", str(sites["operator"]), "--connect", ep, "--wait", "--timeout", "40"],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert submit.returncode == 0, submit.stdout + submit.stderr
        # A session without a certificate cannot even connect (one line, exit non-zero).
        plain = tmp_path / "site-plain.toml"
        plain.write_text(SITE.format(keys=keys / "operator").replace('mode = "sign"', 'mode = "off"')
                         .replace('keys = "', '# keys = "').replace("tls = true", "").replace("pcs = ", "# pcs = "))
        rogue = subprocess.run([sys.executable, "-m", "teop_hw", "cancel", "order-1", "--site", str(plain),
                                "--connect", ep], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert rogue.returncode != 0 and "Traceback" not in rogue.stderr, rogue.stderr
    records = [json.loads(line) for line in events.read_text().splitlines()]
    assert sorted(r["job"] for r in records if r["kind"] == "job_done") == ["order-1", "order-2", "order-3"]
    assert not [r for r in records if r["kind"] == "message_rejected"]  # nothing legitimate refused
    report = check_file(events)
    assert report.ok, report.violations
