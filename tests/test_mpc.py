"""LTV-MPC pieces: linearisation, condensation, and the QP against OSQP (C)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import apf, mpc, qp, units
from jax4wis.testing import qp_reference as reference
from jax4wis.params import VehicleParams

P = VehicleParams()
CFG = mpc.MPCConfig(dt_pred=0.01)  # prediction step = control period (the tuned weights' setting)
FIRST_MOVE_TOL_DEG = 1e-3  # the accuracy target for the first move


def _point(seed):
    rng = np.random.default_rng(seed)
    x0 = jnp.array([22.2 + rng.normal(), 0.3 * rng.normal(), 0.1 * rng.normal(),
                    0.05 * rng.normal(), 2.0 * rng.normal()])
    return x0, jnp.asarray(0.05 * rng.normal(size=4)), jnp.asarray(100 * rng.normal(size=4))


def test_linearisation_matches_finite_differences():
    with jax.enable_x64(True):
        x0, u0, fx = _point(0)
        a, b, f0 = mpc.linearize(P, x0, u0, fx)
        h = 1e-6
        f = lambda x, u: np.asarray(mpc.model(P, x, u, fx))  # noqa: E731
        fd_a = np.stack([(f(x0 + h * e, u0) - f(x0 - h * e, u0)) / (2 * h)
                         for e in np.eye(5)], 1)
        fd_b = np.stack([(f(x0, u0 + h * e) - f(x0, u0 - h * e)) / (2 * h)
                         for e in np.eye(4)], 1)
        np.testing.assert_allclose(np.asarray(a), fd_a, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(b), fd_b, rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(np.asarray(f0), f(x0, u0), rtol=1e-12)


def test_condensed_prediction_equals_a_step_by_step_rollout():
    with jax.enable_x64(True):
        x0, u0, fx = _point(1)
        a, b, f0 = mpc.linearize(P, x0, u0, fx)
        aa, ba, ea, ca = mpc.augment(*mpc.discretize(a, b, f0, x0, u0, CFG.dt))
        f_mat, h_mat, e_vec = mpc.condense(aa, ba, ea, ca, CFG.n_pred, CFG.n_ctrl)
        du = jnp.asarray(np.random.default_rng(2).normal(size=4 * CFG.n_ctrl) * 0.003)
        xa = jnp.concatenate([x0, u0])
        ys = []
        for j in range(CFG.n_pred):
            move = du[4 * j:4 * j + 4] if j < CFG.n_ctrl else jnp.zeros(4)
            xa = aa @ xa + ba @ move + ea
            ys.append(ca @ xa)
        np.testing.assert_allclose(np.asarray(f_mat @ jnp.concatenate([x0, u0]) + h_mat @ du
                                              + e_vec), np.concatenate(ys), rtol=1e-12,
                                   atol=1e-12)
        # and the linear model's first step is the nonlinear model's Euler step
        x1 = (aa @ jnp.concatenate([x0, u0]) + ea)[:5]
        np.testing.assert_allclose(np.asarray(x1), np.asarray(x0 + CFG.dt * f0), rtol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_paper_weight_qp_matches_osqp(seed):
    """Real MPC QPs of the paper scenario (paper weights) against OSQP to 1e-3 deg."""
    x0, u0, fx = _point(seed)
    phi, y, _ = apf.local_path(apf.Scene(), 20.0 + 10.0 * seed, float(x0[4]), x0[0], 16, 0.01)
    ref = jnp.stack([phi, y], 1).reshape(-1)
    a, b, f0 = mpc.linearize(P, x0, u0, fx)
    f_mat, h_mat, e_vec = mpc.condense(*mpc.augment(*mpc.discretize(a, b, f0, x0, u0, CFG.dt)),
                                       CFG.n_pred, CFG.n_ctrl)
    pm, q, am, lo, hi, xs, _ = mpc.build_qp(CFG, mpc.MPCWeights(), f_mat, h_mat, e_vec,
                                            jnp.concatenate([x0, u0]), ref, u0)
    res = jax.jit(qp.solve)(pm, q, am, lo, hi, x_scale=xs)
    ref_z = reference.solve(*[np.asarray(v, np.float64) for v in (pm, q, am, lo, hi)])
    assert int(res.status) == qp.SOLVED
    err = np.rad2deg(np.max(np.abs(np.asarray(res.z[:4], np.float64) - ref_z[:4])))
    assert err < FIRST_MOVE_TOL_DEG, err
    az = np.asarray(am, np.float64) @ np.asarray(res.z, np.float64)
    assert np.all(az >= np.asarray(lo) - 1e-6) and np.all(az <= np.asarray(hi) + 1e-6)


@functools.lru_cache(maxsize=None)  # several tests use the same QPs
def _mpc_qp_full(seed, weights, cfg=CFG):
    """A real MPC QP near the steer limit (magnitude and rate bounds bind), with its soft
    output rows: build_qp's (P, q, A, l, u, x_scale, soft)."""
    x0, u0, fx = _point(seed)
    u0 = jnp.clip(u0 * 6.0, -0.36, 0.36)  # near the 21 deg limit: magnitude and rate bounds bind
    phi, y, _ = apf.local_path(apf.Scene(), 30.0 + 4.0 * seed, float(x0[4]) + 1.0, x0[0], 16,
                               0.01)
    ref = jnp.stack([phi, y], 1).reshape(-1)
    a, b, f0 = mpc.linearize(P, x0, u0, fx)
    f_mat, h_mat, e_vec = mpc.condense(*mpc.augment(*mpc.discretize(a, b, f0, x0, u0, cfg.dt)),
                                       cfg.n_pred, cfg.n_ctrl)
    return mpc.build_qp(cfg, weights, f_mat, h_mat, e_vec, jnp.concatenate([x0, u0]), ref, u0)


