"""Tuning the controllers through the differentiable closed loop (``jax4wis tune-controller``).

The eight tuned numbers (``PARAM_NAMES``) are the MPC weights Q (``q_phi``, ``q_y``) and
R (``r``), and the DYC's side-slip weight ``eta``, switching and proportional gains
``k1``, ``k2``, boundary layer ``phi`` and yaw-rate lag ``tau_r``. Both methods search
their logarithms (all are positive scales), in a box of ``range_factor`` either side of
the starting point (``mpc.TUNED`` and ``DYCConfig()``'s gains):

* ``gradient``: Adam (optax) on ``jax.value_and_grad`` of the surrogate below through the
  whole closed loop: plant, estimator, APF, MPC (its QP by implicit differentiation,
  ``qp.solve_implicit``) and DYC, one ``jax.checkpoint`` per control step;
* ``bayes``: the GP-EI optimiser of ``jax4wis.bayesopt`` on the same surrogate (forward
  runs only).

The surrogate (``SurrogateConfig``), per scenario and then averaged over the batch:

    J = dep_p / dep_scale + w_beta beta_rms / beta_scale
        + w_steer steer_rate_rms / steer_scale + w_mz mz_rms / mz_scale

with dep_p = (mean_t dev^p)^(1/p) (p = 4: between the RMS and the maximum, and smooth)
of the departure dev = Y - Y_ref(X) from the scenario's APF path from the start (the
one ``metrics.compute`` uses), beta the true side-slip, the steer rate of the four
wheels and the DYC's yaw-moment request. Scenarios are random friction scenarios
(``scenario_specs``): a full-width low-mu patch of random friction, place and length
over a random obstacle distance and speed. Training and held-out scenarios come from
different seeds. Wall times exclude compilation (each method's compile time is
reported apart).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jax4wis import apf, closed_loop, dyc, mpc, qp, units
from jax4wis.params import VehicleParams

PARAM_NAMES = ("q_phi", "q_y", "r", "eta", "k1", "k2", "phi", "tau_r")
METHODS = ("gradient", "bayes")
FORMAT = "jax4wis-tune-controller/1"


@struct.dataclass
class ControllerParams:
    """The tuned numbers as a pytree: the MPC weights and the DYC gains."""

    weights: mpc.MPCWeights
    gains: dyc.DYCGains

    @classmethod
    def default(cls) -> "ControllerParams":
        w = mpc.TUNED
        f = jnp.result_type(float)
        return cls(mpc.MPCWeights(*(jnp.asarray(getattr(w, k), f) for k in PARAM_NAMES[:3])),
                   dyc.DYCConfig().gains())

    def vector(self) -> jax.Array:
        return jnp.stack([jnp.asarray(getattr(self.weights, k)) for k in PARAM_NAMES[:3]]
                         + [jnp.asarray(getattr(self.gains, k)) for k in PARAM_NAMES[3:]])

    @classmethod
    def from_vector(cls, v) -> "ControllerParams":
        return cls(mpc.MPCWeights(q_phi=v[0], q_y=v[1], r=v[2]),
                   dyc.DYCGains(eta=v[3], k1=v[4], k2=v[5], phi=v[6], tau_r=v[7]))


@dataclasses.dataclass(frozen=True)
class SurrogateConfig:
    """Weights and scales of the smooth closed-loop metric (module docstring)."""

    dep_power: int = 4
    dep_scale: float = 0.1                   # [m]
    beta_weight: float = 0.5
    beta_scale: float = units.deg(1.0)       # [rad]
    steer_weight: float = 0.1
    steer_scale: float = units.deg(20.0)     # [rad/s]
    mz_weight: float = 0.05
    mz_scale: float = 1000.0                 # [N m]

    def __post_init__(self):
        if self.dep_power < 2 or self.dep_power % 2:
            raise ValueError(f"dep_power: an even integer >= 2, got {self.dep_power}")
        for f in dataclasses.fields(self):
            if f.name.endswith("_scale") and not getattr(self, f.name) > 0:
                raise ValueError(f"{f.name}: must be > 0")
            if f.name.endswith("_weight") and not getattr(self, f.name) >= 0:
                raise ValueError(f"{f.name}: must be >= 0")


@dataclasses.dataclass(frozen=True)
class Setup:
    """What a tuning run optimises (stored in the run folder; a resume must match).

    Attributes:
      controller, estimator: the loop's (``closed_loop.CONTROLLERS``/``ESTIMATORS``;
        ``lstm`` uses the shipped weights).
      seconds: [s] closed-loop horizon of each scenario.
      n_scenarios: training scenarios (and as many held-out ones).
      seed: training scenarios' seed; the held-out ones use seed + 1000.
      range_factor: the search box is [x0 / f, x0 f] around the starting point.
      qp_tol: the MPC's QP tolerance (None: ``MPCConfig``'s 1e-3).
      float64: run the loop in float64 (``jax.enable_x64``).
      surrogate: the metric.

    Why float64 and QPs to 1e-8 by default: the gradient is that of the exact QP
    solutions. Measured on the default 8 scenarios x 4 s (README, "Tuning the
    controllers"): in
    float32 with the loop's 1e-3 QP tolerance the gradient's norm was 62 while the
    surrogate's actual slope along it was under 1 (and the surrogate rose along -g):
    unconverged or unpolished QPs and float32 rounding make J rough at the scale of
    1e-3 steps, and the exact derivative of a rough function is no guide. In float64
    with QPs to 1e-8 the gradient predicted the first decrease to 2 digits (norm 0.88)
    and J fell steadily along -g. Both methods optimise the same (float64) objective.
    """

    controller: str = "4wisd-dyc"
    estimator: str = "oracle"
    seconds: float = 4.0
    n_scenarios: int = 8
    seed: int = 0
    range_factor: float = 10.0
    qp_tol: float | None = 1e-8
    float64: bool = True
    surrogate: SurrogateConfig = SurrogateConfig()

    def __post_init__(self):
        if self.controller != "4wisd-dyc":
            raise ValueError(f"controller: the tuned numbers are the MPC's and the DYC's, "
                             f"so 4wisd-dyc only (got {self.controller!r}: the DYC gains "
                             "would do nothing)")
        if self.estimator not in closed_loop.ESTIMATORS:
            raise ValueError(f"estimator: one of {closed_loop.ESTIMATORS}")
        if not self.seconds >= 0.05 or not self.n_scenarios >= 1 or not self.range_factor > 1:
            raise ValueError(f"need seconds >= 0.05 (a few control steps), n_scenarios >= 1 "
                             f"and range_factor > 1; got {self.seconds}, {self.n_scenarios}, "
                             f"{self.range_factor}")

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def scenario_specs(n: int, seed: int) -> list[dict]:
    """Random friction scenarios (host-side, seeded): a full-width patch of friction
    0.15-0.6 starting 15-35 m ahead and 20-50 m long, an obstacle in the lane 35-50 m
    ahead, 60-90 km/h."""
    return closed_loop.random_specs(n, seed, 11, mu_low=(0.15, 0.6), patch_start=(15.0, 35.0),
                                    patch_length=(20.0, 50.0), speed_kmh=(60.0, 90.0),
                                    obstacle_x=(35.0, 50.0))


def scenarios(specs) -> closed_loop.Scenario:
    """A stacked Scenario batch of ``scenario_specs`` entries."""
    return jax.tree.map(lambda *v: jnp.stack(v),
                        *[closed_loop.scenario_from_spec(sp) for sp in specs])


def loop_config(setup: Setup) -> closed_loop.LoopConfig:
    m = mpc.MPCConfig()
    if setup.qp_tol is not None:
        m = dataclasses.replace(m, qp_tol=setup.qp_tol, qp_maxiter=max(m.qp_maxiter, 3000))
    return closed_loop.LoopConfig(controller=setup.controller, estimator=setup.estimator,
                                  dyc=dyc.DYCConfig(mu_mode="oracle"), mpc=m)


def terms(log, scene: apf.Scene, speed, seconds, dt, sc: SurrogateConfig) -> dict:
    """The surrogate's four terms of one run (module docstring), in their units, and
    the largest departure (reported, not optimised)."""
    n_ref = int(round(seconds * 1.2 / dt))
    _, y_ref, x_ref = apf.local_path(scene, 0.0, 0.0, speed, n_ref, dt)
    dev = log.y - jnp.interp(log.x, x_ref, y_ref)
    p = sc.dep_power
    tiny = jnp.asarray(1e-12, dev.dtype)
    dep = (jnp.mean(dev**p) + tiny) ** (1.0 / p)
    beta = jnp.sqrt(jnp.mean(log.beta**2) + tiny)
    steer = jnp.sqrt(jnp.mean((jnp.diff(log.delta, axis=0) / dt) ** 2) + tiny)
    mz = jnp.sqrt(jnp.mean(log.mz**2) + tiny)
    return {"departure_m": dep, "beta_rms_rad": beta, "steer_rate_rms_rad_s": steer,
            "mz_rms_Nm": mz, "max_departure_m": jnp.max(jnp.abs(dev))}


def combine(t: dict, sc: SurrogateConfig):
    return (t["departure_m"] / sc.dep_scale
            + sc.beta_weight * t["beta_rms_rad"] / sc.beta_scale
            + sc.steer_weight * t["steer_rate_rms_rad_s"] / sc.steer_scale
            + sc.mz_weight * t["mz_rms_Nm"] / sc.mz_scale)


def make_objective(setup: Setup, params: VehicleParams | None = None, lstm_est=None,
                   checkpoint: bool = True):
    """``objective(log_theta (8,), scenario batch) -> (J, aux)``, pure and differentiable.

    aux, per scenario: J, the terms of ``terms``, ``left_road`` and ``qp_failures``.
    ``log_theta`` is the natural log of the eight numbers in ``PARAM_NAMES`` order.
    """
    params = VehicleParams() if params is None else params
    cfg = loop_config(setup)
    dt = cfg.plant.control_dt
    n_steps = int(round(setup.seconds / dt))
    sc = setup.surrogate

    def one(cp, scen, est):
        _, log = closed_loop.simulate(params, cp.weights, scen, n_steps, cfg, est,
                                      gains=cp.gains, checkpoint=checkpoint)
        t = terms(log, scen.scene, scen.speed, setup.seconds, dt, sc)
        # a wheel beyond a road edge (as ``metrics.compute``), for the report only
        wy = (log.y[:, None] + params.wheel_x * jnp.sin(log.psi)[:, None]
              + params.wheel_y * jnp.cos(log.psi)[:, None])
        t["left_road"] = jnp.any(wy < scen.scene.edge_right) | jnp.any(wy > scen.scene.edge_left)
        # steps whose QP did not converge (the MPC held its input; no gradient from them)
        t["qp_failures"] = jnp.sum(log.qp_status != qp.SOLVED)
        return combine(t, sc), t

    def objective(log_theta, scens):
        cp = ControllerParams.from_vector(jnp.exp(log_theta))
        j, t = jax.vmap(one, in_axes=(None, 0, None))(cp, scens, lstm_est)
        return jnp.mean(j), {"J": j, **t}

    return objective


def log_bounds(x0: np.ndarray, factor: float):
    lx = np.log(np.asarray(x0, np.float64))
    return lx - math.log(factor), lx + math.log(factor)


# --- the tuning run -----------------------------------------------------------------

def _json_write(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_jsonl(path) -> list:
    """Lines of a JSON-lines file; a torn last line (a crash mid-write) is dropped."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        text = f.read()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    out = []
    for k, ln in enumerate(lines):
        try:
            out.append(json.loads(ln))
        except json.JSONDecodeError:
            raise ValueError(f"{path}: line {k + 1} is not JSON (corrupt run folder)") from None
    return out


def _rewrite_jsonl(path, rows):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(r, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _finite(x) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, np.float64))))


