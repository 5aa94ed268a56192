"""``jax4wis tune-controller``: a tuning run of the controllers' eight numbers by gradient
descent through the closed loop and by GP-EI, on ``jax4wis.controller_tuning``'s
objective; the run folder, its resume, the before/after summary, figure and report.
"""

from __future__ import annotations

import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax4wis import bayesopt as bo
from jax4wis import hostcpu, rundir, scenarios
from jax4wis.apps import plots
from jax4wis.controller_tuning import (PARAM_NAMES, ControllerParams, Setup, log_bounds,
                                       loop_config, make_objective, scenario_specs)

METHODS = ("gradient", "bayes")
FORMAT = "jax4wis-tune-controller/1"


def _finite(x) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, np.float64))))


class Problem:
    """A Setup's compiled objective on its training and held-out scenario batches."""

    def __init__(self, setup: Setup, lstm_est=None, log=print):
        self.setup = setup
        self.specs = {"train": scenario_specs(setup.n_scenarios, setup.seed),
                      "held_out": scenario_specs(setup.n_scenarios, setup.seed + 1000)}
        self.scens = {k: scenarios.batch(v) for k, v in self.specs.items()}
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
            f = hostcpu.jit(self.objective)
        else:
            f = hostcpu.jit(jax.value_and_grad(self.objective, has_aux=True))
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


def run_gradient(prob: Problem, out_dir, steps: int, budget_s: float | None, lr: float,
                 progress=True) -> list:
    """Adam on the log-parameters; ``steps`` gradient evaluations (the first at the
    start), or fewer when ``budget_s`` of wall time (compilation excluded, summed over
    resumes) is spent. A non-finite evaluation steps back halfway to the last finite
    point and halves the step size. Resumes from ``out_dir/state.npz`` (a resume must
    use the same ``lr``). Returns the history rows."""
    import optax
    from tqdm.auto import tqdm

    os.makedirs(out_dir, exist_ok=True)
    hist_path, state_path = (os.path.join(out_dir, n) for n in ("history.jsonl", "state.npz"))
    opt = optax.chain(optax.clip_by_global_norm(1.0),
                      optax.inject_hyperparams(optax.adam)(learning_rate=lr))
    theta = np.log(prob.x0)
    theta_ok = theta.copy()   # the last point whose evaluation was finite
    state = opt.init(jnp.asarray(theta))
    hist = rundir.read_jsonl(hist_path)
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
    rundir.rewrite_jsonl(hist_path, hist)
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
            rundir.append_jsonl(hist_path, row)
            hist.append(row)
            leaves = jax.tree.leaves(state)
            rundir.save_npz(state_path, step=len(hist), theta=theta, theta_ok=theta_ok, lr0=lr,
                        n_leaves=len(leaves),
                        **{f"leaf{i}": np.asarray(v) for i, v in enumerate(leaves)})
            bar.update(1)
            bar.set_postfix_str(f"J={j:.4g}" if ok else "non-finite")
    finally:
        bar.close()
    return hist


def search_space(prob: Problem):
    return bo.Space(tuple(bo.Real(k, float(np.exp(a)), float(np.exp(b)), log=True)
                          for k, a, b in zip(PARAM_NAMES, prob.lo, prob.hi)))


def run_bayes(prob: Problem, out_dir, trials: int, budget_s: float | None,
              progress=True) -> list:
    """GP-EI (``jax4wis.bayesopt``) on the same surrogate; the first trial is the
    starting point, then the optimiser's own. Elapsed time includes its proposals.
    ``budget_s`` is summed over resumes. Resumes from ``out_dir/trials.jsonl``. Returns
    the history rows."""
    from tqdm.auto import tqdm

    os.makedirs(out_dir, exist_ok=True)
    log_path, hist_path = (os.path.join(out_dir, n) for n in ("trials.jsonl", "history.jsonl"))
    # a resumed run goes on with the settings it began with, even under newer defaults
    opt = bo.open_run(search_space(prob), prob.setup.seed, log_path)
    hist = rundir.read_jsonl(hist_path)[:len(opt.trials)]
    rundir.rewrite_jsonl(hist_path, hist)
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
            rundir.append_jsonl(hist_path, row)
            hist.append(row)
            rundir.append_jsonl(log_path, trial.to_json())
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
    rundir.check_identity(os.path.join(out, "setup.json"),
                          {"format": FORMAT, "setup": setup.to_json()}, "setup",
                          "use another --out, or the same options to resume")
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
    rundir.write_json(os.path.join(out, "scenarios.json"), prob.specs, allow_nan=False)
    for m in methods:
        log(f"tune-controller: {m}")
        if m == "gradient":
            run_gradient(prob, os.path.join(out, m), steps, budget_s, lr, progress)
        else:
            run_bayes(prob, os.path.join(out, m), trials, budget_s, progress)
    summary = summarise(prob, out)
    rundir.write_json(os.path.join(out, "summary.json"), summary, allow_nan=False)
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
        hist = rundir.read_jsonl(os.path.join(out, m, "history.jsonl"))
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
    ax[0].axhline(j0, color="grey", lw=0.8, ls="--", label="start (mpc.TUNED, DYCGains())")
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