def _mpc_qp(seed, weights):
    return _mpc_qp_full(seed, weights)[:6]


@pytest.mark.parametrize("method", ["admm", "boxosqp"])
def test_constrained_mpc_qps_match_osqp(method):
    """Real MPC QPs with active bounds (tuned weights), batched, vs OSQP (C).

    Contract: a QP reported SOLVED is within 1e-3 deg of OSQP and feasible. "admm"
    (the default) solves all of them; jaxopt's BoxOSQP, kept for comparison, misses
    some within maxiter (its absolute stopping rule, see qp.py).
    """
    qps = [_mpc_qp(s, mpc.TUNED) for s in range(12)]
    batch = [jnp.stack(v) for v in zip(*qps)]
    st = (qp.QPSettings(method=method, tol=1e-5, maxiter=4000) if method == "boxosqp"
          else qp.QPSettings())
    res = jax.jit(jax.vmap(lambda *a: qp.solve(*a[:5], x_scale=a[5], settings=st)))(*batch)
    assert np.sum(~np.asarray(res.unconstrained)) >= 6  # most of them need iterations
    solved = np.asarray(res.status) == qp.SOLVED
    assert solved.sum() >= (12 if method == "admm" else 6)
    for i, (pm, q, am, lo, hi, _) in enumerate(qps):
        if not solved[i]:
            continue
        ref_z = reference.solve(*[np.asarray(v, np.float64) for v in (pm, q, am, lo, hi)])
        err = np.rad2deg(np.max(np.abs(np.asarray(res.z[i, :4], np.float64) - ref_z[:4])))
        assert err < FIRST_MOVE_TOL_DEG, (i, err)
        az = np.asarray(am, np.float64) @ np.asarray(res.z[i], np.float64)
        tol = 1e-3 * units.deg(1.0)  # rows are in rad: a thousandth of a degree
        assert np.all(az >= np.asarray(lo) - tol) and np.all(az <= np.asarray(hi) + tol)


def test_soft_rows_match_osqp_with_explicit_slacks():
    """Soft rows (penalty eliminated in the ADMM prox) against OSQP solving the same
    problem with explicit slack variables (``jax4wis.testing.qp_reference``)."""
    rng = np.random.default_rng(11)
    n, m, k = 6, 6, 5
    for trial in range(4):
        g = rng.normal(size=(n, n))
        pm = g @ g.T + 0.5 * np.eye(n)
        q = 10.0 * rng.normal(size=n)
        am = np.eye(n)[:m]
        lo, hi = -np.ones(m), np.ones(m)
        sm = rng.normal(size=(k, n))
        ls, us = -0.3 * np.ones(k), 0.3 * np.ones(k)
        w1 = np.full(k, 0.5 * trial)
        w2 = np.full(k, 20.0)
        soft = qp.Soft(*[jnp.asarray(v, jnp.float32) for v in (sm, ls, us, w1, w2)])
        # polishing covers soft rows outside their bounds; a row held exactly at its
        # bound by a linear penalty (w1 > 0) is left to ADMM, so ask it for more
        tol = 1e-3 if trial == 0 else 1e-5
        res = jax.jit(functools.partial(qp.solve, settings=qp.QPSettings(tol=tol)))(
            *[jnp.asarray(v, jnp.float32) for v in (pm, q, am, lo, hi)], soft=soft)
        assert int(res.status) == qp.SOLVED
        ref_z = reference.solve(pm, q, am, lo, hi, (sm, ls, us, w1, w2))
        viol = np.maximum(sm @ ref_z - us, ls - sm @ ref_z)
        if trial == 0:
            assert viol.max() > 0.05  # the penalties are in play, not just the hard rows
        np.testing.assert_allclose(np.asarray(res.z, np.float64), ref_z, atol=2e-4)


