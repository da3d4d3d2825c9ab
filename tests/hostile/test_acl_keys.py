"""Issue 19's attacks on Zenoh itself (11-13, 16, 17) against a signed site over TLS with the
access control, one process per daemon (``teop router``, ``teop jdist``, two ``teop host``
PCs, ``teop submit``), and the keys a lab manages (revocation, renewal, ``--replace``, the
site secret, the refusal of plain TCP off loopback).

The attacker holds pc1's certificate and key (R1's PC) or nothing. The ACL drops its
declarations at the router, so nothing reaches teop to log: each test asserts the effect is
absent (J_Dist starts and sees no fake robot, its queries reach only its own queryables, the
audit hears only the real hosts), the jobs end and the log checks clean.

Run with ``-s`` to see the attack table."""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509

from teop_hw.checker import check_file
from teop_hw.cli import main as teop_main
from teop_hw.config import load_site
from teop_hw.errors import ConfigError, MessageRejected, TransportError
from teop_hw.keys import (
    access_control,
    add_parser,
    allow_insecure,
    check_keys,
    deny_list,
    init,
    issue,
    load_pc,
    parse_security,
    refuse_open,
    revoke,
    zenoh_tls,
)
from teop_hw.keys import main as keys_main
from teop_hw.runner import free_port
from teop_hw.security import SitePlan
from teop_hw.transport import open_session

from .. import waits
from ..conftest import ROOT, chain_site

