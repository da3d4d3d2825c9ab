"""``teop ros2 bridge`` as a real process attached to a running site, watched by a separate
rclpy node (its own context, on a domain of the test's own): the RViz markers change as zones
are taken and given back, each robot's diagnostics are there, and a drain asked through the
ROS service is acknowledged by the site and takes the robot out of the pool."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from teop_hw.config import load_site
from teop_hw.site_api import open_embedded
from tests import waits
from tests.conftest import kinds
from tui.widgets.colours import job_colour

ROOT = Path(__file__).resolve().parent.parent

try:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray
    MISSING = ""
except ImportError as exc:
    MISSING = f"needs rclpy and the ROS 2 messages ({exc}); make test installs the [ros2] extra"

pytestmark = pytest.mark.skipif(bool(MISSING), reason=MISSING or "ok")

SITE = """
[site]
name = "bridge"

[distributor]
neighbours = ["X1"]

[[resources]]
id = "psi1"
[[resources]]
id = "psi2"

[[tasks]]
id = "T1"
resources = ["psi1"]
duration_s = 1.5
program = [{ op = "sort" }]
[[tasks]]
id = "T2"
resources = ["psi2"]
duration_s = 1.5
program = [{ op = "sort" }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["R2"]
[[nodes]]
id = "R2"
kind = "robot"
driver = "timed"
neighbours = ["X1"]
[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]
"""


class Watcher:
    """A separate ROS node that records what the bridge publishes and calls its services."""

    def __init__(self, domain: int) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("watcher", context=self.ctx)
        self.markers: list[tuple[float, Any]] = []
        self.diagnostics: list[Any] = []
        self.node.create_subscription(MarkerArray, "teop/zones", lambda m: self.markers.append((time.time(), m)), 10)
        self.node.create_subscription(DiagnosticArray, "diagnostics", self.diagnostics.append, 10)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def zones(self) -> dict[str, tuple[str, tuple[float, float, float]]]:
        """The latest markers: zone -> (label, rgb)."""
        if not self.markers:
            return {}
        arr = self.markers[-1][1]
        cubes = {m.id: m for m in arr.markers if m.ns == "teop_zones"}
        labels = {m.id: m.text for m in arr.markers if m.ns == "teop_zone_labels"}
        return {labels[i].split(":")[0]: (labels[i], (c.color.r, c.color.g, c.color.b)) for i, c in cubes.items()}

    def call(self, service: str, timeout: float = 20.0) -> Any:
        client = self.node.create_client(Trigger, service)
        assert client.wait_for_service(timeout_sec=timeout), f"{service} never appeared"
        fut = client.call_async(Trigger.Request())
        waits.until_sync(fut.done, timeout, f"an answer from {service}")
        return fut.result()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


async def wait_for(cond, timeout: float = 30.0, what: str = "") -> None:
    await waits.until(cond, timeout, what, every=0.05)


def _rgb(hex_colour: str) -> tuple[float, float, float]:
    return tuple(int(hex_colour[i:i + 2], 16) / 255.0 for i in (1, 3, 5))  # type: ignore[return-value]


@pytest.mark.slow
@pytest.mark.timeout(180)
async def test_markers_follow_the_zones_and_a_drain_through_ros_is_acknowledged(tmp_path) -> None:
    path = tmp_path / "bridge.toml"
    path.write_text(SITE)
    site = load_site(path)
    domain = 150 + os.getpid() % 80  # apart from other tests' ROS traffic
    async with open_embedded(site, events_path=tmp_path / "e.jsonl", submit_site_jobs=False) as (control, run):
        bridge = subprocess.Popen(
            [sys.executable, "-m", "teop_hw", "ros2", "bridge", str(path), "--connect", run.endpoint,
             "--domain-id", str(domain), "--every", "0.1"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
            env=dict(os.environ, PYTHONPATH=str(ROOT)))
        watcher = Watcher(domain)
        try:
            await wait_for(lambda: set(watcher.zones()) == {"psi1", "psi2"}, 60, "the zone markers")
            assert all(label.endswith(": free") for label, _ in watcher.zones().values()), watcher.zones()
            await wait_for(lambda: bool(watcher.diagnostics) and
                           {s.name for s in watcher.diagnostics[-1].status} == {"teop/R1", "teop/R2"},
                           30, "diagnostics for R1 and R2")
            status = {s.name: s for s in watcher.diagnostics[-1].status}["teop/R1"]
            values = {kv.key: kv.value for kv in status.values}
            assert values["state"] == "S1*" and values["pool"] == "in" and status.level == b"\x00", values

            # A job takes psi1 then psi2: each zone's marker turns the job's colour with its holder named.
            accepted = await control.submit([{"id": "J1", "sequences": [["T1", "T2"]]}])
            assert accepted == ["J1"]
            colour = _rgb(job_colour(["J1"], "J1"))
            seen_held: set[str] = set()

            def note_held() -> bool:
                for zone, (label, rgb) in watcher.zones().items():
                    if "(J1)" in label and all(abs(a - b) < 0.01 for a, b in zip(rgb, colour)):
                        seen_held.add(zone)
                return seen_held == {"psi1", "psi2"}

            await wait_for(note_held, 60, "both zones held by J1 in its colour")
            busy = [s for s in watcher.diagnostics[-5:] for st in s.status
                    if {kv.key: kv.value for kv in st.values}.get("job") == "J1"]
            await wait_for(lambda: "J1" in run.log.finished, 60, "J1 to end")
            await wait_for(lambda: all(label.endswith(": free") for label, _ in watcher.zones().values()),
                           10, "the zones free again")
            assert busy or any({kv.key: kv.value for kv in st.values}.get("job") == "J1"
                               for s in watcher.diagnostics for st in s.status), "no diagnostics named J1"

            # Drain R2 through ROS: the site's acknowledgement comes back as the service's answer.
            reply = await asyncio.to_thread(watcher.call, "teop/R2/drain")
            assert reply.success and reply.message == "R2 left the pool", (reply.success, reply.message)
            await wait_for(lambda: not control.events.state.robots["R2"].in_pool, 10, "R2 out of the pool")
            await wait_for(lambda: any(st.name == "teop/R2" and st.level == b"\x01"
                                       for st in watcher.diagnostics[-1].status), 10, "R2's diagnostics WARN")
            back = await asyncio.to_thread(watcher.call, "teop/R2/resume")
            assert back.success, back.message
            await wait_for(lambda: control.events.state.robots["R2"].in_pool, 10, "R2 back in the pool")
        finally:
            watcher.close()
            bridge.send_signal(signal.SIGINT)
            out, err = await asyncio.to_thread(bridge.communicate, timeout=30)
        assert bridge.returncode == 0 and "Traceback" not in err, err
        assert "bridge for bridge stopped" in out, out
    orders = [(r["op"], r["robot"]) for r in kinds(run.log.records, "operator_order")]
    assert orders == [("drain", "R2"), ("resume", "R2")], orders


def test_the_bridge_refuses_a_bad_option_in_one_line(tmp_path) -> None:
    path = tmp_path / "bridge.toml"
    path.write_text(SITE)
    cli = subprocess.run([sys.executable, "-m", "teop_hw", "ros2", "bridge", str(path), "--connect",
                          "tcp/127.0.0.1:1", "--every", "0"], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert cli.returncode == 2 and "--every" in cli.stderr and "Traceback" not in cli.stderr, cli.stderr
