"""Issue 19's attacks 9 and 10 against a signed multi-process site (``teop jdist``, one ``teop
host`` for the robots' PC, ``teop submit``, each with its own key directory from ``teop keys``).

9. A process with no key floods J_Dist's ``jdist/lease`` from its own Zenoh session: unsigned
   queries, and envelopes under pc1's public credential with random incarnations and random
   signatures. Every lease is renewed (no robot lost, no lease expired), the makespan stays
   within 1.5x of a quiet run on the same site, the refusals are logged (rate-limited) and the
   check is clean.
10. A listen-only queryable on ``jdist/control`` copies the operator's signed pause. Replayed
   as it is, after 4,100 fresh incarnations of a stolen key went through J_Dist's replay
   windows, and again to a J_Dist restarted (``--state``) within the 120 s skew: refused and
   logged each time; the site never pauses again and every job ends.

Run with ``-s`` to see the figures."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import zenoh

from teop_hw.checker import check_file
from teop_hw.config import load_site
from teop_hw.errors import ConfigError, MessageRejected
from teop_hw.keys import init, issue, load_pc, parse_security
from teop_hw.security import ALG_ED25519, MAGIC, Limits, SiteGuard, SitePlan, SiteSecurity
from teop_hw.state_store import ClockMarks
from teop_hw.transport import Transport, zenoh_config

from .. import waits
from ..conftest import chain_site
from ..faults.harness import CONFIGS, PYTHON, Proc, free_port, read_jsonl, teop_argv

ROBOTS = ("R1", "R2", "R3", "R4")
NODES = ("gateway", "rack_node", "packing_node", *ROBOTS)
SCALE = 0.1  # the paper's 9-14 s tasks in about a second


class SignedSite:
    """The paper's warehouse (timed robots) with ``mode = "sign"``: J_Dist on loopback, one
    host process (pc1) for every node, keys from ``teop keys``; no TLS, so a session without
    keys reaches the router as the issue's attacker did."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.site_file = tmp / "site.toml"
        self.site_file.write_text((CONFIGS / "paper-warehouse-timed.toml").read_text()
                                  + '\n[security]\nmode = "sign"\nkeys = "keys/operator"\n')
        self.site = load_site(self.site_file)
        self.keys = tmp / "keys"
        init(self.keys, self.site.prefix)
        issue(self.keys, "pc1", nodes=list(NODES))
        issue(self.keys, "operator", roles=["operator"])
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.events = tmp / "events.jsonl"
        self.state = tmp / "jdist.state"
        self.procs: list[Proc] = []
        self.batches = 0

    def _proc(self, name: str, keys: str, *args: str) -> Proc:
        proc = Proc(name, teop_argv(*args), self.tmp, prefix=["env", f"TEOP_KEYS={self.keys / keys}"])
        self.procs.append(proc)
        return proc

    def start(self) -> "SignedSite":
        self.jdist = self._proc("jdist", "jdist", "jdist", str(self.site_file), "--listen", self.endpoint,
                                "--events", str(self.events), "--state", str(self.state)).start()
        self._up(self.jdist)
        argv = ["host", str(self.site_file), "--connect", self.endpoint, "--time-scale", f"{SCALE:g}"]
        for n in NODES:
            argv += ["--node", n]
        self.host = self._proc("host-pc1", "pc1", *argv).start()
        self.wait(lambda r: r.get("kind") == "robot_joined" and r.get("robot") == "R4", 60, "robots in the pool")
        return self

    def restart_jdist(self) -> float:
        """SIGINT, then the same command again (its state file keeps the jobs); the restart time."""
        self.jdist.send(signal.SIGINT)
        if self.jdist.wait(15) is None:
            self.jdist.kill9()
        self.jdist.start()
        self._up(self.jdist)
        return time.time()

    @staticmethod
    def _up(proc: Proc) -> None:
        """J_Dist says "up on" once it serves."""
        def up() -> bool:
            assert proc.alive, f"{proc.name} exited with {proc.returncode}:\n{proc.diagnostics()}"
            return "up on" in proc.stdout + proc.stderr

        waits.until_sync(up, 30.0, f"{proc.name} up")

    def records(self) -> list[dict[str, Any]]:
        return read_jsonl(self.events)

    def wait(self, pred: Any, timeout: float, what: str) -> dict[str, Any]:
        def found() -> dict[str, Any] | None:
            for p in self.procs:
                if p.name in ("jdist", "host-pc1") and p.starts and not p.alive:
                    raise AssertionError(f"{p.name} exited with {p.returncode}:\n{p.diagnostics()}")
            return next((rec for rec in self.records() if pred(rec)), None)

        try:
            return waits.until_sync(found, timeout, what, every=0.1)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n" + "\n".join(p.diagnostics() for p in self.procs)) from None

    def batch(self, name: str, count: int = 4) -> float:
        """``teop submit --wait`` of ``count`` paper jobs; their makespan from the log (first
        task start to last job end)."""
        self.batches += 1
        jobs = self.tmp / f"jobs-{name}.toml"
        jobs.write_text(f'[[jobs]]\nid = "{name}"\ncount = {count}\nsequences = [["T1", "T2", "T3", "T4"]]\n')
        sub = self._proc(f"submit-{name}", "operator", "submit", str(jobs), "--site", str(self.site_file),
                         "--connect", self.endpoint, "--wait", "--timeout", "150").start()
        rc = sub.wait(180)
        assert rc == 0, f"teop submit {name}: rc {rc}\n{sub.stdout}\n{sub.diagnostics()}"
        recs = [r for r in self.records() if str(r.get("job", "")).startswith(f"{name}-")]
        starts = [r["ts"] for r in recs if r["kind"] == "task_start"]
        ends = [r["ts"] for r in recs if r["kind"] in ("job_done", "job_failed")]
        assert len(ends) == count, (name, ends)
        return max(ends) - min(starts)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop(3.0)


