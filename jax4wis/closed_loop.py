"""The closed loop: sensors -> estimator -> APF -> MPC -> DYC + speed PI -> plant.

One pure control step (100 Hz) of ``step`` runs, in order:

1. the estimator of the tire forces and the lateral speed:
   - ``oracle``: the plant's true tire forces and side-slip (an upper bound);
   - ``none``: a linear-tire guess, F_x = T / R_e from the motor torques, F_y = C_i alpha_i,
     with the side-slip of eq. 21-22 (corrected, docs/design.md section 4) integrated from
     those forces;
   - ``ekf``: the 15-state EKF (``ekf.py``) on the nine measurements of Table V, with
     the measured (actual) steer angles and motor torques as inputs; its own v_y;
   - ``lstm``: the trained network (``lstm.py``) one step at a time on its input
     channels (by default the five IMU signals of Table VI), its carry in the loop
     state; side-slip by eq. 21-22 from its forces, as the paper does.
   Sensor noise (``LoopConfig.noise_case``, Tables V and VI) is added to what the EKF
   and the LSTM read, keyed by the scenario's ``noise_seed``; the MPC and DYC read
   position, heading, speed and yaw rate noise-free (the paper adds noise to the
   estimators' inputs only);
2. the APF reference (phi, Y) over the MPC horizon (``mpc.dt_pred`` apart) from the
   car's position (eq. 12), starting at the plan's heading. The plan is the path the
   planner keeps for itself (its Y at the car's X and its heading, in the carry): its
   heading turns toward the field's at the plan's own point, within the scene's
   lateral-acceleration bound (``apf.turn``), so it is the path ``apf.global_path``
   draws. Read at the car's position instead (as eq. 11-12 alone would), a car that
   lags the path laterally sees a steeper field and overshoots it (docs/design.md
   section 5);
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

from jax4wis import apf, dyc, ekf, friction, models, mpc, qp, rollout, sensors, vehicle
from jax4wis.scenarios import Scenario
from jax4wis.params import WHEELS, PlantConfig, VehicleParams
from jax4wis.vehicle import Command, VehicleState

CONTROLLERS = ("fws", "4wis", "4wisd-dyc")
ESTIMATORS = ("oracle", "none", "ekf", "ekf-mf", "lstm")
#: what an LSTM may read in the loop: the sensor channels, then the last commands
LOOP_CHANNELS = sensors.CHANNELS + tuple(f"steer_cmd_{w}" for w in WHEELS) + tuple(
    f"torque_cmd_{w}" for w in WHEELS)


#: side-slip from estimated forces (``LoopConfig.sideslip``)
SIDESLIP = ("observer", "integrate")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static closed-loop settings.

    Attributes:
      controller: "fws" (MPC steers the front wheels), "4wis" (all four, no DYC),
        "4wisd-dyc" (all four plus DYC).
      estimator: where the controllers' tire forces come from (``ESTIMATORS``).
      noise_case: sensor-noise case 0 (none), 1 or 2 of Tables V (EKF) and VI (LSTM).
      ekf: EKF settings (``estimator="ekf"``; ``"ekf-mf"`` is the Magic-Formula peer,
        ``ekf_config``, with the friction the DYC assumes).
      stop_off_road: freeze a run once the car's reference point is beyond a road edge
        (its outcome, ``left_road``, is then decided): the plant state is held and the
        MPC does no more QP iterations, so a lost car stops holding a batch's vmapped
        QP loop. Departures are then measured up to that moment.
      plant: plant step and substeps (control period = plant.dt * plant.n_sub).
      mpc, dyc: controller settings.
      speed_kp: [1/s], speed_ki: [1/s^2] PI gains on the speed error (as accelerations).
      integ_max: [m/s] clamp of the PI integrator (anti-windup).
      sideslip: how the ``lstm`` and ``none`` estimators get side-slip from their forces
        (``SIDESLIP``): "observer" (``models.sideslip_observer_step``: eq. 21 pulled toward
        the axles' linear-tire side-slip while the tires are in their linear range, with
        the friction the DYC assumes) or "integrate" (the paper's eq. 21-22, open loop).
      sideslip_gain: [1/s] the observer's pull at fully linear tires.
      friction: the friction estimate's settings (``friction.py``), run when
        ``dyc.mu_mode == "estimated"``; its value then also feeds the side-slip observer
        and ``ekf-mf``.
      plan_friction: the friction the APF planner turns with: "scene" (the scenario's
        planner, ``scenarios.PLANNER_MU``) or "estimated" (the estimate at the car, no
        look-ahead; needs ``dyc.mu_mode == "estimated"``).
    """

    controller: str = "4wisd-dyc"
    estimator: str = "oracle"
    plant: PlantConfig = PlantConfig()
    mpc: mpc.MPCConfig = mpc.MPCConfig()
    dyc: dyc.DYCConfig = dyc.DYCConfig()
    speed_kp: float = 1.0
    speed_ki: float = 0.2
    integ_max: float = 5.0
    noise_case: int = 0
    ekf: ekf.EKFConfig = ekf.EKFConfig()
    stop_off_road: bool = False
    sideslip: str = "observer"
    sideslip_gain: float = 2.0
    friction: friction.FrictionConfig = friction.FrictionConfig()
    plan_friction: str = "scene"

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: one of {CONTROLLERS}, got {self.controller!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator: one of {ESTIMATORS}, got {self.estimator!r}")
        if self.noise_case not in (0, 1, 2):
            raise ValueError(f"noise_case: 0, 1 or 2, got {self.noise_case!r}")
        if self.plan_friction not in ("scene", "estimated"):
            raise ValueError(f"plan_friction: 'scene' or 'estimated', got {self.plan_friction!r}")
        if self.plan_friction == "estimated" and self.dyc.mu_mode != "estimated":
            raise ValueError("plan_friction='estimated' needs dyc.mu_mode='estimated' (the "
                             "estimate runs only then)")
        if self.sideslip not in SIDESLIP:
            raise ValueError(f"sideslip: one of {SIDESLIP}, got {self.sideslip!r}")
        if not self.sideslip_gain >= 0:
            raise ValueError(f"sideslip_gain: must be >= 0 [1/s], got {self.sideslip_gain}")
        if abs(self.plant.control_dt - self.mpc.dt) > 1e-12:
            raise ValueError(f"mpc.dt {self.mpc.dt} must equal the control period "
                             f"{self.plant.control_dt}")

    @property
    def ekf_config(self) -> ekf.EKFConfig:
        """The filter this estimator runs: ``self.ekf``, with the Magic Formula tire for
        ``ekf-mf`` (its covariances kept: the default's are ``ekf.EKFConfig.magic()``'s)."""
        if self.estimator == "ekf-mf":
            return dataclasses.replace(self.ekf, tire="magic")
        return self.ekf

    @property
    def mpc_config(self) -> mpc.MPCConfig:
        """The MPC settings this controller runs with (``fws`` steers the front wheels)."""
        if self.controller == "fws":
            return dataclasses.replace(self.mpc, steer_mask=(1.0, 1.0, 0.0, 0.0))
        return self.mpc


class Carry(NamedTuple):
    plant: VehicleState
    u_prev: jax.Array     # (4,) [rad] steer command of the last step
    warm: qp.QPResult     # shifted previous QP solution
    r_t: jax.Array        # [rad/s] lagged desired yaw rate (DYC)
    integ: jax.Array      # [m/s] PI integrator
    beta_hat: jax.Array   # [rad] side-slip estimate (``none``, ``lstm``: ``LoopConfig.sideslip``)
    torque_prev: jax.Array  # (4,) [N m] torque command of the last step
    k: jax.Array          # control-step counter (keys the sensor noise)
    ekf: object           # ekf.State for ``estimator`` "ekf" or "ekf-mf", else ()
    lstm: object          # the LSTM carry for ``estimator="lstm"``, else ()
    off_road: jax.Array   # bool, the run was frozen (``LoopConfig.stop_off_road``)
    y_plan: jax.Array     # [m] the planned path's Y at the car's X
    phi_plan: jax.Array   # [rad] and its heading (``apf.turn``)
    mu_hat: jax.Array     # [-] friction estimate (``friction.step``; nominal unless estimated)


class Log(NamedTuple):
    x: jax.Array
    y: jax.Array
    psi: jax.Array
    vx: jax.Array
    vy: jax.Array
    r: jax.Array
    r_meas: jax.Array     # [rad/s] the yaw rate the estimator read (with its sensor noise;
                          # the true one for oracle and none, which read no sensor)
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
    mu_hat: jax.Array     # [-] friction estimate (``friction.step``; nominal unless estimated)
    meas_skipped: jax.Array  # EKF steps so far with a non-finite measurement skipped
    off_road: jax.Array   # bool, frozen off the road (``LoopConfig.stop_off_road``)


def _check_lstm(cfg: LoopConfig, lstm_est):
    if cfg.estimator != "lstm":
        return
    if lstm_est is None:
        raise ValueError("estimator 'lstm' needs trained weights: pass lstm_est "
                         "(lstm.load(path)[0])")
    lcfg = lstm_est.config
    rate = 1.0 / cfg.plant.control_dt
    if abs(lcfg.rate_hz - rate) > 1e-6 * rate:
        raise ValueError(f"the LSTM was trained at {lcfg.rate_hz:g} Hz, the loop runs at "
                         f"{rate:g} Hz: its sample rate must equal the rate it was trained at")
    bad = [c for c in lcfg.input_channels if c not in LOOP_CHANNELS]
    if bad:
        raise ValueError(f"LSTM input channels {bad} are not available in the loop; "
                         f"available: {', '.join(LOOP_CHANNELS)}")


def init(params: VehicleParams, scen: Scenario, cfg: LoopConfig, lstm_est=None) -> Carry:
    _check_lstm(cfg, lstm_est)
    s0 = vehicle.initial_state(params, scen.speed)
    z = jnp.zeros((), s0.vx.dtype)
    warm = qp.QPResult(z=jnp.zeros(cfg.mpc.n_z, s0.vx.dtype),
                       dual=jnp.zeros(cfg.mpc.n_rows, s0.vx.dtype),
                       status=jnp.asarray(qp.SOLVED, jnp.int32),
                       iterations=jnp.asarray(0, jnp.int32),
                       unconstrained=jnp.asarray(True))
    est_ekf, est_lstm = (), ()
    if cfg.estimator in ("ekf", "ekf-mf"):
        # initialised from the noise-free start (the car starts at a known cruise); the
        # first step then predicts dt from it and updates with the first (noisy) reading
        zero4 = jnp.zeros(4, s0.vx.dtype)
        out0 = vehicle.outputs(params, scen.road, s0, Command(zero4, zero4))
        y0 = ekf.measurement_vector(sensors.measure(s0, out0))
        est_ekf = ekf.init(params, cfg.ekf_config, y0, jnp.concatenate([s0.delta, s0.torque]))
    elif cfg.estimator == "lstm":
        from jax4wis import lstm
        est_lstm = lstm.init_carry(lstm_est)
    c = Carry(plant=s0, u_prev=jnp.zeros(4, s0.vx.dtype), warm=warm, r_t=z, integ=z,
              beta_hat=z, torque_prev=jnp.zeros(4, s0.vx.dtype),
              k=jnp.zeros((), jnp.int32), ekf=est_ekf, lstm=est_lstm,
              off_road=jnp.zeros((), bool), y_plan=s0.y, phi_plan=s0.psi,
              mu_hat=jnp.asarray(cfg.friction.mu_nominal, s0.vx.dtype))
    return _on_scenario_axes(c, scen.speed)


def _on_scenario_axes(tree, ref):
    """``tree`` with ``0 * ref`` (``ref`` a scenario value) added to every leaf.

    Under ``jax.vmap`` over scenarios every leaf of the initial carry is then batched,
    as one control step makes it anyway. ``lax.scan``'s batching rule otherwise finds
    which carry leaves are batched by a fixpoint, re-batching the whole step once more
    for the leaves that start unbatched (a zeros constant is unbatched; ``0 * ref`` is
    not): avoiding that second pass makes a vmapped loop quicker to trace. Values are
    unchanged; a
    non-finite ``ref`` (the speed) makes the plant's start non-finite in any case.
    """
    zero = 0 * ref

    def on(v):
        if v.dtype == jnp.bool_:
            return v | (zero != 0)
        return v + zero.astype(v.dtype)
    return jax.tree.map(on, tree)


def _readings(key, cfg: LoopConfig, gain, consumer, s, out):
    m = sensors.measure(s, out)
    if cfg.noise_case == 0:
        return m
    std = jax.tree.map(lambda v: gain * v, sensors.noise_spec(consumer, cfg.noise_case))
    return sensors.add_noise(key, m, std)


def _friction(params, cfg: LoopConfig, out, mu_hat):
    """(mu the DYC, the planner, the side-slip observer and ``ekf-mf`` assume, by
    ``cfg.dyc.mu_mode``; quasi-static loads (4,))."""
    fz_qs = models.quasi_static_loads(params, out.ax, out.ay)
    return dyc.friction_for_bound(cfg.dyc, jnp.mean(out.mu), mu_hat), fz_qs


def _sideslip(params, cfg: LoopConfig, c: Carry, s, out, fx, fy, scale):
    """(beta, vy) from the estimated forces, by ``cfg.sideslip``; ``scale`` multiplies
    the observer's gain (``Scenario.sideslip_scale``; 0: eq. 21-22 open loop)."""
    dt = cfg.plant.control_dt
    if cfg.sideslip == "integrate":
        return models.sideslip_step(params, c.beta_hat, s.vx, s.r, s.delta, fx, fy, dt)
    mu, fz_qs = _friction(params, cfg, out, c.mu_hat)
    return models.sideslip_observer_step(params, c.beta_hat, s.vx, s.r, s.delta, fx, fy,
                                         fz_qs, mu, dt, cfg.sideslip_gain * scale)


def _estimate(params, cfg, c: Carry, s, out, key, gain, lstm_est, sideslip_scale):
    """(fx_hat, fy_hat, beta_hat, vy_hat, ekf state, lstm carry) of the estimator."""
    dt = cfg.plant.control_dt
    if cfg.estimator == "oracle":
        beta = jnp.arctan2(s.vy, jnp.maximum(s.vx, 1.0))
        return out.fx, out.fy, beta, s.vy, c.ekf, c.lstm
    if cfg.estimator in ("ekf", "ekf-mf"):
        y = ekf.measurement_vector(_readings(key, cfg, gain, "ekf", s, out))
        mu = _friction(params, cfg, out, c.mu_hat)[0]
        st = ekf.step(params, cfg.ekf_config, c.ekf, y, jnp.concatenate([s.delta, s.torque]),
                      dt, mu)
        fx, fy = ekf.forces(st)
        vx_hat = jnp.maximum(st.x[0], 1.0)
        return fx, fy, jnp.arctan2(st.x[1], vx_hat), st.x[1], st, c.lstm
    if cfg.estimator == "lstm":
        from jax4wis import lstm
        m = sensors.to_array(_readings(key, cfg, gain, "lstm", s, out))
        avail = jnp.concatenate([m, c.u_prev, c.torque_prev])
        idx = [LOOP_CHANNELS.index(ch) for ch in lstm_est.config.input_channels]
        carry, y = lstm.step(lstm_est, c.lstm, avail[jnp.asarray(idx)])
        fx, fy = y[:4], y[4:8]
        beta, vy = _sideslip(params, cfg, c, s, out, fx, fy, sideslip_scale)
        return fx, fy, beta, vy, c.ekf, carry
    # "none": linear-tire guess driven by the known motor torques
    vx = jnp.maximum(s.vx, 1.0)
    vy_hat = vx * jnp.tan(c.beta_hat)
    fx = s.torque / params.r_eff
    fy = models.linear_lateral_forces(params, s.delta, vx, vy_hat, s.r)
    beta, vy = _sideslip(params, cfg, c, s, out, fx, fy, sideslip_scale)
    return fx, fy, beta, vy, c.ekf, c.lstm


def step(params: VehicleParams, weights: mpc.MPCWeights, scen: Scenario, c: Carry,
         cfg: LoopConfig, lstm_est=None, gains: dyc.DYCGains | None = None):
    """One control period. Returns (Carry, Log). ``lstm_est``: the trained estimator
    (``lstm.load``) when ``cfg.estimator == "lstm"``. ``gains``: the DYC's gains as
    arrays (tunable, differentiable), default ``dyc.DYCGains()``."""
    s = c.plant
    dt = cfg.plant.control_dt
    zero4 = jnp.zeros(4, s.vx.dtype)
    out = vehicle.outputs(params, scen.road, s, Command(zero4, zero4))
    key = jax.random.fold_in(jax.random.key(scen.noise_seed), c.k)
    fx_hat, fy_hat, beta_hat, vy_hat, est_ekf, est_lstm = _estimate(
        params, cfg, c, s, out, key, scen.noise_gain, lstm_est, scen.sideslip_scale)

    if cfg.dyc.mu_mode == "estimated":
        fz_qs = models.quasi_static_loads(params, out.ax, out.ay)
        mu_hat = friction.step(cfg.friction, params, c.mu_hat, s.vx, vy_hat, s.r, s.delta,
                               fx_hat, fy_hat, fz_qs, dt)
    else:
        mu_hat = c.mu_hat
    # the planner: the scene's friction, or the estimate at the car (no look-ahead)
    a_plan = (apf.ACCEL_SHARE * apf.G * mu_hat if cfg.plan_friction == "estimated"
              else None)
    mcfg = cfg.mpc_config
    phi_r, y_r, _ = apf.local_path(scen.scene, s.x, s.y, s.vx, mcfg.n_pred, mcfg.dt_pred,
                                   c.phi_plan, a_plan)
    phi_plan = apf.turn(scen.scene, c.phi_plan, s.x, c.y_plan, s.vx, dt, a_plan)
    ref = jnp.stack([phi_r, y_r], axis=1).reshape(-1)
    x0 = jnp.stack([s.vx, vy_hat, s.r, s.psi, s.y])
    active = ~c.off_road if cfg.stop_off_road else None
    u, res, soft_active = mpc.step(mcfg, weights, params, x0, c.u_prev, fx_hat, ref, c.warm,
                                   active)

    if cfg.controller == "4wisd-dyc":
        mu, fz_qs = _friction(params, cfg, out, mu_hat)
        g = dyc.DYCGains() if gains is None else gains
        r_t, r_des = dyc.desired_yaw_rate(g, params, c.r_t, s.vx, u, mu, dt,
                                           rear_steer=cfg.dyc.yaw_model == "4ws")
        mz, _ = dyc.yaw_moment(g, params, s.r, r_des, beta_hat, fy_hat, s.delta)
        t_dyc = dyc.torque_split(params, mz, s.delta, fz_qs)
    else:
        r_t, r_des, mz, t_dyc = c.r_t, jnp.zeros_like(s.r), jnp.zeros_like(s.r), zero4

    err = scen.speed - s.vx
    integ = jnp.clip(c.integ + dt * err, -cfg.integ_max, cfg.integ_max)
    resist = params.f_rr * params.mass * params.g + models.drag_force(params, s.vx)
    f_req = params.mass * (cfg.speed_kp * err + cfg.speed_ki * integ) + resist
    torque = jnp.clip(0.25 * f_req * params.r_eff + t_dyc, -params.torque_max,
                      params.torque_max)

    s_next = rollout.control_step(params, scen.road, s, Command(u, torque), cfg.plant)
    off_road = c.off_road
    if cfg.stop_off_road:
        s_next = jax.tree.map(lambda a, b: jnp.where(c.off_road, a, b), s, s_next)
        off_road = c.off_road | (s_next.y < scen.scene.edge_right) | (
            s_next.y > scen.scene.edge_left)
    consumer = {"ekf": "ekf", "ekf-mf": "ekf", "lstm": "lstm"}.get(cfg.estimator)
    # the same key as _estimate's reading: the same noise draw
    r_meas = (s.r if consumer is None
              else _readings(key, cfg, scen.noise_gain, consumer, s, out).yaw_rate)
    log = Log(x=s_next.x, y=s_next.y, psi=s_next.psi, vx=s_next.vx, vy=s_next.vy, r=s_next.r,
              r_meas=r_meas,
              beta=jnp.arctan2(s_next.vy, jnp.maximum(s_next.vx, 1.0)), beta_hat=beta_hat,
              delta=s_next.delta, torque=s_next.torque, steer_cmd=u, torque_cmd=torque,
              r_des=r_des, mz=mz, y_ref=y_r[0], phi_ref=phi_r[0], qp_status=res.status,
              qp_iterations=res.iterations, soft_active=soft_active, fx=out.fx, fy=out.fy,
              fx_hat=fx_hat, fy_hat=fy_hat, mu=out.mu, mu_hat=mu_hat,
              meas_skipped=(est_ekf.skipped if cfg.estimator in ("ekf", "ekf-mf")
                            else jnp.zeros((), jnp.int32)),
              off_road=c.off_road)
    carry = Carry(plant=s_next, u_prev=u, warm=mpc.shift(mcfg, res), r_t=r_t, integ=integ,
                  beta_hat=beta_hat, torque_prev=torque, k=c.k + 1, ekf=est_ekf, lstm=est_lstm,
                  off_road=off_road, y_plan=c.y_plan + (s_next.x - s.x) * jnp.tan(phi_plan),
                  phi_plan=phi_plan, mu_hat=mu_hat)
    return carry, log


def simulate(params: VehicleParams, weights: mpc.MPCWeights, scen: Scenario, n_steps: int,
             cfg: LoopConfig, lstm_est=None, gains: dyc.DYCGains | None = None,
             checkpoint: bool = False):
    """Closed-loop run of ``n_steps`` control periods. Returns (final Carry, Log (T, ...)).

    Differentiable (``jax.grad``) with respect to ``weights``, ``gains``, ``params``,
    ``scen`` and ``lstm_est``: the MPC's QP by implicit differentiation, everything else
    by reverse mode. ``checkpoint=True`` recomputes each control step in the backward
    pass (``jax.checkpoint``) instead of storing its plant substeps and QP internals:
    reverse-mode memory then grows with the carry per step only."""
    return run(params, weights, scen, init(params, scen, cfg, lstm_est), n_steps, cfg,
               lstm_est, gains, checkpoint)


def run(params: VehicleParams, weights: mpc.MPCWeights, scen: Scenario, c: Carry,
        n_steps: int, cfg: LoopConfig, lstm_est=None, gains: dyc.DYCGains | None = None,
        checkpoint: bool = False):
    """``simulate`` from the Carry ``c`` (``init``'s, or a previous ``run``'s): running
    a loop in pieces gives the same steps as one run, with the host between the pieces
    (progress, early stops)."""
    def body(c, _):
        return step(params, weights, scen, c, cfg, lstm_est, gains)
    if checkpoint:
        body = jax.checkpoint(body)
    return jax.lax.scan(body, c, None, length=n_steps)
