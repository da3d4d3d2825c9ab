"""A pseudo-terminal an emulated device listens on, like a Bluetooth serial port.

The driver opens the slave side (``/dev/pts/N``, or a stable symlink to it, as
``/dev/rfcomm0`` would be) with its real library; the emulated device reads and writes
the master side from the event loop. :meth:`PtyLink.pull` is the cable pulled (the
driver's next read fails, the device file disappears); :meth:`PtyLink.open` again is the
device back at the same path.
"""

from __future__ import annotations

import asyncio
import os
import tty
from pathlib import Path
from typing import Callable


class PtyLink:
    def __init__(self, on_data: Callable[[bytes], None], *, link: str | Path | None = None) -> None:
        self.on_data = on_data
        self.link = Path(link) if link else None
        self.pts = ""
        self._master: int | None = None
        self._slave: int | None = None
        self.bytes_in = self.bytes_out = 0

    @property
    def device(self) -> str:
        """The path a driver opens (the symlink if there is one)."""
        return str(self.link) if self.link else self.pts

    @property
    def is_open(self) -> bool:
        return self._master is not None

    def open(self) -> str:
        if self._master is not None:
            return self.device
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes as on a serial link
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.pts = os.ttyname(slave)
        if self.link:
            tmp = self.link.with_name(self.link.name + ".new")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.pts)
            os.replace(tmp, self.link)
        asyncio.get_running_loop().add_reader(master, self._readable)
        return self.device

    def _readable(self) -> None:
        if self._master is None:
            return
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: no one has the slave open
            return
        if data:
            self.bytes_in += len(data)
            self.on_data(data)

    def write(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            os.write(self._master, data)
            self.bytes_out += len(data)
        except OSError:  # the reader is gone; like a radio sending into the void
            pass

    def pull(self) -> None:
        """Close both ends: the link is gone and the device file with it."""
        master, slave = self._master, self._slave
        self._master = self._slave = None
        if master is not None:
            try:
                asyncio.get_running_loop().remove_reader(master)
            except RuntimeError:  # no running loop: closing at exit
                pass
            os.close(master)
        if slave is not None:
            os.close(slave)
        if self.link and self.link.is_symlink():
            self.link.unlink(missing_ok=True)

    close = pull
