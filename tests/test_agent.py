"""Algorithm 2's pieces: conscientious choice, back-off, job-bound matching, the payload."""

from __future__ import annotations

import pytest

from teop_hw.agent import AgentTask, MigrationPolicy, MobileAgent
from teop_hw.errors import AgentRejected, MigrationError
from teop_hw.model import FREE, MigrationSpec, RobotState, Step
from teop_hw.runner import SiteRun

from .conftest import chain_site, kinds, memory_run
from .waits import until


def _agent(job="J1", serves=FREE, sets=FREE, site="teop/t", **kw) -> MobileAgent:
    return MobileAgent(id=f"{job}:0:T2", site=site, job=job, seq=0,
                       tasks=[AgentTask("T2", ("psi2",), (Step("sort"),), 0.05)],
                       serves=serves, sets=sets, **kw)


def test_never_visited_neighbour_first_then_least_recently_visited():
    policy = MigrationPolicy()
    agent = _agent()
    assert policy.next_hop(agent, ["A", "B", "C"]) == "A"
    agent.visits = {"A": 5, "B": 2}
    assert policy.next_hop(agent, ["A", "B", "C"]) == "C"  # never visited beats all
    agent.visits = {"A": 5, "B": 2, "C": 9}
    assert policy.next_hop(agent, ["A", "B", "C"]) == "B"  # least recently visited
    assert policy.next_hop(agent, ["A", "B", "C"], exclude={"B"}) == "A"
    assert policy.next_hop(agent, ["A", "B", "C"], prefer={"C"}) == "C"
    assert policy.next_hop(agent, ["A"], exclude={"A"}) is None


def test_backoff_is_free_in_the_first_round_then_doubles_to_a_cap():
    policy = MigrationPolicy(MigrationSpec(backoff_base_s=0.01, backoff_max_s=0.05))
    agent = _agent()
    agent.visits = {n: i for i, n in enumerate("ABCD")}
    dwell = []
    # run_agent counts a miss before it asks: the first miss is misses == 1
    for misses in (1, 4, 5, 6, 7, 8, 40):
        agent.misses = misses
        dwell.append(policy.dwell_s(agent))
    assert dwell == [0.0, 0.0, 0.01, 0.02, 0.04, 0.05, 0.05]


def test_payload_round_trip_and_rejections():
    agent = _agent(serves=RobotState("J1", 0, "T2"), sets=RobotState("J1", 0, "T3"))
    agent.visits = {"R1": 1}
    back = MobileAgent.from_bytes(agent.to_bytes(), site="teop/t")
    assert back.serves == agent.serves and back.sets == agent.sets and back.visits == {"R1": 1}
    assert back.tasks[0].program == (Step("sort"),)
    with pytest.raises(AgentRejected, match="belongs to site"):
        MobileAgent.from_bytes(agent.to_bytes(), site="teop/other")
    with pytest.raises(AgentRejected, match="malformed"):
        MobileAgent.from_bytes(b"{not json", site="teop/t")
    forged = agent.to_bytes().replace(b'"op":"sort"', b'"op":"exec"')
    with pytest.raises(AgentRejected, match="unknown op"):
        MobileAgent.from_bytes(forged, site="teop/t")


async def test_a_robot_bound_to_one_job_is_never_served_by_another_jobs_agent():
    site = chain_site(robots=1)
    async with memory_run(site, events_path=None) as run:  # the host's decision: no router needed
        host = run.host("R1")
        host.state = RobotState("J2", 0, "T2")  # did T1 of J2: waits for T2 *of J2*
        assert not await host.try_book(_agent(job="J1", serves=RobotState("J1", 0, "T2")))
        assert not await host.try_book(_agent(job="J2", serves=FREE))
        # The state matches, but the distributor never released this agent: the robot's
        # claim before the task is refused, so a forged or stale agent never starts a task.
        assert not await host.try_book(_agent(job="J2", serves=RobotState("J2", 0, "T2")))
        assert host.resident is None
        # and while one agent is resident, no other can book the robot
        host.resident = _agent(job="J2", serves=RobotState("J2", 0, "T2"))
        assert not await host.try_book(_agent(job="J2", serves=RobotState("J2", 0, "T2")))


async def test_forged_agent_is_refused_over_zenoh_and_logged():
    site = chain_site(robots=1)
    async with SiteRun(site, events_path=None) as run:
        t = run.distributor.transport
        with pytest.raises(MigrationError, match="refused"):
            await t.request(t.key("node", "R1", "inbox"), _agent(site="teop/evil").to_bytes(),
                            timeout=2.0)
        with pytest.raises(MigrationError, match="refused"):
            await t.request(t.key("node", "R1", "inbox"), b"\x00garbage", timeout=2.0)
        with pytest.raises(MigrationError, match="no one answers"):
            await t.request(t.key("node", "nowhere", "inbox"), _agent().to_bytes(), timeout=2.0)
        # the host's records reach the log in a batch, soon
        await until(lambda: len(kinds(run.log.records, "agent_rejected")) >= 2, 5.0, "two agent_rejected records")
        await run.log.settle()
        rejected = kinds(run.log.records, "agent_rejected")
        assert len(rejected) == 2 and all(r["node"] == "R1" for r in rejected)