class Problem:
    """A Setup's compiled objective on its training and held-out scenario batches."""

    def __init__(self, setup: Setup, lstm_est=None, log=print):
        self.setup = setup
        self.specs = {"train": scenario_specs(setup.n_scenarios, setup.seed),
                      "held_out": scenario_specs(setup.n_scenarios, setup.seed + 1000)}
        self.scens = {k: scenarios(v) for k, v in self.specs.items()}
        self.x0 = np.asarray(ControllerParams.default().vector(), np.float64)
        self.lo, self.hi = log_bounds(self.x0, setup.range_factor)
        # the yaw-rate lag is Euler-discretised: below one control period it would
        # overshoot (dt / tau_r > 1); at it the lag vanishes
        i = PARAM_NAMES.index("tau_r")
        self.lo[i] = max(self.lo[i], math.log(loop_config(setup).plant.control_dt))
        self.objective = make_objective(setup, lstm_est=lstm_est)
        self._fwd = self._vg = None
        self.compile_s = {}
        self.log = log

    def _compile(self, kind):
        t0 = time.perf_counter()
        theta = jnp.asarray(np.log(self.x0), jnp.result_type(float))
        if kind == "fwd":
            f = jax.jit(self.objective)
        else:
            f = jax.jit(jax.value_and_grad(self.objective, has_aux=True))
        c = f.lower(theta, self.scens["train"]).compile()
        self.compile_s[kind] = time.perf_counter() - t0
        return c

    def prepare(self, kind):
        """Compile the forward (``"fwd"``) or gradient (``"grad"``) function now, outside
        any timed loop."""
        if kind == "fwd" and self._fwd is None:
            self.log("compiling the closed loop (forward) ...")
            self._fwd = self._compile("fwd")
        if kind == "grad" and self._vg is None:
            self.log("compiling the closed loop's gradient (a minute or two) ...")
            self._vg = self._compile("grad")

    def forward(self, log_theta, which="train"):
        """(J, aux) at ``log_theta`` on a scenario batch, as host floats / arrays."""
        self.prepare("fwd")
        j, aux = self._fwd(jnp.asarray(log_theta, jnp.result_type(float)), self.scens[which])
        return float(j), jax.tree.map(np.asarray, aux)

    def value_and_grad(self, log_theta):
        self.prepare("grad")
        (j, aux), g = self._vg(jnp.asarray(log_theta, jnp.result_type(float)),
                               self.scens["train"])
        return float(j), jax.tree.map(np.asarray, aux), np.asarray(g, np.float64)


