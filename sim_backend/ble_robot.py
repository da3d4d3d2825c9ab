"""An emulated BLE robot behind bleak's backend seam: the Nordic UART Service on a fake radio.

:class:`EmulatedBleakClient` is a real bleak client backend (``BleakClient(address,
backend=EmulatedBleakClient)``) and :class:`EmulatedBleakScanner` a scanner backend, so
the BLE driver runs bleak's own client code. As BlueZ does, ``mtu_size`` says 23 whatever
the link negotiated, while each characteristic's ``max_write_without_response_size`` is the
negotiated MTU less 3 (bleak's bluezdbus/manager.py ``get_max_write_without_response_size``).
Writes longer than that are refused, as a real stack refuses them; notifications are cut at
the same size, so lines arrive in pieces. Connecting takes ``connect_s`` (BlueZ's discovery,
connection and service discovery: seconds) and fails past the client's timeout. :meth:`EmulatedBleRobot.drop` is the peripheral going out of range.
"""

from __future__ import annotations

import asyncio
from typing import Any

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDeviceNotFoundError, BleakError

from drivers.ble_robot import ATT_HEADER, NUS_RX, NUS_SERVICE, NUS_TX
from drivers.options import BleOptions

from .backing import Backing, WorldBacking
from .line_firmware import LineFirmware

RADIO: dict[str, "EmulatedBleRobot"] = {}
"""Advertising emulated peripherals by address (the air around this process)."""


class EmulatedBleRobot:
    def __init__(self, backing: Backing, *, address: str, name: str = "teop-ble",
                 latency_ms: float = 15.0, mtu: int = 23, connect_s: float = 0.0) -> None:
        self.backing, self.address, self.name, self.mtu = backing, address.upper(), name, mtu
        self.connect_s = connect_s
        # what the driver keeps time by (the world's, which waits for a host's turn); the firmware keeps backing.clock
        self.clock = getattr(backing, "host_clock", backing.clock)
        self.firmware = LineFirmware(backing, self._notify, name=name, latency_ms=latency_ms)
        self.client: EmulatedBleakClient | None = None
        self.advertising = False
        self.notifications = 0

    @property
    def device(self) -> str:
        return self.address

    async def start(self) -> str:
        RADIO[self.address] = self
        self.advertising = True
        return self.address

    async def stop(self) -> None:
        self.drop()
        RADIO.pop(self.address, None)
        self.backing.close()

    def _notify(self, data: bytes) -> None:
        client = self.client
        if client is None or client.notify is None:
            return
        size = self.mtu - ATT_HEADER
        for i in range(0, len(data), size):
            self.notifications += 1
            client.notify(bytearray(data[i:i + size]))

    def drop(self) -> None:
        """Out of range: the connection drops, the robot stops (its deadman) and stops advertising."""
        self.advertising = False
        self.backing.set_wheels(0.0, 0.0)
        client, self.client = self.client, None
        if client is not None:
            client.peer_lost()

    def restore(self) -> None:
        self.advertising = True

    def reset(self) -> None:
        self.firmware.cancel()
        self.firmware.hello()


def _nus_services(mtu: int) -> BleakGATTServiceCollection:
    services = BleakGATTServiceCollection()
    service = BleakGATTService(None, 1, NUS_SERVICE)
    services.add_service(service)
    for handle, uuid, props in ((2, NUS_RX, ["write-without-response", "write"]), (4, NUS_TX, ["notify"])):
        services.add_characteristic(BleakGATTCharacteristic(None, handle, uuid, props,  # type: ignore[arg-type]
                                                            lambda: mtu - ATT_HEADER, service))
    return services