async def test_duplicate_hand_over_is_acknowledged_but_not_run_twice():
    site = chain_site(robots=1)
    async with memory_run(site, events_path=None) as run:
        t = run.distributor.transport
        # An agent nobody can serve: it roams; the same hop sent twice must make one copy.
        ghost = _agent(job="ghost", serves=RobotState("ghost", 0, "T2"), hop_seq=7)
        for _ in range(2):
            assert await t.request(t.key("node", "X1", "inbox"), ghost.to_bytes(), timeout=2.0) == b"ack"
        await until(lambda: any(r["agent"] == ghost.id and r["src"] == "X1" for r in kinds(run.log.records, "agent_hop")),
                    5.0, "the ghost leaving X1")
        await run.log.settle()
        hops_from_x1 = [r for r in kinds(run.log.records, "agent_hop")
                        if r["agent"] == ghost.id and r["src"] == "X1"]
        first = hops_from_x1[0]["ts"]
        # one copy walks a 2-node ring: hops alternate X1 -> R1 -> X1; two copies would double up
        assert len([r for r in hops_from_x1 if r["ts"] - first < 0.001]) == 1
        present = sum(1 for h in ("R1", "X1") for k in run.host(h).present if k[0] == ghost.id)
        assert present == 1


async def test_the_real_walk_is_free_for_one_round_then_backs_off():
    # Four nodes on a ring, an agent nobody serves: run_agent itself paces it. The first
    # round over the nodes is immediate (no dwell at any of them, issue 12 point 6); every
    # later miss waits, twice as long each time.
    site = chain_site(robots=1, relays=3, extra={"migration": {"backoff_base_s": 0.15, "backoff_max_s": 1.0}})
    async with memory_run(site, events_path=None) as run:
        t = run.distributor.transport
        ghost = _agent(site=site.prefix, job="ghost", serves=RobotState("ghost", 0, "T2"), hop_seq=1)
        assert await t.request(t.key("node", "X1", "inbox"), ghost.to_bytes(), timeout=2.0) == b"ack"
        def ghost_hops() -> list[dict]:
            return [r for r in kinds(run.log.records, "agent_hop") if r["agent"] == ghost.id]

        await until(lambda: len(ghost_hops()) >= 6, 10.0, "six hops of the ghost")
        hops = ghost_hops()
        gaps = [b["ts"] - a["ts"] for a, b in zip(hops, hops[1:])]
        assert len(gaps) >= 5, hops
        # X1 -> X2 -> X3 -> R1 -> X1: the first round (three more nodes) goes without dwelling
        assert max(gaps[:3]) < 0.1, gaps
        # back on X1, known already: it dwells 0.15 s, then 0.3 s at the next node
        assert 0.15 <= gaps[3] < 0.3 and 0.3 <= gaps[4] < 0.6, gaps


async def test_a_robot_that_joins_says_at_once_that_it_takes_work():
    # Its first beacon carries accepting = true: a beacon sent before it joined the pool
    # made agents pass it by (guided ones wait) until the battery watch beaconed again.
    from teop_hw import protocol

    site = chain_site(robots=2, extra={"script": [{"at_s": 3600, "start": "R2"}]})
    async with SiteRun(site, events_path=None) as run:
        t = run.distributor.transport.share()
        beacons: list[protocol.Beacon] = []
        t.subscribe(t.key(protocol.state("R2")),
                    lambda _k, raw: beacons.append(protocol.decode(raw, protocol.Beacon, what="beacon")))
        await run.start_host("R2")
        await until(lambda: beacons, 2.0, "R2's first beacon", every=0.005)
        assert beacons and beacons[0].accepting and beacons[0].state is None
        assert "R2" in run.host("X1").board.matches(FREE)
        await t.close()


@pytest.mark.slow
async def test_bench_hop_measures_a_hand_over_next_to_zenohs_round_trip():
    import io

    from teop_hw.bench_hop import bench_hop

    out = io.StringIO()
    rows = await bench_hop(samples=15, visits=4, out=out)
    for name in ("zenoh_raw_2proc", "ask_2proc", "ask_served_2proc", "hop_2proc", "ask_1proc", "hop_1proc"):
        assert rows[name]["n"] == 15 and 0 < rows[name]["min_ms"] <= rows[name]["p50_ms"] <= rows[name]["p90_ms"]
        assert name in out.getvalue()
    # a hand-over does what a bare query does, and more: never less than the raw round trip's minimum
    assert rows["hop_2proc"]["p50_ms"] >= rows["zenoh_raw_2proc"]["min_ms"]
    assert rows["hop_2proc_over_raw"] == round(rows["hop_2proc"]["p50_ms"] / rows["zenoh_raw_2proc"]["p50_ms"], 2)
