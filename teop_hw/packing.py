"""Algorithm 1's packing, pure: a job's sequences into mobile agents (no state, no network).

Per sequence of a job:

* Case A, sequential tasks with distinct resources: one agent a task, each serving the
  state the previous one set (S1* -> S2^T2 -> S3^T3 -> S1*).
* Case B, independent sequences in one job: each sequence starts from S1*, so each books a
  robot of its own and they run in parallel.
* Case C, tasks that share resources: packed into one agent that runs them back to back on
  one robot. If resource sets chain (T1 and T3 share a resource, so T2 in between must be
  on the same robot anyway), the whole span is one agent; overlapping spans merge.
"""

from __future__ import annotations

from typing import Mapping, Sequence

from .agent import AgentTask, MobileAgent
from .model import FREE, Job, RobotState, Task


def group_shared(seq: Sequence[str], tasks: Mapping[str, Task],
                 handoff: frozenset[str] = frozenset()) -> list[list[str]]:
    """Split a sequence into agent groups: tasks that share resources go together (case C).

    A hand-off spot shared only by two consecutive tasks (one ends there, the next starts
    there) does not merge them: the ledger passes it from one agent to the next."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    uses: dict[str, list[int]] = {}
    for i, tid in enumerate(seq):
        for r in tasks[tid].resources:
            uses.setdefault(r, []).append(i)
    for r, idx in uses.items():
        if r in handoff and idx == list(range(idx[0], idx[-1] + 1)):
            continue  # a spot handed along a run of consecutive tasks
        first[r], last[r] = idx[0], idx[-1]
    # Each shared resource spans [first, last]; merge overlapping spans.
    reach = list(range(len(seq)))
    for r in first:
        for i in range(first[r], last[r] + 1):
            reach[i] = max(reach[i], last[r])
    groups, i = [], 0
    while i < len(seq):
        end = reach[i]
        j = i
        while j <= end:
            end = max(end, reach[j])
            j += 1
        groups.append(list(seq[i:j]))
        i = j
    return groups


def carry(tasks: Mapping[str, Task], tid: str) -> AgentTask:
    t = tasks[tid]
    return AgentTask(tid, tuple(sorted(t.resources)), t.program, t.duration_s)


def pack_sequence(job: str, s: int, seq: Sequence[str], tasks: Mapping[str, Task], site_prefix: str,
                  *, epoch: int = 0, handoff: frozenset[str] = frozenset(), first_is_head: bool = True,
                  version: int = 0) -> list[MobileAgent]:
    """Algorithm 1 for one sequence: an agent per group of tasks (cases A and C)."""
    groups = group_shared(seq, tasks, handoff)
    agents = []
    for g, group in enumerate(groups):
        serves = FREE if g == 0 and first_is_head else RobotState(job, s, group[0])
        sets = FREE if g == len(groups) - 1 else RobotState(job, s, groups[g + 1][0])
        agents.append(MobileAgent(id=f"{job}:{s}:{group[0]}", site=site_prefix, job=job, seq=s,
                                  tasks=[carry(tasks, t) for t in group], serves=serves, sets=sets,
                                  epoch=epoch, plan=list(seq), plan_version=version))
    return agents


def pack_job(job: Job, tasks: Mapping[str, Task], site_prefix: str, epoch: int = 0,
             handoff: frozenset[str] = frozenset(), version: int = 0) -> list[MobileAgent]:
    """Algorithm 1: pack a job into mobile agents (cases A, B and C), in release order.

    Case B falls out of the loop: every sequence's first agent serves S1*, so each
    independent sequence books a robot of its own."""
    return [a for s, seq in enumerate(job.sequences)
            for a in pack_sequence(job.id, s, seq, tasks, site_prefix, epoch=epoch,
                                   handoff=handoff, version=version)]


__all__ = ["carry", "group_shared", "pack_job", "pack_sequence"]
