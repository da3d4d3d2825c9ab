"""The harness itself: a fault really happens, and teardown leaves nothing behind."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from .. import waits
from .harness import CONFIGS, FaultSite, Nemesis, Netns, netns_unavailable


def _state(pid: int) -> str:
    """The kernel's one-letter state of a process (T: stopped, Z: zombie)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


@pytest.mark.slow
def test_a_namespaced_site_is_torn_down_completely(tmp_path):
    reason = netns_unavailable()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    ns = Netns(["jdist", "X1", "R1", "R2"]).setup()
    fs = FaultSite(CONFIGS / "fault-chain2.toml", tmp_path, netns=ns)
    try:
        fs.start()
        nem = Nemesis(fs)
        r1 = fs.hosts["R1"]
        nem.pause(r1, 0.5)
        waits.until_sync(lambda: _state(r1.pid) == "T", 0.4, "SIGSTOP stopping the host", every=0.01)
        nem.join(5)
        assert _state(r1.pid) != "T", "SIGCONT did not resume the host"
        nem.link_down("R2")
        out = subprocess.run(ns.prefix("R2") + ["ip", "-o", "link", "show", "eth0"], capture_output=True,
                             text=True, timeout=10)
        assert "LOWER_UP" not in out.stdout, f"R2's cable is still in: {out.stdout}"
        pids = [p.pid for p in fs.procs.values()]
    finally:
        fs.close()
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10).stdout
    assert ns.tag not in listed, f"namespaces left behind: {listed}"
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists() or _state(pid) == "Z", f"process {pid} left running"