def _theta_dict(log_theta) -> dict:
    return {k: float(v) for k, v in zip(PARAM_NAMES, np.exp(np.asarray(log_theta)))}


_TERMS = ("departure_m", "beta_rms_rad", "steer_rate_rms_rad_s", "mz_rms_Nm")


def _summ(j, aux) -> dict:
    return {"J": j, **{k: float(np.mean(aux[k])) for k in _TERMS},
            "qp_failures": int(np.sum(aux["qp_failures"]))}


def _save_state(path, **arrays):
    tmp = path + ".tmp.npz"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run_gradient(prob: Problem, out_dir, steps: int, budget_s: float | None, lr: float,
                 progress=True) -> list:
    """Adam on the log-parameters; ``steps`` gradient evaluations (the first at the
    start), or fewer when ``budget_s`` of wall time (compilation excluded, summed over
    resumes) is spent. A non-finite evaluation steps back halfway to the last finite
    point and halves the step size. Resumes from ``out_dir/state.npz`` (a resume must
    use the same ``lr``). Returns the history rows."""
    import optax
    from tqdm.auto import tqdm

    from jax4wis import bayesopt as bo

    os.makedirs(out_dir, exist_ok=True)
    hist_path, state_path = (os.path.join(out_dir, n) for n in ("history.jsonl", "state.npz"))
    opt = optax.chain(optax.clip_by_global_norm(1.0),
                      optax.inject_hyperparams(optax.adam)(learning_rate=lr))
    theta = np.log(prob.x0)
    theta_ok = theta.copy()   # the last point whose evaluation was finite
    state = opt.init(jnp.asarray(theta))
    hist = _read_jsonl(hist_path)
    if hist and os.path.exists(state_path):
        try:
            with np.load(state_path) as z:
                n_done, lr0 = int(z["step"]), float(z["lr0"])
                leaves = [z[f"leaf{i}"] for i in range(int(z["n_leaves"]))]
                theta = np.asarray(z["theta"], np.float64)
                theta_ok = np.asarray(z["theta_ok"], np.float64)
        except Exception as e:  # noqa: BLE001 (zip, key and value errors alike)
            raise ValueError(f"{state_path}: unreadable ({type(e).__name__}: {e}); "
                             "remove the gradient/ folder to start it again") from None
        if lr0 != lr:
            raise ValueError(f"{out_dir} was run with --lr {lr0:g}; resume with the same, "
                             "or use another --out")
        if n_done > len(hist):
            raise ValueError(f"{state_path}: {n_done} steps, but {hist_path} has "
                             f"{len(hist)} rows (corrupt run folder)")
        state = jax.tree.unflatten(jax.tree.structure(state), [jnp.asarray(v) for v in leaves])
        hist = hist[:n_done]
    else:
        hist = []
    _rewrite_jsonl(hist_path, hist)
    elapsed = hist[-1]["elapsed_s"] if hist else 0.0
    if len(hist) < steps and (budget_s is None or elapsed < budget_s):
        prob.prepare("grad")
    bar = tqdm(total=steps, initial=len(hist), disable=not progress, desc="gradient",
               unit="step")
    try:
        while len(hist) < steps and (budget_s is None or elapsed < budget_s):
            t0 = time.perf_counter()
            j, aux, g = prob.value_and_grad(theta)
            ok = math.isfinite(j) and _finite(g)
            hp = state[1].hyperparams
            row = {"step": len(hist), "theta": _theta_dict(theta), "finite": ok,
                   **(_summ(j, aux) if ok else {"J": None}),
                   "grad_norm": float(np.linalg.norm(g)) if ok else None,
                   "lr": float(hp["learning_rate"])}
            if ok:
                theta_ok = theta
                upd, state = opt.update(jnp.asarray(g), state)
                theta = np.clip(theta + np.asarray(upd, np.float64), prob.lo, prob.hi)
            elif np.array_equal(theta, theta_ok):
                raise FloatingPointError(
                    f"the closed loop is not finite at {_theta_dict(theta)} (the start or "
                    "the last finite point): nothing to step back to")
            else:
                # step back halfway to the last finite point, with half the step size
                theta = theta_ok + 0.5 * (theta - theta_ok)
                hp["learning_rate"] = 0.5 * hp["learning_rate"]
            elapsed += time.perf_counter() - t0
            row["elapsed_s"] = elapsed
            # the row first, then the state it leads to: a crash between the two
            # repeats this step on resume (the history is cut to the state's count)
            bo.append_log(hist_path, row)
            hist.append(row)
            leaves = jax.tree.leaves(state)
            _save_state(state_path, step=len(hist), theta=theta, theta_ok=theta_ok, lr0=lr,
                        n_leaves=len(leaves),
                        **{f"leaf{i}": np.asarray(v) for i, v in enumerate(leaves)})
            bar.update(1)
            bar.set_postfix_str(f"J={j:.4g}" if ok else "non-finite")
    finally:
        bar.close()
    return hist


