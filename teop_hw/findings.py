"""One finding of a check (``teop doctor``, ``teop doctor --keys``): its own module so that the
key tools and the doctor both report in it without importing each other."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Finding:
    status: str  # "ok", "warn" or "FAIL"
    what: str
    fix: str = ""

    def line(self) -> str:
        return f"{self.status:<4} {self.what}" + (f"\n       fix: {self.fix}" if self.fix else "")
