"""The QP seam: dense box-constrained QPs solved with jaxopt's BoxOSQP.

    minimise 1/2 z' P z + q' z   subject to   l <= A z <= u

jaxopt is no longer maintained; everything that touches it is in this module, so a
swap of solver touches only this file. Measured pitfalls (DESIGN.md section 8) and
what is done about them:

* BoxOSQP's stopping rule is absolute and it does no internal scaling, so the
  problem is equilibrated first: variables scaled by ``x_scale`` (for the MPC, the
  steer-rate limit), the cost by its mean diagonal, every constraint row to unit norm.
* ``implicit_diff=False`` with ``unroll="auto"`` runs all ``maxiter`` iterations; we
  keep implicit differentiation (needed for gradients through the MPC anyway).
* Most MPC QPs have no active constraint. The unconstrained minimiser (one Cholesky
  solve) is computed first; if it satisfies every constraint it is the exact
  solution and is returned as SOLVED with zero iterations. Otherwise BoxOSQP runs,
  warm-started from the previous solution when one is given.

Open problem (work in progress, see the closed-loop issue): on MPC QPs whose bounds
are active (e.g. with ``mpc.TUNED`` weights, where the steer-rate bound binds), BoxOSQP
with the soft-output rows does not reach its tolerance in 4000 iterations, in float32
or float64, though its iterate is often within 1e-5 deg of OSQP's; the same QPs
without the output rows converge in 100-300 iterations. Callers must check ``status``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxopt import BoxOSQP

SOLVED = 1  # == BoxOSQP.SOLVED
_FAR = 1e3  # bound standing in for +-inf in the equilibrated problem


class QPResult(NamedTuple):
    z: jax.Array          # (n,) primal solution, original scaling
    dual: jax.Array       # (m,) dual of the row constraints (equilibrated scaling)
    status: jax.Array     # int, SOLVED (1) or not
    iterations: jax.Array  # int, ADMM iterations (0: unconstrained solution was feasible)
    unconstrained: jax.Array  # bool, the unconstrained minimiser was feasible


def _feasible(A, l, u, z, tol):
    az = A @ z
    return jnp.all((az >= l - tol) & (az <= u + tol))


def solve(P, q, A, l, u, x_scale=None, warm=None, tol=1e-4, maxiter=4000, feas_tol=1e-6,
          zero_free=None):
    """Solve one dense QP (vmap for a batch).

    Args:
      P: (n, n) symmetric positive definite cost Hessian.
      q: (n,) linear cost.
      A: (m, n) constraint matrix; l, u: (m,) bounds (+-inf allowed).
      x_scale: (n,) typical magnitude of each variable (equilibration); default 1.
      warm: optional QPResult of a neighbouring problem (its z and dual are reused).
      tol: BoxOSQP absolute tolerance on the equilibrated problem.
      maxiter: iteration cap.
      feas_tol: constraint tolerance (equilibrated rows have unit norm) for accepting
        the unconstrained minimiser.
      zero_free: optional (n,) bool: variables held at 0 in the unconstrained
        minimiser (e.g. penalised slacks, whose optimum is 0 when no bound is active).
    Returns:
      QPResult.
    """
    n = q.shape[-1]
    d = jnp.ones(n, q.dtype) if x_scale is None else x_scale
    # z = d * w: cost in w, then scale the cost and the rows
    Pw = P * d[:, None] * d[None, :]
    qw = q * d
    c = jnp.mean(jnp.diag(Pw))
    Pw, qw = Pw / c, qw / c
    Aw = A * d[None, :]
    rn = jnp.maximum(jnp.linalg.norm(Aw, axis=1), 1e-12)
    # one-sided rows: a finite far bound (BoxOSQP's residuals misbehave with inf)
    Aw, lw, uw = Aw / rn[:, None], jnp.maximum(l / rn, -_FAR), jnp.minimum(u / rn, _FAR)

    keep = jnp.ones(n, q.dtype) if zero_free is None else 1.0 - zero_free.astype(q.dtype)
    p_f = Pw * keep[:, None] * keep[None, :] + jnp.diag(1.0 - keep)
    w_unc = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(p_f), -qw * keep)
    ok = _feasible(Aw, lw, uw, w_unc, feas_tol)

    solver = BoxOSQP(tol=tol, maxiter=maxiter, eq_qp_solve="lu",
                     check_primal_dual_infeasability=False, jit=True)
    if warm is None:
        w0 = w_unc
        y0 = jnp.zeros(A.shape[0], q.dtype)
    else:
        w0 = warm.z / d
        y0 = warm.dual
    init = solver.init_params(w0, (Pw, qw), Aw, (lw, uw))
    init = init._replace(primal=(w0, jnp.clip(Aw @ w0, lw, uw)), dual_eq=y0)
    sol, state = solver.run(init, params_obj=(Pw, qw), params_eq=Aw, params_ineq=(lw, uw))
    w_osqp = sol.primal[0]
    w = jnp.where(ok, w_unc, w_osqp)
    status = jnp.where(ok, SOLVED, state.status)
    iters = jnp.where(ok, 0, state.iter_num)
    dual = jnp.where(ok, jnp.zeros_like(sol.dual_eq), sol.dual_eq)
    return QPResult(z=w * d, dual=dual, status=status, iterations=iters, unconstrained=ok)