def search_space(prob: Problem):
    from jax4wis import bayesopt as bo

    return bo.Space(tuple(bo.Real(k, float(np.exp(a)), float(np.exp(b)), log=True)
                          for k, a, b in zip(PARAM_NAMES, prob.lo, prob.hi)))


def run_bayes(prob: Problem, out_dir, trials: int, budget_s: float | None,
              progress=True) -> list:
    """GP-EI (``jax4wis.bayesopt``) on the same surrogate; the first trial is the
    starting point, then the optimiser's own. Elapsed time includes its proposals.
    ``budget_s`` is summed over resumes. Resumes from ``out_dir/trials.jsonl``. Returns
    the history rows."""
    from tqdm.auto import tqdm

    from jax4wis import bayesopt as bo

    os.makedirs(out_dir, exist_ok=True)
    log_path, hist_path = (os.path.join(out_dir, n) for n in ("trials.jsonl", "history.jsonl"))
    # a resumed run goes on with the settings it began with, even under newer defaults
    opt = bo.open_run(search_space(prob), prob.setup.seed, log_path)
    hist = _read_jsonl(hist_path)[:len(opt.trials)]
    _rewrite_jsonl(hist_path, hist)
    elapsed = hist[-1]["elapsed_s"] if hist else 0.0
    prob.prepare("fwd")
    bar = tqdm(total=trials, initial=len(hist), disable=not progress, desc="GP-EI",
               unit="trial")
    start = _theta_dict(np.log(prob.x0))
    try:
        while len(opt.trials) < trials and (budget_s is None or elapsed < budget_s):
            t0 = time.perf_counter()
            params = opt.ask() if opt.trials else dict(start)
            theta = np.log([params[k] for k in PARAM_NAMES])
            j, aux = prob.forward(theta)
            ok = math.isfinite(j)
            trial = opt.tell(params, j if ok else None,
                             reason=None if ok else "non-finite surrogate",
                             wall_s=time.perf_counter() - t0)
            elapsed += time.perf_counter() - t0
            row = {"step": trial.index, "theta": _theta_dict(theta), "finite": ok,
                   **(_summ(j, aux) if ok else {"J": None}), "phase": trial.phase,
                   "elapsed_s": elapsed}
            # the row first, then the optimiser's log: a crash between the two repeats
            # this trial on resume (the history is cut to the log's trials)
            bo.append_log(hist_path, row)
            hist.append(row)
            bo.append_log(log_path, trial.to_json())
            bar.update(1)
            b = opt.best
            bar.set_postfix_str("" if b is None else f"best={b.value:.4g}")
    finally:
        bar.close()
    return hist


