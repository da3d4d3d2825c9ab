"""``teop keys`` and ``teop doctor --keys``: a site CA, per-PC keys, what doctor finds wrong, the
``[security]`` table, and Zenoh TLS with mutual authentication and access control."""

from __future__ import annotations

import asyncio
import io
import json
import shutil
import time
from pathlib import Path

import pytest

from teop_hw.config import site_from_dict
from teop_hw.errors import ConfigError, TransportError
from teop_hw.keys import check_keys, init, issue, load_pc, parse_security, plain_note, zenoh_tls
from teop_hw.security import SitePlan
from teop_hw.transport import open_session

from . import waits
from .conftest import chain_site


@pytest.fixture(scope="module")
def keydir(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    init(d, "teop/t")
    issue(d, "R1")
    issue(d, "R2")
    issue(d, "op", roles=["operator"])
    return d


def _status(findings):
    return {f.status for f in findings}


def test_init_and_issue_make_a_chain_doctor_accepts(keydir):
    findings = check_keys(keydir)
    assert _status(findings) == {"ok"}, [f.line() for f in findings if f.status != "ok"]
    assert (keydir / "ca.key").stat().st_mode & 0o777 == 0o600
    assert (keydir / "R1" / "sign.key").stat().st_mode & 0o777 == 0o600
    assert json.loads((keydir / "R1" / "site.json").read_text())["nodes"] == ["R1"]
    with pytest.raises(ConfigError, match="already there"):
        init(keydir, "teop/t")


def test_doctor_finds_a_foreign_certificate_a_wrong_key_and_an_expired_one(keydir, tmp_path):
    other = tmp_path / "other"
    init(other, "teop/t")
    issue(other, "R1")
    pc = tmp_path / "pc"
    shutil.copytree(keydir / "R1", pc / "R1")
    shutil.copy(keydir / "ca.crt", pc / "ca.crt")
    shutil.copy(other / "R1" / "tls.crt", pc / "R1" / "tls.crt")  # a certificate of another CA
    shutil.copy(other / "R1" / "sign.key", pc / "R1" / "sign.key")  # a signing key not in the credential
    lines = [f.line() for f in check_keys(pc) if f.status == "FAIL"]
    assert any("was not issued by this site's CA" in line for line in lines), lines
    assert any("tls.key does not match tls.crt" in line for line in lines), lines
    assert any("sign.key does not match its credential" in line for line in lines), lines
    issue(keydir, "old", days=-0.002)  # ran out three minutes ago
    assert any("expired" in f.line() for f in check_keys(keydir / "old") if f.status == "FAIL")
    (keydir / "R2" / "sign.key").chmod(0o644)
    try:
        assert any("readable by other users" in f.line() for f in check_keys(keydir / "R2"))
    finally:
        (keydir / "R2" / "sign.key").chmod(0o600)


def _keys_cli(argv, out):
    import argparse

    from teop_hw import keys

    parser = argparse.ArgumentParser(prog="teop")
    keys.add_parser(parser.add_subparsers(dest="cmd"))
    return keys.main(parser.parse_args(argv), out=out)


def test_cli_keys_init_and_issue(tmp_path):
    d = tmp_path / "ca"
    out = io.StringIO()
    assert _keys_cli(["keys", "init", str(d), "--prefix", "teop/t"], out) == 0
    assert _keys_cli(["keys", "issue", "pc1", "--dir", str(d), "--nodes", "R1,R2", "--host", "10.0.0.5"], out) == 0
    assert "pc1" in out.getvalue() and "jdist" in out.getvalue()
    assert json.loads((d / "pc1" / "site.json").read_text())["nodes"] == ["R1", "R2"]
    with pytest.raises(ConfigError, match="nowhere"):
        _keys_cli(["keys", "issue", "x", "--dir", str(tmp_path / "nowhere")], out)
    with pytest.raises(ConfigError, match="--days"):
        _keys_cli(["keys", "issue", "x", "--dir", str(d), "--days", "-1"], out)


def test_a_pcs_keys_sign_what_another_pcs_keys_verify(keydir, tmp_path):
    plan = SitePlan.of(chain_site(robots=2, jobs=1, tasks=2))
    r1 = load_pc(keydir / "R1", plan).guard("R1")
    jd = load_pc(keydir / "jdist", plan).guard("jdist")
    key = f"{plan.prefix}/jdist/lease"
    assert jd.open(key, r1.seal(key, b'{"robot":"R1"}')) == b'{"robot":"R1"}'
    with pytest.raises(ConfigError, match="--hmac"):  # the secret goes only where HMAC mode needs it
        load_pc(keydir / "R1", plan, mode="hmac")
    hk = tmp_path / "hk"
    init(hk, "teop/t")
    issue(hk, "R1", hmac=True)
    issue(hk, "jdist", renew=True, hmac=True)
    h1 = load_pc(hk / "R1", plan, mode="hmac").guard("R1")
    hj = load_pc(hk / "jdist", plan, mode="hmac").guard("jdist")
    assert hj.open(key, h1.seal(key, b'{"robot":"R1"}'))


def test_security_table_is_validated_with_file_and_field():
    base = {"site": {"name": "t"}, "resources": [{"id": "a"}],
            "tasks": [{"id": "T1", "resources": ["a"], "duration_s": 1, "program": [{"op": "sort"}]}],
            "nodes": [{"id": "R1", "kind": "robot", "driver": "timed", "neighbours": ["X1"]},
                      {"id": "X1", "kind": "relay", "neighbours": ["R1"]}],
            "distributor": {"neighbours": ["R1"]}, "jobs": []}
    site_from_dict(dict(base, security={"mode": "sign", "keys": "/k", "tls": True}), "s.toml")
    for table, field in (({"mode": "rsa", "keys": "/k"}, "security.mode"), ({"mode": "sign"}, "security.keys"),
                         ({"keys": "/k", "tls": "yes"}, "security.tls"), ({"keys": "/k", "burst": -1}, "security.burst"),
                         ({"keys": "/k", "colour": 1}, "security.colour")):
        with pytest.raises(ConfigError) as info:
            site_from_dict(dict(base, security=table), "s.toml")
        assert info.value.field == field and info.value.file == "s.toml"
    spec = parse_security({"keys": "k/pc1", "tls": True, "rate_per_s": 50}, "s.toml")
    assert spec.mode == "sign" and spec.limits.rate_per_s == 50.0


def test_plain_tcp_beyond_loopback_gets_a_loud_note():
    assert plain_note(["tcp/127.0.0.1:7447", "tls/10.0.0.5:7447"]) is None
    note = plain_note(["tcp/0.0.0.0:7447"])
    assert note and "without TLS" in note


def _tls_router(keydir, port):
    plan = SitePlan.of(chain_site(robots=2, jobs=1, tasks=2))
    return plan, open_session(mode="router", listen=[f"tls/127.0.0.1:{port}"],
                              extra=zenoh_tls(keydir / "jdist", acl=True, plan=plan))


def test_tls_needs_a_certificate_of_the_site_and_acl_keeps_tokens_to_their_node(keydir, tmp_path):
    from teop_hw.runner import free_port

    port = free_port()
    plan, router = _tls_router(keydir, port)
    ep = f"tls/127.0.0.1:{port}"
    try:
        with pytest.raises(TransportError):  # no certificate: the TLS handshake fails
            open_session(mode="client", connect=[ep],
                         extra={"transport/link/tls/root_ca_certificate": json.dumps(str(keydir / "ca.crt"))})
        other = tmp_path / "other"
        init(other, "teop/t")
        issue(other, "R1")
        with pytest.raises(TransportError):  # a certificate of another CA
            open_session(mode="client", connect=[ep], extra=zenoh_tls(other / "R1", acl=False))
        seen: list[str] = []
        watch = router.liveliness().declare_subscriber(f"{plan.prefix}/alive/**", lambda s: seen.append(
            str(s.key_expr)) if str(s.kind).endswith("PUT") else None)
        thief = open_session(mode="client", connect=[ep], extra=zenoh_tls(keydir / "R1", acl=False))
        try:
            held = [thief.liveliness().declare_token(f"{plan.prefix}/alive/node/R1"),
                    thief.liveliness().declare_token(f"{plan.prefix}/alive/node/R2"),  # fake: R2 is not R1's
                    thief.liveliness().declare_token(f"{plan.prefix}/alive/robot/R2"),
                    thief.declare_queryable(f"{plan.prefix}/node/R2/inbox", lambda q: q.reply(q.key_expr, b"ack"))]
            waits.until_sync(lambda: f"{plan.prefix}/alive/node/R1" in seen, 2.0, "R1's own token")
            time.sleep(0.3)  # the behaviour under test: nothing else arrives meanwhile
            assert seen == [f"{plan.prefix}/alive/node/R1"]
            assert list(router.get(f"{plan.prefix}/node/R2/inbox", timeout=0.5)) == []
            assert len(held) == 4
        finally:
            thief.close()
            watch.undeclare()
    finally:
        router.close()


def test_doctor_reports_the_keys_of_a_site(keydir, tmp_path):
    import argparse
    import asyncio

    from teop_hw.doctor import Doctor, doctor

    site = tmp_path / "site.toml"
    site.write_text(f"""
[site]
name = "t"
[security]
mode = "sign"
keys = "{keydir / 'R1'}"
[[resources]]
id = "a"
[[tasks]]
id = "T1"
resources = ["a"]
duration_s = 1
program = [{{op = "sort"}}]
[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["X1"]
[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]
[distributor]
neighbours = ["R1"]
""")
    out = io.StringIO()
    args = argparse.Namespace(site=site, node=[], connect=["tcp/192.0.2.1:9"], keys=None)
    asyncio.run(doctor(args, out=out, d=Doctor(sys_root=tmp_path, dev_root=tmp_path, etc_root=tmp_path)))
    text = out.getvalue()
    assert "R1: signing key matches its credential" in text
    assert "without TLS" in text


async def test_teop_run_of_a_secured_site_guards_every_session(tmp_path):
    from teop_hw.config import load_site
    from teop_hw.keys import embedded_security
    from teop_hw.runner import run_site

    text = (Path(__file__).parent / "hostile" / "test_daemons_tls.py").read_text()
    site_text = text.split('SITE = """', 1)[1].split('"""', 1)[0].replace("{{", "{").replace("}}", "}")
    path = tmp_path / "site.toml"
    path.write_text(site_text.replace("{keys}", str(tmp_path / "nokeys")) + JOBS_IN_SITE)
    site = load_site(path)
    sec = embedded_security(site)
    assert sec is not None and set(sec.signers) >= {"jdist", "log", "R1", "R2", "X1", "operator"}
    with pytest.raises(ConfigError, match="one process"):
        embedded_security(site, processes=2)
    from teop_hw.runner import free_port
    from teop_hw.transport import Transport

    port = free_port()
    run = asyncio.ensure_future(run_site(site, events_path=tmp_path / "ev.jsonl", port=port))
    anon = None
    try:
        async def connected() -> Transport | None:  # the router comes up, then the site runs its jobs a few seconds
            try:
                return await Transport.open(site.prefix, connect=[f"tcp/127.0.0.1:{port}"])
            except TransportError:
                return None

        anon = await waits.until(connected, 5.0, "the site's router", every=0.05)

        async def answered() -> object:
            answer = await anon.ask(f"{site.prefix}/jdist/status", b"", timeout=2.0)
            return answer if answer.outcome.value != "no receiver" or run.done() else None

        answer = await waits.until(answered, 30.0, "an answer from J_Dist", every=0.05)
        assert answer.outcome.value == "refused" and "not signed" in answer.reason
    finally:
        if anon is not None:
            await anon.close()
    res = await run
    assert sorted(res.done) == [f"order-{i}" for i in range(1, 7)] and res.report.ok
    rejected = [r for r in res.records if r["kind"] == "message_rejected"]
    assert [r["key"] for r in rejected] == [f"{site.prefix}/jdist/status"]


JOBS_IN_SITE = """
[[jobs]]
id = "order"
count = 6
sequences = [["T1", "T2"]]
"""
