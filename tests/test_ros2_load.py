"""What a site with ROS 2 robots may ask of them, judged at load (no ROS 2 needed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers import make_driver
from drivers.ros2 import scan_range_cm
from teop_hw.config import load_site
from teop_hw.errors import ConfigError

SITE = """
[site]
name = "ros2-load"

[distributor]
neighbours = ["gw"]

[[resources]]
id = "zone"

[[tasks]]
id = "T1"
resources = ["zone"]
duration_s = 5.0
program = [{program}]

[[nodes]]
id = "gw"
kind = "relay"
neighbours = ["R1"]

[[nodes]]
id = "R1"
kind = "robot"
driver = "{driver}"
options = {options}
neighbours = ["gw"]
"""
ROS = '{ namespace = "/R1", home_x = 10, home_y = 20 }'


def _load(tmp_path: Path, program: str, *, driver: str = "ros2", options: str = ROS):
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(program=program, driver=driver, options=options))
    return load_site(path)


@pytest.mark.parametrize("program, needs", [
    ('{ op = "follow_line", until = "green" }', "see colours"),
    ('{ op = "drive", until = "colour", colour = "red" }', "see colours"),
    ('{ op = "follow_wall", side = "left", distance_cm = 20, until = "blue" }', "see colours"),
    ('{ op = "drive", until = "line" }', "see lines"),
    ('{ op = "claw", open = true }', "move a claw"),
])
def test_a_ros2_robot_has_no_floor_sensor_and_no_claw(tmp_path: Path, program: str, needs: str) -> None:
    with pytest.raises(ConfigError, match=rf"tasks\.T1\.program\[0\]: .* needs a robot that can {needs}, "
                                          r"but robot R1's ros2 driver cannot"):
        _load(tmp_path, program)


def test_what_a_ros2_robot_can_do_loads(tmp_path: Path) -> None:
    site = _load(tmp_path, ", ".join([
        '{ op = "drive", until = "distance", distance_cm = 20 }',
        '{ op = "drive", until = "cm", cm = 30 }',
        '{ op = "turn", direction = "left", angle_deg = 90 }',
        '{ op = "follow_wall", side = "left", distance_cm = 25, cm = 40 }',
        '{ op = "goto", x_cm = 100, y_cm = 50.5, heading_deg = 90 }',
        '{ op = "goto", x_cm = "$home_x", y_cm = "$home_y" }',
    ]))
    assert [s.op for s in site.tasks["T1"].program][-1] == "goto"


def test_goto_needs_a_robot_that_knows_its_pose(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"'goto' needs a robot that can know its pose on the floor, "
                                          r"but robot R1's serial driver cannot"):
        _load(tmp_path, '{ op = "goto", x_cm = 1, y_cm = 2 }', driver="serial",
              options='{ device = "/dev/ttyUSB0" }')


@pytest.mark.parametrize("program, where, reason", [
    ('{ op = "goto", x_cm = 1 }', r"program\[0\]\.y_cm", "required by 'goto'"),
    ('{ op = "goto", x_cm = "$nowhere", y_cm = 2 }', r"program\[0\]\.x_cm", "robot R1 has no option 'nowhere'"),
    ('{ op = "goto", x_cm = "left", y_cm = 2 }', r"program\[0\]\.x_cm", "must be a number or"),
    ('{ op = "follow_wall", side = "left", distance_cm = 20 }', r"program\[0\]\.until", "either until"),
    ('{ op = "follow_wall", side = "left", distance_cm = 20, until = "red", cm = 3 }', r"program\[0\]\.until",
     "either until"),
])
def test_bad_steps_are_one_line_naming_the_field(tmp_path: Path, program: str, where: str, reason: str) -> None:
    with pytest.raises(ConfigError, match=rf"site\.toml: tasks\.T1\.{where}: .*{reason}"):
        _load(tmp_path, program)


@pytest.mark.parametrize("options, field", [
    ('{ cmd_vel = "cmd vel" }', "options.cmd_vel: 'cmd vel' is not a ROS topic name"),
    ('{ domain_id = 300 }', "options.domain_id: expected `int` <= 232"),
    ('{ lidar = 1 }', "options.lidar: unknown option"),
])
def test_bad_ros2_options(tmp_path: Path, options: str, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"nodes\.R1\.{field}"):
        _load(tmp_path, '{ op = "wait", seconds = 1 }', options=options)


class _Scan:
    def __init__(self, ranges: list[float], angle_min: float = 0.0) -> None:
        import math

        self.ranges = ranges
        self.angle_min = angle_min
        self.angle_increment = 2 * math.pi / len(ranges)
        self.range_min, self.range_max = 0.12, 3.5


def test_scan_ranges_read_as_rep_117_says() -> None:
    inf = float("inf")
    ranges = [inf] * 360
    ranges[0], ranges[359], ranges[5] = 1.0, 0.8, 0.5  # ahead, 1 deg right, 5 deg left
    ranges[90] = float("nan")
    ranges[270] = -inf  # too near to measure
    scan = _Scan(ranges)
    assert scan_range_cm(scan, 0.0) == pytest.approx(100.0)
    assert scan_range_cm(scan, 0.0, cone_deg=2) == pytest.approx(80.0)  # the cone wraps past 0
    assert scan_range_cm(scan, 0.0, cone_deg=10) == pytest.approx(50.0)
    assert scan_range_cm(scan, 90.0) == 255.0  # NaN: nothing
    assert scan_range_cm(scan, -90.0) == 0.0  # -inf: something right there
    assert scan_range_cm(scan, 180.0) == 255.0  # +inf: nothing in range


def test_the_driver_is_built_without_touching_dds() -> None:
    d = make_driver("ros2", "R7", {"namespace": "/tb3_7", "max_speed_m_s": 0.26})
    assert d.robot_id == "R7" and d.link_state().value == "disconnected"
