"""Plant stepping at control rate and ``lax.scan`` rollouts.

A control step holds the command (zero-order hold) over ``cfg.n_sub`` RK4 plant
steps of ``cfg.dt``. Rollouts know nothing about physics beyond ``vehicle.derivative``.
"""

from __future__ import annotations

import jax

from jax4wis import vehicle
from jax4wis.integrators import rk4
from jax4wis.params import PlantConfig, RoadParams, VehicleParams
from jax4wis.vehicle import Command, VehicleState


def plant_step(params: VehicleParams, road: RoadParams, s: VehicleState, cmd: Command,
               dt: float) -> VehicleState:
    """One RK4 step of the truth plant."""
    f = lambda x, c: vehicle.derivative(params, road, x, c)  # noqa: E731
    return rk4(f, dt)(s, cmd)


def control_step(params: VehicleParams, road: RoadParams, s: VehicleState, cmd: Command,
                 cfg: PlantConfig) -> VehicleState:
    """``cfg.n_sub`` plant steps with ``cmd`` held."""
    if cfg.n_sub == 1:
        return plant_step(params, road, s, cmd, cfg.dt)
    body = lambda _, x: plant_step(params, road, x, cmd, cfg.dt)  # noqa: E731
    return jax.lax.fori_loop(0, cfg.n_sub, body, s)


def default_log(params, road, s, cmd):
    """What a rollout records after each control step: the state and the outputs."""
    return s, vehicle.outputs(params, road, s, cmd)


def simulate(params: VehicleParams, road: RoadParams, s0: VehicleState, cmds: Command,
             cfg: PlantConfig = PlantConfig(), log_fn=default_log):
    """Open-loop rollout.

    Args:
      params, road: plant and friction map (batch with ``jax.vmap``).
      s0: initial state.
      cmds: Command with (T, 4) steer [rad] and torque [N m], one row per control step.
      cfg: static step sizes.
      log_fn: ``(params, road, state, cmd) -> pytree`` recorded after each step.
    Returns:
      (final state, stacked logs with a leading time axis T).
    """
    def body(s, cmd):
        s = control_step(params, road, s, cmd, cfg)
        return s, log_fn(params, road, s, cmd)
    return jax.lax.scan(body, s0, cmds)
