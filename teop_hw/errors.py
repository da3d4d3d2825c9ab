"""The one error tree of teop-hw.

    TeopError                    root: anything the CLI reports as one line
    ├── ConfigError              bad site/job/program input (file, field, reason)
    ├── DriverError              a robot misbehaved or cannot be reached (robot id)
    │   └── UnsupportedError     the driver lacks a capability a program needs
    ├── TransportError           Zenoh could not open, declare or deliver
    │   └── MigrationError       an agent hand-over was refused or not acknowledged
    ├── AgentRejected            a received agent is forged, malformed or stale
    ├── MessageRejected          a received message failed the transport's guard (reason)
    ├── Fenced                   this robot's copy of an agent was re-issued elsewhere
    ├── StorageError             a file the site keeps (--state, --events) cannot be written
    └── RunError                 a run could not complete (hosts missing, timeout)

Library errors (zenoh, serial, bleak, nxt) are translated into these at the driver and
transport boundaries with ``raise ... from exc``; nothing above sees a library's own error.
"""

from __future__ import annotations


class TeopError(Exception):
    """Root of every error teop-hw raises on purpose."""

    exit_code = 1


class ConfigError(TeopError):
    """Invalid input: names the file, the field (dotted path) and the reason."""

    exit_code = 2

    def __init__(self, file: str, field: str, reason: str) -> None:
        self.file, self.field, self.reason = str(file), field, reason
        where = f"{self.file}: {field}" if field else self.file
        super().__init__(f"{where}: {reason}")


class DriverError(TeopError):
    """A robot failed or did not answer; carries the robot id."""

    def __init__(self, robot: str, reason: str) -> None:
        self.robot, self.reason = robot, reason
        super().__init__(f"robot {robot}: {reason}")


class UnsupportedError(DriverError):
    """The driver of ``robot`` has no such capability (a program step needs it)."""


class TransportError(TeopError):
    """Zenoh could not open a session, declare an entity or deliver a message."""


class NothingListens(TransportError):
    """No router answers on the endpoints a client session was given (it may come up later)."""


class MigrationError(TransportError):
    """An agent hand-over to ``dst`` was refused or not acknowledged."""

    def __init__(self, dst: str, reason: str) -> None:
        self.dst, self.reason = dst, reason
        super().__init__(f"hand-over to {dst}: {reason}")


class AgentRejected(TeopError):
    """A received agent failed validation (wrong site, bad signature, malformed)."""


class MessageRejected(TeopError):
    """An incoming message failed the transport's guard (unsigned, forged, replayed ...)."""

    verified = False
    """True once the sender's signature checked out: only then is a refusal worth signing."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"message rejected: {reason}")


class Fenced(TeopError):
    """The distributor re-issued this agent with a higher epoch (its robot's lease ran out):
    the local copy is stale and must stop acting."""


class StorageError(TeopError):
    """A file the site keeps cannot be written (disk full, read-only, I/O error): names the
    disk (its mount point), the file and the reason; nothing of the write was kept."""

    def __init__(self, path: str, disk: str, reason: str) -> None:
        self.path, self.disk, self.reason = str(path), str(disk), reason
        super().__init__(f"{reason} on {self.disk} ({self.path})")

    @property
    def full(self) -> bool:
        return self.reason == "no space left"


class RunError(TeopError):
    """A run could not be completed."""
