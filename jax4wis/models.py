"""What the controllers and estimators believe about the car (docs/design.md section 4).

The truth plant (``vehicle``) is richer than any of these on purpose: the MPC, the EKF,
the DYC and the ``none`` estimator share this one simplified model, so a change to what
they assume is made once. Symbols (per tire, WHEELS order, wheel positions x_i, y_i):

    alpha_i = delta_i - (vy + x_i r) / vx,   Fy_i = C_i alpha_i        (eq. 17-20)
    Fxb_i = Fx_i cos delta_i - Fy_i sin delta_i                       (wheel -> body)
    Fyb_i = Fx_i sin delta_i + Fy_i cos delta_i
    r_o = vx / (L + K_us vx^2) delta_f                                (eq. 42)
    m v (dbeta/dt + r) = sum_i Fx_i sin(delta_i - beta) + Fy_i cos(delta_i - beta)
                                                                       (eq. 21, corrected)

with C_i Table I's per-tire cornering stiffness and K_us the linear bicycle's
understeer gradient.
"""

from __future__ import annotations

import jax.numpy as jnp

from jax4wis.params import VehicleParams


def cornering_stiffness(params: VehicleParams):
    """(4,) [N/rad] per-tire cornering stiffness (Table I's Cf at the front, Cr at the rear)."""
    return jnp.stack([params.cf, params.cf, params.cr, params.cr])


def linear_lateral_forces(params: VehicleParams, delta, vx, vy, r):
    """(4,) [N] linear-tire lateral forces Fy_i = C_i alpha_i at steer ``delta`` (4,) [rad],
    speeds ``vx``, ``vy`` [m/s] and yaw rate ``r`` [rad/s]. ``vx`` is used as given: the
    caller bounds it away from zero (each with its own floor)."""
    return cornering_stiffness(params) * (delta - (vy + params.wheel_x * r) / vx)


def body_forces(fx, fy, delta):
    """(Fxb, Fyb), each (4,) [N]: wheel-frame forces ``fx``, ``fy`` turned by ``delta``."""
    c, s = jnp.cos(delta), jnp.sin(delta)
    return fx * c - fy * s, fx * s + fy * c


def drag_force(params: VehicleParams, vx):
    """[N] aerodynamic drag at speed ``vx``, signed with it."""
    return 0.5 * params.rho_air * params.cd_area * vx * jnp.abs(vx)


def bicycle_yaw_rate(params: VehicleParams, vx, delta_f):
    """[rad/s] steady-state yaw rate of the linear bicycle model (eq. 42)."""
    return vx / (params.wheelbase + params.understeer_gradient * vx * vx) * delta_f


def quasi_static_loads(params: VehicleParams, ax, ay):
    """(4,) [N] wheel loads from measured accelerations ``ax``, ``ay`` [m/s^2]: static
    loads plus the longitudinal and lateral transfer of a rigid car of CG height h_cg
    (ref. [37] of the paper); the lateral transfer is shared by the axles' static loads."""
    wb, h = params.lf + params.lr, params.h_cg
    m, g = params.mass, params.g
    front = 0.5 * m * (g * params.lr - ax * h) / wb
    rear = 0.5 * m * (g * params.lf + ax * h) / wb
    lat = m * ay * h / params.track   # total left-right transfer, shared by static load
    f_share, r_share = params.lr / wb, params.lf / wb
    return jnp.stack([front - lat * f_share, front + lat * f_share,
                      rear - lat * r_share, rear + lat * r_share])


def sideslip_step(params: VehicleParams, beta, vx, r, delta, fx, fy, dt):
    """One Euler step of the side-slip dynamics from tire forces (eq. 21 with the yaw-rate
    term the print omits, docs/design.md section 4), with v ~ vx. Returns
    (beta [rad], vy = vx tan beta [m/s]) (eq. 22)."""
    vx = jnp.maximum(vx, 1.0)
    d = delta - beta
    beta_dot = jnp.sum(fx * jnp.sin(d) + fy * jnp.cos(d)) / (params.mass * vx) - r
    beta = beta + dt * beta_dot
    return beta, vx * jnp.tan(beta)
