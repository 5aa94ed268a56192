"""The objective for tuning the controllers through the differentiable closed loop (the
tuning run itself, ``jax4wis tune-controller``, is ``jax4wis.apps.tune_controller``).

The eight tuned numbers (``PARAM_NAMES``) are the MPC weights Q (``q_phi``, ``q_y``) and
R (``r``), and the DYC's side-slip weight ``eta``, switching and proportional gains
``k1``, ``k2``, boundary layer ``phi`` and yaw-rate lag ``tau_r``. Both methods search
their logarithms (all are positive scales), in a box of ``range_factor`` either side of
the starting point (``mpc.TUNED`` and ``dyc.DYCGains()``):

* ``gradient``: Adam (optax) on ``jax.value_and_grad`` of the surrogate below through the
  whole closed loop: plant, estimator, APF, MPC (its QP by implicit differentiation,
  ``qp.solve_implicit``) and DYC, one ``jax.checkpoint`` per control step;
* ``bayes``: the GP-EI optimiser of ``jax4wis.bayesopt`` on the same surrogate (forward
  runs only).

The surrogate (``SurrogateConfig``), per scenario and then averaged over the batch:

    J = dep_p / dep_scale + w_beta beta_rms / beta_scale
        + w_steer steer_rate_rms / steer_scale + w_mz mz_rms / mz_scale

with dep_p = (mean_t dev^p)^(1/p) (p = 4: between the RMS and the maximum, and smooth)
of the departure dev = Y - Y_ref(X) from the scenario's APF path from the start (the
one ``metrics.compute`` uses), beta the true side-slip, the steer rate of the four
wheels and the DYC's yaw-moment request. Scenarios are random friction scenarios
(``scenario_specs``, ``scenarios.TUNE_CONTROLLER``): a full-width low-mu patch of random friction, place and length
over a random obstacle distance and speed. Training and held-out scenarios come from
different seeds. Wall times exclude compilation (each method's compile time is
reported apart).
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jax4wis import apf, closed_loop, dyc, mpc, qp, scenarios, units
from jax4wis.params import VehicleParams

PARAM_NAMES = ("q_phi", "q_y", "r", "eta", "k1", "k2", "phi", "tau_r")


@struct.dataclass
class ControllerParams:
    """The tuned numbers as a pytree: the MPC weights and the DYC gains."""

    weights: mpc.MPCWeights
    gains: dyc.DYCGains

    @classmethod
    def default(cls) -> "ControllerParams":
        w = mpc.TUNED
        f = jnp.result_type(float)
        return cls(mpc.MPCWeights(*(jnp.asarray(getattr(w, k), f) for k in PARAM_NAMES[:3]),
                                  toe=jnp.asarray(w.toe, f)),
                   dyc.DYCGains().as_arrays())

    def vector(self) -> jax.Array:
        return jnp.stack([jnp.asarray(getattr(self.weights, k)) for k in PARAM_NAMES[:3]]
                         + [jnp.asarray(getattr(self.gains, k)) for k in PARAM_NAMES[3:]])

    @classmethod
    def from_vector(cls, v) -> "ControllerParams":
        # the toe weight is not tuned: the start's (``mpc.TUNED``)
        return cls(mpc.MPCWeights(q_phi=v[0], q_y=v[1], r=v[2],
                                  toe=jnp.asarray(mpc.TUNED.toe, jnp.asarray(v).dtype)),
                   dyc.DYCGains(eta=v[3], k1=v[4], k2=v[5], phi=v[6], tau_r=v[7]))


@dataclasses.dataclass(frozen=True)
class SurrogateConfig:
    """Weights and scales of the smooth closed-loop metric (module docstring)."""

    dep_power: int = 4
    dep_scale: float = 0.1                   # [m]
    beta_weight: float = 0.5
    beta_scale: float = units.deg(1.0)       # [rad]
    steer_weight: float = 0.1
    steer_scale: float = units.deg(20.0)     # [rad/s]
    mz_weight: float = 0.05
    mz_scale: float = 1000.0                 # [N m]

    def __post_init__(self):
        if self.dep_power < 2 or self.dep_power % 2:
            raise ValueError(f"dep_power: an even integer >= 2, got {self.dep_power}")
        for f in dataclasses.fields(self):
            if f.name.endswith("_scale") and not getattr(self, f.name) > 0:
                raise ValueError(f"{f.name}: must be > 0")
            if f.name.endswith("_weight") and not getattr(self, f.name) >= 0:
                raise ValueError(f"{f.name}: must be >= 0")


@dataclasses.dataclass(frozen=True)
class Setup:
    """What a tuning run optimises (stored in the run folder; a resume must match).

    Attributes:
      controller, estimator: the loop's (``closed_loop.CONTROLLERS``/``ESTIMATORS``;
        ``lstm`` uses the shipped weights).
      seconds: [s] closed-loop horizon of each scenario.
      n_scenarios: training scenarios (and as many held-out ones).
      seed: training scenarios' seed; the held-out ones use seed + 1000.
      range_factor: the search box is [x0 / f, x0 f] around the starting point.
      qp_tol: the MPC's QP tolerance (None: ``mpc.MPC_QP``'s 1e-3).
      float64: run the loop in float64 (``jax.enable_x64``).
      surrogate: the metric.

    Why float64 and QPs to 1e-8 by default: the gradient is that of the exact QP
    solutions. In float32 with the loop's 1e-3 QP tolerance, unconverged or unpolished
    QPs and float32 rounding make J rough at the scale of 1e-3 steps, and the exact
    derivative of a rough function is no guide (J rose along -g); in float64 with QPs to
    1e-8 J falls along -g as the gradient predicts (docs/tune-controller.md). Both
    methods optimise the same (float64) objective.
    """

    controller: str = "4wisd-dyc"
    estimator: str = "oracle"
    seconds: float = 4.0
    n_scenarios: int = 8
    seed: int = 0
    range_factor: float = 10.0
    qp_tol: float | None = 1e-8
    float64: bool = True
    surrogate: SurrogateConfig = SurrogateConfig()

    def __post_init__(self):
        if self.controller != "4wisd-dyc":
            raise ValueError(f"controller: the tuned numbers are the MPC's and the DYC's, "
                             f"so 4wisd-dyc only (got {self.controller!r}: the DYC gains "
                             "would do nothing)")
        if self.estimator not in closed_loop.ESTIMATORS:
            raise ValueError(f"estimator: one of {closed_loop.ESTIMATORS}")
        if not self.seconds >= 0.05 or not self.n_scenarios >= 1 or not self.range_factor > 1:
            raise ValueError(f"need seconds >= 0.05 (a few control steps), n_scenarios >= 1 "
                             f"and range_factor > 1; got {self.seconds}, {self.n_scenarios}, "
                             f"{self.range_factor}")

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


#: the random stream of the tuning scenes (``scenarios.sample``)
SCENARIO_STREAM = 11


def scenario_specs(n: int, seed: int) -> list[dict]:
    """Random friction scenarios (host-side, seeded) over ``scenarios.TUNE_CONTROLLER``."""
    return scenarios.sample(scenarios.TUNE_CONTROLLER, n, seed, SCENARIO_STREAM)


def loop_config(setup: Setup) -> closed_loop.LoopConfig:
    """The tuning runs' loop: the start's weights (``mpc.TUNED``) at their 0.01 s
    prediction step."""
    m = mpc.MPCConfig(dt_pred=mpc.MPCConfig.dt)
    if setup.qp_tol is not None:
        m = dataclasses.replace(m, qp=m.qp.replace(tol=setup.qp_tol,
                                                   maxiter=max(m.qp.maxiter, 3000)))
    return closed_loop.LoopConfig(controller=setup.controller, estimator=setup.estimator,
                                  dyc=dyc.DYCConfig(mu_mode="oracle"), mpc=m)


def terms(log, scene: apf.Scene, speed, seconds, dt, sc: SurrogateConfig) -> dict:
    """The surrogate's four terms of one run (module docstring), in their units, and
    the largest departure (reported, not optimised)."""
    n_ref = int(round(seconds * 1.2 / dt))
    _, y_ref, x_ref = apf.local_path(scene, 0.0, 0.0, speed, n_ref, dt)
    dev = log.y - jnp.interp(log.x, x_ref, y_ref)
    p = sc.dep_power
    tiny = jnp.asarray(1e-12, dev.dtype)
    dep = (jnp.mean(dev**p) + tiny) ** (1.0 / p)
    beta = jnp.sqrt(jnp.mean(log.beta**2) + tiny)
    steer = jnp.sqrt(jnp.mean((jnp.diff(log.delta, axis=0) / dt) ** 2) + tiny)
    mz = jnp.sqrt(jnp.mean(log.mz**2) + tiny)
    return {"departure_m": dep, "beta_rms_rad": beta, "steer_rate_rms_rad_s": steer,
            "mz_rms_Nm": mz, "max_departure_m": jnp.max(jnp.abs(dev))}


def combine(t: dict, sc: SurrogateConfig):
    return (t["departure_m"] / sc.dep_scale
            + sc.beta_weight * t["beta_rms_rad"] / sc.beta_scale
            + sc.steer_weight * t["steer_rate_rms_rad_s"] / sc.steer_scale
            + sc.mz_weight * t["mz_rms_Nm"] / sc.mz_scale)


def make_objective(setup: Setup, params: VehicleParams | None = None, lstm_est=None,
                   checkpoint: bool = True):
    """``objective(log_theta (8,), scenario batch) -> (J, aux)``, pure and differentiable.

    aux, per scenario: J, the terms of ``terms``, ``left_road`` and ``qp_failures``.
    ``log_theta`` is the natural log of the eight numbers in ``PARAM_NAMES`` order.
    """
    params = VehicleParams() if params is None else params
    cfg = loop_config(setup)
    dt = cfg.plant.control_dt
    n_steps = int(round(setup.seconds / dt))
    sc = setup.surrogate

    def one(cp, scen, est):
        _, log = closed_loop.simulate(params, cp.weights, scen, n_steps, cfg, est,
                                      gains=cp.gains, checkpoint=checkpoint)
        t = terms(log, scen.scene, scen.speed, setup.seconds, dt, sc)
        # a wheel beyond a road edge (as ``metrics.compute``), for the report only
        wy = (log.y[:, None] + params.wheel_x * jnp.sin(log.psi)[:, None]
              + params.wheel_y * jnp.cos(log.psi)[:, None])
        t["left_road"] = jnp.any(wy < scen.scene.edge_right) | jnp.any(wy > scen.scene.edge_left)
        # steps whose QP did not converge (the MPC held its input; no gradient from them)
        t["qp_failures"] = jnp.sum(log.qp_status != qp.SOLVED)
        return combine(t, sc), t

    def objective(log_theta, scens):
        cp = ControllerParams.from_vector(jnp.exp(log_theta))
        j, t = jax.vmap(one, in_axes=(None, 0, None))(cp, scens, lstm_est)
        return jnp.mean(j), {"J": j, **t}

    return objective


def log_bounds(x0: np.ndarray, factor: float):
    lx = np.log(np.asarray(x0, np.float64))
    return lx - math.log(factor), lx + math.log(factor)
