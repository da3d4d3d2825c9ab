"""The distributor's state in SQLite (``teop jdist ... --state FILE``), so that a crashed or
stopped J_Dist restarts where it was: the ledger, the job book (plans, agents and their
epochs, who is booked for which sequence), the standing orders and the edit versions.

One row per job plus one row of site-wide state; every decision of the distributor is one
transaction (WAL mode, ``synchronous=NORMAL``: a committed decision survives ``kill -9`` of
the process). A decision is saved before the message that announces it leaves, so a
restart never forgets an agent it had sent. Only rows that changed are written, and only
the jobs the decision touched are looked at (the job book marks them), so a save costs the
same with 50 or 5,000 jobs queued. An ended job's row shrinks to its id and outcome.
Resources held after a failed task (and which robot is out of service for it) are kept
until an operator clears them, across restarts.

A save that fails (a full disk, a read-only one) raises StorageError and keeps nothing of
the decision on disk; what it would have written stays marked, so the next save writes it.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Any, Protocol

from .agent import MobileAgent
from .errors import RunError
from .events import storage_error
from .jobbook import Hold, JobBook, JobState, SeqPlan
from .ledger import ReleaseQueues, ResourceLedger
from .model import Job, Step, Task
from .sequence import StateTransitionDB
from .standing_orders import StandingOrders

SCHEMA = 1
WAL_PAGES = 100


def _task_json(t: Task) -> dict[str, Any]:
    return {"id": t.id, "resources": sorted(t.resources), "program": [s.to_json() for s in t.program],
            "duration_s": t.duration_s, "description": t.description, "idempotent": t.idempotent}


def _task_from(d: dict[str, Any]) -> Task:
    return Task(str(d["id"]), frozenset(d["resources"]), tuple(Step.from_json(s) for s in d["program"]),
                float(d["duration_s"]), str(d.get("description", "")), bool(d.get("idempotent", False)))


class Persisted(Protocol):
    """What the store saves and restores: a distributor's job book (with its standing orders),
    its hand-over count (which entry neighbour is next), and whether it was restored."""

    book: JobBook
    sends: int
    restored: bool


class StateStore:
    """A SQLite file holding one distributor's state."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise RunError(f"--state {self.path}: is a directory, not a state file")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.path), isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            # The WAL is copied back every ~400 KB (SQLite's default lets it grow to 4 MB): a
            # few KB of state should not need megabytes of a lab PC's SD card.
            self._db.execute(f"PRAGMA wal_autocheckpoint={WAL_PAGES}")
            self._db.execute(f"PRAGMA journal_size_limit={WAL_PAGES * 4096}")
            self._db.execute("CREATE TABLE IF NOT EXISTS state (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        except (sqlite3.Error, OSError) as exc:
            raise RunError(f"--state {self.path}: cannot open the state file: {exc}") from exc
        self._written: dict[str, str] = {}
        self._core: str | None = None  # the site-wide row last written, but for its time
        self.saves = 0
        self.failures = 0

    def checkpoint(self) -> None:
        """Copy the write-ahead log back into the file and empty it (RunError if SQLite cannot)."""
        try:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.Error as exc:
            raise RunError(f"--state {self.path}: cannot checkpoint the state file: {exc}") from exc

    def close(self) -> None:
        try:
            self._db.close()
        except sqlite3.Error:
            pass

    # -- writing ------------------------------------------------------------------------------
    def save(self, jd: Persisted, *, force: bool = False) -> None:
        """Write what changed, in one transaction (``force``: the site-wide row even if not,
        to learn whether the disk takes a write again). StorageError when it cannot."""
        book = jd.book
        meta = self._meta(jd)
        core = json.dumps(meta, separators=(",", ":"))
        rows: dict[str, str] = {}
        # The jobs this decision touched, and those in progress (their agents move on their own).
        touched = set(book.dirty) | {j for j, _ in book.active}
        for jid in touched:
            js = book.jobs.get(jid)
            if js is not None:
                rows[f"job:{jid}"] = json.dumps(self._job(js), separators=(",", ":"))
            elif jid in book.ended:
                ended = {"id": jid, "ended": True, "failed": book.ended[jid]}
                if jid in book.ended.digests:
                    ended["digest"] = book.ended.digests[jid]
                rows[f"job:{jid}"] = json.dumps(ended, separators=(",", ":"))
        changed = [(k, v) for k, v in rows.items() if self._written.get(k) != v]
        if changed or force or core != self._core:  # a save that changes nothing writes nothing
            meta["saved"] = time.time()
            changed.append(("meta", json.dumps(meta, separators=(",", ":"))))
        if not changed:
            book.dirty.clear()
            return
        try:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.executemany("INSERT OR REPLACE INTO state (key, value) VALUES (?, ?)", changed)
            self._db.execute("COMMIT")
        except (sqlite3.Error, OSError) as exc:
            if self._db.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    self._db.execute("ROLLBACK")  # nothing of this decision stays on disk
            self.failures += 1
            raise storage_error(self.path, exc) from None
        book.dirty.clear()  # only now: a failed save leaves them marked for the next one
        self._written.update(changed)
        for key, _v in changed:  # an ended job's row is written once: not remembered (flat in history)
            if key.startswith("job:") and key[4:] in book.ended:
                del self._written[key]
        self._core = core
        self.saves += 1

    @staticmethod
    def _meta(jd: Persisted) -> dict[str, Any]:
        book = jd.book
        return {
            "schema": SCHEMA, "site": book.site.prefix, "inc": book.inc,
            "db": book.db.to_json(), "tasks": [_task_json(t) for t in book.tasks.values()],
            "ledger": book.ledger.snapshot(), "active": sorted([j, s] for j, s in book.active),
            "next_order": book.next_order, "paused": book.paused,
            **book.orders.to_json(), "sends": jd.sends,
            "holds": [h.to_json() for _, hs in sorted(book.holds.items()) for h in hs],
        }

    @staticmethod
    def _job(js: JobState) -> dict[str, Any]:
        return {
            "id": js.job.id, "sequences": [list(s) for s in js.job.sequences], "order": js.order,
            "seqs": [{"tasks": sp.tasks, "pos": sp.pos, "done": sorted(sp.done), "ran": sp.ran,
                      "agent_of": sp.agent_of, "finished": sp.finished} for sp in js.seqs],
            "agents": {aid: json.loads(a.to_bytes()) for aid, a in js.agents.items()
                       if not js.finished or aid in js.out},  # a failed job's agents out come home
            "pending": sorted(js.pending), "out": sorted(js.out), "returned": sorted(js.returned),
            "recalled": sorted(js.recalled), "robot_of": {str(k): v for k, v in js.robot_of.items()},
            "failed": js.failed, "finished": js.finished, "digest": js.digest,
        }

    # -- reading ------------------------------------------------------------------------------
    def load(self, jd: Persisted) -> bool:
        """Restore ``jd`` from the file; False if the file holds no state yet."""
        try:
            rows = dict(self._db.execute("SELECT key, value FROM state").fetchall())
        except sqlite3.Error as exc:
            raise RunError(f"--state {self.path}: cannot read the state file: {exc}") from exc
        if "meta" not in rows:
            return False
        book = jd.book
        try:
            meta = json.loads(rows["meta"])
            if meta.get("schema") != SCHEMA:
                raise ValueError(f"schema {meta.get('schema')!r}, this teop-hw writes {SCHEMA}")
            if meta["site"] != book.site.prefix:
                raise ValueError(f"it belongs to site {meta['site']!r}, not {book.site.prefix!r}")
            book.inc = str(meta["inc"])
            book.db = StateTransitionDB.from_json(meta["db"])
            book.tasks = {t["id"]: _task_from(t) for t in meta["tasks"]}
            book.ledger = ResourceLedger()
            book.queues = ReleaseQueues(book.ledger)
            for r, holder in meta["ledger"].items():
                book.ledger.acquire(holder, [r])
            book.active = {(str(j), int(s)) for j, s in meta["active"]}
            book.paused = bool(meta.get("paused", False))
            book.orders = StandingOrders.from_json(meta)
            book.holds = {}
            for h in meta.get("holds", []):
                hold = Hold.from_json(h)
                if any(book.ledger.holder(r) != hold.agent for r in hold.resources):
                    raise ValueError(f"held resources of {hold.robot} are not in the ledger")
                book.holds.setdefault(hold.robot, []).append(hold)
            jd.sends = int(meta.get("sends", 0))
            jobs = [json.loads(v) for k, v in rows.items() if k.startswith("job:")]
            book.jobs = {}
            book.ended.clear()
            for d in [d for d in jobs if d.get("ended")]:
                self._ended(book, d)
            for d in sorted((d for d in jobs if not d.get("ended")), key=lambda d: d["order"]):
                if d["finished"] and not d["out"]:  # ended, written before compaction
                    self._ended(book, d)
                    continue
                job = Job(d["id"], tuple(tuple(s) for s in d["sequences"]))
                seqs = [SeqPlan(list(sp["tasks"]), {k: float(v) for k, v in sp["pos"].items()},
                                set(sp["done"]), list(sp["ran"]), dict(sp["agent_of"]), bool(sp["finished"]))
                        for sp in d["seqs"]]
                agents = {aid: MobileAgent.from_bytes(json.dumps(a).encode(), site=book.site.prefix)
                          for aid, a in d["agents"].items()}
                js = JobState(job, int(d["order"]), seqs, agents, set(d["pending"]), set(d["out"]),
                              set(d["returned"]), set(d["recalled"]),
                              {int(k): v for k, v in d["robot_of"].items()}, d["failed"], bool(d["finished"]),
                              str(d.get("digest", "")))
                book.jobs[job.id] = js
                book.restore_waiting(js)
                book.next_order = max(book.next_order, js.order + 1)
            book.next_order = max(book.next_order, int(meta.get("next_order", 0)))
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise RunError(f"--state {self.path}: cannot restore from it: {exc}") from exc
        self._written = {k: v for k, v in rows.items() if not (k.startswith("job:") and k[4:] in book.ended)}
        jd.restored = True
        return True

    @staticmethod
    def _ended(book: JobBook, d: dict[str, Any]) -> None:
        jid = str(d["id"])
        book.ended[jid] = d["failed"]
        if d.get("digest"):
            book.ended.digests[jid] = str(d["digest"])


class ClockMarks:
    """Beside the state file (``STATE.clocks``): how far each signer's clock runs ahead of
    J_Dist's, as its guard last measured it (:meth:`teop_hw.security.SiteGuard.clock_offsets`).
    A restarted J_Dist refuses what a signer sent before the restart by that signer's own
    clock, so a PC whose clock lags is heard at once. A missing or unreadable file only means
    J_Dist's own start is the floor (safe: old traffic stays refused)."""

    def __init__(self, state_path: str | Path) -> None:
        self.path = Path(str(state_path) + ".clocks")

    def load(self) -> dict[str, float]:
        try:
            d = json.loads(self.path.read_text())
            return {str(k): float(v) for k, v in d["offsets"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return {}

    def save(self, offsets: dict[str, float]) -> bool:
        """Written whole (a temporary file renamed); False when the disk refuses."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            tmp.write_text(json.dumps({"saved": time.time(), "offsets": offsets}, separators=(",", ":")))
            tmp.replace(self.path)
        except OSError:
            return False
        return True


__all__ = ["ClockMarks", "StateStore"]
