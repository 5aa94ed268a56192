"""The closed loop: sensors -> estimator -> APF -> MPC -> DYC + speed PI -> plant.

One pure control step (100 Hz) of ``step`` runs, in order:

1. the estimator: ``oracle`` (the plant's true tire forces and side-slip) or ``none``
   (a linear-tire guess: F_x = T / R_e from the motor torques, F_y = C_i alpha_i with
   the side-slip of eq. 21-22 (corrected, DESIGN.md section 4) integrated from those
   forces). The EKF and the LSTM plug in here (estimators issue);
2. the APF reference (phi, Y) over the MPC horizon from the car's position;
3. the LTV-MPC steer angles (front only for ``fws``); a QP that did not converge
   holds the previous steer and is counted;
4. for ``4wisd-dyc``, the sliding-mode yaw moment and its torque split;
5. a PI speed controller adding equal torque at the four wheels (the paper has none,
   the plant needs one), plus the rolling-resistance and drag feed-forward;
6. ``PlantConfig.n_sub`` plant RK4 steps with the commands held.

``simulate`` scans ``step`` over time; batch over scenarios with ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jax4wis import apf, dyc, mpc, qp, rollout, vehicle
from jax4wis.params import PlantConfig, RoadParams, VehicleParams
from jax4wis.vehicle import Command, VehicleState

CONTROLLERS = ("fws", "4wis", "4wisd-dyc")
ESTIMATORS = ("oracle", "none")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static closed-loop settings.

    Attributes:
      controller: "fws" (MPC steers the front wheels), "4wis" (all four, no DYC),
        "4wisd-dyc" (all four plus DYC).
      estimator: where the controllers' tire forces come from.
      plant: plant step and substeps (control period = plant.dt * plant.n_sub).
      mpc, dyc: controller settings.
      speed_kp: [1/s], speed_ki: [1/s^2] PI gains on the speed error (as accelerations).
      integ_max: [m/s] clamp of the PI integrator (anti-windup).
    """

    controller: str = "4wisd-dyc"
    estimator: str = "oracle"
    plant: PlantConfig = PlantConfig()
    mpc: mpc.MPCConfig = mpc.MPCConfig()
    dyc: dyc.DYCConfig = dyc.DYCConfig()
    speed_kp: float = 1.0
    speed_ki: float = 0.2
    integ_max: float = 5.0

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: one of {CONTROLLERS}, got {self.controller!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator: one of {ESTIMATORS}, got {self.estimator!r}")
        if abs(self.plant.control_dt - self.mpc.dt) > 1e-12:
            raise ValueError(f"mpc.dt {self.mpc.dt} must equal the control period "
                             f"{self.plant.control_dt}")

    @property
    def mpc_config(self) -> mpc.MPCConfig:
        """The MPC settings this controller runs with (``fws`` steers the front wheels)."""
        if self.controller == "fws":
            return dataclasses.replace(self.mpc, steer_mask=(1.0, 1.0, 0.0, 0.0))
        return self.mpc


@struct.dataclass
class Scenario:
    road: RoadParams      # friction map
    scene: apf.Scene      # obstacle and road geometry
    speed: jax.Array      # [m/s] initial and target speed


class Carry(NamedTuple):
    plant: VehicleState
    u_prev: jax.Array     # (4,) [rad] steer command of the last step
    warm: qp.QPResult     # shifted previous QP solution
    r_t: jax.Array        # [rad/s] lagged desired yaw rate (DYC)
    integ: jax.Array      # [m/s] PI integrator
    beta_hat: jax.Array   # [rad] side-slip estimate (``none`` estimator)


class Log(NamedTuple):
    x: jax.Array
    y: jax.Array
    psi: jax.Array
    vx: jax.Array
    vy: jax.Array
    r: jax.Array
    beta: jax.Array       # [rad] true side-slip atan(vy / vx)
    beta_hat: jax.Array
    delta: jax.Array      # (4,) [rad] actual steer
    torque: jax.Array     # (4,) [N m] actual motor torque
    steer_cmd: jax.Array  # (4,)
    torque_cmd: jax.Array  # (4,)
    r_des: jax.Array      # [rad/s] DYC desired yaw rate (0 without DYC)
    mz: jax.Array         # [N m] DYC yaw-moment request
    y_ref: jax.Array      # [m] APF reference one step ahead
    phi_ref: jax.Array    # [rad]
    qp_status: jax.Array  # 1 solved
    qp_iterations: jax.Array
    soft_active: jax.Array  # bool, a soft output bound needed its penalty
    fx: jax.Array         # (4,) [N] true tire forces
    fy: jax.Array
    fx_hat: jax.Array     # (4,) [N] estimated
    fy_hat: jax.Array
    mu: jax.Array         # (4,) friction under the tires


def paper_scenario(speed=80.0 / 3.6, mu_low=0.2, patch=(45.0, 85.0), obstacle_x=60.0):
    """The paper's scene: 80 km/h, an obstacle in the lane, a full-width low-mu patch
    (0.85 -> 0.2 -> 0.85; the paper does not say where: we lay it over the avoidance)."""
    return Scenario(road=RoadParams.patch(0.85, mu_low, *patch),
                    scene=apf.Scene(obstacle_x=jnp.asarray(obstacle_x, jnp.result_type(float))),
                    speed=jnp.asarray(speed, jnp.result_type(float)))


def init(params: VehicleParams, scen: Scenario, cfg: LoopConfig) -> Carry:
    s0 = vehicle.initial_state(params, scen.speed)
    z = jnp.zeros((), s0.vx.dtype)
    warm = qp.QPResult(z=jnp.zeros(cfg.mpc.n_z, s0.vx.dtype),
                       dual=jnp.zeros(cfg.mpc.n_rows, s0.vx.dtype),
                       status=jnp.asarray(qp.SOLVED), iterations=jnp.asarray(0),
                       unconstrained=jnp.asarray(True))
    return Carry(plant=s0, u_prev=jnp.zeros(4, s0.vx.dtype), warm=warm, r_t=z, integ=z,
                 beta_hat=z)


def _estimate(params, cfg, s, out, beta_hat):
    """(fx_hat, fy_hat, beta_hat, vy_hat) from the configured estimator."""
    if cfg.estimator == "oracle":
        beta = jnp.arctan2(s.vy, jnp.maximum(s.vx, 1.0))
        return out.fx, out.fy, beta, s.vy
    # "none": linear-tire guess driven by the known motor torques
    vx = jnp.maximum(s.vx, 1.0)
    vy_hat = vx * jnp.tan(beta_hat)
    c = jnp.stack([params.cf, params.cf, params.cr, params.cr])
    fx = s.torque / params.r_eff
    fy = c * (s.delta - (vy_hat + params.wheel_x * s.r) / vx)
    d = s.delta - beta_hat
    beta_dot = jnp.sum(fx * jnp.sin(d) + fy * jnp.cos(d)) / (params.mass * vx) - s.r
    beta_hat = beta_hat + cfg.plant.control_dt * beta_dot
    return fx, fy, beta_hat, vx * jnp.tan(beta_hat)


def step(params: VehicleParams, weights: mpc.MPCWeights, scen: Scenario, c: Carry,
         cfg: LoopConfig):
    """One control period. Returns (Carry, Log)."""
    s = c.plant
    dt = cfg.plant.control_dt
    zero4 = jnp.zeros(4, s.vx.dtype)
    out = vehicle.outputs(params, scen.road, s, Command(zero4, zero4))
    fx_hat, fy_hat, beta_hat, vy_hat = _estimate(params, cfg, s, out, c.beta_hat)

    mcfg = cfg.mpc_config
    phi_r, y_r, _ = apf.local_path(scen.scene, s.x, s.y, s.vx, mcfg.n_pred, dt)
    ref = jnp.stack([phi_r, y_r], axis=1).reshape(-1)
    x0 = jnp.stack([s.vx, vy_hat, s.r, s.psi, s.y])
    u, res, soft_active = mpc.step(mcfg, weights, params, x0, c.u_prev, fx_hat, ref, c.warm)

    if cfg.controller == "4wisd-dyc":
        mu_true = jnp.mean(out.mu)
        fz_qs = dyc.quasi_static_loads(params, out.ax, out.ay)
        util = jnp.max(jnp.sqrt(fx_hat**2 + fy_hat**2) / jnp.maximum(fz_qs, 1.0))
        mu = dyc.friction_for_bound(cfg.dyc, mu_true, jnp.clip(util, 0.1, 1.2))
        r_t, r_des = dyc.desired_yaw_rate(cfg.dyc, params, c.r_t, s.vx, u, mu, dt)
        mz, _ = dyc.yaw_moment(cfg.dyc, params, s.r, r_des, beta_hat, fy_hat, s.delta)
        t_dyc = dyc.torque_split(params, mz, s.delta, fz_qs)
    else:
        r_t, r_des, mz, t_dyc = c.r_t, jnp.zeros_like(s.r), jnp.zeros_like(s.r), zero4

    err = scen.speed - s.vx
    integ = jnp.clip(c.integ + dt * err, -cfg.integ_max, cfg.integ_max)
    resist = (params.f_rr * params.mass * params.g
              + 0.5 * params.rho_air * params.cd_area * s.vx * jnp.abs(s.vx))
    f_req = params.mass * (cfg.speed_kp * err + cfg.speed_ki * integ) + resist
    torque = jnp.clip(0.25 * f_req * params.r_eff + t_dyc, -params.torque_max,
                      params.torque_max)

    s_next = rollout.control_step(params, scen.road, s, Command(u, torque), cfg.plant)
    log = Log(x=s_next.x, y=s_next.y, psi=s_next.psi, vx=s_next.vx, vy=s_next.vy, r=s_next.r,
              beta=jnp.arctan2(s_next.vy, jnp.maximum(s_next.vx, 1.0)), beta_hat=beta_hat,
              delta=s_next.delta, torque=s_next.torque, steer_cmd=u, torque_cmd=torque,
              r_des=r_des, mz=mz, y_ref=y_r[0], phi_ref=phi_r[0], qp_status=res.status,
              qp_iterations=res.iterations, soft_active=soft_active, fx=out.fx, fy=out.fy,
              fx_hat=fx_hat, fy_hat=fy_hat, mu=out.mu)
    carry = Carry(plant=s_next, u_prev=u, warm=mpc.shift(mcfg, res), r_t=r_t, integ=integ,
                  beta_hat=beta_hat)
    return carry, log


def simulate(params: VehicleParams, weights: mpc.MPCWeights, scen: Scenario, n_steps: int,
             cfg: LoopConfig):
    """Closed-loop run of ``n_steps`` control periods. Returns (final Carry, Log (T, ...))."""
    def body(c, _):
        return step(params, weights, scen, c, cfg)
    return jax.lax.scan(body, init(params, scen, cfg), None, length=n_steps)