def best_row(hist):
    ok = [r for r in hist if r.get("finite") and r.get("J") is not None]
    return min(ok, key=lambda r: r["J"]) if ok else None


def held_out(prob: Problem, theta_dict: dict) -> dict:
    theta = np.log([theta_dict[k] for k in PARAM_NAMES])
    j, aux = prob.forward(theta, "held_out")
    out = _summ(j, aux)
    out["max_departure_m_mean"] = float(np.mean(aux["max_departure_m"]))
    out["max_departure_m_worst"] = float(np.max(aux["max_departure_m"]))
    out["left_road"] = int(np.sum(aux["left_road"]))
    out["J_per_scenario"] = [float(v) for v in aux["J"]]
    return out


def tune(out, setup: Setup = Setup(), methods=METHODS, steps: int = 100, trials: int = 150,
         budget_s: float | None = 300.0, lr: float = 0.05, progress=True, log=print,
         lstm_est=None, problem: "Problem | None" = None) -> dict:
    """Tune by each of ``methods`` into the run folder ``out`` (resumable: the same
    command again continues; a folder made with another Setup is refused). Writes
    summary.json, tuning.png and report.md covering every method the folder holds.
    ``problem``: an already compiled Problem of ``setup`` to reuse. Returns the summary."""
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValueError(f"methods: from {METHODS}, got {list(methods)}")
    if steps < 1 or trials < 1 or (budget_s is not None and not budget_s > 0):
        raise ValueError("need steps >= 1, trials >= 1 and budget_s > 0")
    os.makedirs(out, exist_ok=True)
    setup_path = os.path.join(out, "setup.json")
    want = {"format": FORMAT, "setup": setup.to_json()}
    if os.path.exists(setup_path):
        try:
            with open(setup_path) as f:
                have = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{setup_path}: unreadable ({e})") from None
        if have != want:
            old_s = have.get("setup", {}) if isinstance(have, dict) else {}
            diff = sorted(k for k in set(old_s) | set(want["setup"])
                          if old_s.get(k) != want["setup"].get(k))
            raise ValueError(f"{out} holds a run with another setup (differs in "
                             f"{', '.join(diff) or 'format'}); use another --out, or the "
                             "same options to resume")
    else:
        _json_write(setup_path, want)
    if problem is not None and problem.setup != setup:
        raise ValueError("problem: made for another setup")
    if setup.estimator == "lstm" and lstm_est is None and problem is None:
        from jax4wis import lstm
        lstm_est, _ = lstm.load(lstm.DEFAULT_WEIGHTS)
        if setup.float64:   # the network then runs in float64 too (it computes in its
            with jax.enable_x64(True):   # weights' dtype)
                lstm_est = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), lstm_est)
    with jax.enable_x64(setup.float64):
        return _tune(out, setup, methods, steps, trials, budget_s, lr, progress, log, lstm_est,
                     problem)


