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


def bicycle_yaw_rate(params: VehicleParams, vx, delta_f, delta_r=0.0):
    """[rad/s] steady-state yaw rate of the linear bicycle model with front steer
    ``delta_f`` and rear steer ``delta_r`` [rad]: vx (delta_f - delta_r) / (L + K vx^2).
    With delta_r = 0 it is the paper's eq. 42; rear steer enters with the opposite sign
    and the same understeer gradient K (docs/design.md section 5)."""
    return vx / (params.wheelbase + params.understeer_gradient * vx * vx) * (delta_f - delta_r)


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


def axle_lateral_velocity(params: VehicleParams, vx, r, delta, fy):
    """(vy [m/s], vy per axle (2,)) of the linear tire inverted at each axle.

    An axle whose tires carry Fy_L + Fy_R (``fy`` (4,) [N]) at mean steer delta_a has the
    slip angle alpha_a = (Fy_L + Fy_R) / (C_L + C_R); alpha_a = delta_a - (vy + x_a r) / vx
    then gives vy_a = vx (delta_a - alpha_a) - x_a r. The two axles' vy are averaged with
    weights C_a^2 (an axle-force error dF moves vy_a by vx dF / C_a). Axle sums, not single
    wheels: an IMU-trained estimator gets the sums far better than the left-right split."""
    c = cornering_stiffness(params)
    vx = jnp.maximum(vx, 1.0)
    ca = jnp.stack([c[0] + c[1], c[2] + c[3]])
    alpha = jnp.stack([fy[0] + fy[1], fy[2] + fy[3]]) / ca
    steer = jnp.stack([0.5 * (delta[0] + delta[1]), 0.5 * (delta[2] + delta[3])])
    xa = jnp.stack([params.lf, -params.lr])
    vy_a = vx * (steer - alpha) - xa * r
    w = ca * ca / jnp.sum(ca * ca)
    return jnp.sum(w * vy_a), vy_a


def sideslip_observer_step(params: VehicleParams, beta, vx, r, delta, fx, fy, fz, mu, dt,
                           gain, linear_share=0.5):
    """One side-slip observer step (docs/design.md section 4).

    The eq. 21 prediction (``sideslip_step``) is pulled toward the axles' linear-tire
    side-slip (``axle_lateral_velocity``) at ``gain`` [1/s], scaled by how linear the
    tires are: (1 - u / linear_share)^2, 0 beyond, with u the larger axle's utilisation
    |Fy_a| / (mu Fz_a) (``fz`` (4,) [N] wheel loads, ``mu`` [-] the friction assumed).
    Eq. 21 alone integrates force errors open loop and drifts; the pull bounds the error
    by the tire model's where it holds. Returns (beta [rad], vy [m/s])."""
    vx = jnp.maximum(vx, 1.0)
    beta_p, _ = sideslip_step(params, beta, vx, r, delta, fx, fy, dt)
    vy_m, _ = axle_lateral_velocity(params, vx, r, delta, fy)
    fza = jnp.stack([fz[0] + fz[1], fz[2] + fz[3]])
    fya = jnp.stack([fy[0] + fy[1], fy[2] + fy[3]])
    u = jnp.max(jnp.abs(fya) / jnp.maximum(mu * fza, 1.0))
    trust = jnp.clip(1.0 - u / linear_share, 0.0, 1.0) ** 2
    k = jnp.clip(gain * trust * dt, 0.0, 1.0)
    beta = beta_p + k * (jnp.arctan2(vy_m, vx) - beta_p)
    return beta, vx * jnp.tan(beta)


def sideslip_step(params: VehicleParams, beta, vx, r, delta, fx, fy, dt):
    """One Euler step of the side-slip dynamics from tire forces (eq. 21 with the yaw-rate
    term the print omits, docs/design.md section 4), with v ~ vx. Returns
    (beta [rad], vy = vx tan beta [m/s]) (eq. 22)."""
    vx = jnp.maximum(vx, 1.0)
    d = delta - beta
    beta_dot = jnp.sum(fx * jnp.sin(d) + fy * jnp.cos(d)) / (params.mass * vx) - r
    beta = beta + dt * beta_dot
    return beta, vx * jnp.tan(beta)