def test_admm_shares_an_unbatched_row_matrix():
    """Under vmap a row matrix shared by the batch gives the same answers as a copy per
    problem (the MPC's hard rows depend only on its configuration)."""
    qps = [_mpc_qp(s, mpc.TUNED) for s in range(4)]
    batch = [jnp.stack(v) for v in zip(*qps)]
    f = lambda *a: qp.solve(*a[:5], x_scale=a[5])  # noqa: E731
    per = jax.jit(jax.vmap(f))(*batch)
    shared = jax.jit(jax.vmap(f, in_axes=(0, 0, None, 0, 0, 0)))(*batch[:2], batch[2][0],
                                                                   *batch[3:])
    np.testing.assert_allclose(np.asarray(shared.z), np.asarray(per.z), atol=1e-6)


def test_bad_method_is_refused():
    pm, q, am, lo, hi, xs = _mpc_qp(0, mpc.TUNED)
    with pytest.raises(ValueError, match="method"):
        qp.solve(pm, q, am, lo, hi, settings=qp.QPSettings(method="simplex"))


def test_random_box_qps_match_osqp():
    rng = np.random.default_rng(5)
    n, m = 8, 12
    for _ in range(5):
        g = rng.normal(size=(n, n))
        pm = g @ g.T + 0.1 * np.eye(n)
        q = 5.0 * rng.normal(size=n)
        am = rng.normal(size=(m, n))
        lo, hi = -rng.uniform(0.1, 1.0, m), rng.uniform(0.1, 1.0, m)
        res = jax.jit(qp.solve)(*[jnp.asarray(v, jnp.float32) for v in (pm, q, am, lo, hi)])
        ref_z = reference.solve(pm, q, am, lo, hi)
        assert int(res.status) == qp.SOLVED
        np.testing.assert_allclose(np.asarray(res.z, np.float64), ref_z, atol=2e-3)


def test_solve_batch_compacted_matches_osqp():
    """``qp.solve_batch`` (constrained problems compacted into chunks, a short ADMM run
    and polishing, then the rest) on real MPC QPs: hard rows, through ``vmap`` of
    ``qp.solve_compacting``, against OSQP (C) to 1e-3 deg with a shared row matrix and
    chunks that do not divide the batch; called directly, with soft output
    rows, a row matrix per problem and a per-problem iteration cap against OSQP on the
    explicit-slack form."""
    qps = [_mpc_qp(s, mpc.TUNED) for s in range(12)]
    pm, q, am, lo, hi, xs = [jnp.stack(v) for v in zip(*qps)]
    st = qp.QPSettings(chunk=5, tail_chunk=2, first_iters=10)
    # reached as code written for one problem meets it: through vmap (custom_vmap)
    res = jax.jit(jax.vmap(lambda *a: qp.solve_compacting(*a[:5], x_scale=a[5], settings=st),
                           in_axes=(0, 0, None, 0, 0, None)))(pm, q, am[0], lo, hi, xs[0])
    assert np.sum(~np.asarray(res.unconstrained)) >= 6
    assert np.all(np.asarray(res.status) == qp.SOLVED)
    assert np.max(np.asarray(res.iterations)) > 10  # some went on to the second phase
    for i, (p_i, q_i, a_i, lo_i, hi_i, _) in enumerate(qps):
        ref_z = reference.solve(*[np.asarray(v, np.float64) for v in (p_i, q_i, a_i, lo_i, hi_i)])
        err = np.rad2deg(np.max(np.abs(np.asarray(res.z[i, :4], np.float64) - ref_z[:4])))
        assert err < FIRST_MOVE_TOL_DEG, (i, err)
        az = np.asarray(a_i, np.float64) @ np.asarray(res.z[i], np.float64)
        tol = 1e-3 * units.deg(1.0)
        assert np.all(az >= np.asarray(lo_i) - tol) and np.all(az <= np.asarray(hi_i) + tol)

    cfg = dataclasses.replace(CFG, y_max=0.5)
    sq = [_mpc_qp_full(s, mpc.TUNED, cfg) for s in range(12)]  # tight |Y| bound: soft rows bind
    pm, q, am, lo, hi, xs = [jnp.stack([v[k] for v in sq]) for k in range(6)]
    soft = jax.tree.map(lambda *v: jnp.stack(v), *[v[6] for v in sq])
    st = cfg.qp.replace(chunk=4, tail_chunk=3)
    maxiter = jnp.full(12, 300).at[3].set(0)
    got = jax.jit(functools.partial(qp.solve_batch, settings=st))(
        pm, q, am, lo, hi, x_scale=xs, soft=soft, maxiter=maxiter)
    solved = np.asarray(got.status) == qp.SOLVED
    assert np.sum(~np.asarray(got.unconstrained)) >= 6 and solved.sum() >= 10
    assert not solved[3] or bool(got.unconstrained[3])  # no iterations allowed: no work
    for i in np.flatnonzero(solved):
        ref_z = reference.solve(*[v[i] for v in (pm, q, am, lo, hi)],
                                [v[i] for v in soft])
        err = np.rad2deg(np.max(np.abs(np.asarray(got.z[i, :4], np.float64) - ref_z[:4])))
        assert err < FIRST_MOVE_TOL_DEG, (i, err)