def _judge(site: SignedSite) -> list[dict[str, Any]]:
    """Every job done, nobody lost, the checker clean; the guards' refusals."""
    site.jdist.send(signal.SIGINT)
    site.jdist.wait(15)
    records = site.records()
    ends = {r["job"]: r["kind"] for r in records if r.get("kind") in ("job_done", "job_failed")}
    assert ends and set(ends.values()) == {"job_done"}, ends
    report = check_file(site.events)
    assert report.ok, report.violations
    lost = [r for r in records if r.get("kind") in ("robot_lost", "lease_expired")]
    assert not lost, lost  # every lease renewed, all along
    return [r for r in records if r.get("kind") == "message_rejected"]


def test_a_lease_flood_leaves_every_lease_renewed_and_the_makespan_within_1_5x(tmp_path):
    site = SignedSite(tmp_path).start()
    flood = None
    try:
        quiet = site.batch("quiet")
        # Bounded: at most 175,000 queries (the issue's count) in at most 30 s, from its own session.
        flood = Proc("flood", [PYTHON, "-m", "tests.hostile.flood", "--connect", site.endpoint,
                               "--key", f"{site.site.prefix}/jdist/lease", "--seconds", "30", "--max", "175000",
                               "--cred", str(site.keys / "pc1" / "cred")], tmp_path).start()
        waits.until_sync(lambda: "ready" in flood.stdout, 20.0, f"the flood ready\n{flood.diagnostics()}")
        t_flood = time.time()
        time.sleep(1.0)  # the flood is on before the jobs go
        flooded = site.batch("flooded")
        flood.send(signal.SIGINT)
        assert flood.wait(20) == 0, flood.diagnostics()
        sent = json.loads(flood.stdout.strip().splitlines()[-1])
    finally:
        if flood is not None:
            flood.stop(2.0)
    rejected = _judge(site)
    site.close()
    assert sent["unsigned"] > 1000 and sent["forged"] > 1000 and sent["ok"] == 0, sent
    during = [r for r in rejected if r["ts"] >= t_flood and r["key"].endswith("jdist/lease")]
    reasons = {r["reason"].split(" (")[0] for r in during}
    assert "not signed" in reasons, reasons
    assert any("new incarnations of pc1" in r or "bad signature" in r for r in reasons), reasons
    # Rate-limited: a flood of tens of thousands leaves a few records a second, the rest counted.
    assert len(during) <= 12 * (time.time() - t_flood), len(during)
    assert sum(r["suppressed"] for r in during) > 1000
    assert flooded <= 1.5 * quiet, (quiet, flooded)
    print(f"\nattack 9: {sent['sent']} queries in {sent['seconds']} s ({sent['unsigned']} unsigned, "
          f"{sent['forged']} under pc1's credential with random signatures), {sent['refused']} refusals "
          f"answered, {sent['timeout']} timed out, {sent['ok']} accepted; makespan quiet {quiet:.2f} s, flooded {flooded:.2f} s "
          f"({flooded / quiet:.2f}x); robots lost 0; {len(during)} message_rejected records "
          f"(+{sum(r['suppressed'] for r in during)} suppressed); reasons {sorted(reasons)}")


