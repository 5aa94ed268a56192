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

* The cost is scaled by the larger of P's mean diagonal and |q|_inf (as OSQP does):
  with P's diagonal alone, a large q left the absolute dual residual at float32
  rounding level and half of the constrained MPC QPs never reported SOLVED although
  their iterate was within 1e-6 deg of OSQP's.
* tol 1e-5 on the equilibrated problem keeps the first move within 6e-4 deg of OSQP's
  on 1024 sampled MPC QPs (1e-4 left up to 8e-3 deg).
* Measured: slack rows for soft output bounds (one slack shared by 30 rows) stall
  BoxOSQP (no convergence in 4000 iterations, float32 or float64), so the MPC keeps
  only the u and du rows here and handles soft outputs by penalties (``mpc.solve_soft``).
Callers must check ``status``.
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


def solve(P, q, A, l, u, x_scale=None, warm=None, tol=1e-5, maxiter=4000, feas_tol=1e-6):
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
    Returns:
      QPResult.
    """
    n = q.shape[-1]
    d = jnp.ones(n, q.dtype) if x_scale is None else x_scale
    # z = d * w: cost in w, then scale the cost and the rows
    Pw = P * d[:, None] * d[None, :]
    qw = q * d
    # cost scaling as OSQP's: by the larger of the curvature and the linear term, so the
    # absolute dual residual is not dominated by float32 rounding of a large q
    c = jnp.maximum(jnp.mean(jnp.diag(Pw)), jnp.max(jnp.abs(qw)))
    Pw, qw = Pw / c, qw / c
    Aw = A * d[None, :]
    rn = jnp.maximum(jnp.linalg.norm(Aw, axis=1), 1e-12)
    # one-sided rows: a finite far bound (BoxOSQP's residuals misbehave with inf)
    Aw, lw, uw = Aw / rn[:, None], jnp.maximum(l / rn, -_FAR), jnp.minimum(u / rn, _FAR)

    w_unc = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(Pw), -qw)
    ok = _feasible(Aw, lw, uw, w_unc, feas_tol)

    def admm(_):
        # "cg" measured 3.3x faster than "lu" under vmap for these 16-variable QPs (LAPACK
        # calls on tiny batched matrices are slow on CPU) at the same accuracy
        solver = BoxOSQP(tol=tol, maxiter=maxiter, eq_qp_solve="cg",
                         check_primal_dual_infeasability=False, jit=True)
        if warm is None:
            w0, y0 = w_unc, jnp.zeros(A.shape[0], q.dtype)
        else:
            w0, y0 = warm.z / d, warm.dual
        init = solver.init_params(w0, (Pw, qw), Aw, (lw, uw))
        init = init._replace(primal=(w0, jnp.clip(Aw @ w0, lw, uw)), dual_eq=y0)
        sol, state = solver.run(init, params_obj=(Pw, qw), params_eq=Aw, params_ineq=(lw, uw))
        return sol.primal[0], sol.dual_eq, state.status, state.iter_num

    def exact(_):
        return w_unc, jnp.zeros(A.shape[0], q.dtype), jnp.asarray(SOLVED), jnp.asarray(0)

    # one problem: ADMM only when needed; under vmap this becomes a select of both
    w, dual, status, iters = jax.lax.cond(ok, exact, admm, None)
    return QPResult(z=w * d, dual=dual, status=status.astype(jnp.int32),
                    iterations=iters.astype(jnp.int32), unconstrained=ok)
