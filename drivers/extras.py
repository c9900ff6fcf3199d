"""Which optional extra of the confsm package (`pip install 'confsm[EXTRA]'`, pyproject.toml) provides a
module: a command that needs a missing one says so in one line instead of a ModuleNotFoundError."""

from __future__ import annotations

EXTRAS = {
    "mujoco": "sim",
    "icub_models": "sim",
    "torch": "learn",
    "numba": "learn",
    "matplotlib": "learn",
    "mcap": "tools",
    "rerun": "tools",
    "rosbags": "ros2",
    "foxglove": "foxglove",
    "dask": "cluster",
    "distributed": "cluster",
}


def extra_for(error: BaseException) -> str | None:
    """The extra that provides the module `error` did not find (None: not a module of an extra)."""
    if not isinstance(error, ModuleNotFoundError) or not error.name:
        return None
    return EXTRAS.get(error.name.partition(".")[0])
