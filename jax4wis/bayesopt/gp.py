"""Gaussian-process surrogate: Matern-5/2 ARD kernel, MAP hyperparameters, posterior.

Model on the unit cube (inputs ``u`` in [0, 1]^D) with standardised outputs ``y``:

    f ~ GP(0, k),  y_i = f(u_i) + e_i,  e_i ~ N(0, s_n^2)
    k(u, u') = s_f^2 (1 + sqrt5 r + 5/3 r^2) exp(-sqrt5 r),
    r^2 = sum_d (u_d - u'_d)^2 / l_d^2

Symbols: ``l`` (D,) [unit-cube] length scales (ARD), ``s_f^2`` [-] signal variance,
``s_n^2`` [-] noise variance (both in standardised-y units).

Hyperparameters maximise  ln p(y | theta) + ln p(theta), with priors on their logs:

* ``ln l_d`` split normal around ``c + ln(D)/2``, scale ``s_short`` below that
  median and ``s_long`` above: length scales grow as sqrt(D), as in the
  dimension-scaled prior of Hvarfner, Hellsten & Nardi (2024, "Vanilla Bayesian
  optimization performs great in high dimensions", BoTorch's default: normal, c =
  sqrt2, s = sqrt3). The default is c = -0.3 (median l = 0.74 sqrt(D) in the unit
  cube), s_short = 2.0, s_long = 0.5. The centre is shorter than BoTorch's, whose long
  length scales (l ~ 10 in 6-D) leave whole dimensions unmodelled at 25-50 evaluations.
  The scales differ because too long and too short length scales fail in different
  places: a loose scale above the median lets a relevant input look irrelevant, and the
  search stalls in a local minimum (Hartmann3); a tight one below it keeps out the short
  length scales that narrow wells need (Shekel-10). How they were chosen is in
  docs/bayesopt.md. A floor ``l >= lengthscale_floor`` bounds the wiggliness.
* ``ln s_f^2 ~ N(0, 1)`` (standardised outputs have unit variance).
* noise: fixed ``noise_floor`` (deterministic objectives) or ``ln s_n^2 ~ N(-4, 1)``
  bounded below by ``noise_floor`` (noisy objectives).

Every hyperparameter lives in a box through ``ln v = ln lo + (ln hi - ln lo)
sigmoid(raw)``: the optimiser is unconstrained, the model never leaves the box. The
noise floor (1e-6 of the output variance, float64) is also the Cholesky jitter: with
it, K's smallest eigenvalue is >= 1e-6 s_f^2 even for duplicate points, a condition
number float64 factorises comfortably (tested with repeated and near-duplicate
points), so no escalation loop (which would not differentiate) is needed.

Fixed-size arrays: data are padded to a bucket size ``N`` with ``mask``; padded rows
and columns of K are the identity and padded targets are 0, so they add nothing to the
likelihood or the posterior and one compilation serves every ``n <= N``.

All functions expect float64 inputs: call them inside ``jax.enable_x64(True)`` (the
``Optimizer`` does; global configuration is left untouched).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

SQRT5 = math.sqrt(5.0)
LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class GPConfig:
    """GP model and fit settings.

    Attributes:
      deterministic: True fixes the noise at ``noise_floor`` (exact objectives);
        False fits it under the log-normal prior (noisy objectives).
      noise_floor: [-] smallest noise variance (standardised y); the jitter.
      noise_max: [-] largest noise variance for noisy objectives.
      noise_prior: (loc, scale) of ln s_n^2 (noisy objectives only).
      lengthscale_prior: (offset, scale): ln l_d ~ N(offset + ln(D)/2, scale); or
        (offset, scale_short, scale_long): a split normal with that median and the
        first scale below it (short length scales), the second above.
      lengthscale_floor: [unit cube] smallest length scale.
      lengthscale_max: [unit cube] largest length scale (a dimension that matters
        nothing ends up here).
      signal_bounds: [-] (lo, hi) of s_f^2.
      n_screen: random starts (around the prior centre) scored at once before fitting.
      n_restarts: L-BFGS runs (one after the other), from the best-scored starts.
      n_restarts_small: the same while the data are padded to at most ``small_n``
        points: with few observations the likelihood has several optima, the warm start
        from the last fit can sit in the wrong one, and a small Gram matrix makes extra
        runs cheap.
      small_n: padded size up to which ``n_restarts_small`` applies (32: the first
        bucket).
      n_steps: most L-BFGS iterations per run.
      gtol: a run stops early once every component of the gradient of the objective
        (per observation, in the raw variables) is below this; the fit starts from the
        previous proposal's, so a few iterations usually do, while a fixed count could
        be too few after the model changed (docs/bayesopt.md).
      linesearch: "backtracking" (cheaper per step) or "zoom" (optax's default).
    """

    deterministic: bool = True
    noise_floor: float = 1e-6
    noise_max: float = 1.0
    noise_prior: tuple = (-4.0, 1.0)
    lengthscale_prior: tuple = (-0.3, 2.0, 0.5)
    lengthscale_floor: float = 0.01
    lengthscale_max: float = 100.0
    signal_bounds: tuple = (0.05, 20.0)
    n_screen: int = 16
    n_restarts: int = 1
    n_restarts_small: int = 3
    small_n: int = 32
    n_steps: int = 30
    gtol: float = 1e-4
    linesearch: str = "backtracking"

    def __post_init__(self):
        if not 0 < self.noise_floor < self.noise_max:
            raise ValueError("need 0 < noise_floor < noise_max")
        lp = self.lengthscale_prior
        if len(lp) not in (2, 3) or not all(s > 0 for s in lp[1:]):
            raise ValueError("lengthscale_prior is (offset, scale) or (offset, "
                             f"scale_short, scale_long), scales > 0; got {lp!r}")
        if not 0 < self.lengthscale_floor < self.lengthscale_max:
            raise ValueError("need 0 < lengthscale_floor < lengthscale_max")
        if not 0 < self.signal_bounds[0] < self.signal_bounds[1]:
            raise ValueError("need 0 < signal_bounds[0] < signal_bounds[1]")
        for name in ("n_restarts", "n_restarts_small"):
            if not 1 <= getattr(self, name) <= self.n_screen + 2:
                raise ValueError(f"need 1 <= {name} <= n_screen + 2")
        if self.n_steps < 1 or self.small_n < 0:
            raise ValueError("need n_steps >= 1 and small_n >= 0")
        if not self.gtol >= 0:
            raise ValueError(f"need gtol >= 0, got {self.gtol!r}")
        if self.linesearch not in ("backtracking", "zoom"):
            raise ValueError(f"linesearch must be 'backtracking' or 'zoom', "
                             f"got {self.linesearch!r}")


class GPParams(NamedTuple):
    """Constrained hyperparameters."""

    lengthscale: jax.Array  # (D,) [unit cube] ARD length scales l
    signal_var: jax.Array   # () [-] s_f^2
    noise_var: jax.Array    # () [-] s_n^2


class GPData(NamedTuple):
    """Training data, padded to a bucket size N."""

    x: jax.Array     # (N, D) [unit cube] inputs u; padded rows arbitrary (0)
    y: jax.Array     # (N,) [-] standardised targets; padded entries 0
    mask: jax.Array  # (N,) bool: True for real observations


class Posterior(NamedTuple):
    """What prediction needs: factor of K and the weights alpha = K^-1 y."""

    params: GPParams
    x: jax.Array      # (N, D) training inputs
    mask: jax.Array   # (N,) bool
    chol: jax.Array   # (N, N) lower Cholesky factor of K + s_n^2 I (padded: identity)
    alpha: jax.Array  # (N,) K^-1 y
    chol_inv: jax.Array  # (N, N) its inverse: predictions are then matmuls only


def _scaled_distance(x1, x2, lengthscale):
    """Inputs over the length scales a = x1 / l, b = x2 / l, and r (n1, n2), r^2."""
    # r^2 = |a|^2 + |b|^2 - 2 a.b (a matmul): on XLA:CPU the (n1, n2, D) difference and
    # its minor-axis sum are slower, forward and gradient (docs/bayesopt.md). The cancellation
    # error, ~1e-16 |a|^2 <= 1e-12 D at the length-scale floor, moves k by ~1e-12 s_f^2,
    # far below the noise floor; clamping at 0 keeps duplicates at r = 0.
    a, b = x1 / lengthscale, x2 / lengthscale
    r2 = jnp.maximum(jnp.sum(a * a, axis=-1)[:, None] + jnp.sum(b * b, axis=-1)[None, :]
                     - 2.0 * (a @ b.T), 0.0)
    # sqrt has an infinite derivative at 0: the double-where keeps gradients finite
    # (k is flat in r at r = 0, so the true derivative there is 0).
    pos = r2 > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)
    return a, r, r2


def matern52(x1, x2, lengthscale, signal_var):
    """(n1, n2) Matern-5/2 ARD covariance between (n1, D) and (n2, D) inputs."""
    _, r, r2 = _scaled_distance(x1, x2, lengthscale)
    return signal_var * (1.0 + SQRT5 * r + (5.0 / 3.0) * r2) * jnp.exp(-SQRT5 * r)


def _box(raw, lo, hi):
    """Value in [lo, hi], log-uniform in sigmoid(raw)."""
    return jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * jax.nn.sigmoid(raw))


def _unbox(v, lo, hi):
    t = (jnp.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
    t = jnp.clip(t, 1e-6, 1 - 1e-6)
    return jnp.log(t) - jnp.log1p(-t)


def constrain(raw, cfg: GPConfig) -> GPParams:
    """GPParams from the unconstrained (D + 2,) vector [raw_l (D), raw_sf2, raw_sn2]."""
    dim = raw.shape[0] - 2
    ls = _box(raw[:dim], cfg.lengthscale_floor, cfg.lengthscale_max)
    sf2 = _box(raw[dim], *cfg.signal_bounds)
    if cfg.deterministic:
        sn2 = jnp.asarray(cfg.noise_floor, raw.dtype)
    else:
        sn2 = _box(raw[dim + 1], cfg.noise_floor, cfg.noise_max)
    return GPParams(ls, sf2, sn2)


def prior_centre(dim: int, cfg: GPConfig):
    """(D + 2,) raw vector at the prior medians (clipped into the boxes)."""
    ls = jnp.full((dim,), math.exp(cfg.lengthscale_prior[0] + 0.5 * math.log(dim)))
    ls = jnp.clip(ls, cfg.lengthscale_floor, cfg.lengthscale_max)
    return jnp.concatenate([_unbox(ls, cfg.lengthscale_floor, cfg.lengthscale_max),
                            _unbox(jnp.ones(1), *cfg.signal_bounds),
                            _unbox(jnp.full((1,), math.exp(cfg.noise_prior[0])),
                                   cfg.noise_floor, cfg.noise_max)])


def log_prior(p: GPParams, cfg: GPConfig):
    """Sum of the priors' log densities in the log variables (constants dropped): split
    normal (or normal) for the length scales, normal for the others."""
    dim = p.lengthscale.shape[0]
    mu = cfg.lengthscale_prior[0] + 0.5 * math.log(dim)
    short, long_ = cfg.lengthscale_prior[1], cfg.lengthscale_prior[-1]
    z = jnp.log(p.lengthscale) - mu
    lp = -0.5 * jnp.sum((z / jnp.where(z < 0, short, long_)) ** 2)
    lp = lp - 0.5 * jnp.log(p.signal_var) ** 2
    if not cfg.deterministic:
        loc, sc = cfg.noise_prior
        lp = lp - 0.5 * ((jnp.log(p.noise_var) - loc) / sc) ** 2
    return lp


def log_marginal_likelihood(p: GPParams, data: GPData):
    """ln N(y | 0, K + s_n^2 I) over the unmasked observations.

    Differentiable in every argument, with a hand-written gradient (``_lml``)."""
    n_obs = jnp.sum(data.mask)
    return (_lml(p.lengthscale, p.signal_var, p.noise_var, data.x, data.y, data.mask)
            - 0.5 * n_obs * LOG_2PI)


def _lml_parts(ls, sf2, sn2, x, y, mask):
    """The value of ``_lml`` and what its gradient and ``posterior`` reuse: the Gram
    matrix K + s_n^2 I over the real rows and columns (padded ones the identity), its
    Cholesky factor, alpha = K^-1 y."""
    n = x.shape[0]
    a, r, r2 = _scaled_distance(x, x, ls)
    e = jnp.exp(-SQRT5 * r)
    both = mask[:, None] & mask[None, :]
    eye = jnp.eye(n, dtype=x.dtype)
    kf = jnp.where(both, sf2 * (1.0 + SQRT5 * r + (5.0 / 3.0) * r2) * e, 0.0)
    chol = jnp.linalg.cholesky(jnp.where(both, kf + sn2 * eye, eye))
    y = jnp.where(mask, y, 0.0)
    alpha = jax.scipy.linalg.cho_solve((chol, True), y)
    value = -0.5 * jnp.dot(y, alpha) - jnp.sum(jnp.log(jnp.diag(chol)))
    return value, (a, r, e, both, eye, kf, chol, alpha)


@jax.custom_vjp
def _lml(ls, sf2, sn2, x, y, mask):
    """-(y^T K^-1 y + ln|K|) / 2 (the log marginal likelihood less its constant)."""
    return _lml_parts(ls, sf2, sn2, x, y, mask)[0]


def _lml_fwd(ls, sf2, sn2, x, y, mask):
    value, res = _lml_parts(ls, sf2, sn2, x, y, mask)
    return value, (ls, sf2, sn2, res)


def _lml_bwd(res, g):
    """The classic gradient: dL = -tr(W dK) / 2 with W = K^-1 - alpha alpha^T.

    Value and gradient by autodiff through the Cholesky factor cost several times the
    value alone; here one explicit K^-1 and O(N^2 D) elementwise work and matmuls, which
    makes a fit faster (docs/bayesopt.md). With
    the kernel's radial derivative dk/dr = -G r, G = 5/3 s_f^2 (1 + sqrt5 r)
    exp(-sqrt5 r), and a = x / l:

        dk_ij / d ln l_d = G_ij (a_id - a_jd)^2,   dk_ij / dx_id = -G_ij (a_id - a_jd) / l_d,

    and with M = W o G (real rows and columns only), sum_ij M_ij (a_id - a_jd)^2 =
    2 sum_i a_id^2 (M 1)_i - 2 sum_i a_id (M a)_id (M symmetric); dividing by l_d gives
    the derivative in l_d itself. Padded rows get no gradient. Reverse mode only (a
    ``custom_vjp``): ``jax.jvp`` or ``jax.hessian`` of the likelihood raise."""
    ls, sf2, sn2, (a, r, e, both, eye, kf, chol, alpha) = res
    kinv = jax.scipy.linalg.cho_solve((chol, True), eye)
    w = jnp.where(both, kinv - alpha[:, None] * alpha[None, :], 0.0)
    m = w * ((5.0 / 3.0) * sf2 * (1.0 + SQRT5 * r) * e)
    m1, ma = jnp.sum(m, axis=1), m @ a
    d_ls = -(jnp.sum(a * a * m1[:, None], axis=0) - jnp.sum(a * ma, axis=0)) / ls
    d_sf2 = -0.5 * jnp.sum(w * kf) / sf2
    d_sn2 = -0.5 * jnp.sum(jnp.diagonal(w))
    d_x = (a * m1[:, None] - ma) / ls
    d_y = -alpha
    return (g * d_ls, g * d_sf2, g * d_sn2, g * d_x, g * d_y, None)


_lml.defvjp(_lml_fwd, _lml_bwd)


def neg_log_posterior(raw, data: GPData, cfg: GPConfig):
    """Objective minimised by ``fit``: -(ln p(y | theta) + ln p(theta)) per observation."""
    p = constrain(raw, cfg)
    n_obs = jnp.maximum(jnp.sum(data.mask), 1)
    return -(log_marginal_likelihood(p, data) + log_prior(p, cfg)) / n_obs


def _lbfgs(f, x0, n_steps, linesearch="zoom", gtol=0.0):
    """L-BFGS from x0: at most n_steps iterations, fewer once |grad|_inf <= gtol."""
    if linesearch == "zoom":
        opt = optax.lbfgs()
    else:
        opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=12, store_grad=True))
    value_and_grad = optax.value_and_grad_from_state(f)

    def step(carry):
        x, state, k, _ = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=f)
        gmax = jnp.max(jnp.where(jnp.isfinite(grad), jnp.abs(grad), jnp.inf))
        # converged at x: keep x (the update from a tiny gradient is not applied)
        done = gmax <= gtol
        x = jnp.where(done, x, optax.apply_updates(x, updates))
        return x, state, k + 1, done

    def cond(carry):
        return (carry[2] < n_steps) & ~carry[3]

    x, *_ = jax.lax.while_loop(cond, step, (x0, opt.init(x0), 0, jnp.asarray(False)))
    return x, f(x)


def fit(key, data: GPData, cfg: GPConfig, warm=None):
    """MAP hyperparameters: screen many starts at once, then L-BFGS from the best few.

    The prior centre, ``warm`` (the previous proposal's fit, when given) and
    ``cfg.n_screen`` random draws around the prior centre are scored in one batch
    (vmapped); the ``cfg.n_restarts`` best (``cfg.n_restarts_small`` for data padded
    to at most ``cfg.small_n`` points) run L-BFGS (at most ``cfg.n_steps``
    iterations, fewer once the gradient is below ``cfg.gtol``) and
    the best result is kept.

    Args:
      key: PRNG key for the random starts.
      data: padded training data, float64.
      warm: optional (D + 2,) raw vector to start from (e.g. the last fit).
    Returns:
      (GPParams, raw (D + 2,), objective value of the best start).
    """
    dim = data.x.shape[1]
    centre = prior_centre(dim, cfg).astype(data.x.dtype)
    warm = centre if warm is None else warm.astype(data.x.dtype)
    noise = jax.random.normal(key, (cfg.n_screen, dim + 2), data.x.dtype)
    pool = jnp.concatenate([warm[None], centre[None], centre[None] + 1.5 * noise], axis=0)
    f = lambda raw: neg_log_posterior(raw, data, cfg)  # noqa: E731
    scores = jax.vmap(f)(pool)
    scores = jnp.where(jnp.isfinite(scores), scores, jnp.inf)
    n_runs = cfg.n_restarts_small if data.x.shape[0] <= cfg.small_n else cfg.n_restarts
    _, idx = jax.lax.top_k(-scores, n_runs)
    # lax.map, not vmap: a batched line-search while_loop runs every start to the
    # slowest one's step count and costs several times the sum of sequential runs
    raws, vals = jax.lax.map(lambda x0: _lbfgs(f, x0, cfg.n_steps, cfg.linesearch,
                                               cfg.gtol), pool[idx])
    vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
    best = jnp.argmin(vals)
    return constrain(raws[best], cfg), raws[best], vals[best]


def posterior(p: GPParams, data: GPData) -> Posterior:
    """Factorise K once for many predictions.

    The factor's inverse is formed here so that ``predict`` needs no LAPACK call: the
    acquisition's L-BFGS line search calls it inside a vmapped while loop, where a
    batched triangular solve hung XLA:CPU at 256 training points (docs/bayesopt.md)."""
    _, (_, _, _, _, eye, _, chol, alpha) = _lml_parts(
        p.lengthscale, p.signal_var, p.noise_var, data.x, data.y, data.mask)
    chol_inv = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    return Posterior(p, data.x, data.mask, chol, alpha, chol_inv)


def predict(post: Posterior, xq):
    """Posterior of the latent f at (Q, D) inputs: mean (Q,), variance (Q,) [-].

    The variance excludes the observation noise and is floored at 1e-12 s_f^2 (rounding
    can make it slightly negative at training inputs).
    """
    p = post.params
    ks = matern52(xq, post.x, p.lengthscale, p.signal_var)
    ks = jnp.where(post.mask[None, :], ks, 0.0)
    mean = ks @ post.alpha
    v = post.chol_inv @ ks.T
    var = p.signal_var - jnp.sum(v * v, axis=0)
    return mean, jnp.maximum(var, 1e-12 * p.signal_var)
