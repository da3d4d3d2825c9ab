"""The ledger and the release queues: the same releases as a scan of the whole waiting list,
one holder per resource, and a per-event cost that does not grow with the backlog."""

from __future__ import annotations

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from teop_hw.ledger import ReleaseQueues, ResourceLedger

RESOURCES = ["a", "b", "c", "d"]


def scan(waiting: dict[str, tuple], held: set[str], slots: int) -> list[str]:
    """The old rule, the whole waiting list scanned in priority order (the reference)."""
    blocked: set[str] = set()
    held = set(held)
    out = []
    for _key, aid in sorted((w[0], aid) for aid, w in waiting.items()):
        _, needs, head = waiting[aid]
        needs = set(needs)
        ok = not (needs & held) and not (needs & blocked)
        if head:
            ok = ok and slots > 0
            slots -= 1
        if not ok:
            blocked |= needs
            continue
        held |= needs
        out.append(aid)
    return out


ops = st.lists(st.one_of(
    st.tuples(st.just("add"), st.integers(0, 8), st.sets(st.sampled_from(RESOURCES), min_size=1, max_size=3),
              st.booleans()),
    st.tuples(st.just("return"), st.integers(0, 1000)),
    st.tuples(st.just("drop"), st.integers(0, 1000)),
    st.tuples(st.just("rekey"), st.integers(0, 1000), st.integers(0, 8)),
    st.tuples(st.just("robots"), st.integers(0, 3)),
    st.tuples(st.just("end"), st.integers(0, 1000)),
    st.tuples(st.just("release_one"), st.integers(0, 1000), st.sampled_from(RESOURCES)),
    st.tuples(st.just("hold"), st.integers(0, 1000)),
    st.tuples(st.just("clear"), st.integers(0, 1000)),
), max_size=60)


@settings(max_examples=1000, deadline=None)
@given(ops)
# a head without a slot leaves: the agent behind it on its resource goes
@example([("robots", 0), ("add", 1, {"a"}, True), ("add", 2, {"a"}, False), ("drop", 0)])
# a slot comes free: the first head waiting for admission goes, not a later one
@example([("robots", 1), ("add", 1, {"a"}, True), ("add", 2, {"b"}, True), ("add", 3, {"c"}, True),
          ("end", 0), ("return", 0)])
# a head that needs a resource held after a failure keeps its slot and its place for b
@example([("robots", 1), ("add", 1, {"a"}, False), ("hold", 0), ("add", 2, {"a", "b"}, True),
          ("add", 3, {"b"}, True), ("add", 4, {"b"}, False), ("clear", 0)])
