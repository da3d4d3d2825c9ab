"""The BLE driver (bleak): the teop line protocol over the Nordic UART Service.

Requests are written to the RX characteristic (write without response) in chunks of its
``max_write_without_response_size`` (the negotiated MTU less the 3-byte ATT header; BlueZ
reports ``mtu_size`` 23 whatever was negotiated, so that is not used); replies arrive as TX notifications, which may
split a line anywhere, and are assembled. The peripheral is found by ``address`` or by
scanning for its advertised ``name``. A disconnect (the peripheral out of range or
reset) marks the link lost; the reconnect loop connects again with back-off. bleak is
asyncio-native, so this driver needs no worker thread: each call has a timeout instead.

``backend`` / ``scanner_backend`` (constructor arguments, not site options) swap bleak's
platform backend, as ``BleakClient(..., backend=...)`` does: the emulated robot in
``sim_backend.ble_robot`` plugs in there (``teop_hw.robotfactory`` passes it with ``emulator``).
"""

from __future__ import annotations

import asyncio
from typing import Any, Callable, TypeVar

from bleak import BleakClient, BleakScanner
from bleak.exc import BleakError

from .lineproto import LineAssembler, frame, parse
from .linerobot import BoardReset, LineRobot, Refused
from .link import Emulator
from .options import BleOptions
from .worker import Worker

NUS_SERVICE = "6e400001-b5a3-f393-e0a9-e50e24dcca9e"
NUS_RX = "6e400002-b5a3-f393-e0a9-e50e24dcca9e"  # host writes
NUS_TX = "6e400003-b5a3-f393-e0a9-e50e24dcca9e"  # robot notifies
ATT_HEADER = 3
T = TypeVar("T")


class BleRobot(LineRobot):
    driver_name = "ble"
    opts: BleOptions

    def __init__(self, robot_id: str, opts: BleOptions, *, world: Any = None, emulator: Emulator | None = None,
                 backend: Any = None, scanner_backend: Any = None) -> None:
        super().__init__(robot_id, opts, world=world, emulator=emulator)
        self.backend, self.scanner_backend = backend, scanner_backend
        self._client: BleakClient | None = None
        self._lines = LineAssembler()
        self._waiting: dict[int, asyncio.Future[tuple[str, ...]]] = {}
        self.mtu = 23
        self.write_size = self.mtu - ATT_HEADER
        """The longest write without response the link takes (bleak's max_write_without_response_size)."""

    def _target(self) -> str:
        if self.emulation is not None:
            return self.emulation.device
        return self.opts.address or ""

    # -- no worker thread: bleak is asyncio ----------------------------------------------------------
    def _new_worker(self) -> Worker | None:
        return None

    async def _run(self, worker: Worker | None, fn: Callable[..., Any], *args: Any, timeout: float) -> Any:
        return await asyncio.wait_for(fn(*args), timeout)

    async def _open(self, worker: Worker | None) -> None:
        await asyncio.wait_for(self._connect_ble(), self._open_timeout())

    async def _close(self, worker: Worker | None) -> None:
        client, self._client = self._client, None
        for fut in self._waiting.values():
            if not fut.done():
                fut.set_exception(ConnectionError("disconnected"))
        self._waiting.clear()
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), self.opts.call_timeout_s)
            except (BleakError, OSError, TimeoutError):  # already gone
                pass

    async def _stop_now(self, worker: Worker | None) -> None:
        await asyncio.wait_for(self._xact("X", (), True), self.opts.call_timeout_s)

    def _open_blocking(self) -> None:  # the async hooks above replace the blocking ones
        raise NotImplementedError

    def _close_blocking(self) -> None:
        raise NotImplementedError

    def _stop_blocking(self) -> None:
        raise NotImplementedError

    def _is_link_error(self, exc: BaseException) -> bool:
        return isinstance(exc, (BleakError, OSError, EOFError, TimeoutError))

    def _open_timeout(self) -> float:
        return self.opts.scan_timeout_s + self.opts.connect_timeout_s + self.opts.call_timeout_s * 4

    async def _connect_ble(self) -> None:
        target: Any = self._target()
        if not target and self.opts.name:
            target = await BleakScanner.find_device_by_name(
                self.opts.name, timeout=self.opts.scan_timeout_s,
                **({"backend": self.scanner_backend} if self.scanner_backend else {}))
            if target is None:
                raise ConnectionError(f"no BLE robot advertising {self.opts.name!r}")
        kwargs = {"backend": self.backend} if self.backend else {}
        # BlueZ takes 5-10 s for discovery, connection and service discovery together.
        client = BleakClient(target, disconnected_callback=self._on_disconnect,
                             timeout=self.opts.connect_timeout_s, **kwargs)
        await client.connect()
        self._client = client
        self._lines = LineAssembler()
        rx = client.services.get_characteristic(NUS_RX)
        if rx is None:
            raise ConnectionError(f"{target} has no Nordic UART Service RX characteristic")
        self.write_size = max(1, rx.max_write_without_response_size)
        self.mtu = self.write_size + ATT_HEADER
        await client.start_notify(NUS_TX, self._on_notify)
        for attempt in range(3):
            try:
                self._hello(await asyncio.wait_for(self._xact("V", (), True), self.opts.call_timeout_s))
                return
            except (TimeoutError, BoardReset):
                if attempt == 2:
                    raise

    def _on_disconnect(self, client: BleakClient) -> None:
        if client is self._client:
            self._lost("the BLE peripheral disconnected")

    def _on_notify(self, _char: Any, data: bytearray) -> None:
        for line in self._lines.feed(bytes(data)):
            msg = parse(line)
            if msg is None:
                self.garbage_lines += 1
            elif msg.kind == "!" and msg.words[0] == "HELLO":
                self.resets += 1
                self._heard_hello()
                for fut in self._waiting.values():
                    if not fut.done():
                        fut.set_exception(BoardReset("the robot reset (HELLO mid-session)"))
                if self._waiting or self._link.value in ("ok", "degraded"):
                    self._lost("the robot reset (HELLO mid-session)")
            elif msg.kind == "=" and msg.seq in self._waiting:
                fut = self._waiting.pop(msg.seq)
                if fut.done():
                    continue
                if msg.words[:1] == ("OK",):
                    fut.set_result(msg.words[1:])
                else:
                    fut.set_exception(Refused(" ".join(msg.words[1:]) or "refused"))
            elif msg.kind == "=":
                self.stale_replies += 1

    async def _xact(self, cmd: str, args: tuple[str, ...], want_reply: bool) -> tuple[str, ...]:
        client = self._client
        if client is None or not client.is_connected:
            raise ConnectionError("not connected")
        seq = self._next_seq() if want_reply else 0
        fut: asyncio.Future[tuple[str, ...]] | None = None
        if want_reply:
            fut = asyncio.get_running_loop().create_future()
            self._waiting[seq] = fut
        data = frame("@", seq, [cmd, *args])
        chunk = self.write_size
        try:
            for i in range(0, len(data), chunk):
                await client.write_gatt_char(NUS_RX, data[i:i + chunk], response=False)
            return await fut if fut is not None else ()
        finally:
            if fut is not None:
                self._waiting.pop(seq, None)

    async def _request(self, what: str, cmd: str, *args: str, reply: bool = True) -> tuple[str, ...]:
        return await self._call(what, self._xact, cmd, args, reply)  # type: ignore[arg-type]

    @property
    def garbage(self) -> int:
        return self.garbage_lines + self._lines.garbage