async def _copying_queryable(session: zenoh.Session, key: str, copies: list[bytes]) -> Any:
    """A listen-only queryable: keeps what it gets and answers nothing."""
    def on_query(query: zenoh.Query) -> None:
        if query.payload is not None:
            copies.append(query.payload.to_bytes())
        query.drop()

    return session.declare_queryable(key, zenoh.handlers.Callback(on_query, indirect=False))


def test_a_copied_pause_is_refused_after_4100_incarnations_and_by_a_restarted_jdist(tmp_path):
    site = SignedSite(tmp_path).start()
    p = site.site.prefix
    plan = SitePlan.of(site.site)
    control = f"{p}/jdist/control"
    rows: list[str] = []

    async def attack() -> None:
        operator = await load_pc(site.keys / "operator", plan).open_transport("operator", connect=[site.endpoint])
        spy = await Transport.open(p, connect=[site.endpoint])  # no key
        copies: list[bytes] = []
        queryable = await _copying_queryable(spy._session, control, copies)
        thief = load_pc(site.keys / "pc1", plan)
        stolen = thief.signer_for("pc1")
        try:
            await asyncio.sleep(0.5)  # no event says a listen-only queryable reached the router (a probe would pause J_Dist)
            for op in ("pause", "unpause"):
                answer = await operator.ask(control, json.dumps({"op": op}).encode(), timeout=5.0)
                assert answer.ok, answer
            pause = next(c for c in copies if b'"pause"' in c)

            async def replay(what: str) -> None:
                answer = await spy.ask(control, pause, timeout=5.0)
                assert answer.outcome.value == "refused", (what, answer)
                rows.append(f"{what}: refused ({answer.reason.rsplit('rejected: ', 1)[-1]})")

            await replay("copied pause, replayed")
            # 4,100 fresh incarnations of the stolen key, each a valid signed status query.
            status = f"{p}/jdist/status"
            outcomes: dict[str, int] = {}
            for _ in range(4100):
                guard = SiteGuard(stolen, thief.trust, plan)
                answer = await spy.ask(status, guard.seal(status, b""), timeout=5.0)
                outcomes[answer.outcome.value] = outcomes.get(answer.outcome.value, 0) + 1
            assert outcomes.get("acked", 0) >= 64, outcomes  # more than a signer's windows went through
            rows.append(f"4100 fresh incarnations of pc1: {outcomes} (refusals of unverified input are "
                        "answered at most 100 a second, the rest dropped)")
            await asyncio.sleep(1.2)  # that allowance refills: the replay's refusal is answered
            await replay("copied pause after 4100 incarnations")
        finally:
            queryable.undeclare()
            await spy.close()
            await operator.close()
        site.stash = pause  # type: ignore[attr-defined]

    try:
        site.batch("before", 2)
        asyncio.run(attack())
        restarted = site.restart_jdist()

        async def after_restart() -> None:
            spy = await Transport.open(p, connect=[site.endpoint])
            try:
                await waits.routed(spy, f"{p}/alive/node/*")
                answer = await spy.ask(control, site.stash, timeout=5.0)  # type: ignore[attr-defined]
                assert answer.outcome.value == "refused", answer
                rows.append(f"copied pause to J_Dist restarted {time.time() - restarted:.1f} s ago: refused "
                            f"({answer.reason.rsplit('rejected: ', 1)[-1]})")
            finally:
                await spy.close()

        asyncio.run(after_restart())
        site.batch("after", 2)  # the site was not paused by the replay
        rejected = _judge(site)
    finally:
        site.close()
    records = site.records()
    assert len([r for r in records if r.get("kind") == "distributor_paused"]) == 1
    on_control = [r for r in rejected if r["key"].endswith("jdist/control")]
    reasons = " | ".join(r["reason"] for r in on_control)
    assert "replayed message" in reasons and "before this receiver started" in reasons, reasons
    offsets = ClockMarks(site.state).load()  # what the restart read, as J_Dist wrote it again
    assert {"pc1", "operator"} <= set(offsets) and all(abs(v) < 1.0 for v in offsets.values()), offsets
    print("\nattack 10:\n  " + "\n  ".join(rows))


