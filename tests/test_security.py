"""The transport guard on its own: envelopes, replay, authorisation by key and role, grants, bounds."""

from __future__ import annotations

import json

import pytest

from teop_hw.errors import MessageRejected
from teop_hw.security import Limits, SiteSecurity, json_depth_ok

from .conftest import chain_site

P = "teop/t"  # chain_site's prefix


@pytest.fixture(scope="module", params=["sign", "hmac"])
def sec(request):
    return SiteSecurity.ephemeral(chain_site(robots=3, jobs=1, tasks=3), mode=request.param)


def _agent(**over):
    d = {"v": 1, "id": "J1:0:T1", "site": P, "job": "J1", "seq": 0,
         "tasks": [{"task": "T1", "resources": ["psi1"], "program": [{"op": "sort"}], "duration_s": 0.05}],
         "serves": None, "sets": {"job": "J1", "seq": 0, "task": "T2"}, "epoch": 0, "mode": "roaming",
         "hop_seq": 1, "hops": 0, "visits": {}, "misses": 0, "outcome": None, "plan": ["T1", "T2", "T3"],
         "plan_version": 0, "inc": "abcd", "rerun": False}
    d.update(over)
    return json.dumps(d, separators=(",", ":")).encode()


def _reason(guard, key, payload):
    with pytest.raises(MessageRejected) as info:
        guard.open(key, payload)
    return info.value.reason


def test_prefix_matches_the_test_site():
    assert chain_site().prefix == P


def test_a_sealed_message_opens_once(sec):
    r1, r2 = sec.guard("R1"), sec.guard("R2")
    key = f"{P}/node/R1/owner"
    sealed = r1.seal(key, b"hello")
    # R1's twin (same key) may ask who hosts R1; R2 may not.
    assert "does not host R1" in _reason(sec.guard("R1"), key, r2.seal(key, b"x"))
    twin = sec.guard("R1")
    assert twin.open(key, sealed) == b"hello"
    assert "replayed" in _reason(twin, key, sealed)


def test_unsigned_tampered_and_moved_messages_are_refused(sec):
    jd, r1 = sec.guard("jdist"), sec.guard("R1")
    key = f"{P}/jdist/lease"
    assert "not signed" in _reason(jd, key, b'{"robot":"R1"}')
    sealed = r1.seal(key, b'{"robot":"R1"}')
    assert "bad signature" in _reason(jd, key, sealed[:-2] + b'2}')
    assert "bad signature" in _reason(jd, f"{P}/jdist/freed", sealed)  # moved to another key
    assert jd.open(key, sealed) == b'{"robot":"R1"}'


def test_roles_decide_who_sends_and_who_speaks(sec):
    jd, r1, r3, op = sec.guard("jdist"), sec.guard("R1"), sec.guard("R3"), sec.guard("operator")
    # a host may renew its own lease, never another robot's
    assert "does not host 'R2'" in _reason(jd, f"{P}/jdist/lease", r1.seal(f"{P}/jdist/lease", b'{"robot":"R2"}'))
    # operators order the distributor; hosts may not
    ctl = f"{P}/jdist/control"
    assert jd.open(ctl, op.seal(ctl, b'{"op":"pause"}')) == b'{"op":"pause"}'
    assert "may not send to the distributor" in _reason(jd, ctl, r1.seal(ctl, b'{"op":"pause"}'))
    # only the distributor publishes standing orders
    cs = f"{P}/control/state"
    assert "may not speak for the distributor" in _reason(r3, cs, r1.seal(cs, b"{}"))
    assert r3.open(cs, jd.seal(cs, b"{}")) == b"{}"
    # only R3's host answers on R3's inbox (a reply R1 forges for it is refused)
    inbox = f"{P}/node/R3/inbox"
    assert "may not speak for node R3" in _reason(r1, inbox, r1.seal(inbox, b"ack"))
    assert r1.open(inbox, r3.seal(inbox, b"ack")) == b"ack"
    # a beacon names the robot its signer hosts
    assert "sent the state of 'R2'" in _reason(r3, f"{P}/state/*", r1.seal(f"{P}/state/*", b'{"robot":"R2"}'))
    assert "may not speak for node R2" in _reason(r3, f"{P}/state/R2", r1.seal(f"{P}/state/R2", b'{"robot":"R2"}'))
    # an unknown key or another site's key: nobody
    assert "no one may send" in _reason(jd, "other/site/jdist/lease", r1.seal("other/site/jdist/lease", b"{}"))


