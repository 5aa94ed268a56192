"""Linear time-varying MPC steering all four wheels (paper eq. 23-38).

Control model (eq. 23-26), state x = [vx, vy, r, phi, Y], input u = the four road-wheel
steer angles, linear tires with Table I's per-tire stiffness (eq. 17-20), estimated
longitudinal forces Fx_i held over the horizon:

    alpha_i = u_i - (vy + x_i r) / vx,   Fy_i = C_i alpha_i
    Fx_b,i = Fx_i cos u_i - Fy_i sin u_i,  Fy_b,i = Fx_i sin u_i + Fy_i cos u_i
    m (d vx/dt - vy r) = sum Fx_b,   m (d vy/dt + vx r) = sum Fy_b
    Iz dr/dt = sum (x_i Fy_b,i - y_i Fx_b,i),   d phi/dt = r,   dY/dt = vx sin phi + vy cos phi

Choices where the paper is silent or simplified (docs/design.md section 4): the Y rate is
the exact eq. 12 form, not eq. 24's f5 = x2; the slip angles use the state vy, whose
value at the linearisation point is the estimator's v_hat_y; moment arms come from the
wheel positions; and the linearisation keeps its affine term
d = dt (f(x0, u0) - A x0 - B u0), which eq. 27-28 drop (without it the prediction of
vx drifts by the whole longitudinal acceleration).

Linearised with ``jax.jacfwd`` at the current state and previous input (eq. 27),
Euler-discretised (eq. 28) with a prediction step ``dt_pred`` (0.05 s) longer than the
100 Hz control period (the QP is solved every period and its first move applied), augmented with the previous input (eq. 29-30) and condensed
over the horizon (eq. 33): Y_p = F x~ + H dU + E. The QP (eq. 34-38) over z = dU has
hard bounds on u and du; the output bounds |phi_k| <= phi_max, |Y_k| <= y_max are soft
(a slack with a quadratic penalty, eliminated in closed form inside the ADMM solver,
``qp.Soft``), so the QP is never infeasible. Beyond the paper, the cost also penalises
each axle's toe (left minus right steer), which the tracking terms cannot see.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from jax4wis import models, qp, units
from jax4wis.params import VehicleParams

NX, NU, NY = 5, 4, 2
#: the MPC's QP settings: tolerance 1e-3 (with polishing the first move is within 1e-3
#: deg of OSQP's), at most 300 iterations, rho 10 for the stage with soft rows, and
#: under vmap the compacting batch solver (``qp.solve_batch``: 332 against 276 simulated
#: scenario-seconds per second at batch 1024 on 2 CPU cores, bench/README.md)
MPC_QP = qp.QPSettings(tol=1e-3, maxiter=300, rho=0.1, rho_soft=10.0, compact=True)


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Static MPC settings (paper values as defaults).

    Attributes:
      dt: [s] control period (how often the QP is solved and its first move applied).
      dt_pred: [s] prediction step: the model is discretised, the reference sampled and
        a move held over this step, so the horizon is Np dt_pred (0.8 s by default). The
        paper's Q = 1, R = 1000 need it: at dt_pred = dt = 0.01 s the 0.16 s horizon
        sees too little of the path and the car leaves the road (docs/design.md
        section 8).
      n_pred, n_ctrl: prediction horizon Np and control horizon Nu.
      u_max: [rad] |delta_i|; du_max: [rad/s] steer-rate bound: the first move (applied
        within one control period) at most du_max dt, later moves du_max dt_pred.
      phi_max: [rad] |phi| over the horizon (soft); y_max: [m] |Y| (soft).
      slack_weight: soft-output penalty w_s d^2 on a violation d, w_s = slack_weight x
        P's mean diagonal.
      steer_mask: which wheels the MPC steers (FWS: (1, 1, 0, 0)).
      qp: how its QP is solved (``qp.QPSettings``; default ``MPC_QP``).
    """

    dt: float = 0.01
    dt_pred: float = 0.05
    n_pred: int = 16
    n_ctrl: int = 4
    u_max: float = units.deg(21.0)
    du_max: float = units.deg(90.0)
    phi_max: float = units.deg(21.0)
    y_max: float = 5.0
    slack_weight: float = 100.0
    steer_mask: tuple = (1.0, 1.0, 1.0, 1.0)
    qp: qp.QPSettings = MPC_QP

    def __post_init__(self):
        if not 0 < self.n_ctrl <= self.n_pred:
            raise ValueError(f"need 0 < Nu <= Np, got Nu={self.n_ctrl}, Np={self.n_pred}")
        for name in ("dt", "dt_pred", "u_max", "du_max", "phi_max", "y_max", "slack_weight"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.dt_pred < self.dt - 1e-12:
            raise ValueError(f"dt_pred {self.dt_pred} must be >= the control period dt "
                             f"{self.dt}")
        if len(self.steer_mask) != 4:
            raise ValueError("steer_mask: needs 4 entries, WHEELS order")

    @property
    def n_z(self):
        return NU * self.n_ctrl

    @property
    def n_rows(self):
        """Rows of the QP of ``build_qp``: input magnitudes and increments (hard), then
        phi and Y over steps 2..Np (soft)."""
        return 2 * NU * self.n_ctrl + NY * (self.n_pred - 1)


@struct.dataclass
class MPCWeights:
    """Cost weights as arrays (tunable and differentiable without recompiling)."""

    q_phi: jax.Array = struct.field(default=1.0)   # [1/rad^2] yaw-angle error (paper Q = 1)
    q_y: jax.Array = struct.field(default=1.0)     # [1/m^2] lateral-position error (paper Q = 1)
    r: jax.Array = struct.field(default=1000.0)    # [1/rad^2] steer increment (paper R = 1000)
    # [1/rad^2] toe: (delta_FL - delta_FR)^2 + (delta_RL - delta_RR)^2 at each step of the
    # control horizon. Not in the paper: a left-right symmetric toe makes no lateral force
    # or yaw moment in the control model, so without it the steer drifts there unseen
    # (the tires then fight each other; docs/design.md section 8)
    toe: jax.Array = struct.field(default=1000.0)


#: the weights of the earlier default (Q = 50, R = 1 with a 0.01 s prediction step):
#: aggressive, the steer-rate bound binds; kept as a named option (``--weights tuned``)
TUNED = MPCWeights(q_phi=50.0, q_y=50.0, r=1.0, toe=50.0)


def model(params: VehicleParams, x, u, fx_hat):
    """dx/dt of the control model. x: (5,), u: (4,) [rad], fx_hat: (4,) [N]."""
    vx, vy, r, phi, _ = x[0], x[1], x[2], x[3], x[4]
    vxs = jnp.maximum(vx, 1.0)
    xw, yw = params.wheel_x, params.wheel_y
    fy = models.linear_lateral_forces(params, u, vxs, vy, r)
    fxb, fyb = models.body_forces(fx_hat, fy, u)
    return jnp.stack([
        jnp.sum(fxb) / params.mass + vy * r,
        jnp.sum(fyb) / params.mass - vx * r,
        jnp.sum(xw * fyb - yw * fxb) / params.iz,
        r,
        vx * jnp.sin(phi) + vy * jnp.cos(phi),
    ])


def linearize(params, x0, u0, fx_hat):
    """Continuous-time A (5, 5), B (5, 4) and f(x0, u0) (5,) by ``jax.jacfwd`` (eq. 27)."""
    f = lambda x, u: model(params, x, u, fx_hat)  # noqa: E731
    a, b = jax.jacfwd(f, argnums=(0, 1))(x0, u0)
    return a, b, f(x0, u0)


def discretize(a, b, f0, x0, u0, dt):
    """Euler (eq. 28) with the affine term: x+ = Ad x + Bd u + d."""
    ad = jnp.eye(NX, dtype=a.dtype) + dt * a
    bd = dt * b
    d = dt * (f0 - a @ x0 - b @ u0)
    return ad, bd, d


def augment(ad, bd, d):
    """Augmented system (eq. 30) in x~ = [x; u_prev], input du: x~+ = A x~ + B du + e."""
    z = jnp.zeros((NU, NX), ad.dtype)
    aa = jnp.block([[ad, bd], [z, jnp.eye(NU, dtype=ad.dtype)]])
    ba = jnp.concatenate([bd, jnp.eye(NU, dtype=ad.dtype)], axis=0)
    ea = jnp.concatenate([d, jnp.zeros(NU, ad.dtype)])
    ca = jnp.zeros((NY, NX + NU), ad.dtype).at[0, 3].set(1.0).at[1, 4].set(1.0)
    return aa, ba, ea, ca


def condense(aa, ba, ea, ca, n_pred, n_ctrl):
    """Y_p = F x~ + H dU + E over steps 1..Np (eq. 33), outputs stacked [phi_1, Y_1, ...].

    Returns F (2 Np, 9), H (2 Np, 4 Nu), E (2 Np,).
    Loop invariant: after step j, ``pw`` = A^j and ``gs[i]`` = A^(j-1-i) B.
    """
    nxa = aa.shape[0]
    pw = jnp.eye(nxa, dtype=aa.dtype)
    e_acc = jnp.zeros(nxa, aa.dtype)
    gs = []
    f_rows, h_rows, e_rows = [], [], []
    for j in range(1, n_pred + 1):
        gs = [aa @ g for g in gs] + [ba]          # A^(j-1-i) B for i = 0..j-1
        e_acc = aa @ e_acc + ea                   # sum_i A^(j-1-i) e
        pw = aa @ pw
        f_rows.append(ca @ pw)
        blocks = [ca @ gs[i] if i < j else jnp.zeros((NY, NU), aa.dtype) for i in range(n_ctrl)]
        # moves beyond Nu are zero; gs[i] for i >= Nu do not enter
        h_rows.append(jnp.concatenate(blocks, axis=1))
        e_rows.append(ca @ e_acc)
    return jnp.concatenate(f_rows, 0), jnp.concatenate(h_rows, 0), jnp.concatenate(e_rows, 0)


def build_qp(cfg: MPCConfig, w: MPCWeights, f_mat, h_mat, e_vec, xa0, ref, u_prev):
    """Dense QP of eq. 34-38 in z = dU, with the hard bounds on u and du as rows.

    Args:
      f_mat, h_mat, e_vec: condensed prediction.
      xa0: (9,) augmented initial state [x; u_prev].
      ref: (2 Np,) stacked reference [phi_1, Y_1, ...].
      u_prev: (4,) [rad] previous steer.
    Returns:
      P (nz, nz), q (nz,), A (m, nz), l (m,), u (m,), x_scale (nz,), and the soft output
      rows ``qp.Soft``: |free + H_out z| <= y_max for the outputs of steps 2..Np (with
      Euler discretisation phi_1 and Y_1 do not depend on the moves), penalised by
      w_s d^2 on a violation d, w_s = ``slack_weight`` x mean diag(P) (the toe term
      included). The hard-row
      matrix A depends only on the configuration, so a batch shares it.
    """
    nu, npred = NU * cfg.n_ctrl, cfg.n_pred
    free = f_mat @ xa0 + e_vec   # outputs with no moves
    qdiag = jnp.tile(jnp.stack([w.q_phi, w.q_y]), npred)
    mask = jnp.tile(jnp.asarray(cfg.steer_mask, h_mat.dtype), cfg.n_ctrl)
    hm = h_mat * mask[None, :]
    # input magnitude: u_k = u_prev + sum_{i<=k} du_i, k < Nu
    tri = jnp.kron(jnp.tril(jnp.ones((cfg.n_ctrl, cfg.n_ctrl))), jnp.eye(NU)) * mask[None, :]
    # toe of u_k: T u_k, T = [[1, -1, 0, 0], [0, 0, 1, -1]]
    tmat = jnp.asarray([[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]], h_mat.dtype)
    toe_z = jnp.kron(jnp.eye(cfg.n_ctrl, dtype=h_mat.dtype), tmat) @ tri
    toe_0 = jnp.tile(tmat @ u_prev, cfg.n_ctrl)
    p = 2.0 * (hm.T @ (qdiag[:, None] * hm) + w.r * jnp.eye(nu, dtype=h_mat.dtype)
               + w.toe * toe_z.T @ toe_z)
    q = -2.0 * hm.T @ (qdiag * (ref - free)) + 2.0 * w.toe * toe_z.T @ toe_0
    up = jnp.tile(u_prev, cfg.n_ctrl)
    lim = jnp.where(mask > 0, cfg.u_max, jnp.inf)
    # increments (masked wheels are pinned to 0): the first within one control period
    step_max = jnp.asarray([cfg.dt] + [cfg.dt_pred] * (cfg.n_ctrl - 1), h_mat.dtype)
    x_scale = jnp.repeat(cfg.du_max * step_max, NU)
    dmax = x_scale * mask
    a = jnp.concatenate([tri, jnp.eye(nu, dtype=h_mat.dtype)], 0)
    lo = jnp.concatenate([-lim - up, -dmax])
    hi = jnp.concatenate([lim - up, dmax])
    y_max = jnp.tile(jnp.asarray([cfg.phi_max, cfg.y_max], h_mat.dtype), npred - 1)
    ws = cfg.slack_weight * jnp.mean(jnp.diag(p))
    soft = qp.Soft(S=hm[2:], ls=-y_max - free[2:], us=y_max - free[2:],
                   w1=jnp.zeros_like(y_max), w2=jnp.full_like(y_max, 2.0) * ws)
    return p, q, a, lo, hi, x_scale, soft


def solve(cfg: MPCConfig, p, q, a, lo, hi, x_scale, soft, warm=None, maxiter=None):
    """The MPC QP with its soft output rows. Returns (QPResult, soft_active: an output
    row lies outside its bound at the solution, i.e. the slack was used).

    ``qp.solve`` takes the hard rows first (their matrix is shared by a batch, which makes
    an iteration cheaper) and adds the soft rows warm-started from that solution, so a
    batch iterates with them only as long as its slowest problem that needs the slack.
    """
    # the solution is differentiable with respect to the QP data (weights, state,
    # reference) by implicit differentiation (``qp.solve_implicit``)
    res = qp.solve_implicit(p, q, a, lo, hi, x_scale=x_scale, warm=warm, soft=soft,
                            settings=cfg.qp, maxiter=maxiter)
    y = soft.S @ res.z
    scale = jnp.maximum(jnp.abs(soft.us - soft.ls), 1.0)
    active = jnp.any((y < soft.ls - 1e-6 * scale) | (y > soft.us + 1e-6 * scale))
    return res, active


def qp_data(cfg: MPCConfig, w: MPCWeights, params: VehicleParams, x0, u_prev, fx_hat, ref):
    """The QP of one MPC step (``build_qp``'s outputs) from the state, the previous
    steer, the estimated longitudinal forces and the reference (arguments as ``step``)."""
    a, b, f0 = linearize(params, x0, u_prev, fx_hat)
    ad, bd, d = discretize(a, b, f0, x0, u_prev, cfg.dt_pred)
    f_mat, h_mat, e_vec = condense(*augment(ad, bd, d), cfg.n_pred, cfg.n_ctrl)
    xa0 = jnp.concatenate([x0, u_prev])
    return build_qp(cfg, w, f_mat, h_mat, e_vec, xa0, ref, u_prev)


def step(cfg: MPCConfig, w: MPCWeights, params: VehicleParams, x0, u_prev, fx_hat, ref,
         warm=None, active=None):
    """One MPC step.

    Args:
      x0: (5,) [vx, v_hat_y, r, phi, Y] current (estimated) state.
      u_prev: (4,) [rad] steer applied in the last period.
      fx_hat: (4,) [N] estimated longitudinal tire forces.
      ref: (2 Np,) [rad, m] stacked reference [phi_1, Y_1, ..., phi_Np, Y_Np] at the
        prediction steps (``dt_pred`` apart).
      warm: previous step's QPResult, shifted by one move (see ``shift``), or None.
      active: optional bool; False skips the ADMM iterations (a problem of a batch that
        no longer matters, e.g. a car that has left the road, then does not hold the
        batch's while loop).
    Returns:
      (u (4,) [rad] new steer command, QPResult, soft_active). ``u`` is differentiable
      with respect to the weights, the state, the forces and the reference (the QP by
      implicit differentiation of its exact solution). A QP that did not converge
      holds ``u_prev`` (the caller counts ``result.status != SOLVED``); ``soft_active``
      says an output bound needed its penalty (the "slack used" count).
    """
    p, q, am, lo, hi, xs, soft = qp_data(cfg, w, params, x0, u_prev, fx_hat, ref)
    maxiter = None if active is None else jnp.where(active, cfg.qp.maxiter, 0)
    res, soft_active = solve(cfg, p, q, am, lo, hi, xs, soft, warm, maxiter)
    u = jnp.where(res.status == qp.SOLVED, u_prev + res.z[:NU], u_prev)
    return u, res, soft_active


def shift(cfg: MPCConfig, res):
    """Warm start for the next step: moves shifted by one, last move repeated as zero
    (with a prediction step longer than the control period the next QP is only one
    control period later: its plan is the same moves less the applied first one)."""
    if cfg.dt_pred > cfg.dt + 1e-12:
        return res._replace(z=res.z.at[:NU].set(0.0))
    moves = res.z.reshape(cfg.n_ctrl, NU)
    moves = jnp.concatenate([moves[1:], jnp.zeros((1, NU), moves.dtype)], 0).reshape(-1)
    return res._replace(z=moves)
