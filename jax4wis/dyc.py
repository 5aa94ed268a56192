"""Sliding-mode direct yaw-moment control and the four-motor torque split (eq. 39-49).

Upper level (eq. 39-47), as DESIGN.md section 5 reads the paper:

    s = r - r_des + eta (beta_hat - beta_des),          beta_des = 0 (eq. 41)
    r_o = vx / (L + m vx^2 (lr Cr - lf Cf) / (2 Cf Cr L)) delta_F       (eq. 42, per-tire C)
    tau_r d r_t/dt = r_o - r_t                 (eq. 40 is the lag 1 / (1 + tau_r s))
    r_des = clip(r_t, -0.85 mu g / vx, +0.85 mu g / vx)                (eq. 43)
    Mz = -k1 sat(s / Phi) - k2 s - M_lat(F_hat_y, delta)               (eq. 45)

where M_lat = sum_i Fy_i (x_i cos delta_i + y_i sin delta_i) is the yaw moment of the
estimated lateral forces, with moment arms from the wheel positions (DESIGN.md
section 1; the printed eq. 44-45 mix signs).

Lower level (eq. 48-49): wheel i's longitudinal force Fx_i has the yaw-moment arm
a_i = x_i sin delta_i - y_i cos delta_i (from the wheel positions). Eq. 49 sets
Fx_i = w_i Mz / a_i with w_i = Fz_i / sum Fz (normalised quasi-static loads, ref. [37]),
which divides by zero where a steered rear wheel's arm crosses zero (near 27 deg, inside
the actuator's 30 deg). We use the load-weighted least-norm split

    Fx_i = w_i a_i Mz / sum_j w_j a_j^2,

which gives sum a_i Fx_i = Mz exactly at any steer angles, is continuous, puts no
force where a force makes no yaw moment, and equals eq. 49 whenever the four arms have
the same magnitude (e.g. straight wheels: a_i = -+t_w/2). T_i = R_e Fx_i.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from jax4wis.params import VehicleParams

MU_MODES = ("nominal", "estimated", "oracle")


@dataclasses.dataclass(frozen=True)
class DYCConfig:
    """Attributes (the paper gives eta only; the rest are our documented choices):
      eta: [s] side-slip weight in the sliding surface (paper: 0.01).
      k1: [N m] switching gain; k2: [N m s] proportional gain; phi: [rad/s] boundary layer.
      tau_r: [s] desired-yaw-rate lag time constant.
      mu_mode: friction the r_des bound uses: "nominal" (mu_nominal), "estimated", "oracle".
      mu_nominal: [-] the nominal friction.
      """

    eta: float = 0.01
    k1: float = 2000.0
    k2: float = 20000.0
    phi: float = 0.05
    tau_r: float = 0.1
    mu_mode: str = "nominal"
    mu_nominal: float = 0.85

    def __post_init__(self):
        if self.mu_mode not in MU_MODES:
            raise ValueError(f"mu_mode: one of {MU_MODES}, got {self.mu_mode!r}")
        for name in ("eta", "k1", "k2", "phi", "tau_r", "mu_nominal"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")

    def gains(self) -> "DYCGains":
        """The tunable gains as arrays."""
        return DYCGains(**{k: jnp.asarray(getattr(self, k), jnp.result_type(float))
                           for k in GAIN_NAMES})


#: the DYC's tunable (and differentiable) numbers
GAIN_NAMES = ("eta", "k1", "k2", "phi", "tau_r")


@struct.dataclass
class DYCGains:
    """``DYCConfig``'s gains as a pytree of arrays, for tuning and gradients
    (``closed_loop.step(..., gains=)``); same names, units and meaning. Wherever a
    function here reads a gain it takes either a DYCConfig or a DYCGains."""

    eta: jax.Array
    k1: jax.Array
    k2: jax.Array
    phi: jax.Array
    tau_r: jax.Array


def bicycle_yaw_rate(params: VehicleParams, vx, delta_f):
    """[rad/s] steady-state yaw rate of the linear bicycle model (eq. 42)."""
    return vx / (params.wheelbase + params.understeer_gradient * vx * vx) * delta_f


def desired_yaw_rate(cfg: DYCConfig | DYCGains, params, r_t, vx, delta, mu, dt):
    """Advance the lag state r_t by ``dt`` and return (r_t, r_des) (eq. 40-43)."""
    r_o = bicycle_yaw_rate(params, vx, 0.5 * (delta[0] + delta[1]))
    r_t = r_t + dt * (r_o - r_t) / cfg.tau_r
    bound = 0.85 * mu * params.g / jnp.maximum(vx, 1.0)
    return r_t, jnp.clip(r_t, -bound, bound)


def lateral_yaw_moment(params: VehicleParams, fy, delta):
    """[N m] yaw moment of the lateral tire forces fy (4,) [N] at steer delta (4,)."""
    return jnp.sum(fy * (params.wheel_x * jnp.cos(delta) + params.wheel_y * jnp.sin(delta)))


def yaw_moment(cfg: DYCConfig | DYCGains, params, r, r_des, beta_hat, fy_hat, delta):
    """Sliding-mode yaw-moment request Mz [N m] (eq. 39, 45) and the surface s."""
    s = r - r_des + cfg.eta * beta_hat
    sat = jnp.clip(s / cfg.phi, -1.0, 1.0)
    mz = -cfg.k1 * sat - cfg.k2 * s - lateral_yaw_moment(params, fy_hat, delta)
    return mz, s


def quasi_static_loads(params: VehicleParams, ax, ay):
    """(4,) [N] wheel loads from measured accelerations (longitudinal and lateral transfer)."""
    wb, h = params.lf + params.lr, params.h_cg
    m, g = params.mass, params.g
    front = 0.5 * m * (g * params.lr - ax * h) / wb
    rear = 0.5 * m * (g * params.lf + ax * h) / wb
    lat = m * ay * h / params.track   # total left-right transfer, shared by static load
    f_share, r_share = params.lr / wb, params.lf / wb
    return jnp.stack([front - lat * f_share, front + lat * f_share,
                      rear - lat * r_share, rear + lat * r_share])


def _fx_arm(params: VehicleParams, delta):
    """(4,) [m] yaw-moment arm of a longitudinal wheel force at steer ``delta``."""
    return params.wheel_x * jnp.sin(delta) - params.wheel_y * jnp.cos(delta)


def torque_split(params: VehicleParams, mz, delta, fz):
    """(4,) [N m] wheel torques whose longitudinal forces make yaw moment ``mz`` (eq. 49,
    as the load-weighted least-norm split of the module docstring)."""
    arm = _fx_arm(params, delta)
    w = jnp.maximum(fz, 0.0) / jnp.maximum(jnp.sum(jnp.maximum(fz, 0.0)), 1.0)
    return params.r_eff * w * arm * mz / jnp.sum(w * arm * arm)


def yaw_moment_of_forces(params: VehicleParams, fx, delta):
    """[N m] yaw moment of longitudinal wheel forces fx (4,) at steer delta (4,)."""
    return jnp.sum(fx * _fx_arm(params, delta))


def friction_for_bound(cfg: DYCConfig, mu_true, mu_est):
    """The mu the yaw-rate bound uses, by ``cfg.mu_mode``."""
    return {"nominal": jnp.asarray(cfg.mu_nominal), "estimated": mu_est,
            "oracle": mu_true}[cfg.mu_mode]

