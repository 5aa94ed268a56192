"""Sensors: IMU, speed over ground and wheel speeds, with the paper's white-noise cases.

Channels (SI): the IMU gives roll rate, pitch rate, yaw rate, roll angle, yaw angle
(the five LSTM inputs of Table VI) and the accelerations ax, ay; vx and vy (e.g.
from GNSS/optical sensors) and the four wheel speeds complete the EKF's nine
measurements (Table V).

Noise: white Gaussian with the printed variances in the printed units, converted
to SI here, once (``units.py``). Table VI (LSTM inputs) and Table V (EKF
measurements) give different variances for the yaw rate, so a noise spec is
chosen per consumer: ``noise_spec("lstm", case)`` or ``noise_spec("ekf", case)``;
channels a table does not list stay noise-free. Case 0 is noise-free.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jax4wis import units
from jax4wis.params import WHEELS
from jax4wis.vehicle import Outputs, VehicleState


class Sensors(NamedTuple):
    roll_rate: jax.Array   # [rad/s]
    pitch_rate: jax.Array  # [rad/s]
    yaw_rate: jax.Array    # [rad/s]
    roll: jax.Array        # [rad]
    yaw: jax.Array         # [rad]
    ax: jax.Array          # [m/s^2]
    ay: jax.Array          # [m/s^2]
    vx: jax.Array          # [m/s]
    vy: jax.Array          # [m/s]
    omega: jax.Array       # (4,) [rad/s] wheel speeds, WHEELS order


#: flat channel names, in the order of :func:`to_array`
CHANNELS = ("roll_rate", "pitch_rate", "yaw_rate", "roll", "yaw", "ax", "ay", "vx", "vy",
            "omega_FL", "omega_FR", "omega_RL", "omega_RR")
#: the paper's LSTM inputs (Section II-C, Table VI)
IMU_CHANNELS = ("roll_rate", "pitch_rate", "yaw_rate", "roll", "yaw")


#: the data-set schema (``datagen``, ``loopdata``): each shard group's channel names, in
#: column order; bump ``SCHEMA_VERSION`` when they change
SCHEMA_VERSION = 1
GROUPS = {
    "sensors": CHANNELS,
    "inputs": tuple(f"steer_cmd_{w}" for w in WHEELS) + tuple(f"torque_cmd_{w}" for w in WHEELS),
    "forces": tuple(f"fx_{w}" for w in WHEELS) + tuple(f"fy_{w}" for w in WHEELS),
    "truth": (tuple(f"fz_{w}" for w in WHEELS) + tuple(f"mu_{w}" for w in WHEELS)
              + tuple(f"steer_{w}" for w in WHEELS) + tuple(f"torque_{w}" for w in WHEELS)),
}


def measure(s: VehicleState, out: Outputs) -> Sensors:
    """Noise-free sensor readings of a state."""
    return Sensors(roll_rate=s.roll_rate, pitch_rate=s.pitch_rate, yaw_rate=s.r, roll=s.roll,
                   yaw=s.psi, ax=out.ax, ay=out.ay, vx=s.vx, vy=s.vy, omega=s.omega)


def to_array(m: Sensors):
    """(..., 13) channels in ``CHANNELS`` order."""
    scalars = [getattr(m, n)[..., None] for n in Sensors._fields if n != "omega"]
    return jnp.concatenate(scalars + [m.omega], axis=-1)


# Printed variances: Table VI (deg/s, deg) and Table V (m/s, g, rad/s, rpm), case 1;
# case 2 doubles each.
_TABLE_VI = {"roll_rate": units.deg2_var(0.5), "pitch_rate": units.deg2_var(0.031),
             "yaw_rate": units.deg2_var(0.25), "roll": units.deg2_var(0.125),
             "yaw": units.deg2_var(0.125)}
_TABLE_V = {"vx": 0.02, "vy": 0.2, "ax": units.g2_var(0.02), "ay": units.g2_var(0.02),
            "yaw_rate": 0.02, "omega": units.rpm2_var(6.0)}


def noise_spec(consumer: str, case: int) -> Sensors:
    """Noise standard deviations [SI] per channel for ``consumer`` in {"lstm", "ekf"}."""
    if case not in (0, 1, 2):
        raise ValueError(f"noise case must be 0, 1 or 2, got {case!r}")
    tables = {"lstm": _TABLE_VI, "ekf": _TABLE_V}
    if consumer not in tables:
        raise ValueError(f"noise consumer must be one of {sorted(tables)}, got {consumer!r}")
    var = tables[consumer]
    std = {n: (case * var.get(n, 0.0)) ** 0.5 for n in Sensors._fields}
    std["omega"] = jnp.full((4,), std["omega"])
    return Sensors(**{n: jnp.asarray(v) for n, v in std.items()})


def add_noise(key, m: Sensors, std: Sensors) -> Sensors:
    """Add independent white Gaussian noise (std per channel) to readings of any shape."""
    leaves, tree = jax.tree.flatten(m)
    keys = jax.random.split(key, len(leaves))
    noisy = [x + s * jax.random.normal(k, jnp.shape(x), jnp.result_type(x))
             for x, s, k in zip(leaves, jax.tree.leaves(std), keys)]
    return jax.tree.unflatten(tree, noisy)
