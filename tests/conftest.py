"""Shared fixtures. Compiled functions are module-level so tests reuse them:
one rollout shape (3 s at 100 Hz, unbatched) serves most physics tests.

Compiled programs are also shared between tests on disk, through JAX's persistent
compilation cache: most of the suite's time is XLA compiling closed loops (one takes
30-45 s on two cores), and the same program is compiled by several tests, by both
xdist workers and by the subprocesses some tests start. The cache is
``.pytest_cache/jax-compilation-cache`` under the project root (empty on a fresh
clone, so CI compiles everything at least once), or ``$JAX_COMPILATION_CACHE_DIR``
where that is set. It is exported in the environment, so that workers and
subprocesses use the same one. Entries are keyed by the program, JAX and XLA versions,
flags and devices, so a stale entry is never used; delete the folder to reclaim disk.
"""

import os
import pathlib

_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(pathlib.Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"))

# (imports after the cache folder is in the environment)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

from jax4wis import rollout, vehicle  # noqa: E402
from jax4wis.params import PlantConfig, RoadParams, VehicleParams  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)  # in case jax was imported first

N_STEPS = 300  # 3 s at the default 100 Hz control rate
CFG = PlantConfig()


@jax.jit
def simulate(params, road, s0, cmds):
    """Default-config rollout, compiled once per argument shape."""
    return rollout.simulate(params, road, s0, cmds, CFG)


def hold(steer, torque, n=N_STEPS):
    """Commands: (n, 4) rows of constant steer [rad] and torque [N m]."""
    return vehicle.Command(jnp.broadcast_to(jnp.asarray(steer, jnp.float32), (n, 4)),
                           jnp.broadcast_to(jnp.asarray(torque, jnp.float32), (n, 4)))


@pytest.fixture(scope="session")
def params():
    return VehicleParams()


@pytest.fixture(scope="session")
def dry():
    return RoadParams.uniform(0.85)