# an earlier agent moved behind a later one (an edit): the later one goes first
@example([("add", 1, {"a"}, False), ("add", 2, {"a", "b"}, False), ("rekey", 0, 5), ("return", 0)])
def test_queues_release_exactly_what_a_full_scan_would(program):
    q = ReleaseQueues()
    waiting: dict[str, tuple] = {}  # the reference's view: id -> (key, resources, head)
    out: dict[str, set[str]] = {}  # released agents -> resources they still hold
    kept: dict[str, set[str]] = {}  # agents whose task failed -> what stays held till an operator clears it
    started: list[str] = []  # heads released (each holds an admission slot)
    robots, n = 1, 0
    for op in program:
        kind = op[0]
        if kind == "add":
            n += 1
            aid = f"A{n}"
            key = (op[1], 0, 0.0, n)
            waiting[aid] = (key, tuple(sorted(op[2])), op[3])
            q.add(aid, key, op[2], op[3])
        elif kind == "return" and out:
            aid = sorted(out)[op[1] % len(out)]
            q.freed(q.ledger.release(aid, sorted(out.pop(aid))))
        elif kind == "release_one" and out:
            aid = sorted(out)[op[1] % len(out)]
            if q.ledger.release_one(aid, op[2]):
                out[aid].discard(op[2])
                q.freed([op[2]])
        elif kind == "drop" and waiting:
            aid = sorted(waiting)[op[1] % len(waiting)]
            del waiting[aid]
            q.remove(aid)
        elif kind == "rekey" and waiting:
            aid = sorted(waiting)[op[1] % len(waiting)]
            key, res, head = waiting[aid]
            key = (op[2], 0, 0.0, key[3])
            waiting[aid] = (key, res, head)
            q.update(aid, key, res, head)
        elif kind == "robots":
            robots = op[1]
        elif kind == "end" and started:
            started.pop(op[1] % len(started))
        elif kind == "hold" and out:
            aid = sorted(out)[op[1] % len(out)]
            kept[aid] = out.pop(aid)  # no return: nothing goes back to the ledger
            if aid in started:  # its job failed: the sequence's slot is free again
                started.remove(aid)
        elif kind == "clear" and kept:
            aid = sorted(kept)[op[1] % len(kept)]
            q.freed(q.ledger.release(aid, sorted(kept.pop(aid))))
        slots = robots - len(started)
        expected = scan(waiting, set(q.ledger.held()), slots)
        got = q.ready(slots)
        assert got == expected
        for aid in got:
            _, res, head = waiting.pop(aid)
            out[aid] = set(res)
            if head:
                started.append(aid)
        # one holder per resource, and it is the agent the queues released for it
        holders = q.ledger.snapshot()
        for aid, res in [*out.items(), *kept.items()]:
            assert all(holders[r] == aid for r in res)
        assert sum(len(r) for r in [*out.values(), *kept.values()]) == len(holders)
        assert sorted(q.waiting()) == sorted(waiting)
        # in release priority order, and its head is the head of that order
        assert q.waiting() == [aid for _, aid in sorted((v[0], aid) for aid, v in waiting.items())]
        assert q.waiting(3) == q.waiting()[:3]


def test_ledger_refuses_a_second_holder():
    ledger = ResourceLedger()
    ledger.acquire("mu1", ["a", "b"])
    with pytest.raises(RuntimeError):
        ledger.acquire("mu2", ["b"])
    assert ledger.release("mu2") == []
    assert sorted(ledger.release("mu1", ["a", "b", "c"])) == ["a", "b"]
    assert ledger.snapshot() == {}


def _chain(backlog: int) -> ReleaseQueues:
    """``backlog`` agents, all needing the same two resources, one released and holding them."""
    q = ReleaseQueues()
    for i in range(backlog + 1):
        q.add(f"J{i}:0:T1", (i, 0, 0.0, i), ["a", "b"], head=True)
    assert q.ready(slots=4) == ["J0:0:T1"]
    return q


@pytest.mark.parametrize("backlog", [50, 5000])
def test_a_return_examines_only_the_heads_it_can_unblock(backlog):
    q = _chain(backlog)
    q.examined = 0
    for i in range(20):  # each return frees the resources; only the next head is looked at
        q.freed(q.ledger.release(f"J{i}:0:T1", ["a", "b"]))
        assert q.ready(slots=4) == [f"J{i + 1}:0:T1"]
    assert q.examined <= 20 * 5  # the head, and at most the 4 admission slots
    assert len(q) == backlog - 20


def test_the_distributors_cost_per_event_is_flat_from_50_to_5000_queued_jobs():
    from teop_hw.bench_dist import measure

    ratios = []
    for _ in range(3):  # timing on a shared machine: the best of three rounds
        small, big = measure(50, events=300), measure(5000, events=300)
        ratios.append(big["return_us_p50"] / small["return_us_p50"])
        assert big["examined_per_return_max"] <= small["examined_per_return_max"]
        assert big["jobs_in_memory"] <= 5000 + 4 and big["jobs_compacted"] > 0  # finished jobs leave
        if min(ratios) <= 3.0:
            break
    assert min(ratios) <= 3.0, ratios