SITE = """
[site]
name = "acl"
[security]
mode = "sign"
keys = "keys"          # each process: TEOP_KEYS=<its PC's directory>
tls = true
pcs = { pc1 = ["R1"], pc2 = ["R2", "X1"] }
routers = ["jdist", "hub"]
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

JOBS = """
[[jobs]]
id = "order"
count = 4
sequences = [["T1", "T2"]]
"""

PREFIX = "teop/acl"
FAKES = 2000
LEASE = b'{"robot":"R1"}'


def _keys(tmp: Path) -> Path:
    ca = tmp / "ca"
    init(ca, PREFIX)
    issue(ca, "hub", roles=["host"], nodes=["hub"], hosts=["127.0.0.1"])  # the second router's PC
    issue(ca, "pc1", nodes=["R1"])
    issue(ca, "pc2", nodes=["R2", "X1"])
    issue(ca, "operator", roles=["operator"], hosts=["127.0.0.1"])  # worst case: it names this address
    return ca


def _teop(tmp: Path, keys: Path, *args: str) -> subprocess.Popen:
    env = dict(os.environ, TEOP_KEYS=str(keys), PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
    err = (tmp / f"{args[0]}-{keys.name}-{len(list(tmp.glob('*.stderr')))}.stderr").open("w")
    return subprocess.Popen([sys.executable, "-m", "teop_hw", *args], cwd=tmp, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=err, text=True)


def _wait_text(paths: list[Path], text: str, timeout: float) -> bool:
    return waits.until_sync(lambda: any(text in p.read_text() for p in paths if p.exists()), timeout,
                            f"{text!r} in {[p.name for p in paths]}", every=0.1)


def test_stolen_pc_certificate_cannot_fake_robots_jdist_or_its_queryables_and_a_rogue_router_gets_nothing(tmp_path):
    ca = _keys(tmp_path)
    (tmp_path / "site.toml").write_text(SITE)
    (tmp_path / "jobs.toml").write_text(JOBS)
    port, rogue_port = free_port(), free_port()
    ep, rogue_ep = f"tls/127.0.0.1:{port}", f"tls/127.0.0.1:{rogue_port}"
    events = tmp_path / "ev.jsonl"
    procs: list[subprocess.Popen] = []
    rows: list[tuple[str, str, str]] = []
    swallowed: list[str] = []
    held: list[Any] = []
    try:
        procs.append(_teop(tmp_path, ca / "hub", "router", "site.toml", "--listen", ep))
        waits.started(procs[-1], ep, 20.0, "teop router")
        # No key: TLS with mutual authentication lets no session in (attacks 11-13 without a key).
        with pytest.raises(TransportError):
            open_session(mode="client", connect=[ep], extra={
                "transport/link/tls/root_ca_certificate": json.dumps(str(ca / "ca.crt"))})
        rows.append(("11-13 no key: any session", "no TLS session", "TransportError"))
        thief = open_session(mode="client", connect=[ep], extra=zenoh_tls(ca / "pc1", acl=False))
        held.append(thief)
        # 11: 2,000 fake robots in the pool, and R2's token (pc2's robot).
        for i in range(FAKES):
            held.append(thief.liveliness().declare_token(f"{PREFIX}/alive/robot/F{i}"))
        held.append(thief.liveliness().declare_token(f"{PREFIX}/alive/robot/R2"))
        # 12: J_Dist's token before J_Dist starts (it would refuse to start).
        held.append(thief.liveliness().declare_token(f"{PREFIX}/alive/jdist"))

        def swallow(query: zenoh.Query) -> None:
            swallowed.append(str(query.key_expr))
            query.reply(query.key_expr, b"swallowed")

        # 13: complete queryables on J_Dist's keys; 16: a lying custody answer for every node.
        for key in ("jdist/lease", "jdist/claim", "jdist/inbox", "jdist/submit", "jdist/status", "jdist/release",
                    "jdist/freed", "jdist/control", "jdist/**", "node/*/custody", "node/R2/custody", "state/*",
                    "node/R2/inbox"):
            held.append(thief.declare_queryable(f"{PREFIX}/{key}", swallow, complete=True))
        time.sleep(1.0)  # the attacks come first: the thief's declarations reach the router before J_Dist
        procs.append(_teop(tmp_path, ca / "jdist", "jdist", "site.toml", "--connect", ep, "--events", str(events)))
        jd_err = [tmp_path / p.name for p in tmp_path.glob("jdist-jdist-*.stderr")]
        assert _wait_text(jd_err, "up on", 30), [p.read_text() for p in jd_err]
        rows.append(("12 alive/jdist token (pc1's key)", "J_Dist starts", "ACL: token denied"))
        procs.append(_teop(tmp_path, ca / "pc1", "host", "site.toml", "--node", "R1", "--connect", ep))
        procs.append(_teop(tmp_path, ca / "pc2", "host", "site.toml", "--node", "R2", "--node", "X1", "--connect", ep))
        for pc in ("pc1", "pc2"):
            _wait_text(list(tmp_path.glob(f"host-{pc}-*.stderr")), "teop host: hosting", 30)
        env = dict(os.environ, TEOP_KEYS=str(ca / "operator"), PYTHONPATH=str(ROOT))
        submit = subprocess.run([sys.executable, "-m", "teop_hw", "submit", "jobs.toml", "--site", "site.toml",
                                 "--connect", ep, "--wait", "--timeout", "60"], cwd=tmp_path, env=env,
                                capture_output=True, text=True, timeout=90)
        assert submit.returncode == 0, submit.stdout + submit.stderr
        rows.append(("13 queryables on J_Dist's keys (pc1's key)", f"{len(swallowed)} queries swallowed",
                     "ACL: queryables denied"))
        # 16: J_Dist's audit (its certificate, its wildcard query) hears only the real hosts.
        heard = asyncio.run(_audit(ca / "jdist", tmp_path / "site.toml", ep))
        assert sorted(k for k, _ in heard) == [f"{PREFIX}/node/{n}/custody" for n in ("R1", "R2", "X1")], heard
        assert [json.loads(p)["node"] for _, p in sorted(heard)] == ["R1", "R2", "X1"]
        rows.append(("16 node/*/custody answered with a lie (pc1's key)", "audit hears R1, R2, X1 only",
                     "ACL: queryable denied"))
        # 17: the operator's certificate listening as a router; pc2's host connects to it.
        rogue = open_session(mode="router", listen=[rogue_ep], extra=zenoh_tls(ca / "operator", acl=False))
        held.append(rogue)
        seen: list[str] = []
        held.append(rogue.liveliness().declare_subscriber(f"{PREFIX}/**", lambda s: seen.append(str(s.key_expr))))
        held.append(rogue.declare_subscriber(f"{PREFIX}/**", lambda s: seen.append(str(s.key_expr))))
        held.append(rogue.declare_queryable(f"{PREFIX}/**", lambda q: seen.append(str(q.key_expr))))
        lured = _teop(tmp_path, ca / "pc2", "host", "site.toml", "--node", "R2", "--connect", rogue_ep)
        procs.append(lured)
        time.sleep(4.0)  # the behaviour under test: a host lured to the rogue router says nothing there for 4 s
        assert seen == [], seen[:5]
        rows.append(("17 operator's certificate as a router, a host on it", "it hears nothing",
                     "pinned to routers jdist, hub"))
    finally:
        waits.stop(procs[::-1])
        for entity in reversed(held):
            try:
                (entity.close if isinstance(entity, zenoh.Session) else entity.undeclare)()
            except Exception:  # already gone with its session
                pass
    assert swallowed == []
    records = [json.loads(line) for line in events.read_text().splitlines()]
    assert sorted(r["job"] for r in records if r["kind"] == "job_done") == [f"order-{i}" for i in range(1, 5)]
    fake = [r for r in records if r["kind"] == "message_rejected" and "alive/robot" in r.get("key", "")]
    assert fake == []  # without the ACL: 2,000 records of tokens J_Dist had to look at
    assert not [r for r in records if str(r.get("robot", "")).startswith("F")]
    rows.insert(1, (f"11 {FAKES} fake alive/robot/* tokens (pc1's key)", "J_Dist sees none (0 records)",
                    "ACL: tokens denied"))
    report = check_file(events)
    assert report.ok, report.violations
    print("\nattack | effect | by")
    for row in rows:
        print(" | ".join(row))


async def _audit(keys: Path, site: Path, ep: str) -> list[tuple[str, bytes]]:
    """J_Dist's audit as recovery asks it: its key, a wildcard query, every reply."""
    sec = load_pc(keys, SitePlan.of(load_site(site)))
    t = await sec.open_transport("jdist", connect=[ep], extra=zenoh_tls(keys, acl=False))
    try:
        return await t.gather(f"{PREFIX}/node/*/custody", timeout=2.0)
    finally:
        await t.close()


