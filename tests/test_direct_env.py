"""The direct environment (`environment: direct`, confsm/envs/direct.py on sim_bridge/direct.py) against the HAL."""

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from confsm.compose import open_environments
from confsm.config import load_experiment

ROOT = Path(__file__).resolve().parents[1]
JAMES = ROOT / "configs/experiments/james_active.yaml"
# Same world, same card trajectory and control law, same robot times: after a step both render the
# settled arm. What may differ is when the frame is taken (the HAL's camera frames come on a 30 Hz
# schedule, so up to 33 ms later than the direct render) and the HAL's first observation, taken after
# the host's discovery while the arm settles under gravity. Measured: 0.06 px before the first step,
# 0 px after. Half a pixel is well under the 40x30 px confidence cells and any marker noise.
PIXEL_TOLERANCE = 0.5


def run_commands(environment: str, commands: np.ndarray) -> list[tuple]:
    exp = load_experiment(JAMES, [f"environment={environment}"])
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, JAMES, [], True, stack)
        env = envs["reach"]
        rows = [(env.observe(), env.joint_positions(), None)]
        for u in commands:
            tr = env.step(u)
            rows.append((tr.s_next, env.joint_positions(), tr))
        return rows


def test_direct_moves_the_marker_as_the_hal_does():
    # The 4th command pushes the shoulder pitch past its 0 deg limit: clipping is compared too.
    commands = np.array([[5.0, 4.0], [-3.0, -6.0], [8.0, 5.0], [-2.0, 40.0], [-7.0, -3.0]])
    direct, hal = run_commands("direct", commands), run_commands("robot", commands)
    for i, ((sd, qd, td), (sh, qh, th)) in enumerate(zip(direct, hal, strict=True)):
        assert sd is not None and sh is not None, f"marker not seen at step {i}"
        assert np.abs(sd - sh).max() <= PIXEL_TOLERANCE, (i, sd, sh)
        np.testing.assert_allclose(qd, qh, atol=1e-9)  # the same encoder ticks
        if td is not None:
            assert td.clipped == th.clipped
            np.testing.assert_allclose(td.u_executed, th.u_executed, atol=1e-9)
            np.testing.assert_allclose(td.u_commanded, th.u_commanded)
            np.testing.assert_allclose(td.s, direct[i - 1][0])
    assert direct[4][2].clipped and not direct[1][2].clipped
    # The marker moved: the comparison is not of a still arm.
    assert np.abs(direct[1][0] - direct[0][0]).max() > 5
    # Robot time advances by the interval (dt = 1 s) per step, as on the HAL.
    times = [r[2].time for r in direct[1:]]
    assert np.allclose(np.diff(times), 1.0, atol=1e-3)


@pytest.mark.slow
def test_confsm_run_on_the_direct_environment_completes(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "confsm.cli", "run", str(JAMES), "--out", str(out)]
    for s in (
        "environment=direct",
        "epochs=1",
        "steps_per_epoch=6",
        "iterations=20",
        "tasks.reach.evaluation.targets=2",
    ):
        cmd += ["--set", s]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == [0, 1]
    reach = lines[-1]["tasks"]["reach"]
    assert reach["samples"] == reach["valid_samples"] == 6  # the marker was seen after every step
    assert "heldout_reach_error" in reach  # James's held-out set, on the direct world


def test_direct_threads_take_turns_in_robot_time():
    """Two tasks' threads on one direct world advance it only when both wait (lockstep order)."""
    from confsm.envs.direct import DirectEnvironments

    exp = load_experiment(JAMES)
    envs = DirectEnvironments(exp, JAMES)
    try:
        th, log = envs.threads, []
        import threading

        th_ = []
        with th.fork(2):

            def task(key, period):
                with th.participant(key):
                    for _ in range(3):
                        th.sleep_until(th.now() + period)
                        log.append((key, round(envs.robot.world.time, 3)))

            th_ = [threading.Thread(target=task, args=(k, p)) for k, p in (("a", 0.3), ("b", 0.5))]
            for t in th_:
                t.start()
            for t in th_:
                t.join(30)
        assert log == [("a", 0.3), ("b", 0.5), ("a", 0.6), ("a", 0.9), ("b", 1.0), ("b", 1.5)]
    finally:
        envs.close()


@pytest.mark.parametrize("name", ["direct", "confsm.envs.direct:DirectEnvironments"])
def test_direct_by_alias_or_dotted_name(name):
    exp = load_experiment(JAMES, [f"environment={name}", "epochs=1"])
    with contextlib.ExitStack() as stack:
        envs = open_environments(exp, JAMES, [], True, stack)
        threads = envs.threads
        assert set(envs) == {"reach"} and type(envs["reach"]).__name__ == "DirectEnvironment"
        assert type(threads).__name__ == "DirectThreads"
