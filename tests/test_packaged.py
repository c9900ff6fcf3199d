"""Shipped configs (issue 27 point 5): every file of configs/ is package data, a config is found by name, and
a wheel installed into a fresh virtual environment runs `confsm run james_active` in an empty folder."""

import json
import os
import re
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from confsm.cli import main
from confsm.packaged import CONFIGS, names, resolve
from drivers.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_every_config_and_heldout_set_is_package_data():
    table = (ROOT / "pyproject.toml").read_text().split("[tool.setuptools.package-data]")[1]
    patterns = json.loads(re.search(r"^confsm = (\[.*\])$", table, re.M).group(1))
    shipped = {p for pattern in patterns for p in (ROOT / "confsm").glob(pattern)}
    files = {ROOT / "confsm/configs" / p.relative_to(ROOT / "configs") for p in (ROOT / "configs").rglob("*")}
    assert {p for p in files if p.is_file()} == shipped
    assert CONFIGS.resolve() == (ROOT / "configs").resolve()  # in a checkout, the configs the docs name


def test_a_name_is_a_shipped_config_and_a_path_is_taken_as_it_is(tmp_path, monkeypatch):
    assert Path(resolve("james_active", "experiment")) == CONFIGS / "experiments/james_active.yaml"
    assert Path(resolve("james.yaml", "robot")) == CONFIGS / "robots/james.yaml"
    assert resolve("configs/experiments/james_active.yaml", "experiment") == "configs/experiments/james_active.yaml"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "james_active").write_text("name: mine\n")  # a file in the folder wins over the shipped name
    assert resolve("james_active", "experiment") == "james_active"
    assert {"james_active", "planar_active"} <= set(names("experiment")) and "james" in names("robot")
    with pytest.raises(ConfigError, match="shipped experiment name .*james_active.*got 'jmes_active'"):
        resolve("jmes_active", "experiment")


@pytest.mark.slow
def test_confsm_run_by_name_from_an_empty_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sets = ["--set", "epochs=1", "--set", "steps_per_epoch=5", "--set", "iterations=20"]
    assert main(["run", "planar_active", "--out", "out", *sets]) == 0
    assert (tmp_path / "out/heldout_reach.png").is_file()
    assert main(["run", "no_such_experiment", "--out", "out2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("confsm: config error: field 'experiment': expected an experiment YAML file or a shipped")


def _source_copy(dst: Path) -> Path:
    """What a wheel is built from (the link confsm/configs -> ../configs kept), without caches or the venv."""
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for name in ("confsm", "drivers", "sim_bridge", "configs"):
        shutil.copytree(ROOT / name, dst / name, symlinks=True, ignore=skip)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, dst / name)
    return dst


@pytest.mark.slow
def test_a_wheel_in_a_fresh_venv_runs_james_active_by_name(tmp_path):
    src = _source_copy(tmp_path / "src")
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    subprocess.run([*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp_path / "dist", src], check=True)
    (wheel,) = (tmp_path / "dist").glob("confsm-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    py = venv / "bin/python"
    own = subprocess.run([py, "-c", "import site; print(site.getsitepackages()[0])"], capture_output=True, text=True)
    # the dependencies from this venv's site-packages (no download); a plain path, so its editable finder of the
    # checkout's confsm is not installed: only the wheel's confsm can be imported
    (Path(own.stdout.strip()) / "deps.pth").write_text(site.getsitepackages()[0] + "\n")
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel], check=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    code = "import confsm; print(confsm.__file__)"
    where = subprocess.run([py, "-c", code], cwd=empty, capture_output=True, text=True)
    assert where.stdout.startswith(str(venv)), where.stdout + where.stderr
    sets = ["epochs=1", "iterations=50", "tasks.reach.evaluation.targets=2"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run(
        [venv / "bin/confsm", "run", "james_active", "--out", "out", *(a for s in sets for a in ("--set", s))],
        cwd=empty,
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "held-out reaching error" in done.stdout
    config = (empty / "out/config.yaml").read_text()
    assert f"{venv}/lib/" in config and "configs/experiments/heldout/james_reach_rest.npz" in config  # the shipped set
    assert (empty / "out/heldout_reach.png").is_file()
    assert sorted(p.name for p in empty.iterdir()) == ["out"]
