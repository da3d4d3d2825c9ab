"""The wire protocol: key names, typed messages with today's field names, one decode at the
boundary that only ever fails as a typed project error, bounded agent payloads."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teop_hw import protocol as wire
from teop_hw.agent import VISIT_MEMORY, AgentTask, MigrationPolicy, MobileAgent
from teop_hw.errors import AgentRejected, TransportError
from teop_hw.model import FREE, RobotState, Step
from teop_hw.runner import SiteRun

from .conftest import chain_site
from .waits import until

SITE = "teop/t"


def _agent(**kw) -> MobileAgent:
    base = dict(id="J1:0:T2", site=SITE, job="J1", seq=0,
                tasks=[AgentTask("T2", ("psi2",), (Step("sort"), Step("add", (("value", 3),))), 0.05)],
                serves=RobotState("J1", 0, "T2"), sets=FREE)
    base.update(kw)
    return MobileAgent(**base)  # type: ignore[arg-type]


# -- keys -----------------------------------------------------------------------------------------

def test_keys_are_the_ones_the_site_uses_and_refuse_wildcards():
    assert wire.node_inbox("R1") == "node/R1/inbox"
    assert wire.state("R2") == "state/R2" and wire.BEACONS == "state/*"
    assert wire.alive_node("X1") == "alive/node/X1" and wire.ALIVE_NODES == "alive/node/*"
    assert wire.JDIST_CLAIM == "jdist/claim" and wire.JDIST_RETURN == "jdist/inbox"
    assert wire.log("R1") == "log/R1" and wire.EVENTS_INBOX == "events/inbox"
    for bad in ("*", "R1/inbox", "**", "a$b", ""):
        with pytest.raises(ValueError):
            wire.node_inbox(bad)


# -- agents ---------------------------------------------------------------------------------------

def test_agent_wire_keeps_todays_field_names():
    agent = _agent(outcome={"ok": True, "robot": "R1", "now": ["T2", "T3"]}, plan=["T1", "T2"],
                   inc="abcd", grant="sig.123")
    d = json.loads(agent.to_bytes())
    assert set(d) == {"v", "type", "id", "site", "job", "seq", "tasks", "serves", "sets", "epoch", "mode",
                      "hop_seq", "hops", "visits", "misses", "outcome", "plan", "plan_version", "inc",
                      "rerun", "grant", "booked_for"}
    assert d["type"] == "agent" and d["v"] == 1 and d["sets"] is None
    assert d["serves"] == {"job": "J1", "seq": 0, "task": "T2"}
    assert d["tasks"] == [{"task": "T2", "resources": ["psi2"],
                           "program": [{"op": "sort"}, {"op": "add", "value": 3}], "duration_s": 0.05}]
    assert b'"grant":"sig.123"' in agent.to_bytes()  # compact: the guard finds it as is


def test_agent_round_trip_and_a_hand_written_legacy_payload():
    agent = _agent(outcome={"ok": False, "reason": "x", "cancelled": True}, grant="g", rerun=True, epoch=3)
    back = MobileAgent.from_bytes(agent.to_bytes(), site=SITE)
    assert back == agent
    # What the hand-written codec produced (no "type", no "grant", spaces) still decodes.
    legacy = json.loads(agent.to_bytes())
    del legacy["type"], legacy["grant"]
    old = MobileAgent.from_bytes(json.dumps(legacy).encode(), site=SITE)
    assert old.key == agent.key and old.tasks == agent.tasks and old.grant == ""
    assert isinstance(wire.decode_inbox(json.dumps(legacy).encode()), wire.AgentWire)


@pytest.mark.parametrize("change, reason", [
    (lambda d: d.update(site="teop/other"), "belongs to site"),
    (lambda d: d["tasks"][0]["program"][0].update(op="exec"), "unknown op"),
    (lambda d: d["tasks"][0].update(duration_s=0), "duration_s"),
    (lambda d: d["tasks"][0].update(duration_s=1e9), "duration_s"),
    (lambda d: d.update(tasks=[]), "at least one task"),
    (lambda d: d.update(mode="sleeping"), "mode"),
    (lambda d: d.update(epoch="1"), "epoch"),
    (lambda d: d.update(extra=1), "unknown field"),
    (lambda d: d.update(outcome={"ok": {"deep": 1}}), "outcome"),
])
def test_a_malformed_agent_is_refused_with_a_reason(change, reason):
    d = json.loads(_agent().to_bytes())
    change(d)
    with pytest.raises(AgentRejected, match=reason):
        MobileAgent.from_bytes(json.dumps(d).encode(), site=SITE)


def test_a_long_reason_is_cut_so_the_agent_still_goes_home():
    agent = _agent(outcome={"ok": False, "reason": "x" * 100_000, "robot": "R1"})
    back = MobileAgent.from_bytes(agent.to_bytes(), site=SITE)
    assert back.outcome is not None and back.outcome["reason"].endswith("...")
    assert len(back.outcome["reason"]) == wire.MAX_TEXT and back.outcome["robot"] == "R1"
    assert agent.outcome is not None and len(agent.outcome["reason"]) == 100_000  # the agent's own copy kept


def test_size_and_depth_limits_are_typed_errors():
    with pytest.raises(AgentRejected, match="bytes"):
        wire.decode_inbox(b" " * (wire.MAX_MESSAGE_BYTES + 1))
    deep = b'{"type":"agent","outcome":' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    with pytest.raises(AgentRejected, match="malformed"):
        wire.decode_inbox(deep)
    d = json.loads(_agent().to_bytes())
    d["tasks"][0]["program"] = json.loads("[" * 500 + "]" * 500)
    with pytest.raises(AgentRejected, match="program"):
        MobileAgent.from_bytes(json.dumps(d).encode(), site=SITE)
    with pytest.raises(TransportError, match="claim verdict"):
        wire.decode_reply(b"[1]", wire.ClaimVerdict, what="claim verdict")


def test_a_program_is_validated_once_not_on_every_hop():
    raw = json.dumps([{"op": "wait", "seconds": 0.25}, {"op": "sort"}]).encode()
    first = wire.program_of(raw, task="T9")
    assert first == (Step("wait", (("seconds", 0.25),)), Step("sort"))
    assert wire.program_of(raw, task="T9") is first  # the same bytes: the checked steps, not a re-parse
    agent = MobileAgent.from_bytes(_agent().to_bytes(), site=SITE)
    again = MobileAgent.from_bytes(agent.to_bytes(), site=SITE)
    assert again.tasks[0].program is agent.tasks[0].program


def test_visit_memory_is_bounded_and_keeps_the_most_recent_nodes():
    agent = _agent()
    for i in range(1000):
        agent.hops = i
        agent.remember(f"N{i}")
    assert len(agent.visits) == VISIT_MEMORY
    assert list(agent.visits) == [f"N{i}" for i in range(1000 - VISIT_MEMORY, 1000)]
    agent.remember("N940")  # visited again: now the most recent, not forgotten next
    assert list(agent.visits)[-1] == "N940" and len(agent.visits) == VISIT_MEMORY
    size = len(agent.to_bytes())
    for i in range(1000, 5000):
        agent.hops = i
        agent.remember(f"N{i}")
    assert len(agent.to_bytes()) <= size + 3 * VISIT_MEMORY  # longer names only: it does not grow with the walk
    # the order survives the wire, so the least recent node is still forgotten first
    back = MobileAgent.from_bytes(agent.to_bytes(), site=SITE)
    assert list(back.visits) == list(agent.visits)
    # a forgotten node counts as never visited: the conscientious walk goes there first
    assert MigrationPolicy().next_hop(back, ["N4999", "N0"]) == "N0"


def test_a_custom_memory_bounds_the_walk_too():
    agent = _agent()
    policy = MigrationPolicy(memory=3)
    for i, n in enumerate("ABCDE"):
        agent.hops = i
        agent.remember(n, policy.memory)
    assert list(agent.visits) == ["C", "D", "E"]


# -- other messages -------------------------------------------------------------------------------

def test_messages_round_trip_with_todays_field_names():
    cases = [
        (wire.Beacon("R1", wire.StateWire("J1", 0, "T2"), True, False),
         {"robot": "R1", "state": {"job": "J1", "seq": 0, "task": "T2"}, "busy": True, "accepting": False,
          "working": None}),
        (wire.Beacon("R1", None, True, True, wire.StateWire("J1", 0, "T1")),
         {"robot": "R1", "state": None, "busy": True, "accepting": True,
          "working": {"job": "J1", "seq": 0, "task": "T1"}}),
        (wire.Claim("R1", ("a", "i", 2), "J1", 0), {"robot": "R1", "agent": ["a", "i", 2], "job": "J1", "seq": 0}),
        (wire.Lease("R1", None, None, True), {"robot": "R1", "state": None, "resident": None, "in_pool": True,
                                              "out": "", "link": "", "battery_mv": None, "threshold_mv": None}),
        (wire.Lease("R2", None, None, False, "battery", "ok", 6900.0, 7000.0),  # how it is, for the status
         {"robot": "R2", "state": None, "resident": None, "in_pool": False, "out": "battery", "link": "ok",
          "battery_mv": 6900.0, "threshold_mv": 7000.0}),
        (wire.ControlState(3, "inc", ["J1"], ["a"], [("a", "inc", 2)]),
         {"version": 3, "inc": "inc", "cancelled": ["J1"], "recalled": ["a"], "fenced": [["a", "inc", 2]]}),
        (wire.Release("a", 1, "R1", ["spot"], "inc"),
         {"agent": "a", "epoch": 1, "robot": "R1", "resources": ["spot"], "inc": "inc"}),
        (wire.Freed("J1", 0, "R1", ["T1"], 4), {"job": "J1", "seq": 0, "robot": "R1", "now": ["T1"], "stdb_version": 4}),
        (wire.Doubt(("a", "i", 0), "X1", "R1"), {"agent": ["a", "i", 0], "node": "X1", "reporter": "R1"}),
        (wire.Submission([{"id": "J9", "sequences": [["T1"]]}], "jobs.toml"),
         {"jobs": [{"id": "J9", "sequences": [["T1"]]}], "source": "jobs.toml"}),
        (wire.Custody("X1", [("a", "i", 0, False)], [("b", "i", 1, "R1", 0.5)]),
         {"node": "X1", "present": [["a", "i", 0, False]], "recent": [["b", "i", 1, "R1", 0.5]]}),
    ]
    for msg, today in cases:
        raw = wire.encode(msg)
        assert json.loads(raw) == today
        assert wire.decode(json.dumps(today).encode(), type(msg), what="x") == msg
    # replies the distributor writes by hand today decode as typed replies
    assert wire.decode_reply(b'{"ok": false, "stale": true}', wire.ClaimVerdict, what="v").stale
    grant = wire.decode_reply(b'{"ok": true, "lost": false, "inc": "ab", "control_version": 7}',
                              wire.LeaseGrant, what="g")
    assert grant.control_version == 7 and grant.inc == "ab"


def test_a_sequence_agent_is_tagged_and_its_edits_checked():
    from teop_hw.sequence import Edit, SequenceAgent, StateTransitionDB

    sa = SequenceAgent("seq:1", SITE, StateTransitionDB(1, [(1, Edit("delete", "T2"))]), ["R1"])
    msg = wire.decode_inbox(sa.to_bytes())
    assert isinstance(msg, wire.SequenceWire)
    back = wire.sequence_agent_of(msg, site=SITE)
    assert back.db.version == 1 and back.db.edits[0][1] == Edit("delete", "T2") and back.targets == ["R1"]
    bad = json.loads(sa.to_bytes())
    bad["db"]["edits"][0][1] = {"kind": "insert", "task": "T9"}  # insert needs "after"
    with pytest.raises(AgentRejected, match="after"):
        wire.sequence_agent_of(wire.decode_inbox(json.dumps(bad).encode()), site=SITE)
    with pytest.raises(AgentRejected, match="belongs to site"):
        wire.sequence_agent_of(msg, site="teop/other")


async def test_every_host_passes_the_grant_on_unchanged():
    site = chain_site(robots=1)
    async with SiteRun(site, events_path=None) as run:
        t = run.distributor.transport
        ghost = _agent(site=site.prefix, job="ghost", serves=RobotState("ghost", 0, "T2"), hop_seq=1,
                       grant="distributor-signature")
        assert await t.request(t.key(wire.node_inbox("X1")), ghost.to_bytes(), timeout=2.0) == wire.ACK
        seen: set[str] = set()
        def held() -> set:  # it walks X1 -> R1 -> X1 ...: look at the copies the hosts hold
            for node in ("R1", "X1"):
                seen.update(a.grant for k, a in run.host(node).present.items() if k[0] == ghost.id and a.hops > 1)
            return seen

        await until(held, 2.0, "a copy of the ghost past its first hop")
        assert seen == {"distributor-signature"}


# -- fuzz: whatever arrives, only typed project errors come out -------------------------------------

_json = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8)

_VALID = {
    "agent": json.loads(_agent(outcome={"ok": True, "now": ["T1"]}, plan=["T2"]).to_bytes()),
    "beacon": {"robot": "R1", "state": {"job": "J1", "seq": 0, "task": "T2"}, "busy": True, "accepting": True},
    "control": {"version": 1, "inc": "i", "cancelled": ["J1"], "recalled": [], "fenced": [["a", "i", 1]]},
    "claim": {"robot": "R1", "agent": ["a", "i", 0], "job": "J1", "seq": 0},
    "lease": {"robot": "R1", "state": None, "resident": ["a", "i", 0], "in_pool": True},
    "stdb": {"version": 1, "edits": [[1, {"kind": "move", "task": "T3", "after": "T1"}]]},
}


def _mutate(base: dict, path: list, value) -> bytes:
    d = json.loads(json.dumps(base))
    node = d
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return json.dumps(d).encode()


_AGENT_PATHS = [[k] for k in _VALID["agent"]] + [["tasks", 0, k] for k in ("task", "resources", "program", "duration_s")] \
    + [["tasks", 0, "program", 0], ["serves", "seq"], ["visits", "R1"], ["outcome", "ok"]]

_DECODERS = {
    "inbox": lambda b: wire.decode_inbox(b),
    "agent": lambda b: MobileAgent.from_bytes(b, site=SITE),
    "agent+sequence": lambda b: (lambda m: wire.sequence_agent_of(m, site=SITE) if isinstance(m, wire.SequenceWire)
                                 else MobileAgent.from_wire(m, site=SITE))(wire.decode_inbox(b)),
    "beacon": lambda b: wire.decode(b, wire.Beacon, what="beacon"),
    "control": lambda b: wire.decode(b, wire.ControlState, what="control state"),
    "claim": lambda b: wire.decode(b, wire.Claim, what="claim"),
    "verdict": lambda b: wire.decode_reply(b, wire.ClaimVerdict, what="claim verdict"),
    "lease": lambda b: wire.decode(b, wire.Lease, what="lease"),
    "grant": lambda b: wire.decode_reply(b, wire.LeaseGrant, what="lease grant"),
    "release": lambda b: wire.decode(b, wire.Release, what="release"),
    "freed": lambda b: wire.decode(b, wire.Freed, what="freed"),
    "doubt": lambda b: wire.decode(b, wire.Doubt, what="doubt"),
    "order": lambda b: wire.decode(b, wire.RobotOrder, what="order"),
    "custody": lambda b: wire.decode_reply(b, wire.Custody, what="custody"),
    "owner": lambda b: wire.decode_reply(b, wire.Owner, what="owner"),
    "events": lambda b: wire.decode(b, wire.EventBatch, what="event batch"),
    "submission": lambda b: wire.decode(b, wire.Submission, what="submission"),
    "stdb": lambda b: wire.stdb_of(wire.decode_reply(b, wire.StdbWire, what="stdb")),
    "program": lambda b: wire.program_of(b, task="T"),
}
_TYPED = (AgentRejected, TransportError)
_FUZZ = settings(max_examples=400, deadline=None, database=None, derandomize=True,
                 suppress_health_check=list(HealthCheck))


def _only_typed_errors(name: str, payload: bytes) -> None:
    try:
        _DECODERS[name](payload)
    except _TYPED as exc:
        assert str(exc) and "\n" not in str(exc).strip()  # one line, with a reason


@pytest.mark.parametrize("name", sorted(_DECODERS))
@_FUZZ
@given(payload=st.binary(max_size=40) | _json.map(lambda v: json.dumps(v).encode()))
def test_fuzz_random_input_gives_only_typed_errors(name, payload):
    _only_typed_errors(name, payload)


@pytest.mark.parametrize("name", ["inbox", "agent", "agent+sequence"])
@_FUZZ
@given(path=st.sampled_from(_AGENT_PATHS), value=_json)
def test_fuzz_agents_with_one_field_changed(name, path, value):
    _only_typed_errors(name, _mutate(_VALID["agent"], path, value))


@pytest.mark.parametrize("name, paths", [
    ("beacon", [["robot"], ["state"], ["busy"], ["state", "seq"]]),
    ("control", [["version"], ["fenced"], ["fenced", 0], ["cancelled"]]),
    ("claim", [["agent"], ["agent", 2], ["seq"]]),
    ("lease", [["resident"], ["state"], ["in_pool"]]),
    ("stdb", [["edits"], ["edits", 0], ["edits", 0, 1], ["version"]]),
])
@_FUZZ
@given(data=st.data())
def test_fuzz_messages_with_one_field_changed(name, paths, data):
    path = data.draw(st.sampled_from(paths))
    _only_typed_errors(name, _mutate(_VALID[name], path, data.draw(_json)))


@_FUZZ
@given(payload=st.binary(max_size=64))
def test_fuzz_truncated_and_spliced_agents(payload):
    good = json.dumps(_VALID["agent"]).encode()
    cut = len(payload) % len(good)
    _only_typed_errors("inbox", good[:cut] + payload)
    _only_typed_errors("agent", good[:cut] + payload + good[cut:])
