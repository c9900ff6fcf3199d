"""Typed config: bad values fail at start with the file, the field and what was expected."""

import pytest

from drivers import config
from drivers.config import ConfigError
from drivers.robot import RobotConfig


def write(tmp_path, text):
    p = tmp_path / "robot.yaml"
    p.write_text(text)
    return p


def test_valid_robot_config_loads(tmp_path):
    p = write(
        tmp_path,
        """
name: r
can:
  bus: {interface: virtual, channel: c}
  parts:
    arm:
      joints:
        - {name: a, board: 1, channel: 0, min: -10, max: 10}
        - {name: b, board: 1, channel: 1}
cameras:
  eye: {width: 64, height: 48}
""",
    )
    cfg = config.load(RobotConfig, p)
    assert cfg.can.joint("a").max == 10.0
    assert cfg.cameras["eye"].principal_point == (31.5, 23.5)


@pytest.mark.parametrize(
    "text, field, expected",
    [
        (
            "name: r\ncan: {parts: {arm: {joints: [{name: a, board: x, channel: 0}]}}}",
            "can.parts.arm.joints[0].board",
            "int",
        ),
        ("name: r\ncameras: {eye: {encoding: png}}", "cameras.eye.encoding", "'rgb8' | 'jpeg'"),
        ("name: r\nzenoh: {mode: peer, lisen: []}", "zenoh.lisen", "one of"),
        ("cameras: {}", "name", "a value"),
    ],
)
def test_bad_config_names_file_field_and_expectation(tmp_path, text, field, expected):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        config.load(RobotConfig, p)
    msg = str(e.value)
    assert str(p) in msg and field in msg and expected in msg


def test_validate_errors_carry_the_file(tmp_path):
    p = write(tmp_path, "name: r\ncan: {parts: {arm: {joints: [{name: a, board: 20, channel: 0}]}}}")
    with pytest.raises(ConfigError, match="board address 1..14"):
        config.load(RobotConfig, p)


def test_overrides_set_nested_values(tmp_path):
    p = write(tmp_path, "name: r\ncan: {bus: {interface: virtual, channel: c}}")
    cfg = config.load(RobotConfig, p, ["can.bus.interface=zenoh", "zenoh.listen=[tcp/127.0.0.1:7447]"])
    assert cfg.can.bus["interface"] == "zenoh"
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]
