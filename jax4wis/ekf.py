"""Extended Kalman filter tire-force estimator (paper Section IV-A, eq. 50-56).

The generic filter (``predict``, ``update``) takes any discrete model ``x' = fd(x, u)``
and measurement ``y = h(x, u)``; Jacobians come from ``jax.jacfwd``. The vehicle model
is the paper's 15-state one:

    x = [vx, vy, r, omega_FL..RR, Fx_FL..RR, Fy_FL..RR]      (15)
    y = [vx, vy, ax, ay, r, omega_FL..RR]                    (9)
    u = [delta_FL..RR, T_FL..RR]                             (8)

with body forces Fxb_i = Fx_i cos d_i - Fy_i sin d_i, Fyb_i = Fx_i sin d_i + Fy_i cos d_i:

    m (dvx/dt - vy r) = sum Fxb_i - F_drag        (f1; h3 = ax = (sum Fxb - F_drag) / m)
    m (dvy/dt + vx r) = sum Fyb_i                 (f2; h4 = ay = sum Fyb / m)
    Iz dr/dt = sum_i (x_i Fyb_i - y_i Fxb_i)      (f3)
    Iw domega_i/dt = T_i - R_e Fx_i - f_rr Fz_i R_e          (f4-f7)
    dFx_i/dt = 0                                  (f8-f11, random walk)
    dFy_i/dt = (vx / sigma) (C_i alpha_i - Fy_i),  alpha_i = d_i - (vy + x_i r) / vx
                                                  (f12-f15, linear-tire target)

``EKFConfig.magic()`` is a peer of the paper's filter: f12-f15 relax toward the Magic
Formula (``tire.forces`` at the filter's combined slips, quasi-static loads and a friction
given to ``step``) instead of the linear tire.

Where we depart from the print, and why:
- f3: moment arms from the wheel positions (docs/design.md section 1). The printed
  ``-0.5 t_w (-x8 cos u1 + ...)`` gives a left-wheel drive force a positive yaw moment,
  the opposite of x_i Fy - y_i Fx with y = +t_w / 2 on the left.
- f4-f7: ``R_r F_z`` is read as the rolling-resistance moment f_rr Fz R_e (docs/design.md
  section 4); Fz are the quasi-static loads from the measured ax, ay (ref. [37]).
- f1 and h3: the aerodynamic drag (known from the parameters) is included, since the
  accelerometer measures specific force. The paper has no drag term.
- The prediction is x + dt f(x, u) (Euler, the standard EKF form; its Jacobian is eq.
  52's A_d = I + A dt). Eq. 53's ``A_d x + B_d u`` would be the linear model's.
- The update processes the nine channels one at a time (R is diagonal, so this equals
  eq. 54-56 for the linearised measurement) with the Joseph-form covariance update
  ``P = (I - K H) P (I - K H)^T + K R K^T``, kept symmetric. It needs no matrix inverse,
  and a channel that is not finite is simply skipped: with every channel non-finite the
  step is predict-only. Skipped steps are counted.
- Noise covariances as printed (Section IV-B): Q = diag[1000 1000 100 1 1 1 1 | Qf] 1e-3,
  Qf = [1000 x4, 1 x4], R = diag[10 1 10 1 1 1 1 1 1], in SI units per filter step.
  The printed Q lists 16 numbers for 15 states (five 1s after the 100, for four wheel
  speeds); we drop one 1.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from jax4wis import models, tire
from jax4wis.params import MU_NOMINAL, VehicleParams

N_X, N_Y, N_U = 15, 9, 8
#: the paper's Q* (15 states, one of the printed five 1s dropped) and R*
PAPER_Q = tuple(v * 1e-3 for v in (1000, 1000, 100, 1, 1, 1, 1) + (1000,) * 4 + (1,) * 4)
PAPER_R = (10.0, 1.0, 10.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
#: measurement names, ``y`` order
MEASUREMENTS = ("vx", "vy", "ax", "ay", "yaw_rate", "omega_FL", "omega_FR", "omega_RL",
                "omega_RR")


@dataclasses.dataclass(frozen=True)
class EKFConfig:
    """Static filter settings.

    Attributes:
      q_diag: (15,) process-noise variances per filter step (SI; paper's by default).
      r_diag: (9,) measurement-noise variances (SI; paper's by default).
      p0_diag: (15,) initial covariance (the paper leaves it "arbitrary"): the speeds and
        yaw rate as R, 4 (rad/s)^2 on wheel speeds, (1000 N)^2 on every force.
      sigma: [m] relaxation length of the lateral-force lag (the paper's sigma; our tire's
        lateral relaxation length).
      v_min: [m/s] speed floor in the slip angles and the lag rate.
      tire: the lateral-force target: "linear" (C_i alpha_i, the paper's) or "magic"
        (the Magic Formula of ``tire.forces`` at the filter's slips, the quasi-static
        loads and the friction passed to ``step``; ``EKFConfig.magic``).
    """

    q_diag: tuple = PAPER_Q
    r_diag: tuple = PAPER_R
    p0_diag: tuple = (10.0, 1.0, 1.0, 4.0, 4.0, 4.0, 4.0) + (1e6,) * 8
    sigma: float = 0.4
    v_min: float = 1.0
    tire: str = "linear"

    @classmethod
    def magic(cls, fy_q=PAPER_Q[-1], **kw) -> "EKFConfig":
        """The model-based peer of the paper's filter: the Magic Formula lateral target
        (combined slip, the plant's tire parameters, the friction the loop assumes), the
        printed Q and R otherwise; ``fy_q`` [N^2 per step] replaces the process noise on
        each Fy. Fy relaxes toward its target at v / sigma (about 40 % per 10 ms step at
        60 km/h), so the process noise hardly matters: on 3 s of steady cornering with
        the friction assumed 0.85 on a 0.5 road, fy_q from 1e-3 to 1e6 N^2 moves the
        mean Fy error by a few per cent (docs/estimators.md)."""
        q = PAPER_Q[:11] + (float(fy_q),) * 4
        return cls(q_diag=q, tire="magic", **kw)

    @classmethod
    def matched(cls, **kw) -> "EKFConfig":
        """Covariances matched to the sensors instead of the paper's trial-and-error ones:
        R = the Table V case-1 noise variances (SI), Q as printed for the speeds, yaw
        rate and wheel speeds, and (100 N)^2 per step on every force (the printed 1 N^2
        on Fx and 1e-3 N^2 on Fy let the forces move a few newtons per step). With them
        Fx is tracked far more closely than with the printed set, Fy not (the linear-tire
        target dominates Fy, and ay is trusted less; docs/estimators.md)."""
        from jax4wis import sensors
        std = measurement_vector(sensors.noise_spec("ekf", 1))
        q = PAPER_Q[:7] + (1e4,) * 8
        return cls(q_diag=q, r_diag=tuple(float(v) ** 2 for v in std), **kw)

    def __post_init__(self):
        for name, n in (("q_diag", N_X), ("r_diag", N_Y), ("p0_diag", N_X)):
            v = tuple(getattr(self, name))
            if len(v) != n:
                raise ValueError(f"{name}: {n} entries expected, got {len(v)}")
            bad = [x for x in v if not (x >= 0 and x < float("inf"))]
            if bad:
                raise ValueError(f"{name}: variances must be finite and >= 0, got {bad}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        if not all(x > 0 for x in self.r_diag):
            raise ValueError(f"r_diag: variances must be > 0, got {self.r_diag}")
        if self.tire not in ("linear", "magic"):
            raise ValueError(f"tire: 'linear' or 'magic', got {self.tire!r}")
        if not (self.sigma > 0 and self.v_min > 0):
            raise ValueError(f"sigma and v_min must be > 0, got {self.sigma}, {self.v_min}")


class State(NamedTuple):
    x: jax.Array          # (15,) state estimate
    p: jax.Array          # (15, 15) covariance
    u: jax.Array          # (8,) input held since the last update (steer [rad], torque [N m])
    skipped: jax.Array    # int: steps with at least one non-finite channel skipped


# ---------------------------------------------------------------- generic EKF
def predict(fd: Callable, x, p, u, q):
    """A priori estimate (eq. 53): x' = fd(x, u), P' = F P F^T + Q, F = dfd/dx."""
    f = jax.jacfwd(fd)(x, u)
    p = f @ p @ f.T + q
    return fd(x, u), 0.5 * (p + p.T)


def update(h: Callable, x, p, u, y, r_diag):
    """Measurement update (eq. 54-56) for diagonal R, one channel at a time, Joseph form.

    Channels of ``y`` that are not finite are skipped. Returns (x, P, n_skipped).
    """
    hx = h(x, u)
    hj = jax.jacfwd(h)(x, u)
    x0 = x
    eye = jnp.eye(x.shape[-1], dtype=x.dtype)
    ok = jnp.isfinite(y)
    for i in range(y.shape[-1]):
        hi = hj[i]
        innov = y[i] - hx[i] - hi @ (x - x0)        # linearised about the prior, exact
        s = hi @ p @ hi + r_diag[i]
        k = p @ hi / s
        a = eye - jnp.outer(k, hi)
        p_new = a @ p @ a.T + r_diag[i] * jnp.outer(k, k)
        x = jnp.where(ok[i], x + k * jnp.where(ok[i], innov, 0.0), x)
        p = jnp.where(ok[i], 0.5 * (p_new + p_new.T), p)
    return x, p, jnp.sum(~ok)


# ---------------------------------------------------------------- vehicle model
def magic_lateral_forces(params: VehicleParams, delta, vx, vy, r, omega, fz, mu):
    """(4,) [N] Magic Formula lateral forces (``tire.forces``, combined slip) at the
    steady-state slips of the body motion: contact-point velocity (v_cx, v_cy) in each
    wheel frame, alpha = -v_cy / v, kappa = (omega R_e - v_cx) / v with
    v = sqrt(v_cx^2 + v_low^2) (the plant's lagged slips at rest, ``tire.slip_rates``)."""
    vbx = vx - r * params.wheel_y
    vby = vy + r * params.wheel_x
    c, s = jnp.cos(delta), jnp.sin(delta)
    v_cx, v_cy = c * vbx + s * vby, -s * vbx + c * vby
    tp = params.tire
    v = jnp.sqrt(v_cx * v_cx + tp.v_low * tp.v_low)
    _, fy = tire.forces(tp, -v_cy / v, (omega * params.r_eff - v_cx) / v, fz, mu)
    return fy


def derivative(params: VehicleParams, cfg: EKFConfig, x, u, fz, mu=None):
    """dx/dt (15,) of the EKF model; ``fz`` (4,) [N] quasi-static loads (rolling
    resistance, and the Magic Formula's load), ``mu`` [-] the friction the
    ``tire="magic"`` target assumes (default the nominal)."""
    vx, vy, r = x[0], x[1], x[2]
    fx, fy = x[7:11], x[11:15]
    delta, torque = u[:4], u[4:]
    fxb, fyb = models.body_forces(fx, fy, delta)
    v = jnp.maximum(vx, cfg.v_min)
    dvx = (jnp.sum(fxb) - models.drag_force(params, vx)) / params.mass + vy * r
    dvy = jnp.sum(fyb) / params.mass - vx * r
    dr = jnp.sum(params.wheel_x * fyb - params.wheel_y * fxb) / params.iz
    domega = (torque - params.r_eff * fx - params.f_rr * fz * params.r_eff) / params.iw
    if cfg.tire == "magic":
        mu = MU_NOMINAL if mu is None else mu
        fy_target = magic_lateral_forces(params, delta, v, vy, r, x[3:7], fz, mu)
    else:
        fy_target = models.linear_lateral_forces(params, delta, v, vy, r)
    dfy = v / cfg.sigma * (fy_target - fy)
    return jnp.concatenate([jnp.stack([dvx, dvy, dr]), domega, jnp.zeros(4, x.dtype), dfy])


def measurement(params: VehicleParams, x, u):
    """y (9,) = [vx, vy, ax, ay, r, omega x4] predicted from the state (eq. h*)."""
    fxb, fyb = models.body_forces(x[7:11], x[11:15], u[:4])
    ax = (jnp.sum(fxb) - models.drag_force(params, x[0])) / params.mass
    ay = jnp.sum(fyb) / params.mass
    return jnp.concatenate([x[:2], jnp.stack([ax, ay, x[2]]), x[3:7]])


def measurement_vector(m) -> jax.Array:
    """(..., 9) ``y`` from a ``sensors.Sensors`` reading of any leading shape."""
    return jnp.concatenate([jnp.stack([m.vx, m.vy, m.ax, m.ay, m.yaw_rate], -1), m.omega], -1)


def init(params: VehicleParams, cfg: EKFConfig, y0, u0=None) -> State:
    """Filter state from a first measurement: speeds and yaw rate measured, forces 0."""
    y0 = jnp.asarray(y0)
    z = jnp.zeros_like(y0[0])
    y0 = jnp.where(jnp.isfinite(y0), y0, 0.0)
    x = jnp.concatenate([y0[:2], y0[4:5], y0[5:9], jnp.zeros(8, y0.dtype)])
    u = jnp.zeros(N_U, y0.dtype) if u0 is None else jnp.asarray(u0, y0.dtype)
    return State(x=x, p=jnp.diag(jnp.asarray(cfg.p0_diag, y0.dtype)), u=u,
                 skipped=jnp.zeros((), jnp.int32) + z.astype(jnp.int32))


def step(params: VehicleParams, cfg: EKFConfig, st: State, y, u, dt, mu=None) -> State:
    """One filter step: predict over ``dt`` with the input held since the last step
    (``st.u``), then update with measurement ``y`` (9,) taken with input ``u`` (8,)
    applied now; ``u`` is held for the next prediction. ``mu``: the friction of the
    ``tire="magic"`` target (default the nominal).

    Loads for the rolling resistance come from the measured ax, ay (static loads when
    they are not finite). A non-finite input is replaced by the previous one.
    """
    dtype = st.x.dtype
    y = jnp.asarray(y, dtype)
    u = jnp.where(jnp.isfinite(u), jnp.asarray(u, dtype), st.u)
    ax = jnp.where(jnp.isfinite(y[2]), y[2], 0.0)
    ay = jnp.where(jnp.isfinite(y[3]), y[3], 0.0)
    fz = models.quasi_static_loads(params, ax, ay)

    def fd(x, uu):
        return x + dt * derivative(params, cfg, x, uu, fz, mu)

    x, p = predict(fd, st.x, st.p, st.u, jnp.diag(jnp.asarray(cfg.q_diag, dtype)))
    x_u, p_u, n_bad = update(lambda xx, uu: measurement(params, xx, uu), x, p, u, y,
                             jnp.asarray(cfg.r_diag, dtype))
    good = jnp.all(jnp.isfinite(x_u)) & jnp.all(jnp.isfinite(p_u))
    x, p = jnp.where(good, x_u, x), jnp.where(good, p_u, p)
    return State(x=x, p=p, u=u, skipped=st.skipped + ((n_bad > 0) | ~good).astype(jnp.int32))


def forces(st: State):
    """(fx (4,), fy (4,)) [N] estimated tire forces, wheel frame."""
    return st.x[..., 7:11], st.x[..., 11:15]


def run(params: VehicleParams, cfg: EKFConfig, ys, us, dt, mu=None):
    """Filter a whole record: ``ys`` (T, 9) measurements, ``us`` (T, 8) inputs applied at
    each sample (actual steer [rad], torque [N m]), ``mu`` the friction of a
    ``tire="magic"`` filter (default the nominal). Initialised from the first sample.
    Returns (final State, estimated states (T, 15))."""
    st0 = init(params, cfg, ys[0], us[0])

    def body(st, yu):
        st = step(params, cfg, st, yu[0], yu[1], dt, mu)
        return st, st.x

    st, xs = jax.lax.scan(body, st0, (ys[1:], us[1:]))
    return st, jnp.concatenate([st0.x[None], xs], 0)
