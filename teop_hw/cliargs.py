"""The argument types and the parser class of ``teop`` and its subcommands: apart from
:mod:`teop_hw.cli` so that the benches, which register their own subcommands, share them
without importing the CLI (which imports them)."""

from __future__ import annotations

import argparse
from typing import Callable, NoReturn

from .config import check_endpoint
from .model import LIMITS, show_id

EPILOG = "Exit status: 0 ok, 1 failure (or violations), 2 bad input, 130 interrupted."


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``teop run: error: argument --time-scale: ...``)."""

    def error(self, message: str) -> NoReturn:
        message = " ".join(message.split())
        if "required" in message or "invalid choice" in message:
            usage = " ".join(self.format_usage().split()).removeprefix("usage: ")
            self.exit(2, f"{self.prog}: error: {message} (usage: {usage})\n")
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def ranged(limit_name: str) -> Callable[[str], float]:
    """An argparse type for a number within ``LIMITS[limit_name]`` (the one schema)."""
    limit = LIMITS[limit_name]

    def parse(text: str) -> float:
        try:
            value: float = int(text) if limit.integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{show_id(text)} is not {'a whole number' if limit.integer else 'a number'}") from None
        reason = limit.check(value)
        if reason:
            raise argparse.ArgumentTypeError(reason)
        return value

    parse.__name__ = limit_name  # argparse names the type in its messages
    return parse


positive = ranged("duration_s")
"""A positive number of seconds (at most an hour)."""
count = ranged("bench_count")


def counts(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a list like 1,2,3,4") from None
    if not values or min(values) < 1 or max(values) > 10_000 or len(values) > 64:
        raise argparse.ArgumentTypeError(f"{text[:40]!r}: robot counts are whole numbers 1 to 10000")
    return values


def endpoint(text: str, *, listen: bool = False) -> str:
    reason = check_endpoint(text, listen=listen)
    if reason:
        raise argparse.ArgumentTypeError(reason)
    return text


def listen_endpoint(text: str) -> str:
    return endpoint(text, listen=True)