# -- the guard on its own: what the site tests above rely on ------------------------------------------

P = "teop/t"  # chain_site's prefix
LEASE = f"{P}/jdist/lease"
CONTROL = f"{P}/jdist/control"
STATUS = f"{P}/jdist/status"
BODY = b'{"robot":"R1"}'


def _reason(guard: SiteGuard, key: str, payload: bytes) -> str:
    try:
        guard.open(key, payload)
    except MessageRejected as exc:
        return exc.reason
    raise AssertionError(f"accepted on {key}")


def _forged(cred: bytes, body: bytes = BODY) -> bytes:
    head = (MAGIC + bytes([ALG_ED25519]) + len(cred).to_bytes(2, "big") + cred + os.urandom(8)
            + (1).to_bytes(8, "big") + int(time.time() * 1000).to_bytes(8, "big"))
    return head + os.urandom(64) + body


def test_forged_signatures_under_a_real_credential_are_refused_before_the_signature_check():
    sec = SiteSecurity.ephemeral(chain_site(robots=3))
    jd, r1 = sec.guard("jdist"), sec.guard("R1")
    assert jd.open(LEASE, r1.seal(LEASE, BODY)) == BODY  # R1's real incarnation is known here
    cred = sec.signer_for("R1").credential.raw
    t0 = time.monotonic()
    reasons: Counter[str] = Counter()
    for i in range(3000):
        reasons[_reason(jd, LEASE, _forged(cred)).split(" over ")[0]] += 1
        if i % 500 == 0:  # the real sender keeps getting through, during the flood
            assert jd.open(LEASE, r1.seal(LEASE, BODY)) == BODY
    elapsed = time.monotonic() - t0
    lim = Limits()
    # Signatures checked: the burst of new incarnations and its refill, no more (R1 hosts one node).
    assert reasons["bad signature"] <= lim.fresh_burst + lim.fresh_per_s * elapsed + 1, reasons
    assert reasons["rate limit: new incarnations of R1"] >= 3000 - reasons["bad signature"], reasons
    # Garbage where a credential goes: refused before the CA is asked.
    junk = Counter(_reason(jd, LEASE, _forged(os.urandom(len(cred)))).split(" over ")[0] for _ in range(400))
    assert junk["rate limit: new incarnations of ?"] >= 400 - lim.fresh_burst - 10, junk
    # Credentials of made-up names (each its own allowance): the CA checks a bounded number a second.
    made_up: Counter[str] = Counter()
    for i in range(600):
        body = json.dumps({"n": f"pc{i}", "s": P, "r": ["host"], "nd": ["R1"], "pk": "00" * 32, "na": 0}).encode()
        made_up[_reason(jd, LEASE, _forged(len(body).to_bytes(2, "big") + body + os.urandom(64)))] += 1
    assert made_up["rate limit: too many unknown credentials"] >= 600 - 4 * lim.credentials_per_s - 30, made_up


def test_replay_windows_evict_the_idlest_and_never_reopen_a_replay():
    site = chain_site(robots=3)
    sec = SiteSecurity.ephemeral(site, limits=Limits(signer_windows=4, peers=6))
    now = [time.time()]
    jd = SiteGuard(sec.signer_for("jdist"), sec.trust, sec.plan, sec.limits, clock=lambda: now[0])
    op = SiteGuard(sec.signer_for("operator"), sec.trust, sec.plan, clock=lambda: now[0])
    pause = op.seal(CONTROL, b'{"op":"pause"}')
    assert jd.open(CONTROL, pause)
    now[0] += 0.01
    # Fresh incarnations of a stolen key push out that key's own windows, not the operator's.
    for _ in range(40):  # (a millisecond apart: a new incarnation dated as an evicted one's last is refused)
        now[0] += 0.002
        jd.open(STATUS, SiteGuard(sec.signer_for("R1"), sec.trust, sec.plan, clock=lambda: now[0]).seal(STATUS, b""))
    assert _reason(jd, CONTROL, pause) == "replayed message"
    # Other signers fill the table: the idlest signer's window (the operator's) goes, its floor stays.
    for name in ("R2", "R3", "log"):
        now[0] += 0.01
        jd.open(STATUS, SiteGuard(sec.signer_for(name), sec.trust, sec.plan, clock=lambda: now[0]).seal(STATUS, b""))
    assert "before the last one it forgot" in _reason(jd, CONTROL, pause)
    now[0] += 0.01
    assert jd.open(CONTROL, op.seal(CONTROL, b'{"op":"unpause"}'))  # the operator, later, still gets in


