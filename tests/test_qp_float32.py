"""The QP solver in float32 (the closed loop's dtype) on constrained MPC QPs: every QP
it reports SOLVED has its first move within 1e-3 deg of a float64 reference, and its
polishing (which certifies the ADMM point) is accepted for nearly all of them.

Before the polishing's linear solves became correction steps (``qp._polish``), float32
polished 31 of these 47 constrained QPs and reported 9 SOLVED up to 3.3e-3 deg off; now
46 are polished and all 47 are within 1e-6 deg."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import apf, mpc, qp
from jax4wis.testing import qp_reference as reference
from jax4wis.params import VehicleParams

FIRST_MOVE_TOL_DEG = 1e-3
CFG = mpc.MPCConfig()


@functools.lru_cache(maxsize=None)
def _qps(n=48, seed=3):
    """``n`` MPC QPs (default config and weights, float32) near a path: states a little
    off it, previous steers small (first half) or near the 21 deg limit (second half),
    so that the steer-rate and magnitude bounds and the soft yaw-angle bound bind."""
    p = VehicleParams()
    rng = np.random.default_rng(seed)
    x0 = np.stack([22.2 + rng.normal(size=n), 0.06 * rng.normal(size=n),
                   0.02 * rng.normal(size=n), 0.02 * rng.normal(size=n),
                   2.0 * rng.normal(size=n)], 1).astype(np.float32)
    u0 = np.where(np.arange(n)[:, None] < n // 2, rng.uniform(-0.05, 0.05, (n, 4)),
                  np.sign(rng.normal(size=(n, 1))) * rng.uniform(0.3, 0.36, (n, 4)))
    fx = 100 * rng.normal(size=(n, 4))
    xs = rng.uniform(20.0, 80.0, n)
    ys = rng.normal(size=n)

    def one(x0, u0, fx, xstart, ystart):
        phi, y, _ = apf.local_path(apf.Scene(), xstart, ystart, x0[0], CFG.n_pred,
                                   CFG.dt_pred)
        ref = jnp.stack([phi, y], 1).reshape(-1)
        return mpc.qp_data(CFG, mpc.MPCWeights(), p, x0, u0, fx, ref)

    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    out = jax.jit(jax.vmap(one))(f32(x0), f32(u0), f32(fx), f32(xs), f32(ys))
    return jax.tree.map(np.asarray, out)


def test_float32_solved_first_moves_match_float64_and_polish_is_accepted():
    pm, q, am, lo, hi, xs, soft = _qps()
    n = q.shape[0]
    f = jax.jit(jax.vmap(lambda *a: qp.solve_info(*a[:5], x_scale=a[5], soft=a[6],
                                                  settings=mpc.MPC_QP),
                         in_axes=(0, 0, None, 0, 0, 0, 0)))
    res, polished = f(pm, q, am[0], lo, hi, xs, soft)
    z, polished = np.asarray(res.z, np.float64), np.asarray(polished)
    solved = np.asarray(res.status) == qp.SOLVED
    constrained = ~np.asarray(res.unconstrained)

    ref = np.stack([reference.solve(*[v[i] for v in (pm, q, am, lo, hi)],
                                    [v[i] for v in soft]) for i in range(n)])
    # the QPs are the intended ones: constrained, with hard and soft rows in play
    az = np.einsum("bmn,bn->bm", am.astype(np.float64), ref)
    tight = 1e-7 * np.maximum(1.0, np.abs(az))
    act = (az <= lo + tight) | (az >= hi - tight)   # rows: 16 magnitudes, 16 rates
    sx = np.einsum("bkn,bn->bk", soft.S.astype(np.float64), ref)
    soft_act = np.any((sx < soft.ls - 1e-7) | (sx > soft.us + 1e-7), axis=1)
    assert constrained.sum() >= 0.9 * n
    assert act[:, 16:].any(1).sum() >= n // 2 and act[:, :16].any(1).sum() >= 1
    assert soft_act.sum() >= n // 4

    err = np.rad2deg(np.max(np.abs(z[:, :4] - ref[:, :4]), axis=1))
    assert np.all(err[solved] < FIRST_MOVE_TOL_DEG), (np.flatnonzero(
        solved & (err >= FIRST_MOVE_TOL_DEG)), err.max())
    # polishing certifies nearly every constrained QP in float32 (and only those whose
    # point is accurate: the assert above covers them)
    assert polished[constrained].mean() >= 0.95, polished[constrained].mean()
    assert solved.mean() >= 0.95
    assert not np.any(polished & ~solved)