def test_only_granted_agents_enter_a_node(sec):
    jd, r1, r2 = sec.guard("jdist"), sec.guard("R1"), sec.guard("R2")
    inbox2 = f"{P}/node/R2/inbox"
    # R1 (a neighbour of R2) forwards an agent it made up: no grant
    assert "carries no grant" in _reason(r2, inbox2, r1.seal(inbox2, _agent()))
    # the distributor's guard grants what it sends; R1 passes the grant on
    granted = r1.open(f"{P}/node/R1/inbox", jd.seal(f"{P}/node/R1/inbox", _agent()))
    assert json.loads(granted)["grant"]
    forwarded = json.loads(granted)
    forwarded["hop_seq"], forwarded["visits"] = 2, {"R1": 0}  # what a hop changes
    assert r2.open(inbox2, r1.seal(inbox2, json.dumps(forwarded).encode()))
    # the grant covers the tasks: EVIL with the real grant is refused
    evil = dict(forwarded, tasks=[{"task": "EVIL", "resources": ["psi1", "psi2", "psi3"],
                                   "program": [{"op": "wait", "seconds": 1e9}], "duration_s": 1e9}])
    assert "grant does not match" in _reason(r2, inbox2, r1.seal(inbox2, json.dumps(evil).encode()))
    # a granted agent with a poisoned hop number is refused before anything remembers it
    poisoned = dict(forwarded, hop_seq=10**12)
    assert "hop_seq 1000000000000 out of bounds" in _reason(r2, inbox2, r1.seal(inbox2, json.dumps(poisoned).encode()))
    # and the epoch: a copy claiming a later epoch is refused
    later = dict(forwarded, epoch=7)
    assert "grant does not match" in _reason(r2, inbox2, r1.seal(inbox2, json.dumps(later).encode()))


def test_the_distributor_grants_a_reissued_copy_anew(sec):
    jd, r1 = sec.guard("jdist"), sec.guard("R1")
    inbox = f"{P}/node/R1/inbox"
    first = json.loads(r1.open(inbox, jd.seal(inbox, _agent())))
    again = dict(first, epoch=1)  # re-issued with the old grant still in it
    assert r1.open(inbox, jd.seal(inbox, json.dumps(again).encode()))


def test_a_host_passes_on_a_grant_its_payload_lost(sec):
    jd, r1, r2 = sec.guard("jdist"), sec.guard("R1"), sec.guard("R2")
    r1.open(f"{P}/node/R1/inbox", jd.seal(f"{P}/node/R1/inbox", _agent()))
    inbox2 = f"{P}/node/R2/inbox"
    assert r2.open(inbox2, r1.seal(inbox2, _agent(hop_seq=2)))  # no grant field: R1's guard adds it


def test_a_task_other_than_the_sites_needs_an_edit(sec):
    jd, r1 = sec.guard("jdist"), sec.guard("R1")
    inbox = f"{P}/node/R1/inbox"
    odd = [{"task": "T1", "resources": ["psi1"], "program": [{"op": "wait", "seconds": 9}], "duration_s": 0.05}]
    assert "not the site's definition" in _reason(r1, inbox, jd.seal(inbox, _agent(tasks=odd)))
    assert r1.open(inbox, jd.seal(inbox, _agent(tasks=odd, plan_version=2)))  # a replace edit, granted


def test_returns_releases_and_claims_name_the_signers_robot(sec):
    """The guard checks that the robot a message names is the signer's; whether that robot
    holds the agent is J_Dist's book's to say (tests/hostile/test_state_attacks.py)."""
    jd, r1, r2 = sec.guard("jdist"), sec.guard("R1"), sec.guard("R2")
    claim = json.dumps({"robot": "R2", "agent": ["J1:0:T1", "abcd", 0], "job": "J1", "seq": 0}).encode()
    assert "does not host 'R2' (claim)" in _reason(jd, f"{P}/jdist/claim", r1.seal(f"{P}/jdist/claim", claim))
    jd.open(f"{P}/jdist/claim", r2.seal(f"{P}/jdist/claim", claim))
    granted = json.loads(r2.open(f"{P}/node/R2/inbox", jd.seal(f"{P}/node/R2/inbox", _agent())))
    back = dict(granted, mode="returning", outcome={"ok": True, "robot": "R2"})
    inbox = f"{P}/jdist/inbox"
    # R1 returns R2's agent with an outcome on R2 (done, failed, or held): refused
    for outcome in ({"ok": True, "robot": "R2"}, {"ok": False, "robot": "R2"}, {"ok": True}):
        forged = dict(back, outcome=outcome)
        assert "returned agent" in _reason(jd, inbox, r1.seal(inbox, json.dumps(forged).encode()))
    assert jd.open(inbox, r2.seal(inbox, json.dumps(back).encode()))
    rel = json.dumps({"agent": "J1:0:T1", "epoch": 0, "inc": "abcd", "robot": "R2", "resources": ["psi1"]})
    assert "does not host 'R2' (release)" in _reason(jd, f"{P}/jdist/release",
                                                     r1.seal(f"{P}/jdist/release", rel.encode()))
    # no cache of claims any host could fill decides: R1's release naming R1 passes the guard
    mine = json.dumps({"agent": "J1:0:T1", "epoch": 0, "inc": "abcd", "robot": "R1", "resources": ["psi1"]})
    assert jd.open(f"{P}/jdist/release", r1.seal(f"{P}/jdist/release", mine.encode()))


