"""OSQP (C, float64) as the reference for ``jax4wis.qp``: the QP with soft rows written
with explicit slack variables, and one OSQP solve. For the tests and ``bench/mpc.py``;
needs the ``osqp`` and ``scipy`` packages (the ``test`` and ``bench-mpc`` extras), which
the library itself never imports.

The soft-row problem of ``qp.solve`` (a violation d of ls <= S z <= us costs
w1 d + w2/2 d^2) is the same problem as

    min 1/2 z'Pz + q'z + w1's + 1/2 s' diag(w2) s
    s.t. l <= A z <= u,  S z - s <= us,  S z + s >= ls,  s >= 0

over x = [z, s]: at a solution s is the violation.
"""

from __future__ import annotations

import numpy as np


def slack_form(P, q, A, lo, hi, S, ls, us, w1, w2):
    """(H, f, G, gl, gu) of the slack problem above, float64; the bound s >= 0 is the
    last k rows of G."""
    P, q, A, lo, hi, S, ls, us, w1, w2 = (np.asarray(v, np.float64) for v in
                                          (P, q, A, lo, hi, S, ls, us, w1, w2))
    n, m, k = q.shape[0], lo.shape[0], ls.shape[0]
    h = np.zeros((n + k, n + k))
    h[:n, :n] = 0.5 * (P + P.T)
    h[n:, n:] = np.diag(w2)
    f = np.concatenate([q, w1])
    eye = np.eye(k)
    g = np.vstack([np.hstack([A, np.zeros((m, k))]), np.hstack([S, -eye]),
                   np.hstack([S, eye]), np.hstack([np.zeros((k, n)), eye])])
    inf = np.full(k, np.inf)
    return (h, f, g, np.concatenate([lo, -inf, ls, np.zeros(k)]),
            np.concatenate([hi, us, inf, inf]))


def osqp_solve(P, q, A, lo, hi, eps=1e-10, polish=True):
    """OSQP's result (``.x``, ``.info.status``) for l <= A x <= u (infinite bounds
    allowed), at tolerance ``eps`` absolute and relative."""
    import osqp
    import scipy.sparse as sp

    m = osqp.OSQP()
    m.setup(sp.csc_matrix(np.triu(np.asarray(P, np.float64))), np.asarray(q, np.float64),
            sp.csc_matrix(np.asarray(A, np.float64)),
            np.maximum(np.asarray(lo, np.float64), -1e30),
            np.minimum(np.asarray(hi, np.float64), 1e30), eps_abs=eps, eps_rel=eps,
            max_iter=200000, polishing=polish, verbose=False)
    return m.solve()


def solve(P, q, A, lo, hi, soft=None):
    """z of the QP (hard rows, plus soft rows ``(S, ls, us, w1, w2)`` if given) by OSQP
    at 1e-10 with polishing; asserts that OSQP reports it solved."""
    r = osqp_solve(*((P, q, A, lo, hi) if soft is None else
                     slack_form(P, q, A, lo, hi, *soft)))
    assert r.info.status == "solved", r.info.status
    return r.x[:np.asarray(q).shape[0]]