def _tune(out, setup, methods, steps, trials, budget_s, lr, progress, log, lstm_est, problem):
    prob = Problem(setup, lstm_est=lstm_est, log=log) if problem is None else problem
    _json_write(os.path.join(out, "scenarios.json"), prob.specs)
    for m in methods:
        log(f"tune-controller: {m}")
        if m == "gradient":
            run_gradient(prob, os.path.join(out, m), steps, budget_s, lr, progress)
        else:
            run_bayes(prob, os.path.join(out, m), trials, budget_s, progress)
    summary = summarise(prob, out)
    _json_write(os.path.join(out, "summary.json"), summary)
    plot(summary, os.path.join(out, "tuning.png"))
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write(report(summary))
    return summary


def summarise(prob: Problem, out) -> dict:
    """Before/after numbers of every method in ``out`` (held-out runs evaluated now)."""
    start = _theta_dict(np.log(prob.x0))
    j0, aux0 = prob.forward(np.log(prob.x0))
    s = {"format": FORMAT, "setup": prob.setup.to_json(), "param_names": list(PARAM_NAMES),
         "start": {"theta": start, "train": _summ(j0, aux0),
                   "held_out": held_out(prob, start)},
         "methods": {}, "machine": _machine()}
    for m in METHODS:
        hist = _read_jsonl(os.path.join(out, m, "history.jsonl"))
        if not hist:
            continue
        b = best_row(hist)
        s["methods"][m] = {
            "evaluations": len(hist), "elapsed_s": hist[-1]["elapsed_s"],
            "failed": sum(not r["finite"] for r in hist),
            "curve": [[r["elapsed_s"], r["J"]] for r in hist],
            "best": None if b is None else {"step": b["step"], "theta": b["theta"],
                                            "train": {k: b[k] for k in ("J",) + _TERMS},
                                            "held_out": held_out(prob, b["theta"])}}
    # compile times of this process, else those of the run's earlier summary
    prev = {}
    try:
        with open(os.path.join(out, "summary.json")) as f:
            prev = json.load(f).get("compile_s", {})
    except (OSError, ValueError):
        pass
    s["compile_s"] = {**prev, **prob.compile_s}
    return s


