"""One GP-EI proposal, as a pure jitted function of (key, data).

    propose(key, data, candidates, space, cfg) -> u_next

1. Fit the GP hyperparameters (``gp.fit``, several L-BFGS starts at once).
2. Score ``candidates`` (a scrambled Halton set, rotated by a random shift drawn from
   ``key``; integer columns at cell centres) and the incumbent by ln EI.
3. Local search from the incumbent, the best candidate and candidates drawn with
   probability proportional to EI (Optuna's roulette selection), vmapped over starts:
   rounds of L-BFGS ascent of ln EI on the logit of the continuous columns (by default
   with a ladder of step sizes evaluated at once instead of a line search,
   ``ladder.ladder_lbfgs``; optax's zoom line search or projected Adam as options),
   integers held, alternating with a coordinate search over each integer column's
   values (all values when there are at most ``int_grid``, else an even grid of
   ``int_grid`` values plus the current value +- 1, 2, 4, ...), as Optuna's GP sampler
   alternates continuous and discrete moves. Integers never leave their cell centres,
   so nothing is rounded after the fact and a proposal is exactly what the acquisition
   scored.
4. Return the best point found (never worse than the best candidate).

Everything is float64: call inside ``jax.enable_x64(True)``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jax4wis import hostcpu
from jax4wis.bayesopt import acquisition, gp, ladder
from jax4wis.bayesopt.space import Space


@dataclasses.dataclass(frozen=True)
class BOConfig:
    """GP-EI settings.

    Attributes:
      n_initial: quasi-random (scrambled Halton) trials before the GP takes over.
      n_candidates: quasi-random points scored per proposal.
      n_local_starts: local searches per proposal (the incumbent and
        ``n_local_starts - 1`` candidates, chosen by ``start_selection``).
      start_selection: which candidates start the local searches: "roulette" (default:
        the best one, then draws without replacement with probability proportional to
        EI, as Optuna's GP sampler picks its starts; spreads them over the
        acquisition's modes) or "top" (the best by EI, which can put
        every start in one mode; docs/bayesopt.md compares the two).
      local_steps: steps on the continuous columns per local search (per round).
      local_method: how the continuous columns are searched, always on their logit
        (which keeps iterates inside the box): "lbfgs-ladder" (default: L-BFGS whose
        step is the best of a ladder of step sizes evaluated at once,
        ``ladder.ladder_lbfgs``; no while loop, so the vmapped starts cost one batched
        evaluation per step), "lbfgs" (optax's L-BFGS with its zoom line search) or
        "adam" (projected Adam in the unit cube with ``local_lr``; it stalls short of
        optima that L-BFGS reaches, docs/bayesopt.md).
      local_lr: [unit cube] initial Adam step (cosine decay to 1% of it; "adam" only).
      mixed_rounds: continuous/integer alternations when both kinds are present.
      int_grid: integer columns with more values than this are searched on an even
        grid of this many values plus a neighbourhood of the current value.
      output_warp: "yeo-johnson" (observed values power-transformed before the GP fit,
        ``optimizer.warp_outputs``) or "none" (standardised only).
      gp: the surrogate's settings (``deterministic=False`` for noisy objectives).
    """

    n_initial: int = 10
    n_candidates: int = 1024
    n_local_starts: int = 8
    local_steps: int = 30
    local_lr: float = 0.03
    mixed_rounds: int = 3
    int_grid: int = 32
    local_method: str = "lbfgs-ladder"
    start_selection: str = "roulette"
    output_warp: str = "yeo-johnson"
    gp: gp.GPConfig = gp.GPConfig()

    def __post_init__(self):
        for name in ("n_initial", "n_candidates", "n_local_starts", "mixed_rounds",
                     "int_grid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BOConfig.{name} must be an int >= 1, got {v!r}")
        if self.n_local_starts > self.n_candidates + 1:
            raise ValueError("n_local_starts must be <= n_candidates + 1")
        if self.local_steps < 0 or not self.local_lr > 0:
            raise ValueError("need local_steps >= 0 and local_lr > 0")
        if self.output_warp not in ("yeo-johnson", "none"):
            raise ValueError(f"output_warp: 'yeo-johnson' or 'none', got {self.output_warp!r}")
        if self.start_selection not in ("top", "roulette"):
            raise ValueError(f"start_selection: 'top' or 'roulette', "
                             f"got {self.start_selection!r}")
        if self.local_method not in ("lbfgs-ladder", "lbfgs", "adam"):
            raise ValueError(f"local_method: 'lbfgs-ladder', 'lbfgs' or 'adam', "
                             f"got {self.local_method!r}")
        if not isinstance(self.gp, gp.GPConfig):
            raise ValueError("BOConfig.gp must be a GPConfig")


def bucket(n: int) -> int:
    """Padded training-set size for n observations: 32, 64, 128, ... (one compile each;
    below 32 points the padding costs less than another compilation)."""
    return max(32, 1 << max(0, int(n - 1)).bit_length())


# ---- integer columns inside jit ----
def _int_cols(space: Space):
    """Static per-integer-column constants: (col, a, b, lo, hi, log)."""
    return [(i, *space._int_consts(i)) for i in space.int_index]


def _u_to_k(u, a, b, lo, hi, lg):
    t = a + u * (b - a)
    return jnp.clip(jnp.round(jnp.exp(t) if lg else t), lo, hi)


def _k_to_u(k, a, b, lg):
    return ((jnp.log(k) if lg else k) - a) / (b - a)


def snap(u, space: Space):
    """(..., D) u with integer columns at their cell centres (jnp)."""
    for i, a, b, lo, hi, lg in _int_cols(space):
        u = u.at[..., i].set(_k_to_u(_u_to_k(u[..., i], a, b, lo, hi, lg), a, b, lg))
    return u


def _int_candidates(u_i, a, b, lo, hi, lg, grid):
    """u values to try for one integer column, the current one first."""
    n = hi - lo + 1
    if n <= grid:
        ks = jnp.arange(lo, hi + 1, dtype=u_i.dtype)
    else:
        g = np.unique(np.clip(np.round(
            np.exp(a + (np.arange(grid) + 0.5) / grid * (b - a)) if lg
            else a + (np.arange(grid) + 0.5) / grid * (b - a)), lo, hi))
        offs = 2.0 ** np.arange(int(math.floor(math.log2(n - 1))) + 1)
        k = _u_to_k(u_i, a, b, lo, hi, lg)
        ks = jnp.concatenate([jnp.asarray(g, u_i.dtype),
                              jnp.clip(k + jnp.concatenate([offs, -offs]), lo, hi)])
    return jnp.concatenate([u_i[None], _k_to_u(ks, a, b, lg)])


def _local_search(score, u0, space: Space, cfg: BOConfig):
    """Ascend ``score`` ((D,) -> ()) from u0; returns (u, score(u))."""
    cont = jnp.asarray(~space.is_int, u0.dtype)
    n_cont = int(np.sum(~space.is_int))
    ints = _int_cols(space)
    rounds = cfg.mixed_rounds if (ints and n_cont) else 1
    steps = cfg.local_steps // rounds if n_cont else 0
    value_and_grad = jax.value_and_grad(score)

    def ascend(u):
        opt = optax.adam(optax.cosine_decay_schedule(cfg.local_lr, max(steps, 1), 0.01))

        def body(carry, _):
            u, state, u_best, f_best = carry
            f, g = value_and_grad(u)
            # Adam is not monotone: keep the best point visited
            better = f > f_best
            u_best = jnp.where(better, u, u_best)
            f_best = jnp.where(better, f, f_best)
            g = jnp.where(jnp.isfinite(g), g, 0.0) * cont
            upd, state = opt.update(-g, state, u)
            return (jnp.clip(u + upd, 0.0, 1.0), state, u_best, f_best), None

        init = (u, opt.init(u), u, jnp.asarray(-jnp.inf, u.dtype))
        (u_last, _, u_best, f_best), _ = jax.lax.scan(body, init, None, length=steps)
        return jnp.where(score(u_last) > f_best, u_last, u_best)

    def logit_frame(u):
        """The continuous columns' logit at u, and its inverse with the integer columns
        held at u (the box is open: the logit keeps every iterate inside)."""
        uc = jnp.clip(u, 1e-9, 1 - 1e-9)
        return (jnp.log(uc) - jnp.log1p(-uc),
                lambda z: jnp.where(cont > 0, jax.nn.sigmoid(z), u))

    def ascend_lbfgs(u):
        # optax L-BFGS (zoom line search) on the logit; the best point is kept
        z0, to_u = logit_frame(u)

        def neg(z):
            v = score(to_u(z))
            return -jnp.where(jnp.isfinite(v), v, -1e30)

        opt = optax.lbfgs(memory_size=10)
        vg = optax.value_and_grad_from_state(neg)

        def body(carry, _):
            z, state, z_best, f_best = carry
            f, g = vg(z, state=state)
            better = f < f_best
            z_best = jnp.where(better, z, z_best)
            f_best = jnp.where(better, f, f_best)
            g = jnp.where(jnp.isfinite(g), g, 0.0) * cont
            upd, state = opt.update(g, state, z, value=f, grad=g, value_fn=neg)
            return (z + upd, state, z_best, f_best), None

        init = (z0, opt.init(z0), z0, jnp.asarray(jnp.inf, u.dtype))
        (z_last, _, z_best, f_best), _ = jax.lax.scan(body, init, None, length=steps)
        z = jnp.where(neg(z_last) < f_best, z_last, z_best)
        # never worse than the start
        return jnp.where(score(to_u(z)) >= score(u), to_u(z), u)

    def ascend_ladder(u):
        z0, to_u = logit_frame(u)
        z, _ = ladder.ladder_lbfgs(lambda z: -score(to_u(z)), z0, steps, mask=cont)
        # never worse than the start (u itself, not its clipped logit's image)
        return jnp.where(score(to_u(z)) >= score(u), to_u(z), u)

    ascenders = {"lbfgs-ladder": ascend_ladder, "lbfgs": ascend_lbfgs, "adam": ascend}
    u = u0
    for _ in range(rounds):
        if steps:
            u = ascenders[cfg.local_method](u)
        for i, a, b, lo, hi, lg in ints:
            cand_u = _int_candidates(u[i], a, b, lo, hi, lg, cfg.int_grid)
            pts = jnp.broadcast_to(u, (cand_u.shape[0], u.shape[0])).at[:, i].set(cand_u)
            vals = jax.vmap(score)(pts)
            u = pts[jnp.argmax(jnp.where(jnp.isnan(vals), -jnp.inf, vals))]
    return u, score(u)


def start_indices(key, log_ei, k: int, method: str = "roulette"):
    """Indices of the k candidates that start local searches, the best one first.

    "top": the k largest ``log_ei``. "roulette": the largest, then k - 1 drawn without
    replacement with probability proportional to EI = exp(log_ei), one after the other
    (Gumbel top-k: perturbing ln EI by independent Gumbel noise and taking the largest
    draws exactly that sequence; Optuna draws the same with NumPy's ``choice``).
    ``-inf`` entries (NaN scores) are taken, lowest index first, only when nothing else
    is left; no index is repeated (k <= len(log_ei))."""
    if method == "top" or k < 2:
        return jax.lax.top_k(log_ei, k)[1]
    i_max = jnp.argmax(log_ei)
    g = jax.random.gumbel(key, log_ei.shape, log_ei.dtype)
    lowest = jnp.finfo(log_ei.dtype).min  # below every finite ln EI + noise, above -inf
    logits = jnp.where(jnp.isfinite(log_ei), log_ei + g, lowest)
    logits = jnp.where(jnp.arange(log_ei.shape[0]) == i_max, -jnp.inf, logits)
    return jnp.concatenate([i_max[None], jax.lax.top_k(logits, k - 1)[1]])


@hostcpu.jit(static_argnames=("space", "cfg"))
def propose(seed_and_index, data: gp.GPData, candidates, warm, space: Space,
            cfg: BOConfig):
    """Next point to evaluate.

    Args:
      seed_and_index: (2,) uint32 [seed, trial index]; the trial's key is
        ``fold_in(key(seed), index)`` (fit restarts, the candidate shift and the
        roulette draws of the local-search starts). Built
        inside so that one ask is one dispatch.
      data: padded training data (u in the unit cube, standardised y), float64.
      candidates: (C, D) [unit cube] base quasi-random set (rotated here per key).
      warm: (D + 2,) raw GP hyperparameters to start the fit from (the last fit, or
        ``gp.prior_centre``).
      space: the search space (static).
      cfg: settings (static).
    Returns:
      dict with ``u`` (D,) [unit cube] next point, ``log_ei`` () its ln EI
      [standardised-y units], ``gp`` the fitted GPParams, ``raw`` (D + 2,) the same
      unconstrained (the next proposal's ``warm``), ``nlp`` () the fit objective.
    """
    key = jax.random.fold_in(jax.random.key(seed_and_index[0]), seed_and_index[1])
    k_fit, k_shift = jax.random.split(key)
    params, raw, nlp = gp.fit(k_fit, data, cfg.gp, warm)
    post = gp.posterior(params, data)
    if cfg.gp.deterministic:
        y_obs = jnp.where(data.mask, data.y, jnp.inf)
    else:  # noisy: the incumbent is the best posterior mean at an observed input
        y_obs = jnp.where(data.mask, gp.predict(post, data.x)[0], jnp.inf)
    i_best = jnp.argmin(y_obs)
    best = y_obs[i_best]

    def score_batch(u):
        mean, var = gp.predict(post, u)
        return acquisition.log_ei(mean, var, best)

    score = lambda u: score_batch(u[None])[0]  # noqa: E731

    shift = jax.random.uniform(k_shift, (candidates.shape[1],), candidates.dtype)
    cand = snap(jnp.mod(candidates + shift, 1.0), space)
    cand_val = score_batch(cand)
    cand_val = jnp.where(jnp.isnan(cand_val), -jnp.inf, cand_val)
    top = start_indices(jax.random.fold_in(key, 2), cand_val, cfg.n_local_starts - 1,
                        cfg.start_selection)
    starts = jnp.concatenate([data.x[i_best][None], cand[top]], axis=0)
    u_loc, v_loc = jax.vmap(lambda u0: _local_search(score, u0, space, cfg))(starts)
    v_loc = jnp.where(jnp.isnan(v_loc), -jnp.inf, v_loc)
    j = jnp.argmax(v_loc)
    i_raw = jnp.argmax(cand_val)
    take_local = v_loc[j] >= cand_val[i_raw]
    u = jnp.where(take_local, u_loc[j], cand[i_raw])
    return {"u": u, "log_ei": jnp.maximum(v_loc[j], cand_val[i_raw]), "gp": params,
            "raw": raw, "nlp": nlp}