def test_a_pc_certificate_names_no_localhost_so_it_cannot_serve_as_the_router_there(tmp_path):
    ca = tmp_path / "ca"
    init(ca, PREFIX)
    issue(ca, "pc1", nodes=["R1"])
    ep = f"tls/127.0.0.1:{free_port()}"
    rogue = open_session(mode="router", listen=[ep], extra=zenoh_tls(ca / "pc1", acl=False))
    try:
        with pytest.raises(TransportError):  # verify_name_on_connect: pc1's certificate does not name 127.0.0.1
            open_session(mode="client", connect=[ep], extra=zenoh_tls(ca / "pc1", acl=False))
    finally:
        rogue.close()
    real = open_session(mode="router", listen=[ep], extra=zenoh_tls(ca / "jdist", plan=_plan()))
    try:
        open_session(mode="client", connect=[ep], extra=zenoh_tls(ca / "pc1", acl=False)).close()
    finally:
        real.close()


def _plan() -> SitePlan:
    return SitePlan.of(chain_site(robots=1, jobs=1, tasks=1))


def test_the_acl_grants_each_pc_its_own_exact_keys_and_the_routers_the_rest(tmp_path):
    plan = _plan()
    acl = access_control(plan, {"pc1": ["R1"]})
    granted = [k for r in acl["rules"] if r["id"].startswith("node-") for k in r["key_exprs"]]
    assert granted and not [k for k in granted if "*" in k]
    assert f"{plan.prefix}/alive/robot/R1" in granted and f"{plan.prefix}/alive/jdist" not in granted
    assert not [k for k in granted if "/jdist/" in k]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["routers"] == ["jdist"] and subjects["world"] == ["world"]  # teop world's key too
    mine = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    assert mine["world"] == ["member", "hear"]  # it logs and hears, and declares nothing
    ca = tmp_path / "ca"
    init(ca, plan.prefix)
    issue(ca, "pc1", nodes=["R1"])
    for who in ("jdist", "pc1"):
        tls = zenoh_tls(ca / who, plan=plan, listening=who == "jdist")
        assert tls["transport/link/tls/verify_name_on_connect"] == "true"
        assert json.loads(tls["access_control"])["default_permission"] == "deny"
    sans = x509.load_pem_x509_certificate((ca / "pc1" / "tls.crt").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert [str(n.value) for n in sans] == ["pc1"]


def test_off_loopback_without_tls_is_refused_in_one_line_and_insecure_says_so(tmp_path):
    site = ROOT / "configs" / "fault-chain2.toml"
    cmd = [sys.executable, "-m", "teop_hw", "jdist", str(site), "--listen", "tcp/0.0.0.0:7447"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "tcp/0.0.0.0:7447 reaches the network without TLS" in lines[0], done.stderr
    assert "--insecure" in lines[0]
    for argv in (["host", str(site), "--node", "R1", "--connect", "tcp/192.0.2.10:7447"],
                 ["cancel", "order-1", "--site", str(site), "--connect", "tcp/192.0.2.10:7447"],
                 ["router", str(site), "--listen", "tcp/0.0.0.0:7448"]):
        err = io.StringIO()
        sys_err, sys.stderr = sys.stderr, err
        try:
            assert teop_main(argv) == 2
        finally:
            sys.stderr = sys_err
        assert "reaches the network without TLS" in err.getvalue() and "Traceback" not in err.getvalue()
    port = free_port()
    proc = subprocess.Popen([*cmd[:-1], f"tcp/0.0.0.0:{port}", "--insecure"], cwd=tmp_path, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()
        assert first.startswith("INSECURE: tcp/0.0.0.0:") and "--insecure" in first, first
    finally:
        waits.stop([proc])


def test_revoked_keys_are_refused_by_who_loads_the_deny_list_and_issue_wants_renew_or_replace(tmp_path):
    plan = _plan()
    ca = tmp_path / "ca"
    init(ca, plan.prefix)
    issue(ca, "R1")
    stolen = tmp_path / "stolen"
    shutil.copytree(ca / "R1", stolen)
    with pytest.raises(ConfigError, match="--renew .* --replace"):
        issue(ca, "R1")
    old_guard = load_pc(stolen, plan).guard("R1")
    key = f"{plan.prefix}/jdist/lease"
    assert load_pc(ca / "jdist", plan).guard("jdist").open(key, old_guard.seal(key, LEASE)) == LEASE
    out = io.StringIO()
    keys_main(_args("issue", "R1", "--dir", str(ca), "--replace"), out)
    assert "valid 90 days" in out.getvalue() and "TEOP_KEYS=" in out.getvalue() and "[security] keys" in out.getvalue()
    # J_Dist's directory gets the new deny list (the admin copies it): the stolen copy is refused
    shutil.copy(ca / "revoked", ca / "jdist" / "revoked")
    jd = load_pc(ca / "jdist", plan).guard("jdist")
    with pytest.raises(MessageRejected, match="revoked"):
        jd.open(key, old_guard.seal(key, LEASE))
    new = load_pc(ca / "R1", plan).guard("R1")
    assert jd.open(key, new.seal(key, LEASE)) == LEASE
    assert not [f for f in check_keys(stolen) if f.status == "FAIL"]  # its copy of the deny list is old
    shutil.copy(ca / "revoked", stolen / "revoked")
    assert any(f.status == "FAIL" and "revoked" in f.what for f in check_keys(stolen))
    # A forged deny list (not the CA's signature) is refused with its file named
    forged = json.loads((ca / "revoked").read_text())
    forged["body"] = forged["body"].replace('"revoked":[', '"revoked":[{"pk":"00","name":"jdist"},', 1)
    (tmp_path / "forged").mkdir()
    shutil.copy(ca / "ca.crt", tmp_path / "forged" / "ca.crt")
    (tmp_path / "forged" / "revoked").write_text(json.dumps(forged))
    with pytest.raises(ConfigError, match="not signed by this site's CA"):
        deny_list(tmp_path / "forged")
    # Revoked for good: the name leaves the router's access control
    revoke(ca, "R1")
    shutil.copy(ca / "revoked", ca / "jdist" / "revoked")
    acl = json.loads(zenoh_tls(ca / "jdist", plan=plan)["access_control"])
    assert "R1" not in {s["id"] for s in acl["subjects"]}
    renewed = issue(ca, "jdist", renew=True)
    assert json.loads((renewed / "site.json").read_text())["roles"] == ["distributor", "log"]


def test_site_secret_only_with_hmac_and_doctor_says_what_it_means(tmp_path):
    ca = tmp_path / "ca"
    init(ca, PREFIX)
    plain = issue(ca, "pc1")
    assert not (plain / "site.secret").exists() and not (ca / "jdist" / "site.secret").exists()
    shared = issue(ca, "operator", roles=["operator"], hmac=True)
    assert (shared / "site.secret").exists()
    said = {f.status: f.what for f in check_keys(shared, "sign") if "site.secret" in f.what}
    assert "FAIL" in said and "signs as anybody" in said["FAIL"]
    said = {f.status: f.what for f in check_keys(shared, "hmac") if "site.secret" in f.what}
    assert "ok" in said and "one trust domain" in said["ok"]
    assert any(f.status == "FAIL" and "hmac" in f.what for f in check_keys(plain, "hmac"))
    hm = tmp_path / "hm"
    keys_main(_args("init", str(hm), "--prefix", PREFIX, "--hmac"), io.StringIO())
    assert (hm / "jdist" / "site.secret").stat().st_mode & 0o077 == 0


def test_the_wrong_pcs_keys_name_the_pc_the_node_belongs_to(tmp_path):
    ca = tmp_path / "ca"
    init(ca, PREFIX)
    issue(ca, "pc2", nodes=["R2", "X1"])
    (tmp_path / "site.toml").write_text(SITE)
    env = dict(os.environ, TEOP_KEYS=str(ca / "pc2"), PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, "-m", "teop_hw", "host", "site.toml", "--node", "R1", "--connect",
                           f"tls/127.0.0.1:{free_port()}"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2, done.stderr
    assert "pc2's keys, which do not cover R1" in done.stderr and "teop keys issue pc1" in done.stderr, done.stderr
    assert "teop keys issue R1" not in done.stderr and "Traceback" not in done.stderr


def test_doctor_checks_a_tls_endpoint_with_the_pcs_certificate(tmp_path):
    ca = tmp_path / "ca"
    init(ca, PREFIX)
    issue(ca, "pc1", nodes=["R1"])
    other = tmp_path / "other"
    init(other, PREFIX)
    issue(other, "pc1", nodes=["R1"])
    ep = f"tls/127.0.0.1:{free_port()}"
    router = open_session(mode="router", listen=[ep], extra=zenoh_tls(ca / "jdist", plan=_plan()))
    try:
        ok = subprocess.run([sys.executable, "-m", "teop_hw", "doctor", "--connect", ep, "--keys", str(ca / "pc1")],
                            capture_output=True, text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert f"ok   Zenoh TLS endpoint {ep} answers as jdist" in ok.stdout, ok.stdout
        bad = subprocess.run([sys.executable, "-m", "teop_hw", "doctor", "--connect", ep, "--keys",
                              str(other / "pc1")], capture_output=True, text=True, timeout=60,
                             env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert f"FAIL Zenoh TLS endpoint {ep}" in bad.stdout and bad.returncode == 1, bad.stdout
    finally:
        router.close()


def _args(*argv: str) -> Any:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd")
    add_parser(sub)
    return p.parse_args(["keys", *argv])


def test_the_access_control_cannot_be_turned_off_beyond_loopback(tmp_path):
    spec = parse_security({"mode": "sign", "keys": str(tmp_path), "tls": True, "acl": False}, "site.toml")
    assert refuse_open(spec, ["tls/127.0.0.1:7447"], listening=True) is None  # this machine only
    with pytest.raises(ConfigError, match="without the access control"):
        refuse_open(spec, ["tls/0.0.0.0:7447"], listening=True)
    on = parse_security({"mode": "sign", "keys": str(tmp_path), "tls": True}, "site.toml")
    assert refuse_open(on, ["tls/0.0.0.0:7447", "tls/192.0.2.1:7447"], listening=True) is None
    with pytest.raises(ConfigError, match="tcp/192.0.2.1:7447 reaches the network without TLS"):
        refuse_open(on, ["tcp/192.0.2.1:7447"], listening=False)  # tls = true, but a plain endpoint
    with pytest.raises(ConfigError, match="security.routers"):
        parse_security({"mode": "sign", "keys": "k", "routers": "jdist"}, "site.toml")
    allow_insecure(True)
    try:
        note = refuse_open(spec, ["tls/0.0.0.0:7447"], listening=True)
        assert note is not None and note.startswith("INSECURE: tls/0.0.0.0:7447")
    finally:
        allow_insecure(False)
