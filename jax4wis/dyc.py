"""Sliding-mode direct yaw-moment control and the four-motor torque split (eq. 39-49).

Upper level (eq. 39-47), as docs/design.md section 5 reads the paper:

    s = r - r_des + eta (beta_hat - beta_des),          beta_des = 0 (eq. 41)
    r_o = vx / (L + m vx^2 (lr Cr - lf Cf) / (2 Cf Cr L)) (delta_F - delta_R)
                                                   (eq. 42 with rear steer, per-tire C)
    tau_r d r_t/dt = r_o - r_t                 (eq. 40 is the lag 1 / (1 + tau_r s))
    r_des = clip(r_t, -0.85 mu g / vx, +0.85 mu g / vx)                (eq. 43)
    Mz = -k1 sat(s / Phi) - k2 s - M_lat(F_hat_y, delta)               (eq. 45)

where delta_F, delta_R are the mean front and rear commanded steer. The paper's eq. 42
has delta_F only, the front-steer bicycle model; the MPC here steers all four wheels, often
nearly in parallel, and a parallel steer makes almost no yaw rate, so the front-only
model asks for yaw the car should not make (``DYCConfig.yaw_model = "front"`` keeps the
paper's form). M_lat = sum_i Fy_i (x_i cos delta_i + y_i sin delta_i) is the yaw moment of the
estimated lateral forces, with moment arms from the wheel positions (docs/design.md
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

from jax4wis import models
from jax4wis.params import MU_NOMINAL, VehicleParams

MU_MODES = ("nominal", "estimated", "oracle")
YAW_MODELS = ("4ws", "front")


@dataclasses.dataclass(frozen=True)
class DYCConfig:
    """Static DYC settings (its gains are ``DYCGains``, arrays). Attributes:
      mu_mode: friction the r_des bound uses: "nominal" (mu_nominal), "estimated", "oracle".
      mu_nominal: [-] the nominal friction.
      yaw_model: steer the reference yaw rate r_o is computed from: "4ws" (mean front minus
        mean rear steer, the four-wheel-steer bicycle model) or "front" (the paper's
        eq. 42, mean front steer only).
    """

    mu_mode: str = "nominal"
    mu_nominal: float = MU_NOMINAL
    yaw_model: str = "4ws"

    def __post_init__(self):
        if self.mu_mode not in MU_MODES:
            raise ValueError(f"mu_mode: one of {MU_MODES}, got {self.mu_mode!r}")
        if self.yaw_model not in YAW_MODELS:
            raise ValueError(f"yaw_model: one of {YAW_MODELS}, got {self.yaw_model!r}")
        if not self.mu_nominal > 0:
            raise ValueError(f"mu_nominal: must be > 0, got {self.mu_nominal}")


#: the DYC's tunable (and differentiable) numbers
GAIN_NAMES = ("eta", "k1", "k2", "phi", "tau_r")


@struct.dataclass
class DYCGains:
    """The DYC's gains as arrays (tunable and differentiable without recompiling, like
    ``mpc.MPCWeights``); the paper gives eta only, the rest are our documented choices."""

    eta: jax.Array = struct.field(default=0.01)      # [s] side-slip weight in s (paper 0.01)
    k1: jax.Array = struct.field(default=2000.0)     # [N m] switching gain
    k2: jax.Array = struct.field(default=20000.0)    # [N m s] proportional gain
    phi: jax.Array = struct.field(default=0.05)      # [rad/s] boundary layer
    tau_r: jax.Array = struct.field(default=0.1)     # [s] desired-yaw-rate lag

    def as_arrays(self, dtype=None) -> "DYCGains":
        """The same gains as arrays of ``dtype`` (default the float type in use)."""
        f = jnp.result_type(float) if dtype is None else dtype
        return jax.tree.map(lambda v: jnp.asarray(v, f), self)


def desired_yaw_rate(cfg: DYCGains, params, r_t, vx, delta, mu, dt, rear_steer=True):
    """Advance the lag state r_t by ``dt`` and return (r_t, r_des) (eq. 40-43).

    ``delta`` (4,) is the commanded steer. With ``rear_steer`` (the default) r_o is the
    four-wheel-steer bicycle model's, from the mean front and the mean rear steer; without
    it, the paper's eq. 42 from the mean front steer only, which asks yaw of a car whose
    four wheels steer in parallel (crab) and so make almost none."""
    delta_r = 0.5 * (delta[2] + delta[3]) if rear_steer else 0.0
    r_o = models.bicycle_yaw_rate(params, vx, 0.5 * (delta[0] + delta[1]), delta_r)
    r_t = r_t + dt * (r_o - r_t) / cfg.tau_r
    bound = 0.85 * mu * params.g / jnp.maximum(vx, 1.0)
    return r_t, jnp.clip(r_t, -bound, bound)


def lateral_yaw_moment(params: VehicleParams, fy, delta):
    """[N m] yaw moment of the lateral tire forces fy (4,) [N] at steer delta (4,)."""
    return jnp.sum(fy * (params.wheel_x * jnp.cos(delta) + params.wheel_y * jnp.sin(delta)))


def yaw_moment(cfg: DYCGains, params, r, r_des, beta_hat, fy_hat, delta):
    """Sliding-mode yaw-moment request Mz [N m] (eq. 39, 45) and the surface s."""
    s = r - r_des + cfg.eta * beta_hat
    sat = jnp.clip(s / cfg.phi, -1.0, 1.0)
    mz = -cfg.k1 * sat - cfg.k2 * s - lateral_yaw_moment(params, fy_hat, delta)
    return mz, s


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