def test_event_batches_come_from_their_source_and_hold_events(sec):
    log, r1, jd = sec.guard("log"), sec.guard("R1"), sec.guard("jdist")
    key = f"{P}/events/inbox"

    def batch(source, *records):
        return json.dumps({"stream": f"{source}/b.0", "source": source, "low": 1,
                           "records": list(records)}).encode()

    ok = {"ts": 1.0, "kind": "task_end", "robot": "R1", "id": "R1/b.0/1"}
    assert log.open(key, r1.seal(key, batch("R1", ok)))
    assert "may not write job_done" in _reason(log, key, r1.seal(key, batch("R1", {"ts": 1.0, "kind": "job_done",
                                                                                   "job": "J1"})))
    assert "may not write records of 'jdist'" in _reason(log, key, r1.seal(key, batch("jdist", ok)))
    assert "not an event" in _reason(log, key, r1.seal(key, batch("R1", {"robot": 5})))
    assert "record for 'R2'" in _reason(log, key, r1.seal(key, batch("R1", dict(ok, robot="R2"))))
    assert log.open(key, jd.seal(key, batch("jdist", {"ts": 1.0, "kind": "job_done", "job": "J1"})))


def test_bounds_size_depth_and_rate(sec):
    lim = Limits(max_payload=10_000, max_depth=8, rate_per_s=1.0, burst=3.0)
    small = SiteSecurity(sec.plan, sec.trust, sec.signers, lim)
    jd, r1 = small.guard("jdist"), small.guard("R1")
    key = f"{P}/jdist/status"
    assert "bytes" in _reason(jd, key, r1.seal(key, b"x" * 20_000))
    assert "nested deeper" in _reason(jd, key, r1.seal(key, b"[" * 9 + b"]" * 9))
    assert jd.open(key, r1.seal(key, b"[" * 8 + b"]" * 8))
    jd1 = small.guard("jdist")
    assert "nested deeper" in _reason(jd1, key, r1.seal(key, b" \n" + b"[" * 9 + b"]" * 9))  # leading blanks too
    assert jd1.open(key, r1.seal(key, b"refused: [" * 20))  # a text, not JSON: no depth to check
    jd2 = small.guard("jdist")
    for _ in range(3):
        jd2.open(key, r1.seal(key, b""))
    assert "rate limit" in _reason(jd2, key, r1.seal(key, b""))
    # another peer is not starved by R1's flood
    assert jd2.open(key, small.guard("R2").seal(key, b"")) == b""


def test_old_and_future_messages_are_refused(sec):
    now = [1000.0]
    from teop_hw.security import SiteGuard

    old = SiteGuard(sec.signer_for("R1"), sec.trust, sec.plan, clock=lambda: now[0])
    jd = sec.guard("jdist")
    assert "stale or future" in _reason(jd, f"{P}/jdist/status", old.seal(f"{P}/jdist/status", b""))


def test_a_credential_of_another_site_is_refused(sec):
    other = SiteSecurity.ephemeral(chain_site(robots=3, jobs=1, tasks=3), mode="sign")
    jd = sec.guard("jdist")
    stranger = other.guard("R1").seal(f"{P}/jdist/status", b"")
    reason = _reason(jd, f"{P}/jdist/status", stranger)
    assert any(w in reason for w in ("CA", "scheme", "signature")), reason


def test_depth_check_skips_strings_and_counts_levels():
    assert json_depth_ok(b'{"a":"[[[[[[[[[[[[[[["}', 2)
    assert json_depth_ok(b'[[1],[2],{"x":[3]}]', 3)
    assert not json_depth_ok(b'[[1],[2],{"x":[3]}]', 2)
    assert not json_depth_ok(b"[" * 100_000, 32)
    assert json_depth_ok(b'["\\"[[[[", "\\\\", [[]]]', 3)
