"""Checks of an on-the-fly edit before the job book applies it: pure functions of the tasks
and the jobs in flight (an edit that would break any job is refused and changes nothing)."""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

from .jobbook_state import JobState
from .model import Task
from .programs import parse_program
from .sequence import Edit, EditError, apply_edits


def task_from_edit(edit: Edit, base: Task | None, resources_known: Iterable[str]) -> Task | None:
    """The task definition an insert or replace brings (None: it brings none); EditError if
    it is not a valid task."""
    if edit.kind not in ("insert", "replace") or (edit.program is None and edit.resources is None
                                                  and edit.duration_s is None and base is not None):
        return None
    program = base.program if base else ()
    if edit.program is not None:
        parsed, sub, reason = parse_program(list(edit.program))
        if parsed is None:
            raise EditError(f"{edit.kind} {edit.task}: program{sub}: {reason}")
        program = parsed
    resources = frozenset(edit.resources) if edit.resources is not None else (
        base.resources if base else frozenset())
    if not resources:
        raise EditError(f"{edit.kind} {edit.task}: a task must hold at least one resource")
    known = set(resources_known)
    unknown = sorted(r for r in resources if r not in known)
    if unknown:
        raise EditError(f"{edit.kind} {edit.task}: unknown resource {unknown[0]!r}")
    duration = edit.duration_s if edit.duration_s is not None else (base.duration_s if base else 1.0)
    if not duration > 0:
        raise EditError(f"{edit.kind} {edit.task}: duration_s must be > 0")
    return Task(edit.task, resources, program, duration,
                base.description if base else "", base.idempotent if base else False)


def validate_edit(edit: Edit, known: Mapping[str, Task], jobs: Iterable[JobState],
                  resources: Iterable[str], handoff: frozenset[str]) -> Task | None:
    """Raise EditError if the edit cannot apply to every job in flight (``jobs``); the task an
    insert or replace brings, if any."""
    new_task = _edit_task(edit, known, resources)
    tasks = dict(known)
    if new_task is not None:
        tasks[edit.task] = new_task
    for js in jobs:
        if not js.finished:
            _check_job(edit, js, tasks, known, handoff)
    return new_task



def _edit_task(edit: Edit, known: Mapping[str, Task], resources: Iterable[str]) -> Task | None:
    """EditError if the edit is not well formed on its own; the task it brings, if any."""
    if edit.kind not in ("insert", "delete", "move", "replace"):
        raise EditError(f"unknown edit {edit.kind!r}")
    if edit.program is not None or edit.resources is not None or edit.duration_s is not None:
        if edit.kind not in ("insert", "replace"):
            raise EditError(f"{edit.kind}: program, resources and duration go with insert or replace")
    base = known.get(edit.task)
    if edit.kind == "insert" and base is None and edit.program is None:
        raise EditError(f"insert: task {edit.task!r} is not defined (give its program and resources)")
    if edit.kind != "insert" and base is None:
        raise EditError(f"{edit.kind}: unknown task {edit.task!r}")
    new_task = task_from_edit(edit, base, resources)
    if edit.kind in ("insert", "move"):
        if edit.after is None:
            raise EditError(f"{edit.kind} {edit.task}: say after which task")
        if edit.after not in known:
            raise EditError(f"{edit.kind} {edit.task}: unknown task {edit.after!r}")
        if edit.after == edit.task:
            raise EditError(f"{edit.kind} {edit.task}: a task cannot follow itself")
    return new_task



def _check_job(edit: Edit, js: JobState, tasks: Mapping[str, Task], known: Mapping[str, Task],
               handoff: frozenset[str]) -> None:
    """EditError if the edit cannot apply to this running job (``tasks``: with its new task)."""
    for sp in js.seqs:
        if edit.kind == "insert" and edit.after in sp.tasks and edit.after not in sp.done \
                and edit.task in sp.tasks:
            raise EditError(f"insert {edit.task} after {edit.after} would make job {js.job.id} "
                            f"cyclic: {edit.task} is already in its sequence")
        applies = edit.kind == "insert" and edit.after in sp.tasks and edit.after not in sp.done
        if applies and any(edit.task in (o.tasks + list(o.done)) for o in js.seqs if o is not sp):
            raise EditError(f"insert {edit.task}: job {js.job.id} has it in another sequence "
                            "already (a task appears once per job)")
        if applies and edit.task in sp.done:
            raise EditError(f"insert {edit.task}: it has already run in job {js.job.id}")
        if edit.kind == "delete" and sp.tasks == [edit.task] and not sp.done:
            raise EditError(f"delete {edit.task} would leave job {js.job.id} with an empty sequence")
        if sp.finished:
            continue
        new = apply_edits(sp.tasks, [edit], sp.done)
        broken = _chain_breaks(new, sp.done, tasks, handoff) - _chain_breaks(sp.tasks, sp.done, known, handoff)
        if broken:
            a, b, spot = sorted(broken, key=lambda x: new.index(x[1]))[0]
            where = f"right after {a}" if a else "first (from S1*)"
            raise EditError(f"{edit.describe()} would make job {js.job.id} run {b} {where}, but {b} "
                            f"begins at hand-off spot {spot}, where "
                            f"{a + ' does not end' if a else 'a robot in S1* is not'}; nothing changed")



def _chain_breaks(plan: Sequence[str], done: Iterable[str], tasks: Mapping[str, Task],
                  handoff: frozenset[str]) -> set[tuple[str | None, str, str]]:
    """Hand-over points of a plan where a task begins at a hand-off spot (its program
    releases it once the robot has driven off) that the task before it does not end at.
    Only steps not yet run count."""
    done = set(done)
    out: set[tuple[str | None, str, str]] = set()
    prev: str | None = None
    for t in plan:
        if t not in done:
            for spot in sorted(_begins_at(tasks, t, handoff) - _ends_at(tasks, prev, handoff)):
                out.add((prev, t, spot))
        prev = t
    return out


def _begins_at(tasks: Mapping[str, Task], tid: str, handoff: frozenset[str]) -> set[str]:
    task = tasks.get(tid)
    if task is None:
        return set()
    return {r for s in task.program if s.op == "release" for r in (s.arg("resources") or ())} & handoff


def _ends_at(tasks: Mapping[str, Task], tid: str | None, handoff: frozenset[str]) -> set[str]:
    task = tasks.get(tid) if tid is not None else None
    if task is None:
        return set()
    return (set(task.resources) & handoff) - _begins_at(tasks, tid, handoff)  # type: ignore[arg-type]


__all__ = ["task_from_edit", "validate_edit"]
