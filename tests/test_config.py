"""Typed config: bad values fail at start with the file, the field and what was expected."""

from pathlib import Path

import pytest

from confsm.core.env import Environments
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


def test_a_failed_validate_shows_the_values_it_names():
    """`--set epochs=-1`: the error shows what was written, not only the rule."""
    from confsm.config import load_experiment

    with pytest.raises(ConfigError) as e:
        load_experiment(Path(__file__).parents[1] / "configs/experiments/james_active.yaml", ["epochs=-1"])
    assert "epochs >= 0" in str(e.value) and e.value.got["epochs"] == -1 and "dt" in e.value.got


def test_overrides_set_nested_values(tmp_path):
    p = write(tmp_path, "name: r\ncan: {bus: {interface: virtual, channel: c}}")
    cfg = config.load(RobotConfig, p, ["can.bus.interface=zenoh", "zenoh.listen=[tcp/127.0.0.1:7447]"])
    assert cfg.can.bus["interface"] == "zenoh"
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]


# ---------------------------------------------------------------- experiment: environments by name

EXPERIMENT = """
name: e
{env}
tasks:
  reach:
    part: arm
    joints: [a, b]
    state: {{kind: marker, cameras: [eye]}}
    state_low: [0, 0]
    state_high: [320, 240]
"""


def write_experiment(tmp_path, env_lines):
    p = tmp_path / "exp.yaml"
    p.write_text(EXPERIMENT.format(env=env_lines))
    return p


@pytest.mark.parametrize(
    "env_lines",
    [
        "environment: planar",  # no robot: needed
        "environment: robot\nrobot: r.yaml",
        "environment: direct\nrobot: r.yaml",
        "environment: mypackage.envs:Arm",  # form only here: the composition root imports it
    ],
)
def test_experiment_environment_names_load(tmp_path, env_lines):
    from confsm.config import load_experiment

    load_experiment(write_experiment(tmp_path, env_lines))


@pytest.mark.parametrize(
    "env_lines, expected",
    [
        ("environment: robto\nrobot: r.yaml", "environment: one of ['direct', 'planar', 'robot']"),
        ("environment: 'pkg.mod:'", "'package.module:Class'"),
        ("environment: robot", "robot: a robot YAML path for environment: robot"),
        ("environment: direct", "robot: a robot YAML path for environment: direct"),
    ],
)
def test_experiment_bad_environment_fails_in_one_line(tmp_path, env_lines, expected):
    from confsm.config import load_experiment

    p = write_experiment(tmp_path, env_lines)
    with pytest.raises(ConfigError) as e:
        load_experiment(p)
    msg = str(e.value)
    assert str(p) in msg and expected in msg and "\n" not in msg


def test_an_environment_that_does_not_import_fails_at_start(tmp_path):
    import contextlib

    from confsm.compose import open_environments
    from confsm.config import load_experiment

    p = write_experiment(tmp_path, "environment: no_such_package.envs:Arm")
    exp = load_experiment(p)
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError) as e:
        open_environments(exp, p, [], True, stack)
    msg = str(e.value)
    assert str(p) in msg and "field 'environment'" in msg and "no_such_package" in msg and "\n" not in msg


class _Arms(Environments):
    """A factory loaded by `module:Class` name: planar arms for every task, closed together."""

    closed = False

    def __init__(self, exp, exp_path):
        from confsm.envs.planar import PlanarArm

        super().__init__({name: PlanarArm(exp.planar) for name in exp.tasks})
        self.path = exp_path

    def close(self):
        type(self).closed = True


def test_a_factory_by_dotted_name_gets_the_config_and_path(tmp_path):
    import contextlib

    from confsm.compose import open_environments
    from confsm.config import load_experiment
    from confsm.core.env import FreeThreads

    p = write_experiment(tmp_path, "environment: tests.test_config:_Arms")
    exp = load_experiment(p)
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, p, [], True, stack)
        threads = envs.threads
        assert set(envs) == {"reach"} and isinstance(threads, FreeThreads)
        assert envs["reach"].observe() is not None
    import importlib

    assert importlib.import_module("tests.test_config")._Arms.closed  # the class compose loaded by name


# ---------------------------------------------------------------- experiment: evaluators by name
def test_evaluation_kinds_default_to_the_built_ins_and_take_names(tmp_path):
    from confsm.config import load_experiment

    p = write_experiment(tmp_path, "environment: planar")

    def kinds(*over: str) -> list[str]:
        return load_experiment(p, [f"tasks.reach.evaluation.{o}" for o in over]).tasks["reach"].evaluation.kinds()

    assert kinds() == ["heldout"]
    assert kinds("workspace_targets=5") == ["heldout", "workspace"]
    assert kinds("kind=mypackage.evals:Spread") == ["mypackage.evals:Spread"]
    assert kinds("kind=[heldout, 'mypackage.evals:Spread']") == ["heldout", "mypackage.evals:Spread"]
    assert kinds("kind=[]") == []


@pytest.mark.parametrize(
    "kind, expected",
    [
        ("heldot", "kind': expected ['heldout', 'workspace'] or 'package.module:Class', got 'heldot'"),
        ("[heldout, 'p.m:']", "kind': expected ['heldout', 'workspace'] or 'package.module:Class', got 'p.m:'"),
        ("workspace", "workspace_targets': expected >= 1 for kind: workspace, got 0"),
    ],
)
def test_a_bad_evaluation_kind_fails_at_load_in_one_line(tmp_path, kind, expected):
    from confsm.config import load_experiment

    p = write_experiment(tmp_path, "environment: planar")
    with pytest.raises(ConfigError) as e:
        load_experiment(p, [f"tasks.reach.evaluation.kind={kind}"])
    msg = str(e.value)
    assert msg.startswith(f"{p}: field 'tasks.reach.evaluation.") and expected in msg and "\n" not in msg
