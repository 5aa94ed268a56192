"""Shared fixtures. Compiled functions are module-level so tests reuse them:
one rollout shape (3 s at 100 Hz, unbatched) serves most physics tests.

Compiled programs are also kept on disk, in JAX's persistent compilation cache: most
of the suite's time is tracing and XLA compiling closed loops (one vmapped 8-scenario
loop: 11-15 s on two cores, measured 2026-12-17). The cache is
``.pytest_cache/jax-compilation-cache`` under the project root, or
``$JAX_COMPILATION_CACHE_DIR`` where that is set; it is exported in the environment, so
that both xdist workers and the subprocesses some tests start use the same one. On a
fresh clone (CI) it starts empty and, measured, saves nothing (the suite's tests rarely
compile the same program twice); it pays on reruns, e.g. ``test_loopdata.py`` 55 -> 15
s. Entries are keyed by the program, JAX and XLA versions, flags and devices, so a stale
entry is never used; delete the folder to reclaim disk (one full suite: 6 MB).
"""

import os
import pathlib

_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(pathlib.Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"))

# The suite's own jitted helpers compile at LLVM -O1, as the library's large programs do
# on the CPU (``jax4wis.hostcpu.jit``): most of the suite's time is compiling
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=1").strip()

# (imports after the cache folder and the flags are in the environment)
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
