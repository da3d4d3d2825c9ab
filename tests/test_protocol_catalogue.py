"""The typed protocol's catalogues: every event kind the code writes is in the event catalogue
(and the checker, the guard and the writers' table read it), every key comes from protocol.py's
table, and the operator's replies and orders keep the JSON they had as dicts."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import msgspec
import pytest

from teop_hw import event_catalogue as cat
from teop_hw import events
from teop_hw import protocol as wire
from teop_hw.checker import check_records
from teop_hw.keys import node_keys
from teop_hw.security import DISTRIBUTOR_KINDS
from teop_hw.site_api import SiteState

ROOT = Path(__file__).resolve().parent.parent
SOURCES = sorted([*ROOT.glob("teop_hw/*.py"), *ROOT.glob("sim_backend/*.py"), *ROOT.glob("drivers/*.py")])
TYPES = {"id", "ids", "seqs", "int", "bool", "number", "text", "label", "object", "any"}


def _written_kinds() -> dict[str, str]:
    """Kinds the code writes: ``emit``/``note`` calls and ``{"kind": ...}`` records (kind -> file)."""
    constants = {k: v for k, v in vars(cat).items() if k.isupper() and isinstance(v, str)}
    found: dict[str, str] = {}
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            kind = None
            if isinstance(node, ast.Call) and node.args:
                name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
                if name in ("emit", "_emit", "note"):
                    arg = node.args[0]
                    if isinstance(arg, ast.IfExp):  # emit("a" if x else "b")
                        for branch in (arg.body, arg.orelse):
                            if isinstance(branch, ast.Constant) and isinstance(branch.value, str):
                                found.setdefault(branch.value, path.name)
                        continue
                    kind = arg.value if isinstance(arg, ast.Constant) else constants.get(getattr(arg, "id", ""))
            elif isinstance(node, ast.Dict):
                for k, v in zip(node.keys, node.values):
                    if isinstance(k, ast.Constant) and k.value == "kind" and isinstance(v, ast.Constant):
                        kind = v.value
            if isinstance(kind, str) and re.fullmatch(r"[a-z_]+", kind):
                found.setdefault(kind, path.name)
    return found


def test_every_kind_the_code_writes_is_catalogued():
    written = _written_kinds()
    assert len(written) > 30  # the scan sees the writers (a broken scan would pass vacuously)
    # ros2_robot's own stdout lines and the site files' node kinds are no event records
    missing = {k: f for k, f in written.items() if k not in cat.CATALOGUE and not k.startswith(cat.LIVE)
               and k not in ("robot", "relay", "ready", "cmd_vel_timeout")}
    assert not missing, f"event kinds written but not in teop_hw.event_catalogue: {missing}"


def test_entries_are_well_formed():
    assert events.CATALOGUE is cat.CATALOGUE
    constants = {v for k, v in vars(cat).items() if k.isupper() and isinstance(v, str)}
    for kind, e in cat.CATALOGUE.items():
        assert e.kind == kind and kind in constants
        assert e.writers and set(e.writers) <= {cat.HOST, cat.WORLD, cat.JDIST, cat.LOG}, kind
        assert e.doc and "\n" not in e.doc, kind
        for name, type_name in e.fields.items():
            assert type_name.lstrip("?") in TYPES, (kind, name, type_name)
        assert set(e.checked) <= set(e.fields), kind
        assert not kind.startswith(cat.LIVE)  # a console's own kinds are never logged


def test_writers_table_is_the_catalogues():
    assert events.writer_of("collision") == "world" and events.writer_of("job_done") == "jdist"
    assert events.writer_of("log_started") == "log" and events.writer_of("task_start") is None
    assert dict(events.WRITERS) == {k: e.writers[0] for k, e in cat.CATALOGUE.items() if e.reserved}
    assert DISTRIBUTOR_KINDS == {k for k, w in events.WRITERS.items() if w == "jdist"}
    assert cat.also_written_by(cat.WORLD) == {"records_dropped", "message_rejected", "message_refused"}


_VALUES = {"id": "R1", "ids": ["psi"], "seqs": [["T1"]], "int": 1, "bool": True}


@pytest.mark.parametrize("kind", sorted(k for k, e in cat.CATALOGUE.items()
                                        if any(not e.fields[f].startswith("?") for f in e.checked)))
def test_checker_requires_the_catalogues_fields(kind):
    e = cat.CATALOGUE[kind]
    required = [f for f in e.checked if not e.fields[f].startswith("?")]
    for gone in required:
        rec = {"ts": 1.0, "kind": kind, "id": f"jdist/b/{len(gone)}",
               **{f: _VALUES[e.fields[f]] for f in required if f != gone}}
        report = check_records([rec])
        assert any(f"lacks the field {gone!r}" in v for v in report.violations), (kind, gone, report.violations)


# -- keys ------------------------------------------------------------------------------------------------

def test_no_literal_keys_outside_the_table():
    offenders = [f"{p.name}:{n}" for p in ROOT.glob("teop_hw/*.py") if p.name != "protocol.py"
                 for n, line in enumerate(p.read_text().splitlines(), 1) if '.key("' in line]
    assert not offenders, offenders
    assert wire.node_stdb("R1") == "node/R1/stdb" and wire.central_robot("R1") == "central/robot/R1"
    with pytest.raises(ValueError):
        wire.node_stdb("R*")


# -- replies and orders keep today's JSON ------------------------------------------------------------------

def _same_json(struct: object, as_dict: dict) -> None:
    assert json.loads(wire.encode(struct)) == as_dict


def test_replies_decode_from_the_dicts_the_distributor_sends():
    sub = wire.decode_reply(json.dumps({"accepted": ["j1", "j2"]}).encode(), wire.SubmitReply, what="submit")
    assert sub.accepted == ["j1", "j2"]
    _same_json(sub, {"accepted": ["j1", "j2"]})
    edit = wire.decode_reply(json.dumps({"version": 7}).encode(), wire.EditReply, what="edit")
    assert edit.version == 7
    _same_json(edit, {"version": 7})
    # an order's answer: its line; a status order's answer carries the whole status besides
    ctl = wire.decode_reply(json.dumps({"applied": "R1 drained", "pool": ["R2"]}).encode(), wire.ControlReply,
                            what="order")
    assert ctl.applied == "R1 drained"
    status = {"jobs": {"j1": "done"}, "robots": ["R1"], "on_hold": {}}
    assert wire.decode_reply(json.dumps(status).encode(), wire.Status, what="status") == status
    with pytest.raises(wire.TransportError, match="malformed submit"):
        wire.decode_reply(b'{"accepted": "j1"}', wire.SubmitReply, what="submit")


def test_operator_orders_are_the_dicts_clients_sent():
    _same_json(wire.OperatorOrder("clear", robot="R1", by="ann", then="rerun"),
               {"op": "clear", "robot": "R1", "by": "ann", "then": "rerun"})
    _same_json(wire.OperatorOrder("cancel", job="j1"), {"op": "cancel", "job": "j1"})
    _same_json(wire.OperatorOrder("threshold", robot="R1", mv=6800.0), {"op": "threshold", "robot": "R1", "mv": 6800.0})
    _same_json(wire.OperatorOrder("status"), {"op": "status"})
    order = wire.decode(b'{"op": "clear", "robot": "R1", "by": "ann", "then": "fail"}', wire.OperatorOrder,
                        what="order")
    assert (order.op, order.robot, order.by, order.then) == ("clear", "R1", "ann", "fail")


def test_event_batch_and_ack_keep_their_bytes():
    enc = msgspec.json.Encoder(enc_hook=str)  # the event sink's encoder
    records = [{"ts": 1.5, "kind": "task_start", "id": "R1/b.0/1", "robot": "R1", "path": Path("/x")}]
    as_dict = {"stream": "R1/b.0", "source": "R1", "low": 1, "records": records}
    assert enc.encode(wire.EventBatch(stream="R1/b.0", source="R1", low=1, records=records)) == enc.encode(as_dict)
    assert enc.encode(wire.EventAck(3, 2)) == enc.encode({"acked": 3, "new": 2})
    old = wire.decode(b'{"stream": "R1/b.0", "records": [1, {"kind": "x"}]}', wire.EventBatch, what="event batch")
    assert (old.source, old.low, old.records) == ("", 0, [1, {"kind": "x"}])  # the log judges each record


# -- one table of owners and senders -----------------------------------------------------------------------

def test_every_queryable_key_has_an_access_row():
    for name in ("JDIST_RETURN", "JDIST_CLAIM", "JDIST_LEASE", "JDIST_RELEASE", "JDIST_FREED", "JDIST_DOUBT",
                 "JDIST_CONTROL", "JDIST_CONTROL_STATE", "JDIST_STDB", "JDIST_SUBMIT", "JDIST_STATUS", "JDIST_EDIT",
                 "CONTROL_STATE", "EVENTS_INBOX", "TELEMETRY_ROBOTS"):
        assert wire.access_of(getattr(wire, name)) is not None, name
    for key in (wire.node_inbox("R1"), wire.node_custody("R1"), wire.node_control("R1"), wire.node_owner("R1"),
                wire.node_stdb("R1"), wire.state("R1"), wire.log("R1")):
        assert wire.access_of(key) is not None, key
    row, node = wire.access_of("node/R1/inbox")
    assert (row.owner, node, row.node_senders, row.message) == ("node", "R1", "neighbours", wire.Inbox)
    assert wire.access_of("node/*/inbox") is None and wire.access_of("jdist/nope") is None
    assert wire.access_of("alive/jdist") is None  # tokens: the router's ACL, not the guard


def test_router_acl_node_keys_come_from_the_table():
    owned = {wire.access_of(k[len("p/"):])[0].pattern for k in node_keys("p", "R1") if not k.startswith("p/alive/")}
    assert owned == {r.pattern for r in wire.ACCESS if r.owner == "node"}
    assert node_keys("p", "R1")[:2] == ["p/alive/node/R1", "p/alive/robot/R1"]


def test_robot_order_replies_keep_their_json():
    _same_json(wire.RevokeReply(True), {"present": True})
    _same_json(wire.RevokeReply(False, fenced=True), {"present": False, "fenced": True})
    assert wire.order_of(wire.decode(b'{"op": "cancel", "job": "j1"}', wire.OperatorOrder, what="order")) \
        == {"op": "cancel", "job": "j1"}
    sub = wire.decode(json.dumps({"source": "jobs.toml", "jobs": [{"id": "a"}]}).encode(), wire.Submission,
                      what="submission")
    assert (sub.source, sub.jobs) == ("jobs.toml", [{"id": "a"}])
    with pytest.raises(wire.AgentRejected, match="malformed submission"):
        wire.decode(b'{"jobs": [], "extra": 1}', wire.Submission, what="submission")


def test_the_console_folds_only_catalogued_kinds():
    handled = {name[len("_on_"):] for name in vars(SiteState) if name.startswith("_on_")}
    assert len(handled) > 10
    assert handled <= set(cat.CATALOGUE) | cat.LIVE_KINDS, handled - set(cat.CATALOGUE) - cat.LIVE_KINDS