def _machine() -> dict:
    import platform

    return {"platform": platform.platform(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()]}


def plot(summary: dict, path):
    """Training surrogate against wall time (best so far; dots: every evaluation) for
    each method, and the held-out surrogate before and after."""
    from jax4wis import plots

    plt = plots._plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [2, 1]})
    j0 = summary["start"]["train"]["J"]
    colours = {"gradient": "C0", "bayes": "C1"}
    labels = {"gradient": "gradient (Adam through the loop)", "bayes": "Bayesian (GP-EI)"}
    names, held = ["start"], [summary["start"]["held_out"]["J"]]
    for m, r in summary["methods"].items():
        t = np.array([0.0] + [c[0] for c in r["curve"]])
        j = np.array([j0] + [np.nan if c[1] is None else c[1] for c in r["curve"]], float)
        best = np.fmin.accumulate(np.where(np.isfinite(j), j, np.inf))
        ax[0].plot(t[1:], j[1:], ".", color=colours[m], alpha=0.35, ms=4)
        ax[0].step(t, best, where="post", color=colours[m], label=labels[m])
        if r["best"] is not None:
            names.append(m)
            held.append(r["best"]["held_out"]["J"])
    ax[0].axhline(j0, color="grey", lw=0.8, ls="--", label="start (mpc.TUNED, DYCConfig())")
    ax[0].set(xlabel="wall time [s] (compilation excluded)",
              ylabel="training surrogate J", title=f"{summary['setup']['n_scenarios']} "
              f"training scenarios, {summary['setup']['seconds']:g} s each")
    ax[0].legend(fontsize=8)
    ax[1].bar(names, held, color=["grey"] + [colours[n] for n in names[1:]])
    ax[1].set(ylabel="held-out surrogate J", title="held-out scenarios")
    plots._save(plt, fig, os.path.dirname(os.path.abspath(path)), os.path.basename(path))


def report(summary: dict) -> str:
    st = summary["start"]
    lines = ["# tune-controller", "",
             f"Setup: `{json.dumps(summary['setup'])}`", "",
             "| method | evaluations | wall time [s] | compile [s] | training J | held-out J "
             "| held-out mean max departure [m] | held-out left road |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
             f"| start | 1 | - | - | {st['train']['J']:.4f} | {st['held_out']['J']:.4f} | "
             f"{st['held_out']['max_departure_m_mean']:.3f} | {st['held_out']['left_road']} |"]
    comp = summary.get("compile_s", {})
    for m, r in summary["methods"].items():
        b = r["best"]
        c = comp.get("grad" if m == "gradient" else "fwd")
        cs = "-" if c is None else f"{c:.0f}"
        if b is None:
            lines.append(f"| {m} | {r['evaluations']} | {r['elapsed_s']:.0f} | {cs} | "
                         "failed | | | |")
            continue
        h = b["held_out"]
        lines.append(f"| {m} | {r['evaluations']} | {r['elapsed_s']:.0f} | {cs} | "
                     f"{b['train']['J']:.4f} | {h['J']:.4f} | "
                     f"{h['max_departure_m_mean']:.3f} | {h['left_road']} |")
    lines += ["", "Best parameters:", "",
              "| | " + " | ".join(PARAM_NAMES) + " |",
              "| --- |" + " ---: |" * len(PARAM_NAMES),
              "| start | " + " | ".join(f"{st['theta'][k]:.4g}" for k in PARAM_NAMES) + " |"]
    for m, r in summary["methods"].items():
        if r["best"] is not None:
            lines.append(f"| {m} | " + " | ".join(f"{r['best']['theta'][k]:.4g}"
                                                for k in PARAM_NAMES) + " |")
    return "\n".join(lines) + "\n"
