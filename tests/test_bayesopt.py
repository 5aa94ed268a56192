"""GP-EI Bayesian optimiser: references (NumPy GP, SciPy EI), invariants, end to end."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jax4wis import bayesopt as bo
from jax4wis.bayesopt import acquisition, gp, qmc
from jax4wis.bayesopt import propose as propose_mod
from jax4wis.bayesopt.propose import snap

# float64 GP algebra against float64 NumPy: agreement to ~1e-12 is typical; the
# margin covers the triangular-solve ordering.
_GP_RTOL = 1e-9
# SciPy's norm.cdf/pdf and our ndtr/log_ndtr agree to a few ulps; h(z) loses a few
# more digits to cancellation near z = -1.
_EI_RTOL = 1e-9
BRANIN_MIN = 0.397887


def branin(p):
    x1, x2 = p["x1"], p["x2"]
    b, c, t = 5.1 / (4 * math.pi ** 2), 5 / math.pi, 1 / (8 * math.pi)
    return (x2 - b * x1 ** 2 + c * x1 - 6) ** 2 + 10 * (1 - t) * math.cos(x1) + 10


BRANIN = bo.Space((bo.Real("x1", -5.0, 10.0), bo.Real("x2", 0.0, 15.0)))


# ---------------------------------------------------------------- GP vs NumPy
def _np_matern(a, b, ls, sf2):
    r = np.sqrt(np.sum(((a[:, None] - b[None]) / ls) ** 2, -1))
    return sf2 * (1 + math.sqrt(5) * r + 5 / 3 * r ** 2) * np.exp(-math.sqrt(5) * r)


def _padded(x, y, n_pad):
    n, d = x.shape
    xp, yp = np.zeros((n_pad, d)), np.zeros(n_pad)
    xp[:n], yp[:n] = x, y
    return gp.GPData(jnp.asarray(xp), jnp.asarray(yp), jnp.asarray(np.arange(n_pad) < n))


def test_gp_posterior_and_likelihood_match_numpy_closed_form():
    rng = np.random.default_rng(0)
    x, xq = rng.uniform(size=(12, 3)), rng.uniform(size=(7, 3))
    y = rng.normal(size=12)
    ls, sf2, sn2 = np.array([0.3, 0.7, 1.9]), 1.3, 1e-3
    k = _np_matern(x, x, ls, sf2) + sn2 * np.eye(12)
    ks = _np_matern(xq, x, ls, sf2)
    mean_ref = ks @ np.linalg.solve(k, y)
    var_ref = sf2 - np.einsum("ij,ji->i", ks, np.linalg.solve(k, ks.T))
    lml_ref = (-0.5 * y @ np.linalg.solve(k, y) - 0.5 * np.linalg.slogdet(k)[1]
               - 6 * math.log(2 * math.pi))
    with jax.enable_x64(True):
        p = gp.GPParams(jnp.asarray(ls), jnp.asarray(sf2), jnp.asarray(sn2))
        data = _padded(x, y, 32)  # padding must not change anything
        mean, var = gp.predict(gp.posterior(p, data), jnp.asarray(xq))
        lml = gp.log_marginal_likelihood(p, data)
        assert mean.dtype == jnp.float64
    np.testing.assert_allclose(mean, mean_ref, rtol=_GP_RTOL, atol=1e-12)
    np.testing.assert_allclose(var, var_ref, rtol=_GP_RTOL, atol=1e-12)
    np.testing.assert_allclose(lml, lml_ref, rtol=_GP_RTOL)
    assert jnp.ones(1).dtype == jnp.float32  # the global config is untouched


def test_gp_likelihood_gradient_matches_autodiff_and_numpy_differences():
    # the hand-written gradient (gp._lml's custom VJP) against (a) JAX autodiff of the
    # same likelihood written with solve/slogdet and (b) central differences of the
    # NumPy closed form; padded rows must get no gradient
    rng = np.random.default_rng(3)
    n, d = 11, 3
    x, y = rng.uniform(size=(n, d)), rng.normal(size=n)
    x[4] = x[2]  # a duplicate: r = 0 off the diagonal
    ls, sf2, sn2 = np.array([0.4, 0.9, 1.7]), 1.4, 2e-3

    def np_lml(ls, sf2, sn2, x, y):
        k = _np_matern(x, x, ls, sf2) + sn2 * np.eye(len(y))
        return -0.5 * y @ np.linalg.solve(k, y) - 0.5 * np.linalg.slogdet(k)[1]

    def jnp_lml(ls, sf2, sn2, x, y):
        diff = (x[:, None] - x[None]) / ls
        r = jnp.sqrt(jnp.sum(diff ** 2, -1) + 1e-300)
        k = sf2 * (1 + math.sqrt(5) * r + 5 / 3 * r ** 2) * jnp.exp(-math.sqrt(5) * r)
        k = k + sn2 * jnp.eye(len(y))
        return -0.5 * y @ jnp.linalg.solve(k, y) - 0.5 * jnp.linalg.slogdet(k)[1]

    args = (ls, sf2, sn2, x, y)
    with jax.enable_x64(True):
        data = _padded(x, y, 16)

        def ours(ls, sf2, sn2, xp, yp):
            p = gp.GPParams(ls, sf2, sn2)
            return gp.log_marginal_likelihood(p, gp.GPData(xp, yp, data.mask))

        g = jax.jit(jax.grad(ours, argnums=range(5)))(
            jnp.asarray(ls), jnp.asarray(sf2), jnp.asarray(sn2), data.x, data.y)
        g_ad = jax.jit(jax.grad(jnp_lml, argnums=range(5)))(*map(jnp.asarray, args))
    g = [np.asarray(v) for v in g]
    np.testing.assert_array_equal(g[3][n:], 0.0)
    np.testing.assert_array_equal(g[4][n:], 0.0)
    g = g[:3] + [g[3][:n], g[4][:n]]
    for ours_i, ad_i in zip(g, g_ad):
        np.testing.assert_allclose(ours_i, ad_i, rtol=1e-8, atol=1e-8 * np.max(np.abs(ad_i)))
    for i, ours_i in enumerate(g):  # central differences, relative step 1e-6
        base = np.atleast_1d(np.asarray(args[i], float))
        fd = np.zeros(base.size)
        for j in range(base.size):
            h = 1e-6 * max(abs(base.flat[j]), 1e-2)
            plus, minus = base.copy(), base.copy()
            plus.flat[j] += h
            minus.flat[j] -= h
            at = lambda v: [*args[:i], v.reshape(np.shape(args[i])), *args[i + 1:]]  # noqa: E731
            fd[j] = (np_lml(*at(plus)) - np_lml(*at(minus))) / (2 * h)
        np.testing.assert_allclose(np.ravel(ours_i), fd, rtol=1e-5,
                                   atol=1e-6 * np.max(np.abs(fd)))


def test_log_prior_is_the_normal_or_split_normal_log_density():
    """gp.log_prior against SciPy's log densities, up to the constant it drops: ln l_d
    normal around offset + ln(D)/2, or split normal (one scale below the median, one
    above), ln s_f^2 ~ N(0, 1), and (noisy objectives) ln s_n^2 ~ N(loc, scale)."""
    def ref(p, offset, short, long_, noise):
        z = np.log(p.lengthscale) - (offset + 0.5 * math.log(p.lengthscale.size))
        # split normal: density 2 / (sqrt(2 pi) (short + long)) exp(-z^2 / (2 s^2))
        lp = np.sum(stats.norm.logpdf(z / np.where(z < 0, short, long_)))
        lp += stats.norm.logpdf(np.log(p.signal_var))
        if noise is not None:
            lp += stats.norm.logpdf((np.log(p.noise_var) - noise[0]) / noise[1])
        return lp

    with jax.enable_x64(True):
        ps = [gp.GPParams(jnp.array(ls), jnp.asarray(sf2), jnp.asarray(sn2))
              for ls, sf2, sn2 in [([0.05, 0.9, 3.0], 0.7, 1e-3), ([0.4, 2.5, 0.02], 2.0, 0.1)]]
        for lp_cfg, det in [((-0.3, 0.5), True), ((-0.3, 2.0, 0.5), True),
                            ((0.2, 0.4, 1.5), False)]:
            cfg = gp.GPConfig(lengthscale_prior=lp_cfg, deterministic=det)
            offset, short, long_ = lp_cfg[0], lp_cfg[1], lp_cfg[-1]
            noise = None if det else cfg.noise_prior
            got = [float(gp.log_prior(p, cfg)) for p in ps]
            want = [ref(p, offset, short, long_, noise) for p in ps]
            # the dropped constant is the same for every point: compare differences
            assert got[0] - got[1] == pytest.approx(want[0] - want[1], rel=1e-12), lp_cfg
        # a two-entry prior is the three-entry one with equal scales
        assert float(gp.log_prior(ps[0], gp.GPConfig(lengthscale_prior=(-0.3, 0.7)))) == \
            float(gp.log_prior(ps[0], gp.GPConfig(lengthscale_prior=(-0.3, 0.7, 0.7))))


def test_gp_fit_finite_with_duplicate_points_and_improves_objective():
    rng = np.random.default_rng(1)
    x = rng.uniform(size=(10, 2))
    x = np.concatenate([x, x[:4], x[:4] + 1e-12])  # exact and near duplicates
    y = np.sin(6 * x[:, 0]) + x[:, 1]
    y = (y - y.mean()) / y.std()
    with jax.enable_x64(True):
        data = _padded(x, y, 32)
        cfg = gp.GPConfig()
        p, raw, nlp = jax.jit(lambda k, d: gp.fit(k, d, cfg))(jax.random.key(0), data)
        # one L-BFGS run (the best-screened start) instead of cfg.n_restarts_small: the
        # restarts include that run, so they can only lower the objective
        one = dataclasses.replace(cfg, n_restarts_small=1)
        nlp_one = float(jax.jit(lambda k, d: gp.fit(k, d, one))(jax.random.key(0), data)[2])
        start = gp.neg_log_posterior(gp.prior_centre(2, cfg), data, cfg)
        mean, var = gp.predict(gp.posterior(p, data), jnp.asarray(x))
        nlp, start = float(nlp), float(start)
        mean, var = np.asarray(mean), np.asarray(var)
    assert np.isfinite(nlp) and nlp <= start
    assert cfg.n_restarts_small > 1 and nlp <= nlp_one
    assert np.all(np.isfinite(mean)) and np.all(var > 0)
    assert np.all(np.asarray(p.lengthscale) >= cfg.lengthscale_floor)
    np.testing.assert_allclose(mean, y, atol=1e-2)  # near-interpolation, noise 1e-6


# ---------------------------------------------------------------- ladder L-BFGS
def _rosen(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def test_ladder_lbfgs_reaches_scipys_minima_holds_masked_and_skips_nan():
    """The acquisition's minimiser against SciPy's L-BFGS-B: Rosenbrock's minimum in 2-D
    and 4-D, a masked coordinate held (the 1-D minimum of the rest), and a region where
    the function is NaN never entered."""
    from scipy import optimize

    from jax4wis.bayesopt.ladder import ladder_lbfgs

    with jax.enable_x64(True):
        run = jax.jit(lambda x0, m: ladder_lbfgs(_rosen, x0, 120, mask=m))
        for x0 in ([-1.2, 1.0], [-1.0, 0.5, 1.5, -0.5]):
            ref = optimize.minimize(lambda v: float(_rosen(jnp.asarray(v))), x0,
                                    jac=lambda v: np.asarray(jax.grad(_rosen)(jnp.asarray(v))),
                                    method="L-BFGS-B", options={"gtol": 1e-10})
            x, f = run(jnp.asarray(x0), jnp.ones(len(x0)))
            np.testing.assert_allclose(np.asarray(x), ref.x, atol=1e-5)
            assert float(f) <= ref.fun + 1e-9
        # x[0] held at 0.5: the minimum over x[1] of 100 (x1 - 0.25)^2 + 0.25 is 0.25
        x, f = run(jnp.asarray([0.5, -2.0]), jnp.asarray([0.0, 1.0]))
        assert float(x[0]) == 0.5
        np.testing.assert_allclose([float(x[1]), float(f)], [0.25, 0.25], atol=1e-9)
        # NaN beyond x0 > 0.9: the search stays in the finite region and still descends
        nan_fun = lambda v: jnp.where(v[0] > 0.9, jnp.nan, _rosen(v))  # noqa: E731
        x0 = jnp.asarray([-1.2, 1.0])
        x, f = jax.jit(lambda x0: ladder_lbfgs(nan_fun, x0, 60))(x0)
        assert np.isfinite(float(f)) and float(x[0]) <= 0.9
        assert float(f) < 0.05 * float(_rosen(x0))
        # zero steps: the start itself
        x, f = jax.jit(lambda x0: ladder_lbfgs(_rosen, x0, 0))(x0)
        assert np.array_equal(np.asarray(x), np.asarray(x0))


# ---------------------------------------------------------------- EI
def test_ei_and_log_ei_match_scipy_and_log_ei_stays_finite():
    rng = np.random.default_rng(2)
    mean = rng.normal(size=400) * 3
    var = np.exp(rng.uniform(-6, 2, 400))
    best = 0.1
    s = np.sqrt(var)
    z = (best - mean) / s
    ei_ref = s * (z * stats.norm.cdf(z) + stats.norm.pdf(z))
    with jax.enable_x64(True):
        e = np.asarray(acquisition.ei(jnp.asarray(mean), jnp.asarray(var), best))
        le = np.asarray(acquisition.log_ei(jnp.asarray(mean), jnp.asarray(var), best))
        # far below the incumbent: EI underflows, ln EI does not
        z_far = jnp.array([-40.0, -100.0, -1e3, -1e5])
        le_far = acquisition.log_ei(-z_far, jnp.ones(4), 0.0)
        e_far = acquisition.ei(-z_far, jnp.ones(4), 0.0)
        g_far = jax.vmap(jax.grad(acquisition.log_h))(z_far)
    ok = ei_ref > 1e-300
    np.testing.assert_allclose(e[ok], ei_ref[ok], rtol=_EI_RTOL, atol=1e-300)
    np.testing.assert_allclose(le[ok], np.log(ei_ref[ok]), rtol=_EI_RTOL)
    assert np.all(np.asarray(e_far) == 0.0)
    assert np.all(np.isfinite(le_far)) and np.all(np.diff(np.asarray(le_far)) < 0)
    # asymptotically ln h(z) = -z^2/2 - ln(z^2) - ln sqrt(2 pi) + O(z^-2): d/dz -> -z - 2/z
    zf = np.asarray(z_far)
    np.testing.assert_allclose(g_far, -zf - 2 / zf, rtol=1e-5)


def test_roulette_starts_are_the_best_then_draws_in_proportion_to_ei():
    # sequential draws without replacement, p proportional to EI: P(i, then j) =
    # p_i p_j / (1 - p_i) over the candidates other than the best (a NaN score, -inf
    # here, has EI 0 and is never drawn while others are left)
    ei = np.array([0.5, 4.0, 1.0, 2.0, 0.0, 1.5, 0.25])
    with np.errstate(divide="ignore"):
        log_ei = np.log(ei)
    keys = jax.random.split(jax.random.key(0), 40_000)
    with jax.enable_x64(True):
        idx = np.asarray(jax.vmap(lambda k: propose_mod.start_indices(
            k, jnp.asarray(log_ei), 3))(keys))
        top = np.asarray(propose_mod.start_indices(keys[0], jnp.asarray(log_ei), 3, "top"))
        # nothing finite besides the best: the rest in index order, none repeated
        few = np.asarray(propose_mod.start_indices(
            keys[0], jnp.array([-jnp.inf, 1.0, -jnp.inf, 0.5, -jnp.inf]), 4))
    np.testing.assert_array_equal(few, [1, 3, 0, 2])
    np.testing.assert_array_equal(top, [1, 3, 5])
    assert np.all(idx[:, 0] == 1)
    assert np.all(idx[:, 1] != idx[:, 2]) and not np.any(np.isin(idx[:, 1:], [1, 4]))
    p = np.where(np.arange(7) == 1, 0.0, ei) / (ei.sum() - ei[1])
    pairs = [(i, j) for i in range(7) for j in range(7) if i != j and p[i] * p[j] > 0]
    expected = np.array([p[i] * p[j] / (1 - p[i]) for i, j in pairs]) * len(keys)
    counts = np.array([np.sum((idx[:, 1] == i) & (idx[:, 2] == j)) for i, j in pairs])
    assert counts.sum() == len(keys)
    assert stats.chisquare(counts, expected).pvalue > 1e-3


# ---------------------------------------------------------------- spaces
@pytest.mark.parametrize("make", [
    lambda: bo.Real("x", 1.0, 1.0),
    lambda: bo.Real("x", 2.0, 1.0),
    lambda: bo.Real("x", 0.0, 1.0, log=True),
    lambda: bo.Real("x", float("nan"), 1.0),
    lambda: bo.Real("x", 0.0, float("inf")),
    lambda: bo.Real("not a name", 0.0, 1.0),
    lambda: bo.Integer("n", 1.0, 5),
    lambda: bo.Integer("n", 1, 2.5),
    lambda: bo.Integer("n", 3, 3),
    lambda: bo.Integer("n", 0, 8, log=True),
    lambda: bo.Space(()),
    lambda: bo.Space((bo.Real("x", 0.0, 1.0), bo.Integer("x", 1, 3))),
    lambda: bo.Space((bo.Real("x", 0.0, 1.0), (0.0, 1.0))),
    lambda: bo.Optimizer(BRANIN, seed=-1),
    lambda: bo.BOConfig(n_initial=0),
    lambda: gp.GPConfig(n_restarts_small=0),
    lambda: gp.GPConfig(n_restarts=19),
    lambda: gp.GPConfig(lengthscale_prior=(0.0,)),
    lambda: gp.GPConfig(lengthscale_prior=(0.0, 1.0, 0.0)),
])
def test_bad_definitions_refused(make):
    with pytest.raises(ValueError):
        make()


def test_space_maps_and_told_params_checked():
    from jax4wis.apps.tune_lstm import paper_lstm_space
    space = paper_lstm_space()
    assert space.names == ("max_epochs", "validation_frequency", "gradient_threshold",
                           "initial_learning_rate", "drop_period", "drop_factor",
                           "mini_batch_size", "sequence_length")
    u = qmc.halton(200, space.ndim, seed=3)
    for ui in u:
        p = space.from_unit(ui)
        np.testing.assert_allclose(space.to_unit(space.from_unit(space.to_unit(p))),
                                   space.to_unit(p), atol=1e-12)
    ends = space.from_unit(np.ones(space.ndim))
    assert ends["sequence_length"] == 10000 and ends["initial_learning_rate"] == 0.01
    assert space.from_unit(np.zeros(space.ndim))["max_epochs"] == 500
    opt = bo.Optimizer(space, seed=0)
    p = opt.ask()
    for bad in ({**p, "max_epochs": 600.5}, {**p, "drop_factor": 0.9},
                {k: v for k, v in p.items() if k != "drop_period"}, {**p, "extra": 1}):
        with pytest.raises(ValueError):
            opt.tell(bad, 1.0)
    with pytest.raises(ValueError):
        opt.tell(p, 1.0, reason="finite values are not failures")
    # asking again before telling gives the same point
    assert opt.ask() == p


def test_halton_prefix_and_range():
    a, b = qmc.halton(64, 5, seed=7), qmc.halton(16, 5, seed=7)
    np.testing.assert_array_equal(a[:16], b)
    np.testing.assert_array_equal(qmc.halton(8, 5, seed=7, start=16), a[16:24])
    assert a.min() >= 0 and a.max() < 1
    # low discrepancy: each of 8 bins in every column gets exactly 8 of 64 points in
    # base 2 (column 0); other columns within +-2
    counts = np.stack([np.histogram(a[:, j], bins=8, range=(0, 1))[0] for j in range(5)])
    assert np.all(counts[0] == 8) and np.all(np.abs(counts - 8) <= 3)


# ---------------------------------------------------------------- proposals
MIXED = bo.Space((bo.Real("lr", 1e-3, 1e-2, log=True), bo.Integer("k", 3, 10),
                  bo.Integer("seq", 5000, 10000), bo.Real("f", 0.2, 0.4)))


def _mixed_objective(p):
    return ((math.log10(p["lr"]) + 2.3) ** 2 + 0.05 * (p["k"] - 7) ** 2
            + ((p["seq"] - 7321) / 2000) ** 2 + (p["f"] - 0.3) ** 2)


def test_integers_only_proposed_as_integers_and_log_dims_in_bounds():
    opt = bo.Optimizer(MIXED, seed=0, n_initial=5)
    for _ in range(20):
        p = opt.ask()
        assert type(p["k"]) is int and 3 <= p["k"] <= 10
        assert type(p["seq"]) is int and 5000 <= p["seq"] <= 10000
        assert 1e-3 <= p["lr"] <= 1e-2 and 0.2 <= p["f"] <= 0.4
        opt.tell(p, _mixed_objective(p))
    assert [t.phase for t in opt.trials].count("gp") == 15
    # learning something: the initial design's best here is 0.64 (measured over seeds
    # 0-7: the median best after 12 trials 0.05-0.09, after 20 below 1e-3)
    assert opt.best.value < 0.5
    # inside jit, integer columns sit at cell centres
    with jax.enable_x64(True):
        u = snap(jnp.asarray(qmc.halton(50, 4, seed=1)), MIXED)
    np.testing.assert_allclose(np.asarray(u), MIXED.snap(qmc.halton(50, 4, seed=1)),
                               atol=1e-12)


@pytest.mark.slow
def test_branin_median_best_within_005_after_40_evaluations():
    best = [bo.minimize(branin, BRANIN, budget=40, seed=s, progress=False).best_value
            for s in range(5)]
    assert np.median(best) - BRANIN_MIN < 0.05, best


def test_resume_from_log_proposes_what_an_uninterrupted_run_does(tmp_path):
    full = bo.minimize(branin, BRANIN, budget=14, seed=3, progress=False)
    log = tmp_path / "run.jsonl"

    class Stop(BaseException):  # not an Exception: minimize lets it through
        pass

    calls = []

    def stops_after_12(p):
        if len(calls) == 12:
            raise Stop
        calls.append(p)
        return branin(p)

    with pytest.raises(Stop):
        bo.minimize(stops_after_12, BRANIN, budget=14, seed=3, log_path=log,
                    progress=False)
    assert len(log.read_text().splitlines()) == 1 + 12  # header + every finished trial
    with open(log, "a") as f:
        f.write('{"kind": "trial", "ind')  # a torn line from a crash mid-write
    with pytest.warns(UserWarning, match="torn"):
        resumed = bo.minimize(branin, BRANIN, budget=14, seed=3, log_path=log,
                              progress=False)
    assert [t.params for t in resumed.trials] == [t.params for t in full.trials]
    assert [t.phase for t in full.trials][10:] == ["gp"] * 4
    assert len(log.read_text().splitlines()) == 1 + 14
    with pytest.raises(ValueError, match="different seed"):
        bo.minimize(branin, BRANIN, budget=15, seed=4, log_path=log, progress=False)


def test_log_from_before_a_setting_resumes_with_the_old_behaviour(tmp_path):
    # a log written before start_selection existed (its header lacks the key) was made
    # with top-k starts: resuming it without a config goes on with those, and proposes
    # what an uninterrupted top-k run does; today's default config is refused, by name
    old = bo.BOConfig(start_selection="top")
    full = bo.minimize(branin, BRANIN, budget=13, seed=5, config=old, progress=False)
    log = tmp_path / "old.jsonl"
    bo.minimize(branin, BRANIN, budget=12, seed=5, config=old, log_path=log,
                progress=False)
    lines = log.read_text().splitlines()
    header = json.loads(lines[0])
    del header["config"]["start_selection"]
    log.write_text("\n".join([json.dumps(header)] + lines[1:]) + "\n")
    assert bo.log_config(log) == old
    with pytest.raises(ValueError, match="start_selection: 'top' in the log, 'roulette'"):
        bo.minimize(branin, BRANIN, budget=13, seed=5, config=bo.BOConfig(), log_path=log,
                    progress=False)
    resumed = bo.minimize(branin, BRANIN, budget=13, seed=5, log_path=log, progress=False)
    assert [t.params for t in resumed.trials] == [t.params for t in full.trials]
    assert full.trials[12].phase == "gp"


def test_failed_trials_recorded_and_search_goes_on(tmp_path):
    def flaky(p):
        if p["x1"] > 6.0:
            raise RuntimeError("diverged")
        if p["x2"] > 13.0:
            return float("nan")
        return branin(p)

    log = tmp_path / "flaky.jsonl"
    res = bo.minimize(flaky, BRANIN, budget=16, seed=0, log_path=log, progress=False)
    failed = [t for t in res.trials if t.status == "failed"]
    assert failed and len(res.trials) == 16
    assert all(t.value is None and t.reason for t in failed)
    assert any("RuntimeError: diverged" in t.reason for t in failed)
    assert res.best_value == min(t.value for t in res.trials if t.status == "ok")
    lines = [json.loads(s) for s in log.read_text().splitlines()]
    assert sum(o.get("status") == "failed" for o in lines) == len(failed)
    assert any(t.phase == "gp" for t in res.trials)
    png = bo.plot_trials(res.trials, str(tmp_path / "fig7.png"))
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_output_warp_is_scipys_yeo_johnson_at_its_best_grid_exponent():
    """``warp_outputs``: standardise, Yeo-Johnson at the grid exponent of largest
    likelihood, standardise; against SciPy's transform and log-likelihood."""
    from jax4wis.bayesopt import optimizer as bo_opt

    rng = np.random.default_rng(3)
    y = np.exp(2.0 * rng.normal(size=40))  # heavy right tail, like Rosenbrock's values
    z = (y - y.mean()) / y.std()
    for lam in (-1.5, 0.0, 0.5, 2.0):
        np.testing.assert_allclose(bo_opt._yeo_johnson(z, lam), stats.yeojohnson(z, lam),
                                   rtol=1e-12, atol=1e-12)
    grid = np.linspace(-2.0, 2.0, 41)
    lam = grid[np.argmax([stats.yeojohnson_llf(g, z) for g in grid])]
    t = stats.yeojohnson(z, lam)
    np.testing.assert_allclose(bo_opt.warp_outputs(y), (t - t.mean()) / t.std(), rtol=1e-9,
                               atol=1e-12)
    w = bo_opt.warp_outputs(y)
    assert np.array_equal(np.argsort(w), np.argsort(y))       # monotone: same incumbent
    assert abs(stats.skew(w)) < 0.6 * abs(stats.skew(y))      # the tail pulled in
    np.testing.assert_allclose(bo_opt.warp_outputs(y, "none"), z)