class EmulatedBleakClient(BaseBleakClient):
    """A bleak client backend talking to an :class:`EmulatedBleRobot` in :data:`RADIO`."""

    def __init__(self, address_or_ble_device: BLEDevice | str, **kwargs: Any) -> None:
        super().__init__(address_or_ble_device, disconnected_callback=kwargs.get("disconnected_callback"),
                         timeout=kwargs.get("timeout", 10.0))
        self.timeout_s = float(kwargs.get("timeout", 10.0))
        self.peer: EmulatedBleRobot | None = None
        self.notify: NotifyCallback | None = None

    @property
    def mtu_size(self) -> int:
        return 23  # BlueZ: the minimum, unless the MTU is acquired (bleak's mtu_size warning)

    @property
    def is_connected(self) -> bool:
        return self.peer is not None

    async def connect(self, pair: bool, **kwargs: Any) -> None:
        peer = RADIO.get(str(self.address).upper())
        if peer is None or not peer.advertising:
            raise BleakDeviceNotFoundError(str(self.address), f"device {self.address} was not found")
        if peer.connect_s > self.timeout_s:  # BlueZ gives up; bleak raises TimeoutError
            await asyncio.sleep(self.timeout_s)
            raise TimeoutError(f"connecting to {self.address} took longer than {self.timeout_s:g} s")
        await asyncio.sleep(peer.connect_s)
        if peer.client is not None:
            raise BleakError(f"{self.address} is connected to another central")
        peer.client = self
        self.peer = peer
        self.services = _nus_services(peer.mtu)

    async def disconnect(self) -> None:
        peer, self.peer = self.peer, None
        self.notify = None
        if peer is not None and peer.client is self:
            peer.client = None

    def peer_lost(self) -> None:
        self.peer = None
        self.notify = None
        if self._disconnected_callback is not None:
            self._disconnected_callback()

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        raise NotImplementedError("the emulated robot needs no pairing")

    async def unpair(self) -> None:
        raise NotImplementedError("the emulated robot needs no pairing")

    async def read_gatt_char(self, characteristic: BleakGATTCharacteristic, **kwargs: Any) -> bytearray:
        raise BleakError("the Nordic UART characteristics are not readable")

    async def read_gatt_descriptor(self, descriptor: BleakGATTDescriptor, **kwargs: Any) -> bytearray:
        raise BleakError("no descriptors")

    async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any, response: bool) -> None:
        peer = self.peer
        if peer is None:
            raise BleakError("not connected")
        if characteristic.uuid != NUS_RX:
            raise BleakError(f"characteristic {characteristic.uuid} is not writable")
        if len(data) > peer.mtu - ATT_HEADER:
            raise BleakError(f"write of {len(data)} bytes exceeds the MTU payload ({peer.mtu - ATT_HEADER})")
        peer.firmware.feed(bytes(data))

    async def write_gatt_descriptor(self, descriptor: BleakGATTDescriptor, data: Any) -> None:
        raise BleakError("no descriptors")

    async def start_notify(self, characteristic: BleakGATTCharacteristic, callback: NotifyCallback,
                           **kwargs: Any) -> None:
        if characteristic.uuid != NUS_TX:
            raise BleakError(f"characteristic {characteristic.uuid} does not notify")
        self.notify = callback

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        self.notify = None


class EmulatedBleakScanner(BaseBleakScanner):
    """A bleak scanner backend that hears the advertising robots in :data:`RADIO`."""

    def __init__(self, detection_callback: Any, service_uuids: Any, scanning_mode: Any = "active",
                 **kwargs: Any) -> None:
        super().__init__(detection_callback, service_uuids)
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self.seen_devices = {}
        self._task = asyncio.ensure_future(self._advertise())

    async def _advertise(self) -> None:
        while True:
            for peer in list(RADIO.values()):
                if peer.advertising:
                    adv = _advert(peer)
                    device = self.create_or_update_device(peer.address, peer.address, peer.name, None, adv)
                    self.call_detection_callbacks(device, adv)
            await asyncio.sleep(0.05)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None


def _advert(peer: EmulatedBleRobot) -> AdvertisementData:
    return AdvertisementData(local_name=peer.name, manufacturer_data={}, service_data={},
                             service_uuids=[NUS_SERVICE], tx_power=None, rssi=-60, platform_data=())


async def start_world_ble_robot(world, robot_id: str, opts: BleOptions) -> EmulatedBleRobot:
    """An emulated BLE robot driving ``robot_id`` of the pymunk ``world``."""
    backing = WorldBacking(world, robot_id, slot=int(opts.slot or 1), battery_mv=opts.battery_mv,
                           drain_mv_per_s=opts.drain_mv_per_s)
    n = len(RADIO) + 1
    robot = EmulatedBleRobot(backing, address=f"C0:FF:EE:00:00:{n:02X}", name=f"teop-{robot_id}",
                             latency_ms=opts.latency_ms)
    await robot.start()
    return robot
