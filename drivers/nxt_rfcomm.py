"""nxt-python's Bluetooth link without PyBluez: the standard library's RFCOMM socket.

nxt-python's ``bluetooth`` backend needs PyBluez, which no longer installs from PyPI, and its
locator then skips the backend silently ("no brick found"). Linux's socket module has RFCOMM
itself (``AF_BLUETOOTH`` / ``BTPROTO_RFCOMM``) when Python was built with the BlueZ headers
(Debian's and Fedora's python3 are; a Python built by pyenv or uv without libbluetooth-dev
is not). :class:`RfcommSock` is the socket nxt-python's :class:`nxt.brick.Brick` talks
through, framed as ``nxt.backend.bluetooth.BluetoothSock`` frames it (a 2-byte little-endian
length before each telegram), on the NXT's serial port profile channel 1.
"""

from __future__ import annotations

import socket
import struct
from typing import Any

CHANNEL = 1
"""The NXT's RFCOMM channel (``nxt.backend.bluetooth.PORT``)."""


def unavailable() -> str | None:
    """Why this Python cannot open an RFCOMM socket, or None if it can."""
    if not hasattr(socket, "AF_BLUETOOTH") or not hasattr(socket, "BTPROTO_RFCOMM"):
        return "this Python has no AF_BLUETOOTH sockets (it was built without the BlueZ headers)"
    try:
        socket.socket(socket.AF_BLUETOOTH, socket.SOCK_STREAM, socket.BTPROTO_RFCOMM).close()
    except OSError as exc:
        return f"the kernel refuses RFCOMM sockets ({exc.strerror or exc}): is the bluetooth module loaded?"
    return None


def open_rfcomm(host: str, timeout_s: float) -> socket.socket:
    """A connected RFCOMM stream to ``host`` (the hardware seam the tests replace)."""
    if (why := unavailable()) is not None:
        raise OSError(f"{why}: use backend = \"devfile\" with an rfcomm binding (README: Real robots)")
    sock = socket.socket(socket.AF_BLUETOOTH, socket.SOCK_STREAM, socket.BTPROTO_RFCOMM)
    sock.settimeout(timeout_s)
    try:
        sock.connect((host, CHANNEL))
    except BaseException:
        sock.close()
        raise
    return sock


class RfcommSock:
    """A Bluetooth link to one brick, for :class:`nxt.brick.Brick`; reads time out after
    ``timeout_s`` (an ``OSError``: the driver counts the link lost)."""

    bsize = 118
    type = "bluetooth"

    def __init__(self, host: str, timeout_s: float) -> None:
        self.host, self.timeout_s = host, timeout_s
        self._sock: socket.socket | None = None

    def __str__(self) -> str:
        return f"Bluetooth RFCOMM ({self.host})"

    def connect(self) -> Any:
        import nxt.brick  # here, so `teop doctor` can ask unavailable() without nxt-python

        self._sock = open_rfcomm(self.host, self.timeout_s)
        return nxt.brick.Brick(self)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def send(self, data: bytes) -> None:
        self._need().sendall(struct.pack("<H", len(data)) + data)

    def recv(self) -> bytes:
        (n,) = struct.unpack("<H", self._exactly(2))
        return self._exactly(n)

    def _exactly(self, n: int) -> bytes:
        # An RFCOMM read may return part of a telegram: read until it is whole.
        sock, buf = self._need(), b""
        while len(buf) < n:
            chunk = sock.recv(n - len(buf))
            if not chunk:
                raise EOFError("the brick closed the Bluetooth link")
            buf += chunk
        return buf

    def _need(self) -> socket.socket:
        if self._sock is None:
            raise OSError("not connected")
        return self._sock

