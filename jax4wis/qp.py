"""The QP seam: small dense QPs with hard and soft row bounds, batched with ``jax.vmap``.

    minimise 1/2 z' P z + q' z + sum_soft [w1 d_i + w2/2 d_i^2]
    subject to l_i <= (A z)_i <= u_i for the hard rows,

where d_i is how far a soft row's (A z)_i lies outside [l_i, u_i] (a slack with linear
and quadratic penalty, eliminated in closed form). Everything that touches a QP solver is
in this module. Two methods:

* ``"admm"`` (default): OSQP's ADMM algorithm (Stellato et al. 2020, Alg. 1) written for
  this problem size. The KKT matrix P + sigma I + A' diag(rho) A (n x n, n = 16 for the
  MPC) is inverted once per rho and reused by every iteration, so an iteration is two
  small mat-vecs; rho is fixed (0.1 on the equilibrated problem unless given), or adapts
  by OSQP's rule after the iteration counts in ``phases``. Residuals are checked every
  ``check_every`` iterations. A soft row's z-update is the proximal map of its penalty,
  so soft output bounds need no slack variables (the slack form stalled BoxOSQP, below).
* ``"boxosqp"``: jaxopt's ``BoxOSQP`` (hard rows only), kept for comparison. It is
  several times slower than "admm" and less accurate: its CG solve of the KKT system in
  every iteration, and under vmap its step-size ``cond`` computing both branches, cost
  the time; with tight bounds some MPC QPs never meet its absolute stopping rule
  (tests). jaxopt is unmaintained; the design card's "solved with jaxopt" is kept as
  this option, not as the default (docs/performance.md).

The last ADMM point is polished (OSQP's polishing, repeated as a primal-dual
active-set method): the active set is guessed, the equality-constrained problem solved,
and the result kept only if it passes the KKT checks, which also certifies it when ADMM
itself has not met ``tol``. Its linear solves are correction steps, so it certifies
float32 solutions as well as float64 ones (``_polish``; ``solve_info`` says which
problems it certified). The tests hold the first move within 1e-3 deg of OSQP solved
to 1e-10, in float32 too (docs/performance.md, tests/test_qp_float32.py).

``solve_implicit`` is ``solve`` with a gradient: the solution is differentiated
implicitly through its KKT conditions (``jaxopt.implicit_diff.custom_root``), not
through the iterations; the MPC uses it, so the closed loop is differentiable.

Both work on an equilibrated problem: variables scaled by ``x_scale`` (for the MPC, the
steer-rate limit), the cost by the larger of P's mean diagonal and |q|_inf (as OSQP
does), every row to unit norm. Both first try the unconstrained minimiser (one small
inverse): if it satisfies every row, it is the exact solution (about 80 % of MPC QPs) and
is returned as SOLVED with zero iterations. Under vmap the iterations run until the
slowest problem of the batch has converged (or ``maxiter``); converged problems are
frozen. ``solve_batch`` avoids both costs for a batch: it works only on the constrained
problems, compacted into chunks, and runs ADMM long only for the few that need it
(``solve_compacting`` dispatches to it under vmap). Callers must check ``status``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

SOLVED = 1     # == BoxOSQP.SOLVED
MAX_ITER = 2   # did not converge within maxiter
METHODS = ("admm", "boxosqp")
_FAR = 1e3     # bound standing in for +-inf in BoxOSQP's equilibrated problem
_POLISH_TOL = 1e-5  # primal and dual consistency of a polished point (equilibrated units)


@dataclasses.dataclass(frozen=True)
class QPSettings:
    """How a QP is solved (static: a jit argument by value). Attributes:
      method: "admm" or "boxosqp" (module docstring).
      tol: absolute and relative tolerance on the equilibrated residuals.
      maxiter: iteration cap (a call may lower it per problem with its ``maxiter``).
      feas_tol: row tolerance (equilibrated rows have unit norm) for accepting the
        unconstrained minimiser.
      check_every, rho, phases: ADMM residual-check period, initial step size, and the
        iteration counts after which rho adapts (OSQP's rule).
      rho_soft: initial step size of the stage with soft rows (None: ``rho``).
      polish, polish_rounds: refine the ADMM point on its active set (OSQP's polishing),
        with this many active-set rounds.
      first_iters, chunk, tail_chunk: ``solve_batch``'s short first run and its chunk
        sizes.
      compact: ``solve_implicit`` solves with ``solve_compacting`` (under vmap,
        ``solve_batch``).
    """

    method: str = "admm"
    tol: float = 1e-4
    maxiter: int = 1000
    feas_tol: float = 1e-6
    check_every: int = 10
    rho: float = 0.1
    phases: tuple = ()
    rho_soft: float | None = None
    polish: bool = True
    polish_rounds: int = 2
    first_iters: int = 20
    chunk: int = 256
    tail_chunk: int = 32
    compact: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: one of {METHODS}, got {self.method!r}")
        if not self.tol > 0 or self.maxiter < 0 or self.check_every < 1:
            raise ValueError(f"need tol > 0, maxiter >= 0 and check_every >= 1; got "
                             f"{self.tol}, {self.maxiter}, {self.check_every}")

    def replace(self, **changes) -> "QPSettings":
        return dataclasses.replace(self, **changes)


class QPResult(NamedTuple):
    z: jax.Array          # (n,) primal solution, original scaling
    dual: jax.Array       # (m,) row multipliers (equilibrated scaling)
    status: jax.Array     # int, SOLVED (1) or not
    iterations: jax.Array  # int, ADMM iterations (0: unconstrained solution was exact)
    unconstrained: jax.Array  # bool, the unconstrained minimiser was feasible


class Soft(NamedTuple):
    """Soft rows: ls <= S z <= us penalised by w1 d + w2/2 d^2, d the violation.

    Kept apart from the hard rows so that a hard-row matrix shared by a batch stays
    unbatched under vmap (a mat-mat product instead of one mat-vec per problem).
    """

    S: jax.Array      # (k, n)
    ls: jax.Array     # (k,)
    us: jax.Array     # (k,)
    w1: jax.Array     # (k,) linear penalty per unit of violation
    w2: jax.Array     # (k,) quadratic penalty per unit of violation squared


def spd_inverse(a):
    """Inverse of a small symmetric positive definite matrix by unrolled Gauss-Jordan.

    No pivoting is needed for SPD matrices. Pure element-wise ops: faster under vmap than
    LAPACK's batched calls for 16 x 16 on XLA:CPU, and batched LAPACK calls inside a
    vmapped while loop hung XLA:CPU (jax 0.10.2; docs/performance.md).
    """
    n = a.shape[-1]
    m = jnp.concatenate([a, jnp.eye(n, dtype=a.dtype)], axis=-1)
    for k in range(n):
        piv = m[k] / m[k, k]
        m = (m - jnp.outer(m[:, k], piv)).at[k].set(piv)
    return m[:, n:]


def _unit_rows(A, d):
    Aw = A * d[None, :]
    rn = jnp.maximum(jnp.linalg.norm(Aw, axis=1), 1e-12)
    return Aw / rn[:, None], rn


def _cost_scale(P, q, x_scale):
    """(d, Pw, qw, c): variable scales, the scaled cost and its scale c."""
    n = q.shape[-1]
    d = jnp.ones(n, q.dtype) if x_scale is None else x_scale
    Pw = P * d[:, None] * d[None, :]
    qw = q * d
    return d, Pw, qw, jnp.maximum(jnp.mean(jnp.diag(Pw)), jnp.max(jnp.abs(qw)))


def _equilibrate(P, q, A, l, u, x_scale, soft):
    d, Pw, qw, c = _cost_scale(P, q, x_scale)
    Aw, rn = _unit_rows(A, d)
    eq = (Pw / c, qw / c, Aw, l / rn, u / rn)
    if soft is None:
        return d, eq, None
    Sw, rs = _unit_rows(soft.S, d)
    # a row scaled by 1/rs has its violation scaled by 1/rs; the cost is scaled by 1/c
    return d, eq, Soft(Sw, soft.ls / rs, soft.us / rs, soft.w1 * rs / c, soft.w2 * rs**2 / c)


def _soft_prox(v, sw, rho):
    """Proximal map of the soft-row penalty with step 1/rho."""
    p = jnp.clip(v, sw.ls, sw.us)
    dist = jnp.abs(v - p)
    return p + jnp.sign(v - p) * jnp.maximum(0.0, (rho * dist - sw.w1) / (rho + sw.w2))


class _Rows(NamedTuple):
    """The row operator [A; S] and its z-update, hard block first."""

    A: jax.Array
    l: jax.Array
    u: jax.Array
    soft: Soft | None

    def dot(self, x):
        ax = self.A @ x
        return ax if self.soft is None else jnp.concatenate([ax, self.soft.S @ x])

    def tdot(self, y):
        m = self.l.shape[0]
        out = self.A.T @ y[:m]
        return out if self.soft is None else out + self.soft.S.T @ y[m:]

    def gram(self, rho):
        m = self.l.shape[0]
        g = self.A.T @ (rho[:m, None] * self.A)
        return g if self.soft is None else g + self.soft.S.T @ (rho[m:, None] * self.soft.S)

    def prox(self, v, rho):
        m = self.l.shape[0]
        p = jnp.clip(v[:m], self.l, self.u)
        if self.soft is None:
            return p
        return jnp.concatenate([p, _soft_prox(v[m:], self.soft, rho[m:])])

    @property
    def size(self):
        return self.l.shape[0] + (0 if self.soft is None else self.soft.ls.shape[0])


def _admm(Pw, qw, rows, x0, y0, tol, maxiter, check_every, rho0, phases, sigma=1e-6,
          alpha=1.6):
    n, m = qw.shape[0], rows.size
    eye = jnp.eye(n, dtype=qw.dtype)
    inf = lambda v: jnp.max(jnp.abs(v))  # noqa: E731

    def factor(rho):
        return spd_inverse(Pw + sigma * eye + rows.gram(rho))

    def residuals(x, z, y):
        ax, px, aty = rows.dot(x), Pw @ x, rows.tdot(y)
        rp, rd = inf(ax - z), inf(px + qw + aty)
        sp_ = jnp.maximum(inf(ax), inf(z))
        sd = jnp.maximum(jnp.maximum(inf(px), inf(aty)), inf(qw))
        done = (rp <= tol + tol * sp_) & (rd <= tol + tol * sd)
        # OSQP's rho update: balance the normalised residuals
        ratio = jnp.sqrt((rp / (sp_ + 1e-10)) / (rd / (sd + 1e-10) + 1e-10))
        return done, ratio

    def iterate(_, s):
        x, z, y, rho, kinv = s
        xt = kinv @ (sigma * x - qw + rows.tdot(rho * z - y))
        zt = rows.dot(xt)
        x = alpha * xt + (1.0 - alpha) * x
        zr = alpha * zt + (1.0 - alpha) * z
        zn = rows.prox(zr + y / rho, rho)
        y = y + rho * (zr - zn)
        return x, zn, y, rho, kinv

    rho = jnp.full(m, rho0, qw.dtype)
    s = (x0, rows.prox(rows.dot(x0), rho), y0, rho, factor(rho))
    done = residuals(*s[:3])[0]
    it = jnp.asarray(0)
    # rho adapts after fixed iteration counts only: under vmap, a data-dependent
    # refactorisation would be computed for every problem at every check
    for k in phases:
        s1 = jax.lax.fori_loop(0, k, iterate, s)
        done1, ratio = residuals(*s1[:3])
        rho1 = jnp.clip(s1[3] * ratio, 1e-6, 1e6)
        s1 = s1[:3] + (rho1, factor(rho1))
        s = jax.tree.map(lambda a, b: jnp.where(done, a, b), s, s1)  # done ones stay
        done, it = done | done1, it + k

    def cond(c):
        return ~c[0] & (c[1] < maxiter)

    def body(c):
        _, i, s = c
        s = jax.lax.fori_loop(0, check_every, iterate, s)
        return residuals(*s[:3])[0], i + check_every, s

    done, it, (x, z, y, _, _) = jax.lax.while_loop(cond, body, (done, it, s))
    return x, z, y, done, it


def _polish(Pw, qw, rows, x, z, y, tol, rounds=2, rho_p=1e3, delta=1e-7, n_refine=4):
    """Active-set refinement of a converged ADMM iterate (OSQP's polishing, repeated as
    a primal-dual active-set method). Each round guesses the active set from (x, y) (a
    hard row is active where y + (A x - b) points outside, a soft row is penalised
    where its value lies outside), solves that equality-constrained problem by a few
    augmented-Lagrangian steps, and takes the result as the next guess. The final point
    is accepted only if it is primal and dual consistent and the steps have converged.
    Returns (x, y, accepted).

    Written for float32 (the closed loop's dtype): each step corrects x by K^-1 times
    the gradient of the true Lagrangian (iterative refinement), so that the rounding of
    the explicit inverse K^-1 (K = P + soft penalties + rho_p A_act' A_act, condition
    about 1e6 with an active soft row) slows the steps but does not move their fixed
    point; rho_p = 1e3 keeps K^-1 accurate enough in float32 for the steps to contract
    fast (with 1e4 an accepted first move of a tuned-weight QP was 4e-2 deg off). Solving
    K x = rhs directly instead (as before) failed the checks for 43 of 148 constrained
    loop QPs in float32 and accepted first moves up to 3.6e-3 deg off (bench/mpc.py)."""
    m = rows.l.shape[0]
    n = qw.shape[0]
    eye = jnp.eye(n, dtype=qw.dtype)
    A, sw = rows.A, rows.soft
    lo_f = jnp.where(jnp.isfinite(rows.l), rows.l, -1e30)
    hi_f = jnp.where(jnp.isfinite(rows.u), rows.u, 1e30)
    sx0 = jnp.zeros(0, qw.dtype) if sw is None else z[m:]

    def round_(_, c):
        yh, ax, xp, sx, acc, x_acc, y_acc = c
        upper = yh + (ax - hi_f) > 0
        lower = (yh + (ax - lo_f) < 0) & ~upper
        act = (lower | upper).astype(qw.dtype)
        b = jnp.where(lower, lo_f, jnp.where(upper, hi_f, 0.0))
        p2 = Pw
        if sw is not None:
            out_lo, out_hi = sx < sw.ls, sx > sw.us
            o = (out_lo | out_hi).astype(qw.dtype)
            bo = jnp.where(out_lo, sw.ls, jnp.where(out_hi, sw.us, 0.0))
            sg = jnp.where(out_lo, -1.0, 1.0)
            p2 = Pw + sw.S.T @ ((o * sw.w2)[:, None] * sw.S)
        kinv = spd_inverse(p2 + delta * eye + rho_p * A.T @ (act[:, None] * A))
        yh = yh * act
        for _ in range(n_refine):
            # augmented-Lagrangian step in correction form: x -= K^-1 grad, with the
            # gradient of the true Lagrangian (soft rows' penalty slope from their own
            # violation, not expanded), so the fixed point is the exact KKT point of
            # the active set whatever K^-1's rounding: only the rate depends on it
            grad = Pw @ xp + qw + A.T @ yh + rho_p * A.T @ (act * (A @ xp - b))
            if sw is not None:
                grad = grad + sw.S.T @ (o * (sg * sw.w1 + sw.w2 * (sw.S @ xp - bo)))
            dx = kinv @ grad
            xp = xp - dx
            yh = yh + rho_p * act * (A @ xp - b)
        ax = A @ xp
        # the last correction is small: the refinement has converged (a gradient test
        # would not do in float32: a soft row's penalty slope w2 (S x - bo) carries the
        # rounding of S x times w2, but K^-1 scales that back down)
        ok = jnp.max(jnp.abs(dx)) <= tol
        ok &= jnp.all(act * jnp.abs(ax - b) <= tol)
        ok &= jnp.all((ax >= rows.l - tol) & (ax <= rows.u + tol))
        ok &= jnp.all(jnp.where(lower, yh <= tol, True) & jnp.where(upper, yh >= -tol, True))
        y_new = yh
        if sw is not None:
            sx = sw.S @ xp
            inside = (sx >= sw.ls - tol) & (sx <= sw.us + tol)
            ok &= jnp.all(jnp.where(o > 0, sg * (sx - bo) >= -tol, inside))
            y_new = jnp.concatenate([yh, o * (sg * sw.w1 + sw.w2 * (sx - bo))])
        # the first consistent round is kept (a later one may cycle away from it)
        x_acc = jnp.where(acc, x_acc, xp)
        y_acc = jnp.where(acc, y_acc, y_new)
        return yh, ax, xp, sx, acc | ok, x_acc, y_acc

    # the rounds are a loop, not unrolled: the round (an inverse and the refinement
    # steps) then appears once in the compiled program. The flag starts False but made
    # from x, so that under vmap it is batched from the start (the loop's batching rule
    # then settles in one pass over the round instead of two)
    init = (y[:m], z[:m], x, sx0, (x[0] != x[0]) & False, x, y)
    _, _, _, _, acc, x_acc, y_acc = jax.lax.fori_loop(0, rounds, round_, init)
    return x_acc, y_acc, acc


def _boxosqp(Pw, qw, Aw, lw, uw, w0, y0, tol, maxiter):
    from jaxopt import BoxOSQP

    # "cg" is faster than "lu" under vmap for these 16-variable QPs (docs/performance.md)
    solver = BoxOSQP(tol=tol, maxiter=maxiter, eq_qp_solve="cg",
                     check_primal_dual_infeasability=False, jit=True)
    lw, uw = jnp.maximum(lw, -_FAR), jnp.minimum(uw, _FAR)  # its residuals misbehave with inf
    init = solver.init_params(w0, (Pw, qw), Aw, (lw, uw))
    init = init._replace(primal=(w0, jnp.clip(Aw @ w0, lw, uw)), dual_eq=y0)
    sol, state = solver.run(init, params_obj=(Pw, qw), params_eq=Aw, params_ineq=(lw, uw))
    return sol.primal[0], sol.dual_eq, state.status, state.iter_num


def solve(P, q, A, l, u, x_scale=None, warm=None, soft=None, settings=QPSettings(),
          maxiter=None):
    """Solve one dense QP (vmap for a batch).

    Args:
      P: (n, n) symmetric positive definite cost Hessian.
      q: (n,) linear cost.
      A: (m, n) hard rows; l, u: (m,) bounds (+-inf allowed). An A shared by a batch
        (unbatched under vmap) is cheaper.
      x_scale: (n,) typical magnitude of each variable (equilibration); default 1.
      warm: optional QPResult of a neighbouring problem (its z and dual are reused).
      soft: optional ``Soft`` rows ("admm" only). The problem is then solved in two
        stages, hard rows only and then all rows warm-started from that solution
        (``iterations`` counts both).
      settings: QPSettings.
      maxiter: optional iteration cap of this problem (may be traced, e.g. 0 for a
        problem that needs no work); default ``settings.maxiter``.
    Returns:
      QPResult.
    """
    return solve_info(P, q, A, l, u, x_scale, warm, soft, settings, maxiter)[0]


def solve_info(P, q, A, l, u, x_scale=None, warm=None, soft=None, settings=QPSettings(),
               maxiter=None):
    """``solve``, and whether its result is a polished point: (QPResult, polished).

    ``polished`` (bool) says the last stage's polishing passed its KKT checks (the
    result is then that point, not the ADMM iterate); False for a problem the
    unconstrained minimiser solves, and for method "boxosqp". For diagnostics (the
    share of polished problems, bench/mpc.py and the tests)."""
    st = settings
    maxiter = st.maxiter if maxiter is None else maxiter
    if soft is not None and st.method != "admm":
        raise ValueError("soft rows need method='admm'")
    pr = _prepare(P, q, A, l, u, x_scale, warm, soft, st.feas_tol)
    rho, rho_soft = st.rho, st.rho_soft
    if st.method == "admm":
        def stage(rows, w0, y0, exact, rho_):
            w, dual, done, iters, good = _stage(pr.Pw, pr.qw, rows, w0, y0, st.tol, maxiter,
                                                st.check_every, rho_, st.phases, st.polish,
                                                st.polish_rounds)
            return _or_exact(pr, exact, w, dual, done, iters) + (good & ~exact,)

        # hard rows first (their matrix may be shared by a batch); then, where there are
        # soft rows, all rows warm-started from that solution: a problem whose soft rows
        # hold there starts at its fixed point and does no iterations
        w, dual, done, iters, polished = stage(pr.rows_h, pr.w0, pr.y0, pr.ok_h, rho)
        if pr.sw is not None:
            w, dual, done, it2, polished = stage(pr.rows, w, _soft_dual(pr, dual), pr.ok,
                                                 rho if rho_soft is None else rho_soft)
            iters = iters + it2
        status = jnp.where(done, SOLVED, MAX_ITER)
    else:
        Pw, qw, Aw, lw, uw = pr.Pw, pr.qw, pr.rows_h.A, pr.rows_h.l, pr.rows_h.u

        def run(_):
            return _boxosqp(Pw, qw, Aw, lw, uw, pr.w0, pr.y0, st.tol, maxiter)

        def exact(_):
            return pr.w_unc, jnp.zeros_like(lw), jnp.asarray(SOLVED), jnp.asarray(0)

        w, dual, status, iters = jax.lax.cond(pr.ok, exact, run, None)
        polished = jnp.zeros_like(pr.ok)
    return _result(pr, w, dual, status, iters), polished


class _Prepared(NamedTuple):
    """One equilibrated problem, its unconstrained minimiser and the ADMM start."""

    d: jax.Array
    Pw: jax.Array
    qw: jax.Array
    rows_h: _Rows      # hard rows
    rows: _Rows        # hard and soft rows (== rows_h without soft rows)
    sw: Soft | None
    w_unc: jax.Array
    ok_h: jax.Array    # the unconstrained minimiser satisfies the hard rows
    ok: jax.Array      # ... and the soft rows: it is the solution
    w0: jax.Array
    y0: jax.Array


def _prepare(P, q, A, l, u, x_scale, warm, soft, feas_tol):
    d, (Pw, qw, Aw, lw, uw), sw = _equilibrate(P, q, A, l, u, x_scale, soft)
    m_h = lw.shape[0]
    w_unc = spd_inverse(Pw) @ -qw
    aw = Aw @ w_unc
    ok_h = jnp.all((aw >= lw - feas_tol) & (aw <= uw + feas_tol))
    ok = ok_h
    if sw is not None:
        sx = sw.S @ w_unc
        ok &= jnp.all((sx >= sw.ls - feas_tol) & (sx <= sw.us + feas_tol))
    if warm is None:
        w0, y0 = w_unc, jnp.zeros(m_h, q.dtype)
    else:
        w0, y0 = warm.z / d, warm.dual[:m_h]
    # an exact unconstrained minimiser starts the iterations at their fixed point
    w0 = jnp.where(ok_h, w_unc, w0)
    y0 = jnp.where(ok_h, 0.0, y0)
    rows_h = _Rows(Aw, lw, uw, None)
    rows = rows_h if sw is None else _Rows(Aw, lw, uw, sw)
    return _Prepared(d, Pw, qw, rows_h, rows, sw, w_unc, ok_h, ok, w0, y0)


def _stage(Pw, qw, rows, w0, y0, tol, maxiter, check_every, rho, phases, polish,
           polish_rounds):
    """ADMM from (w0, y0), then polishing: (w, dual, done, iterations, polished)."""
    w, z, dual, done, iters = _admm(Pw, qw, rows, w0, y0, tol, maxiter, check_every, rho,
                                    phases)
    good = jnp.zeros_like(done)
    if polish:
        wp, yp, good = _polish(Pw, qw, rows, w, z, dual, _POLISH_TOL, rounds=polish_rounds)
        # a polished point that passes the KKT checks is a solution whether or not the
        # ADMM residuals reached tol (ADMM then only supplied the active set)
        w, dual = jnp.where(good, wp, w), jnp.where(good, yp, dual)
        done = done | good
    return w, dual, done, iters, good


def _or_exact(pr, exact, w, dual, done, iters):
    """A stage's result, or the unconstrained minimiser where that is exact."""
    return (jnp.where(exact, pr.w_unc, w), jnp.where(exact, 0.0, dual), exact | done,
            jnp.where(exact, 0, iters))


def _soft_dual(pr, dual):
    return jnp.concatenate([dual, jnp.zeros_like(pr.sw.ls)])


def _result(pr, w, dual, status, iters):
    return QPResult(z=w * pr.d, dual=dual, status=jnp.asarray(status).astype(jnp.int32),
                    iterations=jnp.asarray(iters).astype(jnp.int32), unconstrained=pr.ok)


# --- batched entry point with compaction -------------------------------------------
#
# Under vmap a while loop runs every problem until the slowest of the batch is done, and
# everything is computed for the problems the unconstrained minimiser already solves.
# ``solve_batch`` instead sorts the problems that still need work to the front and works
# on them a chunk at a time, in a loop that stops when none is left: first a short ADMM
# run and polishing for every constrained problem (polishing certifies most of them),
# then the full ADMM run for the few left, in smaller chunks.


def _compacted(fn, need, data, init, chunk):
    """``init`` with the rows where ``need`` replaced by ``vmap(fn)`` of ``data``'s rows,
    computed ``chunk`` rows at a time, needing rows first, until none is left. ``data``
    and ``init`` are pytrees of (B, ...) arrays; fn maps one row of data to one of init."""
    b = need.shape[0]
    chunk = max(1, min(chunk, b))
    n_chunks = -(-b // chunk)
    order = jnp.argsort(~need, stable=True)
    # rows that do not need work (and the padding) scatter to index b: dropped
    idx = jnp.where(need[order], order, b)
    idx = jnp.concatenate([idx, jnp.full(n_chunks * chunk - b, b, idx.dtype)])
    count = jnp.sum(need)
    vfn = jax.vmap(fn)

    def body(c):
        k, out = c
        ix = jax.lax.dynamic_slice_in_dim(idx, k * chunk, chunk)
        rows = jax.tree.map(lambda v: jnp.take(v, ix, axis=0, mode="clip"), data)
        res = vfn(rows)
        out = jax.tree.map(lambda o, r: o.at[ix].set(r, mode="drop"), out, res)
        return k + 1, out

    return jax.lax.while_loop(lambda c: c[0] * chunk < count, body, (0, init))[1]


def solve_batch(P, q, A, l, u, x_scale=None, warm=None, soft=None, settings=QPSettings(),
                maxiter=None):
    """``solve`` (method "admm") for a batch, with the constrained problems compacted.

    Same problem and result as ``vmap(solve)``, but the batch axis is explicit: every
    argument has a leading batch axis B except ``A``, which may be (m, n), shared by the
    batch, or (B, m, n), and ``x_scale``, which may be (n,); ``maxiter`` may be (B,).
    Each stage (hard rows; then all rows, with soft ones) runs

    1. on the problems whose unconstrained minimiser is not the solution, ``chunk`` at
       a time: at most ``first_iters`` ADMM iterations and polishing;
    2. on those still unsolved, ``tail_chunk`` at a time: ADMM up to ``maxiter`` from
       there, and polishing.

    So the work is that of the constrained problems, and the long ADMM runs are those of
    the few that need them (a vmapped while loop runs its whole batch until the slowest
    member has converged). A problem solved by polishing in step 1 is certified by the
    same KKT checks as in ``solve``; its iterate may differ from ``vmap(solve)``'s within
    ``tol``. A problem with ``maxiter`` 0 gets no work (SOLVED only where the
    unconstrained minimiser is exact). Faster than ``vmap(solve)`` on MPC batches at the
    same accuracy (docs/performance.md). Not differentiable itself:
    ``solve_implicit(..., compact=True)`` is, and uses it under vmap.
    """
    st = settings
    if st.method != "admm":
        raise ValueError("solve_batch: method 'admm' only")
    tol, check_every, phases, polish, polish_rounds = (
        st.tol, st.check_every, st.phases, st.polish, st.polish_rounds)
    first_iters, chunk, tail_chunk = st.first_iters, st.chunk, st.tail_chunk
    rho, rho_soft = st.rho, st.rho_soft
    b = q.shape[0]
    n = q.shape[-1]
    a_axis = None if A.ndim == 2 else 0
    xs = None if x_scale is None else jnp.broadcast_to(x_scale, (b, n))
    maxiter = jnp.broadcast_to(jnp.asarray(st.maxiter if maxiter is None else maxiter), (b,))
    pr = jax.vmap(_prepare, in_axes=(0, 0, a_axis, 0, 0, 0, 0, 0, None))(
        P, q, A, l, u, xs, warm, soft, st.feas_tol)
    Ah = pr.rows_h.A if a_axis == 0 else pr.rows_h.A[0]
    if a_axis is None:  # equilibrated rows of a shared A are equal: keep one copy
        pr = pr._replace(rows_h=pr.rows_h._replace(A=None),
                         rows=pr.rows._replace(A=None))

    def rows_of(r, soft_rows):
        a = Ah if r.rows_h.A is None else r.rows_h.A
        src = r.rows if soft_rows else r.rows_h
        return _Rows(a, src.l, src.u, src.soft)

    def run_stage(w0, y0, exact, rho_, soft_rows):
        def first(r):
            pr_i, w0_i, y0_i, mi = r
            return _stage(pr_i.Pw, pr_i.qw, rows_of(pr_i, soft_rows), w0_i, y0_i, tol,
                          jnp.minimum(mi, first_iters), check_every, rho_, phases, polish,
                          polish_rounds)[:4]

        def rest(r):
            pr_i, w0_i, y0_i, mi, it0 = r
            w, dual, done, it, _ = _stage(pr_i.Pw, pr_i.qw, rows_of(pr_i, soft_rows), w0_i,
                                          y0_i, tol, mi - it0, check_every, rho_, (), polish,
                                          polish_rounds)
            return w, dual, done, it + it0

        need = ~exact & (maxiter > 0)  # a problem allowed no iterations gets no work
        init = (w0, y0, exact, jnp.zeros(b, jnp.int32))
        out = _compacted(first, need, (pr, w0, y0, maxiter), init, chunk)
        need = need & ~out[2] & (out[3] < maxiter)
        out = _compacted(rest, need, (pr, out[0], out[1], maxiter, out[3]), out, tail_chunk)
        return jax.vmap(_or_exact)(pr._replace(rows_h=None, rows=None), exact, *out)

    w, dual, done, iters = run_stage(pr.w0, pr.y0, pr.ok_h, rho, False)
    if pr.sw is not None:
        y_s = jnp.concatenate([dual, jnp.zeros_like(pr.sw.ls)], axis=1)
        w, dual, done, it2 = run_stage(w, y_s, pr.ok, rho if rho_soft is None else rho_soft,
                                       True)
        iters = iters + it2
    return jax.vmap(_result)(pr._replace(rows_h=None, rows=None), w, dual,
                             jnp.where(done, SOLVED, MAX_ITER), iters)


def solve_compacting(P, q, A, l, u, x_scale=None, warm=None, soft=None,
                     settings=QPSettings(), maxiter=None):
    """``solve`` (method "admm") for one problem; under ``jax.vmap``, ``solve_batch``
    (``jax.custom_batching.custom_vmap``), so code written for one problem (the MPC
    step) and vmapped over scenarios gets the compacted batch."""
    if settings.method != "admm":
        raise ValueError("solve_compacting: method 'admm' only")
    maxiter = settings.maxiter if maxiter is None else maxiter

    @jax.custom_batching.custom_vmap
    def f(P, q, A, l, u, x_scale, warm, soft, maxiter):
        return solve(P, q, A, l, u, x_scale=x_scale, warm=warm, soft=soft, settings=settings,
                     maxiter=maxiter)

    @f.def_vmap
    def rule(axis_size, in_batched, P, q, A, l, u, x_scale, warm, soft, maxiter):
        def full(v, batched):
            return v if batched else jnp.broadcast_to(v, (axis_size,) + v.shape)

        args = (P, q, l, u, x_scale, warm, soft, maxiter)
        flags = tuple(in_batched[i] for i in (0, 1, 3, 4, 5, 6, 7, 8))
        P, q, l, u, x_scale, warm, soft, maxiter = jax.tree.map(full, args, flags)
        res = solve_batch(P, q, A, l, u, x_scale=x_scale, warm=warm, soft=soft,
                          settings=settings, maxiter=maxiter)
        return res, jax.tree.map(lambda _: True, res)

    return f(P, q, A, l, u, x_scale, warm, soft, jnp.asarray(maxiter))


# --- implicit differentiation -------------------------------------------------------
#
# The ADMM iterations (a while loop) are not differentiated. The solution z* of the QP
# is a function of its data defined by the KKT conditions, written as a root
# F(z, lam; data) = 0 in the original (unscaled) variables:
#
#     F1 = P z + q + A' lam + S' g(S z)           stationarity (g: the soft penalty's slope)
#     F2 = A z - clip(A z + k lam, l, u)          complementarity of the box rows, k > 0
#
# F2 says lam = 0 on an inactive row (A z strictly inside) and A z = bound on an active
# one; its Jacobian is that of the equality-constrained QP on the active set.
# ``jaxopt.implicit_diff.custom_root`` turns this into a VJP: one linear solve with the
# transposed Jacobian (a (n + m) square matrix, materialised and LU-solved: n = 16,
# m = 32 for the MPC). The dual block gets a tiny negative ridge so that a degenerate
# active set (two active rows that coincide, e.g. the first move at both its rate and
# its magnitude bound) still has a (regularised) derivative instead of a NaN.


def _kkt_residual(sol, P, q, A, l, u, kappa, soft, x_scale, lam_scale, maxiter):
    del x_scale, lam_scale, maxiter  # the forward solver's, not the conditions'
    z, lam = sol
    g = P @ z + q + A.T @ lam
    if soft is not None:
        v = soft.S @ z
        viol = v - jnp.clip(v, soft.ls, soft.us)
        g = g + soft.S.T @ (soft.w1 * jnp.sign(viol) + soft.w2 * viol)
    az = A @ z
    return g, az - jnp.clip(az + kappa * lam, l, u)


def _ridge_lu(matvec, b):
    """Solve ``matvec(x) = b`` (b = (z part, dual part)) densely, with a ridge on the
    dual block's diagonal (see above) of sqrt(machine eps) in each row's own units:
    r_i = sqrt(eps) |A_i|^2 / c, with |A_i| read off the stationarity rows' column of
    row i and c the mean of the cost block's diagonal, so that the bias it puts on the
    gradient stays about sqrt(eps) relative whatever the units of the QP."""
    bz, bl = b
    n, m = bz.shape[0], bl.shape[0]
    flat = lambda t: jnp.concatenate([t[0], t[1]])  # noqa: E731
    eye = jnp.eye(n + m, dtype=bz.dtype)
    # matvec is the transposed Jacobian's product: cols[i] = M' e_i, so cols = M
    cols = jax.vmap(lambda e: flat(matvec((e[:n], e[n:]))))(eye)
    mat = cols.T
    c = jnp.maximum(jnp.mean(jnp.abs(jnp.diag(mat)[:n])), jnp.finfo(bz.dtype).tiny)
    rn2 = jnp.sum(mat[n:, :n] ** 2, axis=1) + jnp.sum(mat[:n, n:] ** 2, axis=0)
    ridge = jnp.sqrt(jnp.finfo(bz.dtype).eps) * jnp.maximum(rn2, 1e-30) / c
    mat = mat - jnp.diag(jnp.concatenate([jnp.zeros(n, bz.dtype), ridge]))
    x = jnp.linalg.solve(mat, flat(b))
    return x[:n], x[n:]


def solve_implicit(P, q, A, l, u, x_scale=None, warm=None, soft=None, settings=QPSettings(),
                   maxiter=None):
    """``solve``, differentiable: the returned ``z`` has gradients with respect to P, q,
    A, l, u and the soft rows' data by implicit differentiation of the KKT conditions
    (the block comment above); ``dual`` and the rest carry none. Same arguments and
    result as ``solve``. Where a QP did not converge its gradient is that of the
    returned point's active set, i.e. meaningless: callers that hold a previous input
    on ``status != SOLVED`` (``mpc.step``) take no gradient from it. A soft row with a
    linear penalty (w1 > 0) held exactly at its bound is differentiated as if free
    (its subgradient is not part of the conditions): the MPC's soft rows have w1 = 0.
    ``settings.compact``: solve with ``solve_compacting`` (under vmap, ``solve_batch``);
    the gradient is the same implicit one.
    """
    from jaxopt.implicit_diff import custom_root

    # the equilibration's cost and row scales, without gradient: they only set the units
    # of the dual and of kappa
    sg = jax.lax.stop_gradient
    xs, _, _, c = _cost_scale(sg(P), sg(q), x_scale)
    _, rn = _unit_rows(sg(A), xs)
    kappa = rn * rn / c   # A z + kappa lam = rn (A_w w + y_w): the solver's own criterion
    lam_scale = c / rn    # equilibrated dual -> original units

    def forward(init, P, q, A, l, u, kappa, soft, x_scale, lam_scale, maxiter):
        res = (solve_compacting if settings.compact else solve)(
            P, q, A, l, u, x_scale=x_scale, warm=init, soft=soft, settings=settings,
            maxiter=maxiter)
        lam = lam_scale * res.dual[:l.shape[0]]
        return (res.z, lam), res

    f = custom_root(_kkt_residual, has_aux=True, solve=_ridge_lu)(forward)
    maxiter = settings.maxiter if maxiter is None else maxiter
    (z, _), res = f(warm, P, q, A, l, u, kappa, soft, xs, lam_scale, maxiter)
    return res._replace(z=z)
