"""The "Several PCs, secured" recipe of docs/security.md, run as printed: its commands are read from
that page (the shell block of that section), ``<jdist-pc>`` becomes the distributor namespace's
address, and each command runs in the namespace of the PC its comment names (the admin PC:
the test's own). A third namespace on the same network holds no keys: it cannot connect,
and over plain TCP finds nobody to talk to. The page's ``[security]`` table is valid TOML
and is the shipped site's."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from teop_hw.checker import check_file

from .. import waits
from ..conftest import ROOT
from ..faults.harness import Netns, netns_unavailable

pytestmark = pytest.mark.slow

SECTION = "## Several PCs, secured"
PAGE = ROOT / "docs" / "security.md"
DAEMONS = ("jdist", "host", "router", "world")


def recipe() -> list[tuple[str, str]]:
    """(PC, command line) of the page's secured recipe, in order; PC "admin", "jdist" or "pc1"."""
    text = PAGE.read_text(encoding="utf-8")
    body = text[text.index(SECTION):]
    block = body[body.index("```sh\n") + 6:body.index("```\n", body.index("```sh\n"))]
    pc, out = "admin", []
    for line in block.splitlines():
        if line.startswith("#"):
            said = line.lower()
            pc = "admin" if "admin" in said else "jdist" if "distributor" in said else "pc1" if "robots" in said else pc
            continue
        for cmd in line.split(";"):
            cmd = cmd.split("  #")[0].strip()
            if cmd:
                out.append((pc, cmd))
    return out


def readme_security() -> dict:
    text = PAGE.read_text(encoding="utf-8")
    body = text[text.index(SECTION):]
    start = body.index("```toml\n") + 8
    return tomllib.loads(body[start:body.index("```\n", start)])


def test_the_readmes_security_table_is_valid_toml_and_the_shipped_sites():
    shipped = tomllib.loads((ROOT / "configs" / "secured-site.toml").read_text())
    assert readme_security()["security"] == shipped["security"]
    cmds = recipe()
    assert [pc for pc, _ in cmds][:4] == ["admin"] * 4 and {pc for pc, _ in cmds} == {"admin", "jdist", "pc1"}
    assert any("teop jdist configs/secured-site.toml" in c for _, c in cmds)
    assert any("teop submit configs/jobs-secured.toml" in c for _, c in cmds)


def test_the_secured_two_pc_recipe_across_network_namespaces(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    base = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
    base.pop("TEOP_KEYS", None)
    net = Netns(["jdist", "pc1", "rogue"]).setup()
    procs: list[subprocess.Popen] = []
    ran: dict[str, subprocess.CompletedProcess[str]] = {}

    def argv(pc: str, line: str) -> tuple[list[str], dict[str, str]]:
        words = shlex.split(line.replace("<jdist-pc>", net.addr["jdist"]))
        env = dict(base)
        while re.fullmatch(r"[A-Z_]+=.*", words[0]):
            k, _, v = words.pop(0).partition("=")
            env[k] = v
        assert words[0] == "teop", line
        pre = [] if pc == "admin" else ["ip", "netns", "exec", net.ns[pc]]
        return [*pre, sys.executable, "-m", "teop_hw", *words[1:]], env

    try:
        for i, (pc, line) in enumerate(recipe()):
            cmd, env = argv(pc, line)
            if cmd[cmd.index("teop_hw") + 1] in DAEMONS:
                err = (tmp_path / f"{i}.stderr").open("wb")
                procs.append(subprocess.Popen(cmd, cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                                              stdout=subprocess.DEVNULL, stderr=err, start_new_session=True))
                def up(i: int = i, line: str = line) -> bool:  # a daemon says it is up before the next starts
                    said = (tmp_path / f"{i}.stderr").read_text()
                    assert procs[-1].poll() is None, (line, said)
                    return "up on" in said or "teop host: hosting" in said

                waits.until_sync(up, 60.0, f"{line} up", every=0.1)
            else:
                done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
                ran[line] = done
                if " doctor " not in f" {line} ":  # doctor also judges this machine's Bluetooth, USB, ...
                    assert done.returncode == 0, (line, done.stdout + done.stderr)
        connect = next(out for line, out in ran.items() if "doctor --connect" in line)
        assert f"ok   Zenoh TLS endpoint tls/{net.addr['jdist']}:7447 answers as jdist" in connect.stdout, connect.stdout
        keys = next(out for line, out in ran.items() if "doctor --keys" in line)
        assert "jdist: signing key matches its credential" in keys.stdout, keys.stdout
        assert "FAIL" not in "\n".join(ln for ln in keys.stdout.splitlines() if "jdist" in ln or "revoked" in ln)
        # The rogue PC on the same network, without keys: no TLS session, and plain TCP is refused.
        plain = tmp_path / "plain.toml"
        text = (ROOT / "configs" / "secured-site.toml").read_text()
        plain.write_text(text[:text.index("[security]")] + text[text.index("[distributor]"):])
        ep = f"tls/{net.addr['jdist']}:7447"
        for target, extra in ((ep, []), (f"tcp/{net.addr['jdist']}:7447", ["--insecure"])):
            rogue = subprocess.run(["ip", "netns", "exec", net.ns["rogue"], sys.executable, "-m", "teop_hw", "cancel",
                                    "order-1", "--site", str(plain), "--connect", target, *extra], cwd=tmp_path,
                                   env=base, capture_output=True, text=True, timeout=60)
            assert rogue.returncode != 0 and "Traceback" not in rogue.stderr, rogue.stderr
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