def test_a_message_dated_before_the_receiver_started_is_refused():
    sec = SiteSecurity.ephemeral(chain_site(robots=3))
    now = [time.time()]
    r1 = SiteGuard(sec.signer_for("R1"), sec.trust, sec.plan, clock=lambda: now[0])
    old = r1.seal(LEASE, BODY)
    now[0] += 1.0  # J_Dist restarts a second later: well within the 120 s skew
    jd = SiteGuard(sec.signer_for("jdist"), sec.trust, sec.plan, clock=lambda: now[0])
    assert "dated 1.0 s before this receiver started" in _reason(jd, LEASE, old)
    assert jd.open(LEASE, r1.seal(LEASE, BODY)) == BODY  # what R1 sends now counts


async def test_refusals_of_unsigned_input_are_not_signed_and_a_verified_senders_are():
    site = chain_site(robots=3)
    sec = SiteSecurity.ephemeral(site)
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = await sec.open_transport("jdist", mode="router", listen=[ep])
    client = await sec.open_transport("R1", connect=[ep])
    raw = zenoh.open(zenoh_config(mode="client", connect=[ep]))
    try:
        async def lease(payload: bytes, _key: str) -> bytes:
            return b"granted"

        server.serve(LEASE, lease)
        await waits.served(client, LEASE)
        got: list[bytes] = []
        for reply in raw.get(LEASE, payload=BODY, timeout=2.0):
            got.append(reply.err.payload.to_bytes() if reply.err is not None else b"ok")
        assert got == [b"teop:rejected: not signed"]  # plain text: no signing work for garbage
        assert (await client.ask(LEASE, BODY, timeout=2.0)).ok
        refused = await client.ask(LEASE, b'{"robot":"R2"}', timeout=2.0)  # signed, so R1 can trust it
        assert refused.outcome.value == "refused" and "does not host 'R2'" in refused.reason, refused
    finally:
        raw.close()
        await client.close()
        await server.close()


def test_the_flood_and_replay_bounds_are_set_in_the_security_table():
    spec = parse_security({"keys": "/k", "fresh_per_s": 5, "fresh_burst": 10, "signer_windows": 32,
                           "start_grace_s": 1.5}, "site.toml")
    assert (spec.limits.fresh_per_s, spec.limits.fresh_burst, spec.limits.signer_windows,
            spec.limits.start_grace_s) == (5.0, 10.0, 32, 1.5)
    with pytest.raises(ConfigError, match="security.signer_windows"):
        parse_security({"keys": "/k", "signer_windows": 0}, "site.toml")


def test_a_restarted_receiver_hears_a_lagging_clock_at_once_and_still_refuses_its_old_messages(tmp_path):
    sec = SiteSecurity.ephemeral(chain_site(robots=3))
    now = [time.time() - 60]
    jd = SiteGuard(sec.signer_for("jdist"), sec.trust, sec.plan, clock=lambda: now[0])  # up a minute
    now[0] += 60
    r1 = SiteGuard(sec.signer_for("R1"), sec.trust, sec.plan, clock=lambda: now[0] - 5.0)  # 5 s behind
    old = r1.seal(LEASE, BODY)
    assert jd.open(LEASE, old) == BODY
    marks = ClockMarks(tmp_path / "jdist.state")
    assert marks.save(jd.clock_offsets())
    assert -5.05 < marks.load()["R1"] <= -4.99
    now[0] += 2.0  # J_Dist restarts
    new = r1.seal(LEASE, BODY)  # sent after the restart, dated 3 s before it by J_Dist's clock
    naive = SiteGuard(sec.signer_for("jdist"), sec.trust, sec.plan, clock=lambda: now[0])
    assert "before this receiver started" in _reason(naive, LEASE, new)  # what the offsets are for
    restarted = SiteGuard(sec.signer_for("jdist"), sec.trust, sec.plan, clock=lambda: now[0])
    restarted.restore_offsets(marks.load())
    assert "before this receiver started (by its clock)" in _reason(restarted, LEASE, old)
    assert restarted.open(LEASE, new) == BODY
    assert ClockMarks(tmp_path / "none.state").load() == {}
