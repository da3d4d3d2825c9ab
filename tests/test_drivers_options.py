"""Driver options are typed per driver and refused at site load with one line naming the robot."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers import REGISTRY, check_options, make_driver, needs_world
from drivers.options import NxtOptions, OptionError, parse
from teop_hw.config import load_site
from teop_hw.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
LAB = (ROOT / "configs" / "lab-nxt.toml").read_text()
R1 = ('options = { backend = "devfile", device = "/dev/rfcomm0", name = "NXT-R1", bay_count = 1, speed_scale = 0.6, '
      'touch_port = "none", light_left_port = 1, light_right_port = 2, side_ultrasonic_port = 4, '
      'side_ultrasonic_address = 4 }')


def _lab(tmp_path: Path, options: str) -> Path:
    assert R1 in LAB
    path = tmp_path / "lab.toml"
    path.write_text(LAB.replace(R1, options))
    return path


def test_the_lab_site_loads_with_four_nxt_robots():
    site = load_site(ROOT / "configs" / "lab-nxt.toml")
    assert [(n.id, n.robot.driver) for n in site.robot_nodes] == [(f"R{i}", "nxt") for i in range(1, 5)]
    assert parse(NxtOptions, site.nodes["R3"].robot.options).device == "/dev/rfcomm0"


@pytest.mark.parametrize("options, field, words", [
    ('options = { device = "/dev/rfcomm0", bay_count = 1, speed = 3 }', "nodes.R1.options.speed",
     ["unknown option", "left_motor"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, ultrasonic_port = 5 }', "nodes.R1.options.ultrasonic_port",
     ["<= 4"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, left_motor = "D" }', "nodes.R1.options.left_motor",
     ["'A', 'B', 'C'"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, claw_motor = "B" }', "nodes.R1.options.claw_motor",
     ["already the left_motor"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, touch_port = 3 }', "nodes.R1.options.touch_port",
     ["port 3 is already the colour_port"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, side_ultrasonic_port = 4 }',
     "nodes.R1.options.side_ultrasonic_address", ["distinct I2C addresses", "its own port"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, touch_port = 2, light_left_port = 1 }',
     "nodes.R1.options.light_right_port", ["both light sensors"]),
    ('options = { backend = "devfile", bay_count = 1 }', "nodes.R1.options.device", ["/dev/rfcomm0"]),
    ('options = { device = "/dev/rfcomm0", bay_count = 1, call_timeout_s = "soon" }',
     "nodes.R1.options.call_timeout_s", ["expected `float`, got `str`"]),
    ('options = { emulate = true, bay_count = 1 }', "nodes.R1.options.slot", ["bay slot"]),
])
def test_a_bad_option_is_one_line_naming_robot_and_option(tmp_path, options, field, words):
    path = _lab(tmp_path, options)
    with pytest.raises(ConfigError) as info:
        load_site(path)
    message = str(info.value)
    assert info.value.field == field, message
    assert "\n" not in message and message.startswith(str(path))
    for word in words:
        assert word in message, message


def test_an_emulated_robot_needs_the_world(tmp_path):
    path = _lab(tmp_path, 'options = { emulate = true, slot = 1, bay_count = 1 }')
    with pytest.raises(ConfigError, match=r"nodes\.R1\.driver: 'nxt' robots live in a simulated world"):
        load_site(path)


def test_registry_is_the_one_place():
    assert set(REGISTRY) == {"timed", "sim", "nxt", "serial", "ble", "world", "ros2"}
    assert needs_world("sim", {}) and needs_world("nxt", {"emulate": True}) and not needs_world("nxt", {})
    assert check_options("serial", {"device": "/dev/ttyACM0", "baud": 9600}) is None
    assert check_options("serial", {"device": "/dev/ttyACM0", "baud": 1234})[0] == "baud"
    assert check_options("ble", {})[0] == "address"
    assert check_options("timed", {"data_size": 0})[0] == "data_size"
    with pytest.raises(ValueError, match="unknown driver 'lego'"):
        make_driver("lego", "R1", {})


def test_command_line_options_are_converted():
    robot = make_driver("nxt", "R1", {"device": "/dev/null", "call_timeout_s": "0.5", "colour_port": "2"},
                        strict=False)
    assert robot.opts.call_timeout_s == 0.5 and robot.opts.colour_port == 2
    with pytest.raises(OptionError) as err:
        make_driver("nxt", "R1", {"device": "/dev/null", "colour_port": "two"}, strict=False)
    assert err.value.field == "colour_port"
