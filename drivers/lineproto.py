"""The teop line protocol for Arduino / HC-05 / BLE robots (spec: firmware/PROTOCOL.md).

ASCII lines, at most :data:`MAX_LINE` bytes, each ending in ``*CC\\n`` where CC is the
CRC-8 (polynomial 0x07) of everything before the ``*`` in two upper-case hex digits::

    host  -> robot   @17 S*3A            a request; 17 is its sequence number (1..255)
    robot -> host    =17 OK 42 30 255 W 71 70 0 1234 1240 7890*5F
    host  -> robot   @0 M 40 40 500*C1   sequence 0: no reply wanted (motor commands)
    robot -> host    !HELLO teop 1 0.3 ardu1*9E   unsolicited: after a reset (boot)

A reply whose sequence number is not the one awaited is stale and dropped; a line with a
bad CRC, bytes that are not printable ASCII or no end within MAX_LINE is garbage and
dropped. Both are counted.
"""

from __future__ import annotations

from dataclasses import dataclass

from .base import Colour

PROTOCOL_MAJOR = 1
MAX_LINE = 96
COLOUR_CODES = {"K": Colour.BLACK, "W": Colour.WHITE, "R": Colour.RED, "G": Colour.GREEN,
                "B": Colour.BLUE, "Y": Colour.YELLOW, "N": Colour.NONE}
CODE_OF = {c: k for k, c in COLOUR_CODES.items()}


def crc8(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def frame(kind: str, seq: int | None, words: list[str] | tuple[str, ...]) -> bytes:
    """One line: ``kind`` is ``@`` (request), ``=`` (reply) or ``!`` (event)."""
    text = kind + " ".join(words) if seq is None else " ".join([f"{kind}{seq}", *words])
    body = text.encode("ascii")
    return body + b"*%02X\n" % crc8(body)


@dataclass(frozen=True)
class Message:
    kind: str
    seq: int | None
    words: tuple[str, ...]


def parse(line: bytes) -> Message | None:
    """A checked line (without its newline), or None if it is garbage."""
    line = line.rstrip(b"\r")
    star = line.rfind(b"*")
    if star < 1 or len(line) - star != 3:
        return None
    body, cc = line[:star], line[star + 1:]
    if cc != b"%02X" % crc8(body):
        return None
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        return None
    if not text.isprintable() or text[0] not in "@=!":
        return None
    head, *words = text.split(" ")
    seq = None
    if head[0] in "@=":
        if not head[1:].isdigit() or not 0 <= int(head[1:]) <= 255:
            return None
        seq = int(head[1:])
        return Message(head[0], seq, tuple(words))
    return Message("!", None, (head[1:], *words))


class LineAssembler:
    """Bytes in, complete lines out; over-long lines and stray bytes are dropped and counted."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._skipping = False
        self.garbage = 0

    def feed(self, data: bytes) -> list[bytes]:
        lines = []
        for b in data:
            if b == 0x0A:
                if not self._skipping and self._buf:
                    lines.append(bytes(self._buf))
                elif self._skipping:
                    self.garbage += 1
                self._buf.clear()
                self._skipping = False
            elif self._skipping:
                continue
            elif len(self._buf) >= MAX_LINE:
                self._buf.clear()
                self._skipping = True  # drop the rest of this line
            else:
                self._buf.append(b)
        return lines


@dataclass(frozen=True)
class Snapshot:
    """Every sensor of a line-protocol robot, from one ``S`` request."""

    distance_cm: float
    left_cm: float
    right_cm: float
    colour: Colour
    reflect_left: float
    reflect_right: float
    touch: bool
    tacho_left: float
    tacho_right: float
    battery_mv: int

    @classmethod
    def from_words(cls, words: tuple[str, ...]) -> "Snapshot":
        if len(words) != 10 or words[3] not in COLOUR_CODES:
            raise ValueError(f"malformed sensor reply {' '.join(words)!r}")
        d, left, right = (float(w) for w in words[:3])
        rl, rr = float(words[4]), float(words[5])
        return cls(d, left, right, COLOUR_CODES[words[3]], rl, rr, words[6] == "1",
                   float(words[7]), float(words[8]), int(words[9]))

    def to_words(self) -> list[str]:
        return [f"{self.distance_cm:.0f}", f"{self.left_cm:.0f}", f"{self.right_cm:.0f}", CODE_OF[self.colour],
                f"{self.reflect_left:.0f}", f"{self.reflect_right:.0f}", "1" if self.touch else "0",
                f"{self.tacho_left:.0f}", f"{self.tacho_right:.0f}", str(self.battery_mv)]
