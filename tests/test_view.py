"""The Rerun view (confsm/robot_tools/view.py), headless: a simulated James and a run's steps logged to .rrd files,
checked by their header and read back with Rerun's own RrdReader."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")

from confsm.core.steps import StepRecord  # noqa: E402
from confsm.robot_tools.view import RRD_MAGIC, RobotView, RunView, close_stream, open_stream  # noqa: E402
from confsm.run.store import SampleStore  # noqa: E402
from tests.helpers import simulated_james  # noqa: E402


def entities(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    return {str(c.entity_path) for c in reader.stream()}


def check_rrd(path: Path, min_size: int) -> None:
    data = path.read_bytes()
    assert data[:4] == RRD_MAGIC and len(data) >= min_size


def test_a_simulated_james_viewed_headless_writes_an_rrd(tmp_path, tmp_path_factory):
    out = tmp_path / "james.rrd"
    with simulated_james("view", tmp_path_factory.mktemp("models")) as (bridge, cfg, session, bus):
        rec = open_stream("confsm-test-view", out)
        with RobotView(rec, cfg, session, bus) as view:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and min(view.counts.values()) < 5:
                time.sleep(0.1)
        close_stream(rec)
    assert bridge.error is None
    assert view.counts["images"] >= 5 and view.counts["markers"] >= 5 and view.counts["joints"] >= 5
    check_rrd(out, 50_000)  # a few frames (compressed in the file)
    got = entities(out)
    assert {"/james/cam/eye", "/james/cam/eye/marker", "/james/joints/r_shoulder_pitch"} <= got, got


def test_a_runs_steps_and_confidence_map_go_to_an_rrd(tmp_path):
    store = SampleStore(tmp_path / "samples.sqlite")
    v = np.array([100.0, 120.0])
    for i in range(6):
        store.add(StepRecord("reach", 1, i, 1e9 + i, v, v, v, v, v, "SU"[i % 2], None, None, False, True,
                             0.1, 0.2, None, i, True, 0.1 * i, 0.5))  # fmt: skip
    out = tmp_path / "run.rrd"
    rec = open_stream("confsm-test-run", out)
    view = RunView(rec, store.path, {"reach": (8, 8)})
    assert view.poll() == 6 and view.poll() == 0
    store.add(StepRecord("reach", 1, 6, 1e9 + 6, v, v, v, v, v, "S", None, None, False, True,
                         0.1, 0.2, None, 63, True, 0.9, 0.5))  # fmt: skip
    view.close()  # polls what is new
    store.close()
    close_stream(rec)
    assert view.steps == 7
    np.testing.assert_allclose(view.maps["reach"][[1, 5, 63]], [0.1, 0.5, 0.9])
    check_rrd(out, 1000)
    got = entities(out)
    assert {"/learner/reach/confidence", "/learner/reach/mode", "/learner/reach/c_control"} <= got, got
