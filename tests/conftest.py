"""Shared fixtures. Compiled functions are module-level so tests reuse them:
one rollout shape (3 s at 100 Hz, unbatched) serves most physics tests."""

import jax
import jax.numpy as jnp
import pytest

from jax4wis import rollout, vehicle
from jax4wis.params import PlantConfig, RoadParams, VehicleParams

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