def test_default_qp_is_the_cost_written_out_with_toe_and_per_move_bounds():
    """The default MPC (0.05 s prediction step, toe term): 1/2 z'Pz + q'z equals the cost
    written out move by move, sum_k Q (ref_k - y_k(z))^2 + R |dU|^2 + toe sum_k |T u_k|^2
    with u_k = u_prev + du_1 + ... + du_k, up to a constant; the first move's rate bound is
    one control period's, the later moves' one prediction step's."""
    cfg = mpc.MPCConfig()
    w = mpc.MPCWeights(q_phi=3.0, q_y=2.0, r=500.0, toe=700.0)
    with jax.enable_x64(True):
        x0, u0, fx = _point(3)
        phi, y, _ = apf.local_path(apf.Scene(), 30.0, float(x0[4]), x0[0], cfg.n_pred,
                                   cfg.dt_pred)
        ref = np.asarray(jnp.stack([phi, y], 1).reshape(-1))
        a, b, f0 = mpc.linearize(P, x0, u0, fx)
        f_mat, h_mat, e_vec = mpc.condense(*mpc.augment(*mpc.discretize(
            a, b, f0, x0, u0, cfg.dt_pred)), cfg.n_pred, cfg.n_ctrl)
        pm, q, am, lo, hi, xs, _ = mpc.build_qp(cfg, w, f_mat, h_mat, e_vec,
                                                jnp.concatenate([x0, u0]), ref, u0)
        pm, q = np.asarray(pm), np.asarray(q)
        free = np.asarray(f_mat) @ np.concatenate([x0, u0]) + np.asarray(e_vec)
        hm, up = np.asarray(h_mat), np.asarray(u0)

        def cost(z):
            yk = free + hm @ z
            qd = np.tile([3.0, 2.0], cfg.n_pred)
            moves = z.reshape(cfg.n_ctrl, 4)
            u = up + np.cumsum(moves, axis=0)
            toe = (u[:, 0] - u[:, 1]) ** 2 + (u[:, 2] - u[:, 3]) ** 2
            return np.sum(qd * (ref - yk) ** 2) + 500.0 * np.sum(z**2) + 700.0 * np.sum(toe)

        rng = np.random.default_rng(0)
        for _ in range(3):
            z = 0.01 * rng.normal(size=pm.shape[0])
            np.testing.assert_allclose(0.5 * z @ pm @ z + q @ z, cost(z) - cost(0 * z),
                                       rtol=1e-9, atol=1e-12)
    nu = 4 * cfg.n_ctrl
    span = (np.asarray(hi) - np.asarray(lo))[nu:]   # the increment rows, after the u rows
    want = 2 * cfg.du_max * np.repeat([cfg.dt] + [cfg.dt_pred] * (cfg.n_ctrl - 1), 4)
    np.testing.assert_allclose(span, want, rtol=1e-12)
